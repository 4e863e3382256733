"""Run-time parameter changes: the pure logic (services/core/live_params.py) and, with real processes,
``lbcs param set/get`` against a running controller, recorded and re-run with a match."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from interfaces.messages import ControllerStatus, MissionOutcome, ParamChange
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, wait_for
from services.core.live_params import LiveParams
from sim_plant.analysis.arrival import scenario_arrival_radius_m

SHORT = ROOT / "scenarios" / "short_mission.toml"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SHORT)


# ---------------------------------------------------------------------------------------------
# real processes: change beta mid-run, acknowledged, recorded, re-run with a match
def lbcs(bus, *argv: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_param_set_mid_run_is_acknowledged_recorded_and_rerun_matches(bus, tmp_path):
    status, applied, outcome = Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.controller_status, ControllerStatus, status)
    bus.subscribe(bus.keys.param, ParamChange, applied)
    bus.subscribe(bus.keys.mission_outcome, MissionOutcome, outcome)
    rec = tmp_path / "param.mcap"
    common = [*bus.args(), "--sim-time"]
    bus.spawn("recorder", "record", "--out", str(rec), *bus.args())
    bus.spawn("mission", "mission", str(SHORT), *common)
    bus.spawn("plant", "plant", *common, "--speedup", "2", "--lockstep", "--start-paused")
    bus.spawn("controller", "controller", *common, "--lockstep")
    wait_for(lambda: len(status.snapshot()) > 20, 60, "the controller ticking")

    ok = lbcs(bus, "param", "set", "controller.beta", "12", *bus.args())
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "controller.beta = 12 (acknowledged by the controller: from tick" in ok.stdout
    from_tick = int(ok.stdout.split("from tick ")[1].split(",")[0])
    wait_for(lambda: applied.last(bus.keys.param) is not None, 10, "the applied change on controller/param")
    change = applied.last(bus.keys.param)
    assert (change.name, change.value_json, change.applied, change.from_tick) == ("controller.beta", "12", True, from_tick)

    bad = lbcs(bus, "param", "set", "controller.beta", "-1", *bus.args())
    assert bad.returncode == 2 and "'controller.beta' = -1" in bad.stderr, bad.stdout + bad.stderr
    unknown = lbcs(bus, "param", "set", "controller.speed", "3", *bus.args())
    assert unknown.returncode == 2 and "unknown parameter 'controller.speed'" in unknown.stderr
    got = lbcs(bus, "param", "get", "controller.beta", *bus.args())
    assert got.returncode == 0 and got.stdout.strip() == "controller.beta = 12.0", got.stdout + got.stderr
    assert "Traceback" not in bad.stderr + unknown.stderr + got.stderr

    wait_for(lambda: status.snapshot()[-1][1].tick > from_tick + 40, 60, "40 ticks with the new beta")
    assert bus.stop("recorder") == 0
    # the mission judges arrival with the formation the changed law rests in
    bus.stop("mission")
    wait_for(lambda: outcome.last(bus.keys.mission_outcome) is not None, 20, "the mission's outcome")
    scenario = load_scenario(SHORT)
    changed = LiveParams(scenario).check("controller.beta", 12.0)
    radius = outcome.last(bus.keys.mission_outcome).arrival_radius_m
    assert radius == pytest.approx(scenario_arrival_radius_m(changed))
    assert radius != pytest.approx(scenario_arrival_radius_m(scenario))
    out = tmp_path / "rerun.json"
    again = lbcs(bus, "rerun", str(rec), "--prefix", bus.keys.prefix, "--json", str(out), timeout=180)
    report = json.loads(out.read_text())
    assert again.returncode == 0 and "IDENTICAL" in again.stdout, again.stdout + again.stderr
    assert report["param_changes"] == [f"controller.beta=12@{from_tick}"]
    assert report["ticks"] > 40

    # without the recorded change the re-run must diverge from the tick it took effect
    from services.tools.rerun import compare, load_inputs
    mission, imps, poses, cmds, _ = load_inputs(rec, bus.keys.prefix)
    plain = compare(mission, imps, poses, cmds, form=None, sets=[], partial_ok=True)
    assert not plain["identical"] and plain["first_divergence"]["tick"] == from_tick


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_a_change_to_a_controller_that_does_not_tick_is_reported_as_queued(bus):
    """A controller waiting for a simulated clock (no plant) answers, but applies nothing until it
    ticks: the command says so (exit 1), never "acknowledged" nor "access control"."""
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", str(SHORT), *common)
    bus.spawn("controller", "controller", *common)
    wait_for(lambda: lbcs(bus, "param", "get", *bus.args(), "--timeout", "2").returncode == 0, 60,
             "the controller answering", interval_s=0.5)
    r = lbcs(bus, "param", "set", "controller.beta", "12", *bus.args(), "--timeout", "3")
    assert r.returncode == 1 and "accepted by the controller but not applied" in r.stderr, r.stdout + r.stderr
    assert "acknowledged" not in r.stdout and "access control" not in r.stderr
    got = lbcs(bus, "param", "get", "controller.beta", *bus.args())
    assert got.returncode == 0 and got.stdout.strip() == "controller.beta = 10.0", got.stdout + got.stderr
