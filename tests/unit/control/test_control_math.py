"""The control law's mathematics: gradients, the printed form, kernels, steering, switching."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lbcs_control import (
    ControlParams, Noise, SwitchConfig, SwitchingState, evaluate, gradient_reference,
    landmark_distances, lyapunov, lyapunov_all, subsystem_by_distance,
)
from lbcs_control.kernels import field_kernel
from sim_plant.kinematics import car_derivative

R_V = 1.2530


def spread_positions(rng: np.random.Generator, n: int, obstacles: np.ndarray | None = None,
                     box: float = 30.0, gap: float = 4.0) -> np.ndarray:
    """n positions at least ``gap`` apart and clear of the obstacles (well inside D(L_p))."""
    out: list[np.ndarray] = []
    while len(out) < n:
        c = rng.uniform(-box, box, size=2)
        if out and np.min(np.linalg.norm(np.array(out) - c, axis=1)) < gap:
            continue
        if obstacles is not None and obstacles.size and np.any(
                np.linalg.norm(obstacles[:, :2] - c, axis=1) < obstacles[:, 2] + R_V + 2.0):
            continue
        out.append(c)
    return np.array(out)


def make_params(rng, n, *, q=3, zeta=3.0, per_vehicle=True, form="exact"):
    waypoints = np.array([[60.0, 40.0], [120.0, -10.0], [200.0, 30.0]])
    obstacles = np.column_stack([rng.uniform(-40, 40, q), rng.uniform(-40, 40, q),
                                 rng.uniform(1.0, 3.0, q)]) if q else None
    gamma = rng.uniform(0.05, 0.3, n) if per_vehicle else 0.1
    b = rng.uniform(5.0, 15.0, (n, n))
    beta = (b + b.T) / 2 if per_vehicle else 10.0
    lam = rng.uniform(5.0, 15.0, (n, q)) if per_vehicle and q else 10.0
    delta = np.array([0.2, 0.3, 0.4]) if per_vehicle else 0.2
    return ControlParams.create(n=n, waypoints=waypoints, obstacles=obstacles, gamma=gamma,
                                beta=beta, lam=lam, delta=delta, zeta=zeta, form=form)


def fd_gradient(xy, p, params, noise, h=1e-6):
    """Central finite differences of L_p with respect to every x_i, y_i, (n, 2)."""
    grad = np.empty_like(xy)
    for i in range(xy.shape[0]):
        for d in range(2):
            plus, minus = xy.copy(), xy.copy()
            plus[i, d] += h
            minus[i, d] -= h
            grad[i, d] = (lyapunov(plus, p, params, noise) - lyapunov(minus, p, params, noise)) / (2 * h)
    return grad


# ----------------------------------------------------------------------------------------------
# exact form = gradient of L_p


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("with_noise", [False, True])
def test_exact_form_is_the_gradient_of_lp(seed, with_noise):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 9))
    params = make_params(rng, n, q=3, zeta=float(rng.uniform(0.5, 5.0)))
    xy = spread_positions(rng, n, params.obstacles)
    theta = rng.uniform(-np.pi, np.pi, n)
    noise = Noise.draw(rng, 0.3, n, 3) if with_noise else None
    for p in range(1, params.n_subsystems + 1):
        fd = fd_gradient(xy, p, params, noise)
        out = evaluate(xy, theta, p, params, noise, form="exact")
        got = np.column_stack([out.f, out.g])
        scale = np.max(np.abs(fd))
        assert np.max(np.abs(got - fd)) <= 1e-6 * scale, (p, got, fd)
        ref = gradient_reference(xy, p, params, noise, form="exact")
        np.testing.assert_allclose(ref, fd, rtol=0, atol=1e-6 * scale)


def test_exact_and_paper_forms_differ_in_general():
    """NOTES point 1: the printed (20)-(21) is not the gradient (zeta != 1, obstacles)."""
    rng = np.random.default_rng(3)
    params = make_params(rng, 6, q=2, zeta=3.0)
    xy = spread_positions(rng, 6, params.obstacles)
    exact = gradient_reference(xy, 1, params, form="exact")
    paper = gradient_reference(xy, 1, params, form="paper")
    assert np.max(np.abs(exact - paper)) > 0.05 * np.max(np.abs(exact))


# ----------------------------------------------------------------------------------------------
# paper form against a hand computation of (20)-(21)


def test_paper_form_matches_hand_computed_20_21():
    # 3 vehicles, 1 landmark + target, 1 obstacle; per-pair beta, per-vehicle gamma, zeta = 2.
    x = [0.0, 6.0, 2.0]
    y = [0.0, 1.0, 7.0]
    n = 3
    a, b = 50.0, 20.0  # target
    lx, ly = 30.0, -5.0  # landmark 1
    o1, o2, ro = 8.0, 8.0, 1.5  # obstacle
    alpha, delta1, zeta, r_v = 1e-6, 0.2, 2.0, R_V
    gamma = [0.1, 0.2, 0.3]
    beta = [[0.0, 10.0, 12.0], [10.0, 0.0, 8.0], [12.0, 8.0, 0.0]]
    lam = [5.0, 7.0, 9.0]

    xc = (x[0] + x[1] + x[2]) / 3
    yc = (y[0] + y[1] + y[2]) / 3
    H = 0.5 * ((xc - a) ** 2 + (yc - b) ** 2)
    V1 = 0.5 * ((xc - lx) ** 2 + (yc - ly) ** 2)

    def R(i):
        return 0.5 * ((x[i] - xc) ** 2 + zeta * (y[i] - yc) ** 2)

    def Q(i, j):
        return 0.5 * ((x[i] - x[j]) ** 2 + (y[i] - y[j]) ** 2 - (2 * r_v) ** 2)

    def W(i):
        return 0.5 * ((x[i] - o1) ** 2 + (y[i] - o2) ** 2 - (ro + r_v) ** 2)

    expected = []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        bracket = (alpha + delta1 * V1 + gamma[i] * R(i)
                   + sum(beta[i][j] / Q(i, j) for j in others) + lam[i] / W(i))
        f = ((xc - a) / n * bracket
             + H * (delta1 / n * (xc - lx) + gamma[i] * (x[i] - xc))
             - H * (2 * sum(beta[i][j] / Q(i, j) ** 2 * (x[i] - x[j]) for j in others)
                    + lam[i] / W(i) ** 2 * (x[i] - o1)))
        g = ((yc - b) / n * bracket
             + H * (delta1 / n * (yc - ly) + gamma[i] * (y[i] - yc))  # (21): no zeta, as printed
             - H * (2 * sum(beta[i][j] / Q(i, j) ** 2 * (y[i] - y[j]) for j in others)
                    + lam[i] / W(i) ** 2 * (y[i] - o2)))
        expected.append((f, g))

    params = ControlParams.create(
        n=3, waypoints=np.array([[lx, ly], [a, b]]), obstacles=np.array([[o1, o2, ro]]),
        alpha=alpha, delta=delta1, gamma=np.array(gamma), beta=np.array(beta),
        lam=np.array(lam).reshape(3, 1), zeta=zeta, r_v=r_v, form="paper")
    xy = np.column_stack([x, y])
    out = evaluate(xy, np.zeros(3), 1, params)
    got = np.column_stack([out.f, out.g])
    np.testing.assert_allclose(got, np.array(expected), rtol=1e-12)
    np.testing.assert_allclose(gradient_reference(xy, 1, params, form="paper"), np.array(expected),
                               rtol=1e-12)


# ----------------------------------------------------------------------------------------------
# numba kernel against the numpy reference


@pytest.mark.parametrize("n", [1, 2, 50])
@pytest.mark.parametrize("form", ["exact", "paper"])
@pytest.mark.parametrize("xi", [0.0, 0.4])
def test_kernel_matches_numpy_reference(n, form, xi):
    rng = np.random.default_rng(n)
    params = make_params(rng, n, q=5, zeta=2.5)
    xy = spread_positions(rng, n, params.obstacles, box=10.0 * math.sqrt(n) + 10.0)
    noise = Noise.draw(rng, xi, n, 5)
    for p in (1, params.n_subsystems):
        fg, lyap = np.empty((n, 2)), np.empty(params.n_subsystems)
        field_kernel(xy, p - 1, params.waypoints, params.obstacles, params.alpha, params.delta,
                     params.gamma, params.beta, params.lam, params.zeta, params.r_v,
                     form == "exact", noise.xi, noise.varpi, noise.rho, fg, lyap)
        ref = gradient_reference(xy, p, params, noise, form=form)
        np.testing.assert_allclose(fg, ref, rtol=1e-10, atol=1e-12 * np.max(np.abs(ref)))
        np.testing.assert_allclose(lyap, lyapunov_all(xy, params, noise), rtol=1e-10)
        out = evaluate(xy, np.zeros(n), p, params, noise, form=form)
        np.testing.assert_allclose(out.lyapunov, lyapunov_all(xy, params, noise), rtol=1e-10)


# ----------------------------------------------------------------------------------------------
# steering laws (24) through the kinematics (3) give (25); bounds (27)


@pytest.mark.parametrize("seed", range(5))
def test_steering_laws_give_25_through_kinematics(seed):
    rng = np.random.default_rng(100 + seed)
    n = 7
    params = make_params(rng, n, q=2)
    xy = spread_positions(rng, n, params.obstacles)
    theta = rng.uniform(-np.pi, np.pi, n)
    out = evaluate(xy, theta, 2, params)
    d = car_derivative(np.column_stack([xy, theta]), out.v, out.w, params.eta)
    np.testing.assert_allclose(d[:, 0], -out.kappa * out.f, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(d[:, 1], -out.kappa * out.g, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(d[:, :2], out.velocity, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("seed", range(20))
def test_speed_and_turn_rate_bounds_on_random_states(seed):
    rng = np.random.default_rng(200 + seed)
    n = int(rng.integers(1, 15))
    params = make_params(rng, n, q=3, form=("exact", "paper")[seed % 2])
    xy = spread_positions(rng, n, params.obstacles, gap=2 * R_V + rng.uniform(0.01, 3.0))
    theta = rng.uniform(-np.pi, np.pi, n)
    p = int(rng.integers(1, params.n_subsystems + 1))
    out = evaluate(xy, theta, p, params, Noise.draw(rng, float(rng.uniform(0, 1)), n, 3))
    assert np.all(np.abs(out.v) < params.v_max)
    assert np.all(np.abs(out.w) < 2 * params.v_max / params.eta)


def test_scalar_and_array_parameters_agree():
    rng = np.random.default_rng(7)
    n, q = 6, 2
    wp = np.array([[40.0, 10.0], [80.0, 0.0]])
    obs = np.array([[10.0, 10.0, 2.0], [-10.0, 5.0, 1.0]])
    scalar = ControlParams.create(n=n, waypoints=wp, obstacles=obs, gamma=0.15, beta=9.0,
                                  lam=11.0, delta=0.3, zeta=1.7)
    array = ControlParams.create(n=n, waypoints=wp, obstacles=obs, gamma=np.full(n, 0.15),
                                 beta=np.full((n, n), 9.0), lam=np.full((n, q), 11.0),
                                 delta=np.full(2, 0.3), zeta=1.7)
    xy = spread_positions(rng, n, obs)
    theta = rng.uniform(-np.pi, np.pi, n)
    for form in ("exact", "paper"):
        a = evaluate(xy, theta, 1, scalar, form=form)
        b = evaluate(xy, theta, 1, array, form=form)
        for name in ("f", "g", "v", "w", "kappa", "lyapunov"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


# ----------------------------------------------------------------------------------------------
# switching rule (18) and the state machine


def test_rule_18_edge_cases():
    d_lm = np.array([10.0, 20.0, 30.0])  # two landmarks + target
    assert subsystem_by_distance(0.0, d_lm) == 1
    assert subsystem_by_distance(9.999, d_lm) == 1
    assert subsystem_by_distance(10.0, d_lm) == 2  # d_LM1 <= d: switch exactly at the boundary
    assert subsystem_by_distance(19.999, d_lm) == 2
    assert subsystem_by_distance(20.0, d_lm) == 3
    assert subsystem_by_distance(1e9, d_lm) == 3  # never beyond m + 1
    assert subsystem_by_distance(5.0, np.array([30.0])) == 1  # only the target
    np.testing.assert_allclose(landmark_distances(np.array([0.0, 0.0]),
                                                  np.array([[3.0, 4.0, 1.0], [6.0, 8.0, 1.0]])),
                               [5.0, 10.0])


WAYPOINTS = np.array([[10.0, 0.0, 1.0], [20.0, 0.0, 1.0], [30.0, 0.0, 2.0]])


def drive(state: SwitchingState, path, dt=0.1, t0=0.0, held=False):
    """Feed a synthetic centroid path (K, 2): the commanded velocity at each sample is the one
    that takes the centroid to the next sample in dt (what a law obeyed exactly would do)."""
    t = t0
    path = np.asarray(path, float)
    for k, c in enumerate(path):
        vel = (path[k + 1] - c) / dt if k + 1 < len(path) else np.zeros(2)
        state.update(t, c, vel, held)
        t += dt
        if state.stalled:
            break
    return t


def straight(a, b, speed=1.0, dt=0.1):
    a, b = np.asarray(a, float), np.asarray(b, float)
    k = max(int(np.linalg.norm(b - a) / (speed * dt)), 1)
    return a + np.linspace(0, 1, k + 1)[:, None] * (b - a)


def hold(c, seconds, dt=0.1):
    return np.repeat(np.asarray(c, float)[None, :], int(seconds / dt), axis=0)


def test_distance_rule_switches_on_distance_not_arrival():
    s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="distance", rest_capture=False))
    # move 10 m in +y: never near landmark 1, yet (18) switches at d = d_LM1 = 10 m
    drive(s, straight([0, 0], [0, 10.5]))
    assert s.p == 2 and s.events[0].reason == "distance"


def test_arrival_rule_switches_inside_disc_and_latches():
    s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="arrival", rest_capture=False))
    drive(s, straight([0, 0], [8.5, 0]))
    assert s.p == 1
    drive(s, straight([8.5, 0], [9.5, 0]))
    assert s.p == 2 and s.events[-1].reason == "arrival"
    drive(s, straight([9.5, 0], [0, 0]))  # going back never switches back
    assert s.p == 2


def test_rest_capture_switches_near_landmark_and_stall_without_it():
    rest_point = [7.5, 0.0]  # 2.5 m from landmark 1, outside its 1 m disc, inside 1 + 5 m
    path = np.vstack([straight([0, 0], rest_point), hold(rest_point, 60.0)])
    with_cap = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="arrival", rest_capture=True,
                                                                   rest_time_s=5.0, stall_time_s=30.0))
    drive(with_cap, np.vstack([straight([0, 0], rest_point), hold(rest_point, 10.0)]))
    assert with_cap.p == 2 and with_cap.events[0].reason == "rest" and not with_cap.stalled
    assert 7.5 + 5.0 - 0.3 <= with_cap.events[0].t_s <= 7.5 + 5.0 + 0.3

    without = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="arrival", rest_capture=False,
                                                                  stall_time_s=30.0))
    t = drive(without, path)
    assert without.p == 1 and without.stalled
    assert t == pytest.approx(7.5 + 30.0, abs=0.5)


def test_rest_far_from_landmark_is_a_stall_even_with_capture():
    far = [3.0, 5.0]  # far outside the capture radius of landmark 1
    s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="arrival", rest_capture=True,
                                                            stall_time_s=10.0))
    drive(s, np.vstack([straight([0, 0], far), hold(far, 20.0)]))
    assert s.stalled and s.p == 1 and not s.events


def test_rest_at_target_is_not_a_stall():
    s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="arrival", stall_time_s=5.0))
    path = np.vstack([straight([0, 0], [10, 0]), straight([10, 0], [20, 0]),
                      straight([20, 0], [30, 0]), hold([30, 0], 20.0)])
    drive(s, path)
    assert s.p == 3 and not s.stalled and s.at_target(np.array([30.0, 0.0]))
    assert [e.reason for e in s.events] == ["arrival", "arrival"]


def test_moving_resets_rest_timer():
    s = SwitchingState(WAYPOINTS, np.zeros(2), SwitchConfig(rule="arrival", rest_capture=True,
                                                            rest_time_s=5.0, stall_time_s=8.0))
    far = np.array([3.0, 5.0])
    path = [far] * 40 + [far + [0.5, 0]] + [far + [0.5, 0]] * 40  # 4 s rest, a jump, 4 s rest
    drive(s, np.array(path))
    assert not s.stalled


def test_limit_steering_creeps_only_for_turns_it_cannot_follow():
    """A front-steered car creeps at v_turn_min to turn in place, but a turn it can already follow
    at the commanded speed (the law's tiny (v, w) near rest) keeps that speed: no creep, no cap."""
    from sim_plant.kinematics import limit_steering
    eta, phi, v_min = 2.0, math.atan(2.0), 0.05  # cap |w| <= |v| tan(phi) / eta = |v|
    v, w = limit_steering(np.array([0.0, 0.0017, 0.0017, -0.01, 0.3]),
                          np.array([-1.0, -3.8e-6, 0.5, 0.02, 0.9]), eta, phi, v_min)
    np.testing.assert_allclose(v, [0.05, 0.0017, 0.05, -0.05, 0.3])
    np.testing.assert_allclose(w, [-0.05, -3.8e-6, 0.05, 0.02, 0.3])
