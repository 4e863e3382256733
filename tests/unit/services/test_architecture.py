"""The import rules are declared, not hand-checked: import-linter's contracts in pyproject.toml
(services over sim_plant over the law and the interfaces; the role packages inside services;
the Zenoh-free plant API; the pure law), run here in-process as ``lint-imports`` runs them in
CI. Also: no import cycle between our modules, and the lists kept twice across the layering."""

from __future__ import annotations

from pathlib import Path

import grimp
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[3]
OURS = ("lbcs_control", "sim_plant", "interfaces", "services")


def test_the_import_contracts_are_kept(monkeypatch):
    monkeypatch.chdir(ROOT)
    assert lint_imports(no_cache=True, no_logo=True) == 0, "run lint-imports for the broken contract"


def test_a_broken_contract_is_reported(tmp_path, monkeypatch):
    """The checker is live: a contract the code breaks (the plant port imports the service
    core) fails."""
    (tmp_path / "broken.toml").write_text(
        '[tool.importlinter]\nroot_packages = ["services"]\n\n[[tool.importlinter.contracts]]\n'
        'name = "port without core"\ntype = "forbidden"\nsource_modules = ["services.plant.port"]\n'
        'forbidden_modules = ["services.core"]\n', encoding="utf-8")
    monkeypatch.chdir(ROOT)
    assert lint_imports(config_filename=str(tmp_path / "broken.toml"), no_cache=True, no_logo=True) == 1


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a list of modules (first == last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


def test_find_cycle_reports_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles_between_our_modules():
    """Imports between our modules form no cycle (function-level imports included: that is how
    the launcher and launcher_mavlink hid theirs). A package's __init__ importing its own
    submodules is not a cycle of concepts."""
    graph = grimp.build_graph(*OURS)
    modules = set(graph.modules)
    deps = {m: {d for d in graph.find_modules_directly_imported_by(m)
                if d in modules and d != m and not m.startswith(d + ".")} for m in modules}
    cycle = find_cycle(deps)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_scenario_vocabulary_is_the_laws():
    """interfaces and lbcs_control may not import each other, so the scenario keeps its own list
    of law forms and switching rules (to name them in its errors); this keeps the two one list."""
    from interfaces import scenario
    from lbcs_control import FORMS, RULES

    assert scenario.FORMS == FORMS
    assert scenario.SWITCHING_RULES == RULES


def test_scenario_switching_defaults_are_the_laws():
    """The scenario's [controller] defaults for the switching options are SwitchConfig's."""
    from dataclasses import fields

    from interfaces.scenario import ControllerConfig
    from lbcs_control import SwitchConfig

    ours, law = ControllerConfig(), SwitchConfig()
    for f in fields(SwitchConfig):
        mine = ours.switching if f.name == "rule" else getattr(ours, f.name)
        assert mine == getattr(law, f.name), f.name
