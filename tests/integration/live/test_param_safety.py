"""Run-time parameters checked for safety, with real processes: with the safety layer on,
``lbcs param set controller.beta 0`` (the law's pair avoidance off) costs progress, never a
collision; a change that makes the law unusable, or touches the layer, is refused with the reason."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from interfaces.messages import ControllerStatus, MissionStatus
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, wait_for
from services.core.live_params import (
    LiveParams, ParamDesk, ParamError, SwarmNow, law_problem,
)
from interfaces.codec import encode
from interfaces.messages import ParamChange

SHORT = ROOT / "scenarios" / "short_mission.toml"


def lbcs(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_a_change_giving_non_finite_commands_is_refused_and_beta_0_is_not():
    scenario = load_scenario(SHORT)
    now = SwarmNow(scenario.poses[:, :2].copy(), scenario.poses[:, 2].copy(), 1)
    ids = scenario.vehicle_ids
    live = LiveParams(scenario)
    desk = ParamDesk(live, "m1", lambda change: law_problem(change.params, now, ids))
    request = lambda name, value: encode(ParamChange(0, 1, "", name, value, False, "", -1, -1))  # noqa: E731
    huge = desk.offer(request("controller.gamma", "1e308"), "q", 1)
    assert "controller.gamma = 1e308: refused: the law gives non-finite commands" in huge.reason
    assert desk.offer(request("controller.beta", "0"), "q", 1).reason == ""  # queued: the layer copes
    with pytest.raises(ParamError, match="fixed at start"):
        live.check("safety.margin_m", 0.0)
    unknown = SwarmNow(np.full((scenario.n, 2), np.nan), np.zeros(scenario.n), 1)
    assert law_problem(live.prepare("controller.gamma", 1e308).params, unknown, ids) is None


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_beta_0_mid_run_costs_progress_never_a_collision(bus):
    status, mstatus = Latest(), Latest()
    bus.subscribe(bus.keys.controller_status, ControllerStatus, status)
    bus.subscribe(bus.keys.mission_status, MissionStatus, mstatus)
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", str(SHORT), *common)
    bus.spawn("plant", "plant", *common, "--speedup", "4")
    bus.spawn("controller", "controller", *common)
    wait_for(lambda: len(status.snapshot()) > 10, 90, "the controller ticking")
    assert status.snapshot()[-1][1].safety_filter

    # beta = 0 first, while the swarm is surely on its way (each tool takes seconds to start on a
    # loaded machine); then the refusals
    off = lbcs("param", "set", "controller.beta", "0", *bus.args())
    assert off.returncode == 0 and "acknowledged" in off.stdout, off.stdout + off.stderr
    refused = lbcs("param", "set", "controller.gamma", "1e308", *bus.args())
    assert refused.returncode == 2 and "non-finite commands" in refused.stderr, refused.stdout + refused.stderr
    layer = lbcs("param", "set", "safety.margin_m", "0", *bus.args())
    assert layer.returncode == 2 and "fixed at start" in layer.stderr, layer.stdout + layer.stderr
    assert "Traceback" not in refused.stderr + layer.stderr + off.stderr

    def last_mission():
        got = mstatus.last(bus.keys.mission_status)
        return got if got is not None else MissionStatus(0, 0, "", "running", "", 1, 1, 0.0, -1.0, 0, False, 0.0)

    # the vehicles, no longer repelled by the law, close in until the layer holds them apart; the
    # layer may let them through in the end (the mission then succeeds late), never into a collision
    wait_for(lambda: sum(status.snapshot()[-1][1].interventions) > 50, 90, "the layer intervening")
    t_first = last_mission().elapsed_s
    wait_for(lambda: last_mission().elapsed_s > t_first + 15.0 or last_mission().state != "running", 60,
             "15 s of mission time held apart")
    final = last_mission()
    r_v = load_scenario(SHORT).geometry.r_v
    assert final.state in ("running", "succeeded") and final.collisions == 0, final
    assert final.min_separation_m >= 2.0 * r_v, final
    last = status.snapshot()[-1][1]
    assert last.safety_filter and sum(last.interventions) > 50 and not last.safety_braking
