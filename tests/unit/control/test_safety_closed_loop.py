"""Closed loops where the pure law breaks 2 r_V (or an obstacle's r_V) and the safety layer
keeps the bound: the sampled live-timing loop on actuators with lag and rate limits, and the
offline RK4 loop (both engines)."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces.scenario import load_scenario, scenario_from_dict, scenario_to_dict
from lbcs_control.safety import BRAKING
from sim_plant.actuators import ActuatorLimits
from sim_plant.analysis.metrics import min_pair_distance
from sim_plant.sampled import simulate_sampled
from sim_plant.simulate import simulate

SCENARIOS = "scenarios"


def _scenario(name: str, **sections):
    data = scenario_to_dict(load_scenario(f"{SCENARIOS}/{name}.toml"))
    for section, values in sections.items():
        data[section] = {**data.get(section, {}), **values}
    return scenario_from_dict(data)


def _min_separation(log) -> float:
    return min(min_pair_distance(np.ascontiguousarray(p[:, :2])) for p in log.poses)


@pytest.fixture(scope="module")
def no_repulsion():
    """The short mission without the law's pair avoidance (beta = 0: nothing keeps the vehicles
    apart but the layer), on rover-like actuators: 0.2 s lag, 0.5 m/s/s, 1 rad/s/s."""
    scenario = _scenario("short_mission", controller={"beta": 0.0},
                         safety={"accel_m_s2": 0.5, "decel_m_s2": 0.5, "turn_accel_rad_s2": 1.0,
                                 "lag_s": 0.2})
    actuators = ActuatorLimits(accel_m_s2=0.5, decel_m_s2=0.5, turn_accel_rad_s2=1.0, lag_s=0.2,
                               timeout_s=scenario.live.command_timeout_s)
    return scenario, actuators


def test_the_pure_law_collides_on_lagging_actuators_and_the_layer_keeps_2_r_v(no_repulsion):
    scenario, actuators = no_repulsion
    bound = 2.0 * scenario.geometry.r_v
    pure = simulate_sampled(scenario, t_end_s=45.0, actuators=actuators, stop_on_convergence=False)
    safe = simulate_sampled(scenario, t_end_s=45.0, actuators=actuators, safety_filter=True,
                            stop_on_convergence=False)
    assert _min_separation(pure) < bound - 1.0
    assert _min_separation(safe) >= bound + scenario.safety.margin_m - 1e-6
    assert safe.safety_status.shape == (len(safe.t), scenario.n)
    assert (safe.safety_status != 0).any()
    # a stop flagged "no safe command" happens where the bound, worked out again from the new
    # state, is more pessimistic than the certificate of the tick before: rare, and still safe
    assert (safe.safety_status == BRAKING).mean() < 0.005


def test_a_layer_assuming_worse_actuators_than_the_real_ones_is_still_safe(no_repulsion):
    scenario, _ = no_repulsion
    quicker = ActuatorLimits(accel_m_s2=2.0, decel_m_s2=2.0, turn_accel_rad_s2=4.0, lag_s=0.05,
                             timeout_s=0.3)
    log = simulate_sampled(scenario, t_end_s=45.0, actuators=quicker, safety_filter=True,
                           stop_on_convergence=False)
    assert _min_separation(log) >= 2.0 * scenario.geometry.r_v + scenario.safety.margin_m - 1e-6


def test_offline_the_layer_keeps_vehicles_off_obstacles_the_law_ignores():
    """Example 8.3 without obstacle avoidance (lambda = 0) drives through an obstacle; with the
    layer every vehicle stays r_V + margin off every obstacle and the engines agree."""
    scenario = _scenario("ex8_3_obstacles", controller={"lambda": 0.0},
                         simulation={"t_end": 150.0})
    pure = simulate(scenario, engine="compiled")
    assert pure.summary.min_obstacle_clearance < scenario.geometry.r_v
    runs = {engine: simulate(scenario, engine=engine, safety_filter=True)
            for engine in ("compiled", "python")}
    compiled, python = runs["compiled"], runs["python"]
    clearance = scenario.geometry.r_v + scenario.safety.margin_m
    assert compiled.summary.min_obstacle_clearance >= clearance - 1e-3
    assert compiled.summary.collision_free and compiled.safety.interventions.sum() > 0
    np.testing.assert_allclose(compiled.log.poses, python.log.poses, atol=1e-9)
    np.testing.assert_array_equal(compiled.safety.interventions, python.safety.interventions)
    assert compiled.summary.safety_interventions == python.summary.safety_interventions
