"""The switching logic is exact about what it does (issue 9, section 4, and the law side of 1).

Each test names the point it pins down. The state machine is driven with synthetic centroid
paths (commanded velocity = the one that reaches the next sample), the controller and the
simulators with the real law and the real plant.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from interfaces.scenario import ScenarioError, load_scenario, scenario_from_dict, scenario_to_dict
from lbcs_control import (
    ControlParams, Noise, SwitchConfig, SwitchingState, commanded_centroid_velocity, evaluate,
    gradient_reference, lyapunov,
)
from lbcs_control.loop import SwitchedController
from sim_plant.from_scenario import make_command_hold, make_controller, make_plant
from sim_plant.simulate import simulate

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"
WAYPOINTS = np.array([[10.0, 0.0, 1.0], [20.0, 0.0, 1.0], [30.0, 0.0, 2.0]])
DT = 0.1


def drive(state: SwitchingState, path, held=False, t0=0.0):
    """Feed centroid samples DT apart; returns the events made and the time reached."""
    path = np.asarray(path, float)
    events, t = [], t0
    for k, c in enumerate(path):
        vel = (path[k + 1] - c) / DT if k + 1 < len(path) else np.zeros(2)
        ev = state.update(t, c, vel, held)
        if ev is not None:
            events.append(ev)
        t += DT
    return events, t


def line(a, b, speed):
    a, b = np.asarray(a, float), np.asarray(b, float)
    k = max(int(round(np.linalg.norm(b - a) / (speed * DT))), 1)
    return a + np.linspace(0, 1, k + 1)[:, None] * (b - a)


def still(c, seconds):
    return np.repeat(np.asarray(c, float)[None, :], int(round(seconds / DT)), axis=0)


def load(name: str, **controller):
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    if not controller:
        return sc
    data = scenario_to_dict(sc)
    data["controller"] = dict(data["controller"], **controller)
    return scenario_from_dict(data)


# ----------------------------------------------------------------------------------------------
# (a) rest_time_s = 0


@pytest.mark.parametrize("value", [0.0, -1.0, math.nan])
def test_rest_time_zero_or_negative_is_rejected_naming_the_field(value):
    with pytest.raises(ValueError, match=r"rest_time_s .*got"):
        SwitchConfig(rest_time_s=value)
    with pytest.raises(ScenarioError) as info:
        load("short_mission", rest_time_s=value)
    assert info.value.field == "controller.rest_time_s"
    assert f"= {value!r}" in str(info.value)


def test_moving_swarm_never_switches_by_rest_however_short_the_rest_time():
    # 0.9 m/s straight through the capture zone of landmark 1 (5 m margin), never into its disc
    for rest_time in (1e-9, DT / 2, DT, 1.0):
        s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(
            rule="arrival", pass_capture=False, rest_time_s=rest_time, stall_time_s=30.0))
        events, _ = drive(s, line([0.0, 3.0], [16.0, 3.0], 0.9))
        assert [e.reason for e in events] == [], rest_time
        assert not s.stalled


# ----------------------------------------------------------------------------------------------
# (b) the new L_p acts from the step at which the switch happens


def test_tick_that_switches_commands_with_the_new_subsystem():
    params = ControlParams.create(n=3, waypoints=np.array([[5.0, 0.0], [30.0, 20.0]]))
    sw = SwitchingState(np.array([[5.0, 0.0, 3.0], [30.0, 20.0, 2.0]]), np.zeros(2),
                        SwitchConfig(rule="arrival"))
    ctrl = SwitchedController(params, sw)
    xy = np.array([[2.0, -2.0], [6.0, 3.0], [7.0, -1.0]])  # centroid (5, 0): inside the disc
    theta = np.array([0.3, -1.0, 2.0])
    res = ctrl.tick(0.0, xy, theta, np.ones(3, bool))
    assert res.switched is not None and res.p == 2
    new, old = evaluate(xy, theta, 2, params), evaluate(xy, theta, 1, params)
    np.testing.assert_array_equal(res.v, new.v)
    np.testing.assert_array_equal(res.w, new.w)
    np.testing.assert_array_equal(res.velocity, new.velocity)
    assert np.max(np.abs(res.v - old.v)) > 1e-3  # and that is a different command


def test_offline_simulation_steps_with_the_new_subsystem_from_the_switch_step():
    sc = load_scenario(SCENARIOS / "short_mission.toml")
    sc = sc.with_overrides(simulation=dict(vars(sc.simulation), log_every=1, t_end=40.0))
    res = simulate(sc)
    (event,) = res.events
    k = int(np.argmax(res.log.p == 2))
    # the first step run under p = 2 is the step at which the switch was decided
    assert res.log.t[k] == pytest.approx(event.t_s, abs=1e-9)
    from sim_plant.from_scenario import control_params

    params = control_params(sc)
    out = evaluate(res.log.poses[k, :, :2], res.log.poses[k, :, 2], 2, params)
    np.testing.assert_allclose(res.log.v[k], out.v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.log.w[k], out.w, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# (c) "(18) as printed, nothing added" is one explicit choice


def test_paper_rule_adds_nothing_to_18():
    rest_point = [7.5, 0.0]  # within capture of landmark 1, outside its disc, d < d_LM1
    path = np.vstack([line([0, 0], rest_point, 1.0), still(rest_point, 40.0)])
    paper = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="paper", rest_capture=True,
                                                                pass_capture=True))
    events, _ = drive(paper, path)
    assert events == [] and paper.stalled  # no rest capture, and the deadlock is reported
    distance = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="distance"))
    events, _ = drive(distance, path)
    assert [e.reason for e in events] == ["rest"]  # the default distance rule is (18) + rest
    # moving past landmark 1 at distance < d_LM1 and turning away: pass capture is arrival-only
    sweep = np.vstack([line([0, 0], [9.0, 3.0], 1.0), line([9.0, 3.0], [0.0, 6.0], 1.0)])
    for rule in ("paper", "distance"):
        s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule=rule, rest_capture=False))
        assert drive(s, sweep)[0] == [], rule


def test_paper_rule_in_a_scenario_turns_the_captures_off_and_checks_ordering_11():
    sc = load("short_mission", switching="paper", rest_capture=True, pass_capture=True)
    assert sc.controller.switching == "paper"
    assert not sc.controller.rest_capture and not sc.controller.pass_capture
    assert scenario_from_dict(scenario_to_dict(sc)).controller == sc.controller
    with pytest.raises(ScenarioError, match="ordering"):
        data = scenario_to_dict(sc)
        data["target"] = {"x": 5.0, "y": 5.0, "r": 1.0}
        scenario_from_dict(data)


def test_bends_back_with_the_paper_rule_stalls_and_with_distance_completes():
    # NOTES point 6 under (18): the rest point lies short of d_LM1, so (18) alone deadlocks
    paper = simulate(load("bends_back", switching="paper")).summary
    assert paper["switching"] == "paper"
    assert paper["stop_reason"] == "stalled" and paper["switch_times"] == []
    dist = simulate(load("bends_back", switching="distance")).summary
    assert dist["converged"] and dist["switch_reasons"] == ["rest"]


# ----------------------------------------------------------------------------------------------
# (d) a rest inside the landmark disc that no rule will end is a stall


@pytest.mark.parametrize("rule", ["paper", "distance"])
def test_rest_inside_the_disc_short_of_d_lm_is_a_stall_under_18(rule):
    inside = [9.5, 0.0]  # in landmark 1's 1 m disc, but d = 9.5 < d_LM1 = 10
    s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule=rule, rest_capture=False,
                                                            stall_time_s=10.0))
    events, _ = drive(s, np.vstack([line([0, 0], inside, 1.0), still(inside, 15.0)]))
    assert events == [] and s.p == 1 and s.stalled


def test_bends_back_with_a_wide_disc_stalls_under_the_distance_rule_without_rest_capture():
    # the rest point of L_1 (3.5 m from the centre) inside a 5 m disc, short of d_LM1
    sc = load_scenario(SCENARIOS / "bends_back.toml")
    data = scenario_to_dict(sc)
    data["controller"] = dict(data["controller"], switching="distance", rest_capture=False)
    data["landmarks"] = [dict(data["landmarks"][0], r=5.0)]
    for form in ("paper", "exact"):
        s = simulate(scenario_from_dict(data), form=form).summary
        assert s["stop_reason"] == "stalled" and s["final_subsystem"] == 1, form
        assert s["landmark_closest_approach"][0] < 5.0, form  # it did rest inside the disc


# ----------------------------------------------------------------------------------------------
# (e) varpi is symmetric by construction


def test_noise_rejects_an_asymmetric_varpi_naming_it():
    rng = np.random.default_rng(1)
    a = rng.uniform(-1, 1, (4, 4))
    with pytest.raises(ValueError, match=r"Noise\.varpi must be symmetric.*varpi\[0, 1\]"):
        Noise(0.5, a, np.zeros((4, 0)))
    with pytest.raises(ValueError, match=r"Noise\.varpi must lie in \[-1, 1\]"):
        Noise(0.5, 3.0 * (a + a.T), np.zeros((4, 0)))
    with pytest.raises(ValueError, match=r"Noise\.rho must have shape"):
        Noise(0.5, (a + a.T) / 2, np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"Noise\.xi"):
        Noise(1.5, (a + a.T) / 2, np.zeros((4, 0)))
    ok = Noise(0.5, (a + a.T) / 2, rng.uniform(-1, 1, (4, 2)))
    params = ControlParams.create(n=4, waypoints=np.array([[50.0, 0.0]]),
                                  obstacles=np.array([[-20.0, 20.0, 2.0], [20.0, -20.0, 1.0]]))
    xy = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [6.0, 6.0]])
    out = evaluate(xy, np.zeros(4), 1, params, ok)  # kernel (upper triangle) = reference (both)
    np.testing.assert_allclose(np.column_stack([out.f, out.g]),
                               gradient_reference(xy, 1, params, ok), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="noise.varpi must be"):
        evaluate(xy[:3], np.zeros(3), 1, ControlParams.create(n=3, waypoints=np.array([[9.0, 0.0]])),
                 ok)


# ----------------------------------------------------------------------------------------------
# (f) exact differentiates what is floored


def _floored_state():
    # vehicles 0-1 are 2.8 m apart (Q = 0.78) and varpi_01 = -1, xi = 1: Q + xi varpi < Q / 2;
    # vehicle 2 is 0.3 m from an obstacle's margin with rho = -1: floored too.
    xy = np.array([[0.0, 0.0], [2.8, 0.3], [10.0, 3.0], [-6.0, 8.0]])
    obstacles = np.array([[10.0, 6.553, 2.0], [-30.0, -30.0, 1.5]])
    params = ControlParams.create(n=4, waypoints=np.array([[40.0, 10.0], [80.0, -10.0]]),
                                  obstacles=obstacles, zeta=2.0, form="exact")
    varpi = np.full((4, 4), 0.3)
    varpi[0, 1] = varpi[1, 0] = -1.0
    rho = np.full((4, 2), 0.2)
    rho[2, 0] = -1.0
    return xy, params, Noise(1.0, varpi, rho)


def test_exact_form_is_the_gradient_where_the_noise_floor_acts():
    xy, params, noise = _floored_state()
    from lbcs_control.potentials import obstacle_avoidance, pair_avoidance

    q, w = pair_avoidance(xy, params.r_v), obstacle_avoidance(xy, params.obstacles, params.r_v)
    assert q[0, 1] + noise.varpi[0, 1] < 0.45 * q[0, 1]  # floored, and not at the kink
    assert w[2, 0] + noise.rho[2, 0] < 0.45 * w[2, 0]
    h = 1e-6
    fd = np.empty_like(xy)
    for i in range(xy.shape[0]):
        for d in range(2):
            plus, minus = xy.copy(), xy.copy()
            plus[i, d] += h
            minus[i, d] -= h
            fd[i, d] = (lyapunov(plus, 1, params, noise) - lyapunov(minus, 1, params, noise)) / (2 * h)
    out = evaluate(xy, np.zeros(4), 1, params, noise)
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(np.column_stack([out.f, out.g]), fd, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(gradient_reference(xy, 1, params, noise), fd, rtol=0, atol=1e-6 * scale)


# ----------------------------------------------------------------------------------------------
# (g) rest and stall from the law; a held swarm is held, never stalled, never switched


def test_held_swarm_never_switches_stalls_or_rests():
    s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="arrival", pass_capture=False,
                                                            stall_time_s=5.0))
    rest_point = [7.5, 0.0]
    drive(s, line([0, 0], rest_point, 1.0))
    events, t = drive(s, still(rest_point, 60.0), held=True, t0=8.0)
    assert events == [] and not s.stalled and s.held
    events, t = drive(s, np.vstack([line(rest_point, [10.0, 0.0], 1.0)]), held=True, t0=t)
    assert events == [] and s.p == 1  # not even the arrival rule acts on held poses
    # released: windows start afresh, so the rest capture needs rest_time_s of its own
    events, t2 = drive(s, still([9.5, 3.0], 4.0), t0=t)
    assert events == [] and not s.held
    events, _ = drive(s, still([9.5, 3.0], 2.0), t0=t2)
    assert [e.reason for e in events] == ["rest"]


def _controller(name: str, **controller) -> tuple[SwitchedController, object]:
    sc = load(name, **controller)
    return make_controller(sc), sc


def test_controller_reports_held_and_suspends_switching_stall_and_convergence():
    ctrl, sc = _controller("short_mission", stall_time_s=5.0)
    xy, theta = sc.poses[:, :2].copy(), sc.poses[:, 2].copy()
    fresh = np.ones(sc.n, bool)
    fresh[1] = False
    for k in range(200):  # 10 s, poses frozen, one vehicle stale
        res = ctrl.tick(0.05 * k, xy, theta, fresh)
        assert res.held and not res.stalled and not res.converged and res.switched is None
        assert res.v[1] == 0.0 and res.w[1] == 0.0
    # at the target, at rest, but held: not converged
    tgt = sc.target[:2]
    ring = tgt + 3.0 * np.column_stack([np.cos(np.arange(sc.n) * 2 * np.pi / sc.n),
                                        np.sin(np.arange(sc.n) * 2 * np.pi / sc.n)])
    ctrl.switching.p = ctrl.switching.n_subsystems
    res = ctrl.tick(20.0, ring, np.zeros(sc.n), fresh)
    assert res.held and not res.converged
    never_seen = xy.copy()
    never_seen[0] = np.nan
    assert ctrl.tick(20.05, never_seen, theta, np.ones(sc.n, bool)).held


def test_frozen_poses_the_law_moves_are_not_a_stall_nor_a_rest():
    # A plant that ignores commands (poses fresh but not moving): the law still commands motion,
    # so this is neither a stall nor a rest at the landmark. Measured from motion it was both.
    ctrl, sc = _controller("short_mission", stall_time_s=10.0)
    lm = sc.landmarks[0]
    xy = sc.poses[:, :2] - sc.poses[:, :2].mean(axis=0) + lm[:2] + [lm[2] + 2.0, 0.0]
    theta = sc.poses[:, 2]
    for k in range(400):  # 20 s within capture of landmark 1, outside its disc
        res = ctrl.tick(0.05 * k, xy, theta, np.ones(sc.n, bool))
        assert res.switched is None and not res.stalled
        assert np.hypot(*commanded_centroid_velocity(res.velocity)) > sc.controller.rest_speed_m_s


def _lockstep(sc, t_end_s: float):
    """Controller at 20 Hz on the real plant at 100 Hz, poses every tick; ticks until stall."""
    ctrl, plant, hold = make_controller(sc), make_plant(sc), make_command_hold(sc)
    t_ns, tick_ns, step_ns, res = 0, 50_000_000, 10_000_000, None
    while t_ns <= round(t_end_s * 1e9):
        if t_ns % tick_ns == 0:
            res = ctrl.tick(t_ns * 1e-9, plant.state[:, :2].copy(), plant.state[:, 2].copy(),
                            np.ones(plant.n, bool))
            hold.take(np.arange(plant.n), res.v, res.w, np.zeros(plant.n, bool), t_ns, t_ns)
            if res.stalled or res.converged:
                break
        plant.set(*hold.in_force(t_ns)[:2])
        plant.step(step_ns * 1e-9)
        t_ns += step_ns
    return ctrl, res, t_ns * 1e-9


def test_sampled_loop_rests_and_stalls_from_the_law_although_it_chatters():
    # At L_1's rest point the 20 Hz loop chatters (each vehicle ~0.5 m/s back and forth, the
    # centroid ~0.09 m/s): an instantaneous speed never rests, so the swarm waited for ever.
    ctrl, res, t = _lockstep(load("bends_back", rest_capture=False), 150.0)
    assert res.stalled and ctrl.switching.p == 1 and t < 120.0
    ctrl, res, t = _lockstep(load("bends_back"), 200.0)
    assert [e.reason for e in ctrl.switching.events] == ["rest"] and res.converged
