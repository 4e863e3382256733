"""Shared fixtures and the parallel-run rules.

``bus``: a loopback Zenoh peer in the test process for integration tests (each test its own
port and prefix). ``./test.sh`` runs the suite on every core (pytest-xdist, ``--dist
loadgroup``): tests are independent by their ports, prefixes and tmp_path, except the groups
below, whose members run one after the other on one worker.
"""

from __future__ import annotations

import pytest

from livebus import Bus

# Tests whose ``lbcs up`` listens where it does by default (tcp/127.0.0.1:7447, else the next
# free port: a probe that two launchers at once would race for), or that need 7447 itself; and
# the network-namespace tests (fixed namespace names and addresses). Every other ``lbcs up`` in
# the suite is given ``--listen`` on a free port.
SERIAL_GROUPS: dict[str, tuple[str, ...]] = {
    "default_port": (
        "integration/live/test_supervision.py::test_other_commands_find_a_local_lbcs_up_with_no_flags",
        "integration/live/test_live_system.py::test_up_completes_the_short_mission",
    ),
    "netns": ("integration/security/test_netns.py::",),
    # Tests that need the same numba kernels that the setup's warm-up (sim_plant/warm.py) does
    # not compile: on one worker the first compiles them (~8 s of CPU) and the rest load them;
    # spread over the workers at once, each compiled them (4 x 9 s at the start of a fresh run).
    "kernels_large_n": ("unit/control/test_large_n.py::",),
    "kernels_reference_loop": ("unit/control/test_compiled_loop.py::",),
}


def _shared_fixtures(item) -> tuple[str, ...]:
    """The module- or session-scoped fixtures defined in ``item``'s own module that it uses (a
    running system its tests share): run on different workers, each would start one of its own."""
    defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    module = getattr(item, "module", None)
    if module is None or "integration/" not in item.nodeid:
        return ()
    return tuple(sorted(name for name, fixturedefs in defs.items() for d in fixturedefs
                        if d.scope in ("module", "session")
                        and getattr(d.func, "__module__", None) == module.__name__))


def pytest_collection_modifyitems(config, items):
    used = {prefix: False for prefixes in SERIAL_GROUPS.values() for prefix in prefixes}
    grouped: set[str] = set()
    for item in items:
        for group, prefixes in SERIAL_GROUPS.items():
            for prefix in prefixes:
                if prefix in item.nodeid:
                    item.add_marker(pytest.mark.xdist_group(group))
                    used[prefix] = True
                    grouped.add(item.nodeid)
        shared = _shared_fixtures(item)
        if item.nodeid not in grouped and shared:
            # one worker for the tests of a shared system: it starts once
            item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}:{'+'.join(shared)}"))
            grouped.add(item.nodeid)
    # The long ones first: the groups (whole modules, or tests one after the other), then the
    # other integration tests, then the unit tests, which fill the workers at the end.
    items.sort(key=lambda it: 0 if it.nodeid in grouped else 1 if "integration/" in it.nodeid else 2)
    full_run = not config.args or any(a.rstrip("/").endswith("tests") for a in config.args)
    missing = [p for p, hit in used.items() if not hit]
    if full_run and missing and not config.option.keyword and not config.option.markexpr:
        raise pytest.UsageError(f"tests/conftest.py SERIAL_GROUPS names tests that do not exist: {missing}")


@pytest.fixture
def bus(tmp_path, request):
    b = Bus(tmp_path, prefix=f"lbcs/t{abs(hash(request.node.nodeid)) % 10**8}")
    yield b
    failed = getattr(request.node, "rep_call", None) is not None and request.node.rep_call.failed
    b.close()
    if failed:
        for name in b.procs:
            print(f"----- {name} log -----\n{b.log(name)}")


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, "rep_" + rep.when, rep)


@pytest.fixture(autouse=True)
def _own_runtime_dir(tmp_path, monkeypatch):
    """Each test its own discovery directory (interfaces/discovery.py: where a running lbcs up
    says where it listens): run in parallel, a tool with no --connect finds the system its own
    test started, never another test's (and two tests' systems never clash on a prefix)."""
    monkeypatch.setenv("LBCS_RUNTIME_DIR", str(tmp_path / "lbcs-runtime"))
