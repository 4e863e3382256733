"""The sampled simulator's link and run-time hooks (sim_plant.link, sim_plant.sampled): pose
delay with true stamps, jitter never replacing a newer pose, drops, radio cuts after which the
vehicles drive on to their command timeout and brake, command latency, and the truth-based
summary."""

from __future__ import annotations

import math

import numpy as np
import pytest

from interfaces.scenario import scenario_from_dict
from sim_plant.actuators import ActuatorLimits
from sim_plant.link import Cut, LinkModel, PosePath
from sim_plant.sampled import run_sampled


def straight_scenario(**live) -> object:
    """One vehicle heading at a target 100 m ahead: it drives at v_max until far beyond the run."""
    return scenario_from_dict({
        "vehicles": {"poses": [[0.0, 0.0, 0.0]], "ids": ["a"]},
        "target": {"x": 100.0, "y": 0.0, "r": 2.0},
        "controller": {"switching": "arrival", "form": "exact"},
        "simulation": {"t_end": 6.0},
        "live": {"command_timeout_s": 0.5, **live},
    })


def test_poses_arrive_late_with_their_own_stamp_and_a_late_older_copy_is_not_taken():
    path = PosePath(2, LinkModel(delay_s=0.1))
    state = np.zeros((2, 3))
    path.publish(0.0, state, np.ones(2), np.zeros(2))
    path.deliver(0.05)
    assert np.isnan(path.pose).all() and np.isneginf(path.stamp_s).all()
    path.publish(0.05, state + 1.0, np.ones(2), np.zeros(2))
    path.deliver(0.1)
    assert (path.stamp_s == 0.0).all() and (path.pose == 0.0).all()
    path.deliver(0.15)
    assert (path.stamp_s == 0.05).all() and (path.pose == 1.0).all()
    # jitter: a pose that arrives after a newer one is not taken
    path = PosePath(1, LinkModel())
    path._air.append((np.array([0.3]), 0.0, np.zeros((1, 3)), np.zeros(1), np.zeros(1)))
    path._air.append((np.array([0.2]), 0.1, np.ones((1, 3)), np.zeros(1), np.zeros(1)))
    path.deliver(0.4)
    assert path.stamp_s[0] == 0.1 and path.pose[0, 0] == 1.0 and not path._air


def test_a_cut_silences_only_its_vehicles_and_drops_are_counted():
    path = PosePath(3, LinkModel(cuts=(Cut(1.0, 0.5, (1,)),), drop_prob=0.5, seed=3))
    for k in range(40):
        t = 0.025 * k + 0.9
        path.publish(t, np.full((3, 3), t), np.zeros(3), np.zeros(3))
        path.deliver(t)
        if 1.0 <= t < 1.5:
            assert path.stamp_s[1] < 1.0  # nothing from vehicle 1 during its cut
    assert path.stamp_s[1] >= 1.5 - 0.025 * 6 and path.dropped > 20
    with pytest.raises(ValueError, match="drop_prob"):
        LinkModel(drop_prob=1.0)


def _speed_at(run, t_s: float) -> float:
    return float(run.log.v[np.searchsorted(run.log.t, t_s), 0])


def test_a_radio_cut_drives_on_to_the_command_timeout_then_brakes():
    """Cut at 2 s for 3 s: the actuators hold the last command 0.5 s (the command timeout) then
    brake at 1 m/s/s; the distance covered in the cut is v (0.5 + lag) + v^2 / 2 a from the last
    command, not the 3 s at speed an unbounded blind time would give."""
    scenario = straight_scenario()
    acts = ActuatorLimits(accel_m_s2=1.0, decel_m_s2=1.0, lag_s=0.1, timeout_s=0.5)
    free = run_sampled(scenario, actuators=acts, stop_on_convergence=False)
    cut = run_sampled(scenario, actuators=acts, stop_on_convergence=False,
                      link=LinkModel(cuts=(Cut(2.0, 3.0),)))
    x_free = free.log.poses[:, 0, 0]
    x_cut = cut.log.poses[:, 0, 0]
    k_cut, k_end = np.searchsorted(cut.log.t, [2.0, 5.0])
    v = _speed_at(free, 1.9)
    assert v > 0.9
    # the controller sees no pose during the cut: its last one is from just before 2 s
    assert x_cut[k_end - 1] == pytest.approx(x_cut[k_cut], abs=1e-9)
    # after the cut the truth: drove on for about 0.5 + 0.1 s, then braked (v^2 / 2 a)
    moved = cut.summary.vehicle_distance_to_target_m["a"]
    free_moved = free.summary.vehicle_distance_to_target_m["a"]
    assert 100.0 - moved < 100.0 - free_moved - 2.0  # it stopped, the free one did not
    k_after = np.searchsorted(cut.log.t, 5.06)
    travelled_in_cut = cut.log.poses[k_after, 0, 0] - x_cut[k_cut]
    assert travelled_in_cut == pytest.approx(v * 0.6 + v * v / 2.0, abs=0.15)


def test_command_latency_delays_the_first_motion_and_a_stale_link_holds_the_vehicles():
    scenario = straight_scenario()
    acts = ActuatorLimits(lag_s=0.1, timeout_s=0.5)
    late = run_sampled(scenario, actuators=acts, t_end_s=1.0, stop_on_convergence=False,
                       link=LinkModel(command_latency_s=0.25))
    moving = late.log.poses[:, 0, 0] > 1e-9
    first = late.log.t[np.argmax(moving)]
    assert first == pytest.approx(0.35 + 0.05, abs=0.051)  # acts at 0.35 s, seen at the next pose/tick
    # poses older than the pose timeout: the controller holds, nothing moves (a safe stop)
    stale = run_sampled(scenario, actuators=acts, t_end_s=2.0, stop_on_convergence=False,
                        link=LinkModel(delay_s=0.6))
    assert stale.summary.vehicle_distance_to_target_m["a"] == pytest.approx(100.0)


def converging_pair():
    """Two vehicles 8 m apart pulled together by the law without its pair avoidance (beta = 0)
    on their way to a target 30 m away: the pure law drives them into each other."""
    return scenario_from_dict({
        "vehicles": {"poses": [[0.0, -4.0, 0.5], [0.0, 4.0, -0.5]], "ids": ["a", "b"]},
        "target": {"x": 30.0, "y": 0.0, "r": 2.0},
        "controller": {"switching": "arrival", "form": "exact", "beta": 0.0, "gamma": 2.0},
        "simulation": {"t_end": 8.0},
    })


def test_the_summary_is_the_truth_at_every_physics_step_not_the_poses_seen():
    """With poses 0.3 s late the controller sees the pair apart when it is not; the summary's
    min separation is the plant's, and the layer (given the true pose age) keeps the bound."""
    scenario = converging_pair()
    run = run_sampled(scenario, link=LinkModel(delay_s=0.3), stop_on_convergence=False)
    seen = np.hypot(*(run.log.poses[:, 0, :2] - run.log.poses[:, 1, :2]).T)
    assert run.summary.min_separation < np.nanmin(seen) - 1e-3
    assert not run.summary.collision_free and run.interventions is None
    first = run_sampled(scenario, link=LinkModel(delay_s=0.3), stop_on_convergence=False, stop_on_collision=True)
    assert first.summary.stop_reason == "collision" and first.summary.t_end < run.summary.t_end
    assert 2 * scenario.geometry.r_v - 0.05 < first.summary.min_separation < 2 * scenario.geometry.r_v
    safe = run_sampled(scenario, link=LinkModel(delay_s=0.3), stop_on_convergence=False, safety_filter=True)
    assert safe.summary.min_separation >= 2 * scenario.geometry.r_v + scenario.safety.margin_m - 1e-6
    assert safe.interventions.sum() > 0 and safe.summary.safety_interventions["a"] > 0


def test_the_compiled_plant_step_equals_the_numpy_reference_to_rounding():
    from sim_plant.plant import SwarmPlant

    rng = np.random.default_rng(5)
    poses = np.column_stack([rng.uniform(-5, 5, (6, 2)), rng.uniform(-3, 3, 6)])
    ref, fast = SwarmPlant(poses, 2.0, compiled=False), SwarmPlant(poses, 2.0)
    assert fast.compiled and not SwarmPlant(poses, 2.0, phi_max=1.1).compiled  # steering limit: numpy
    for _ in range(300):
        v, w = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6)
        for plant in (ref, fast):
            plant.set(v, w)
            plant.step(0.01)
    np.testing.assert_allclose(fast.state, ref.state, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fast.applied_v, ref.applied_v)
