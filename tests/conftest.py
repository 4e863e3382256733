"""Shared fixtures. ``bus``: a loopback Zenoh peer in the test process for integration tests."""

from __future__ import annotations

import pytest

from livebus import Bus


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
