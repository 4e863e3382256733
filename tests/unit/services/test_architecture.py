"""Imports flow one way: services -> sim_plant -> (lbcs_control, interfaces); the last two use
none of our other packages. Checked on the source, so a stray import fails here first."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
OURS = {"lbcs_control", "sim_plant", "interfaces", "services"}
ALLOWED = {
    "lbcs_control": set(),
    "interfaces": set(),
    "sim_plant": {"lbcs_control", "interfaces"},
    "services": {"lbcs_control", "interfaces", "sim_plant"},
}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & OURS


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_flow_one_way(package):
    bad = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        extra = imported_packages(path) - ALLOWED[package] - {package}
        if extra:
            bad[str(path.relative_to(ROOT))] = sorted(extra)
    assert not bad, f"{package} may not import {bad}"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, known: set[str]) -> set[str]:
    """Our modules that ``path`` imports, anywhere in the file (function-level imports too)."""
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.add(base)
            found |= {f"{base}.{a.name}" for a in node.names}
    # a submodule import also runs its package's __init__, which cannot form a cycle we care about
    return {m for m in found if m in known and m != me}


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
    """Imports inside a package form no cycle either (function-level imports included: that is
    how the launcher and launcher_mavlink hid theirs)."""
    paths = [p for pkg in sorted(ALLOWED) for p in sorted((ROOT / pkg).rglob("*.py"))]
    known = {module_name(p) for p in paths}
    graph = {module_name(p): imported_modules(p, known) for p in paths}
    packages = {m for m in known if (ROOT / m.replace(".", "/") / "__init__.py").exists()}
    # package __init__ files that import their own submodules are not a cycle of concepts
    graph = {m: {d for d in deps if not (d in packages and m.startswith(d + "."))} for m, deps in graph.items()}
    cycle = find_cycle(graph)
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
