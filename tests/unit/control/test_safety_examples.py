"""On the paper's examples with ideal actuation the safety layer is inactive: the same
trajectories, switch times and summary figures, to the bit, and 0 interventions."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces.scenario import load_scenario
from sim_plant.simulate import simulate

EXAMPLES = ["ex8_1_obstacle_free", "ex8_2_linear_formation", "ex8_3_obstacles", "ex9_1_noise"]
SAFETY_FIELDS = {"safety_filter", "safety_interventions", "safety_braking", "wall_time_s"}


@pytest.mark.parametrize("name", EXAMPLES)
def test_the_layer_leaves_the_papers_examples_unchanged(name):
    scenario = load_scenario(f"scenarios/{name}.toml")
    pure = simulate(scenario, engine="compiled")
    safe = simulate(scenario, engine="compiled", safety_filter=True)
    assert safe.log.poses.tobytes() == pure.log.poses.tobytes()
    assert safe.log.v.tobytes() == pure.log.v.tobytes()
    assert safe.log.lyapunov.tobytes() == pure.log.lyapunov.tobytes()
    assert [e.t_s for e in safe.events] == [e.t_s for e in pure.events]
    same = {k: v for k, v in safe.summary.to_json().items() if k not in SAFETY_FIELDS}
    assert same == {k: v for k, v in pure.summary.to_json().items() if k not in SAFETY_FIELDS}
    assert pure.summary.safety_filter is False and pure.summary.safety_interventions is None
    assert safe.summary.safety_filter is True
    assert safe.summary.safety_interventions == {vid: 0 for vid in scenario.vehicle_ids}
    assert int(np.sum(safe.safety.braking)) == 0
