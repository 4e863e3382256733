"""`lbcs rerun` re-runs the law, not the safety layer: a recorded command that the layer changed
at its tick (ControllerStatus.safety_modified / safety_braking) is counted and left out of the
comparison; the same change unmarked is a divergence."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from interfaces.messages import Command, Mission, Pose
from interfaces.scenario import load_scenario, scenario_to_dict
from services.tools.rerun import compare
from sim_plant.from_scenario import make_controller

ROOT = Path(__file__).resolve().parents[3]
PERIOD_NS = 50_000_000


def recorded_run(ticks: int = 4):
    """A mission, its poses and the law's own commands, as a live controller would record them."""
    scenario = load_scenario(ROOT / "scenarios" / "short_mission.toml")
    ids = scenario.vehicle_ids
    mission = Mission(0, 0, "m1", scenario_to_dict(scenario))
    ctrl = make_controller(scenario)
    xy, theta = scenario.poses[:, :2].copy(), scenario.poses[:, 2].copy()
    poses: dict = {}
    commands = []
    for k in range(ticks):
        stamp = k * PERIOD_NS
        for i, vid in enumerate(ids):
            poses[(vid, k)] = [("plant", Pose(vid, k, stamp, float(xy[i, 0]), float(xy[i, 1]), float(theta[i]), 0.0, 0.0))]
        res = ctrl.tick(stamp * 1e-9, xy, theta, np.ones(len(ids), dtype=bool))
        for i, vid in enumerate(ids):
            commands.append((stamp, Command(vid, k, stamp, float(res.v[i]), float(res.w[i]), 0.0, 0.0, k, stamp, k, False)))
        xy = xy + 0.05 * np.column_stack([res.v * np.cos(theta), res.v * np.sin(theta)])
        theta = theta + 0.05 * res.w
    return mission, poses, commands, ids


def test_a_command_the_layer_changed_is_counted_not_a_divergence() -> None:
    mission, poses, commands, ids = recorded_run()
    assert compare(mission, [], poses, commands, form=None, sets=[])["identical"]
    # tick 2: the layer slowed the first vehicle down (as the controller records it)
    changed = [(t, replace(c, v_m_s=c.v_m_s * 0.5) if (c.tick, c.vehicle_id) == (2, ids[0]) else c)
               for t, c in commands]
    plain = compare(mission, [], poses, changed, form=None, sets=[])
    assert not plain["identical"] and plain["first_divergence"]["tick"] == 2
    marked = compare(mission, [], poses, changed, form=None, sets=[], safety_changed={2: {ids[0]}})
    assert marked["identical"] and marked["safety_changed_commands"] == 1
    assert marked["commands_compared"] == 4 * len(ids) - 1 and marked["ticks"] == 4
