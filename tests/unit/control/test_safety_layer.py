"""The safety layer (lbcs_control.safety): its bound against the simulated worst case, its
guarantee on commands it lets through, pass-through where the law is safe, the vectorised code
against a brute-force reference, and braking when boxed in."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lbcs_control.safety import BRAKING, HELD, INACTIVE, MODIFIED, SafetyFilter, SafetyLimits
from lbcs_control.safety_bound import NF, advance, family
from lbcs_control.safety_kernels import _all_pairs, candidate_pairs, pair_budgets, solve_vehicle
from sim_plant.actuators import ActuatorLimits, Actuators

from safety_worst_case import (
    Schedule, min_obstacle_gap, min_pair_distance, simulate,
)

ETA, R_V, V_MAX, W_MAX = 2.0, 1.253, 1.0, 1.0


def limits(**kw) -> SafetyLimits:
    base = dict(r_v=R_V, eta=ETA, v_max=V_MAX, w_max=W_MAX, margin_m=0.1, accel_m_s2=1.0,
                decel_m_s2=1.0, turn_accel_rad_s2=2.0, lag_s=0.1, blind_s=0.5)
    base.update(kw)
    return SafetyLimits(**base)


def test_advance_bounds_every_simulated_future_of_the_family():
    """The closed-form advance is never below the simulated worst case, along any direction,
    for any hold duration, with random states, rates, lags, caps and commands."""
    rng = np.random.default_rng(7)
    worst = -math.inf
    for _ in range(60):
        a_up, a_dn, w_rate = rng.uniform(0.3, 3.0, 3)
        th = rng.uniform(-math.pi, math.pi)
        va, vp, vc = rng.uniform(-1, 1, 3)
        wa, wp, wc = rng.uniform(-1, 1, 3)
        if rng.random() < 0.3:
            vc = wc = 0.0
        tau1 = rng.uniform(0.0, 0.3)
        cap = rng.uniform(0.0, 1.0) if rng.random() < 0.3 else 10.0
        hold = rng.uniform(0.0, 0.8)
        fam = np.empty(NF)
        family(fam, th, min(va, vp), max(va, vp), min(wa, wp), max(wa, wp), vc, wc, tau1, cap,
               hold, 0.5 * ETA, a_up, a_dn, w_rate)
        schedules = []
        for h in np.linspace(0.0, hold, 5):
            times, vs, ws = [0.0], [vp], [wp]
            if cap < tau1:
                times, vs, ws = times + [cap], vs + [0.0], ws + [0.0]
            times, vs, ws = times + [tau1], vs + [vc], ws + [wc]
            schedules.append(Schedule(tuple(times), tuple(vs), tuple(ws), tau1 + h))
        paths = simulate(np.array([0.0, 0.0, th]), va, wa, schedules, eta=ETA, accel=a_up,
                         decel=a_dn, turn_accel=w_rate, dt=2e-3)
        for ang in np.linspace(-math.pi, math.pi, 16, endpoint=False):
            m = np.array([math.cos(ang), math.sin(ang)])
            worst = max(worst, float((paths @ m).max()) - advance(fam, m[0], m[1]))
    assert worst <= 1e-9


def test_advance_is_exact_for_straight_motion():
    """Going straight, the bound is the travel itself: hold, then the braking distance."""
    fam = np.empty(NF)
    family(fam, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.1, 10.0, 0.5, 1.0, 1.0, 1.0, 2.0)
    assert advance(fam, 1.0, 0.0) == pytest.approx(0.1 + 0.5 + 0.5)
    assert advance(fam, 0.0, 1.0) == 0.0  # nothing sideways
    assert advance(fam, -1.0, 0.0) == 0.0  # nothing backwards


def _adversarial_run(n: int, seconds: float, lim: SafetyLimits, seed: int):
    """A closed loop in which a 'law' drives every vehicle at full speed toward the swarm's
    centroid, filtered by the layer, on actuators with the layer's own limits. Yields, at each
    tick, what the filter saw and sent and the commands in flight."""
    rng = np.random.default_rng(seed)
    side = 4.0 * math.sqrt(n)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(0.0, side, 2)
        if all(np.hypot(*(p - q)) > lim.separation_m + 1.0 for q in pts):
            pts.append(p)
    state = np.column_stack([np.array(pts), rng.uniform(-math.pi, math.pi, n)])
    act = Actuators(n, ActuatorLimits(lim.accel_m_s2, lim.decel_m_s2, lim.turn_accel_rad_s2,
                                      lim.lag_s, lim.blind_s))
    filt = SafetyFilter(lim, n)
    tick, dt = 0.05, 0.005
    everyone = np.arange(n)
    for k in range(int(seconds / tick)):
        t = k * tick
        goal = state[:, :2].mean(axis=0) + rng.normal(0.0, 0.5, 2)
        err = np.arctan2(goal[1] - state[:, 1], goal[0] - state[:, 0]) - state[:, 2]
        err = np.arctan2(np.sin(err), np.cos(err))
        v_law = V_MAX * np.cos(err)
        w_law = np.clip(2.0 * err, -W_MAX, W_MAX)
        pose_state, av, aw = state.copy(), act.v.copy(), act.w.copy()
        res = filt.apply(t, state[:, :2], state[:, 2], v_law, w_law, np.zeros(n, bool), av, aw,
                         np.zeros(n))
        in_flight = [(ta - t, idx.copy(), vv.copy(), ww.copy()) for ta, idx, vv, ww in act._in_flight]
        target = (act._target_v.copy(), act._target_w.copy(), act._received_s - t)
        yield t, pose_state, av, aw, res, in_flight, target
        act.send(t, everyone, res.v, res.w)
        for s in range(int(round(tick / dt))):
            v, w = act.step(t + s * dt, dt)
            th = state[:, 2] + 0.5 * w * dt
            state[:, 0] += dt * (v * np.cos(th) - 0.5 * ETA * w * np.sin(th))
            state[:, 1] += dt * (v * np.sin(th) + 0.5 * ETA * w * np.cos(th))
            state[:, 2] += w * dt


def _futures(i, lim, res, in_flight, target, holds):
    """Every covered future of vehicle i after this tick, as actuator schedules: commands
    already in flight arrive as sent; this tick's arrives after the lag and is held for h, or
    never arrives (blind); the plant's timeout stops a command held too long."""
    tv, tw, t_rx = target
    base_t, base_v, base_w = [0.0], [tv[i]], [tw[i]]
    last_rx = t_rx[i]
    for ta, idx, vv, ww in in_flight:
        j = np.nonzero(idx == i)[0]
        if j.size:
            base_t.append(max(ta, 0.0))
            base_v.append(float(vv[j[0]]))
            base_w.append(float(ww[j[0]]))
            last_rx = max(last_rx, ta)
    blind = Schedule(tuple(base_t), tuple(base_v), tuple(base_w), last_rx + lim.blind_s)
    out = [blind]
    for h in holds:
        out.append(Schedule(tuple(base_t) + (lim.lag_s,), tuple(base_v) + (float(res.v[i]),),
                            tuple(base_w) + (float(res.w[i]),), lim.lag_s + h))
    return out


@pytest.mark.parametrize("seed", [1, 2])
def test_commands_let_through_keep_every_pair_apart_in_every_covered_future(seed):
    """Closed loop against an adversarial law: at sampled ticks, every vehicle's possible
    futures (this tick's command held 0..blind_s then braking, or never received) are simulated
    with the actuator model. No two vehicles come within 2 r_V + margin when both receive the
    command (any holds), when neither does (the whole swarm loses the link), and when one does
    not, unless the layer reports that vehicle's partner as exposed to it."""
    lim = limits()
    holds = np.linspace(0.0, lim.blind_s, 4)
    checked = intervened = exposed = 0
    for k, (t, pose, av, aw, res, in_flight, target) in enumerate(_adversarial_run(5, 6.0, lim, seed)):
        intervened += int(res.intervened.sum())
        exposed += int(((res.exposed > 0) & ~res.intervened).sum())
        assert not res.braking.any(), f"t = {t}: no safe command for {np.nonzero(res.braking)[0]}"
        if k % 6 != 5:
            continue
        paths = [simulate(pose[i], av[i], aw[i], _futures(i, lim, res, in_flight, target, holds),
                          eta=ETA, accel=lim.accel_m_s2, decel=lim.decel_m_s2,
                          turn_accel=lim.turn_accel_rad_s2, dt=4e-3, horizon_s=2.5)
                 for i in range(len(pose))]
        for i in range(len(pose)):
            for j in range(i + 1, len(pose)):
                a, b = paths[i], paths[j]  # variant 0: blind, then the holds
                combos = [(a[:, 1:], b[:, 1:]), (a[:, :1], b[:, :1])]
                if res.exposed[i] == 0:
                    combos.append((a[:, 1:], b[:, :1]))
                if res.exposed[j] == 0:
                    combos.append((a[:, :1], b[:, 1:]))
                for x, y in combos:
                    d = min_pair_distance(x, y)
                    assert d >= lim.separation_m - 1e-6, f"t = {t}: {i}-{j} {d:.4f} m"
                    checked += 1
    assert checked >= 150 and intervened > 20  # the law pushed, the layer acted
    assert exposed == 0  # a command the layer passes unchanged is certified against partial losses


def test_the_law_passes_unchanged_to_the_bit_where_every_constraint_is_slack():
    rng = np.random.default_rng(3)
    n = 30
    xy = np.column_stack([np.arange(n) * 9.0, np.zeros(n)])  # 9 m apart: far beyond any reach
    theta = rng.uniform(-math.pi, math.pi, n)
    v, w = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    lim = limits(obstacles=np.array([[0.0, 50.0, 3.0]]))
    res = SafetyFilter(lim, n).apply(0.0, xy, theta, v, w, np.zeros(n, bool), v, w, np.full(n, 0.03))
    assert (res.status == INACTIVE).all()
    assert res.v.tobytes() == v.tobytes() and res.w.tobytes() == w.tobytes()


def test_a_vehicle_speeding_into_a_parked_one_is_slowed_just_enough():
    """Head-on toward a parked vehicle: the command is reduced (not zeroed) while there is
    room, and the worst case then stops short of 2 r_V + margin."""
    lim = limits()
    gap = 0.7  # braking from 0.6 m/s needs 0.24 m, the law's 1 m/s held 0.98 m
    xy = np.array([[0.0, 0.0], [lim.separation_m + gap, 0.0]])
    theta = np.zeros(2)
    v, w = np.array([1.0, 0.0]), np.zeros(2)
    applied = np.array([0.6, 0.0])
    res = SafetyFilter(lim, 2).apply(0.0, xy, theta, v, w, np.zeros(2, bool), applied, np.zeros(2),
                                     np.zeros(2))
    assert res.status[0] == MODIFIED and 0.0 < res.v[0] < 1.0 and res.status[1] == INACTIVE
    futures = [Schedule((0.0, lim.lag_s), (0.6, float(res.v[0])), (0.0, float(res.w[0])), lim.lag_s + h)
               for h in np.linspace(0, lim.blind_s, 6)]
    path = simulate(np.array([0.0, 0.0, 0.0]), 0.6, 0.0, futures, eta=ETA, accel=1.0, decel=1.0,
                    turn_accel=2.0)
    assert path[..., 0].max() <= gap + 1e-9  # stops within the gap
    assert path[..., 0].max() >= gap - 0.02  # and uses it: the bound is exact going straight


def test_boxed_in_at_speed_brakes_and_says_so():
    """Moving at 1 m/s with parked vehicles 2.7 m away all around (gap 0.09 m, braking needs
    0.6 m): no command is safe; the layer brakes and reports it."""
    lim = limits()
    d = lim.separation_m + 0.09
    ring = [(d * math.cos(a), d * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 6, endpoint=False)]
    xy = np.array([(0.0, 0.0)] + ring)
    n = len(xy)
    v = np.r_[1.0, np.zeros(n - 1)]
    applied = v.copy()
    res = SafetyFilter(lim, n).apply(0.0, xy, np.zeros(n), v, np.zeros(n), np.zeros(n, bool),
                                     applied, np.zeros(n), np.zeros(n))
    assert res.status[0] == BRAKING and res.v[0] == 0.0 and res.w[0] == 0.0
    # at rest in the same box, a command to move is cut to the little the gap allows
    res = SafetyFilter(lim, n).apply(0.0, xy, np.zeros(n), v, np.zeros(n), np.zeros(n, bool),
                                     np.zeros(n), np.zeros(n), np.zeros(n))
    assert res.status[0] == MODIFIED and 0.0 <= res.v[0] < 0.3
    futures = [Schedule((0.0, lim.lag_s), (0.0, float(res.v[0])), (0.0, float(res.w[0])),
                        lim.lag_s + h) for h in np.linspace(0, lim.blind_s, 6)]
    path = simulate(np.zeros(3), 0.0, 0.0, futures, eta=ETA, accel=1.0, decel=1.0, turn_accel=2.0)
    assert np.hypot(path[..., 0] - d, path[..., 1]).min() >= lim.separation_m - 1e-9


def test_a_vehicle_heading_for_an_obstacle_stops_clear_of_it():
    lim = limits(obstacles=np.array([[4.0, 0.3, 2.0]]))  # 0.66 m beyond r_V + margin
    xy, theta = np.array([[0.0, 0.0]]), np.array([0.0])
    res = SafetyFilter(lim, 1).apply(0.0, xy, theta, np.array([1.0]), np.array([0.1]),
                                     np.zeros(1, bool), np.array([1.0]), np.array([0.1]), np.zeros(1))
    assert res.status[0] == MODIFIED
    futures = [Schedule((0.0, lim.lag_s), (1.0, float(res.v[0])), (0.1, float(res.w[0])), lim.lag_s + h)
               for h in np.linspace(0, lim.blind_s, 6)]
    path = simulate(np.array([0.0, 0.0, 0.0]), 1.0, 0.1, futures, eta=ETA, accel=1.0, decel=1.0,
                    turn_accel=2.0)
    assert min_obstacle_gap(path, lim.obstacles[0]) >= lim.obstacle_clearance_m - 1e-6


def test_a_held_vehicle_keeps_its_hold_and_an_old_pose_keeps_others_away():
    lim = limits()
    xy = np.array([[0.0, 0.0], [lim.separation_m + 1.5, 0.0]])
    v, w = np.array([1.0, 0.0]), np.zeros(2)
    hold = np.array([False, True])
    applied = np.array([0.0, -1.0])  # the held vehicle was last seen driving toward the other
    fresh = SafetyFilter(lim, 2).apply(0.0, xy, np.zeros(2), v, w, hold, applied, np.zeros(2),
                                       np.array([0.0, 0.0]))
    old = SafetyFilter(lim, 2).apply(0.0, xy, np.zeros(2), v, w, hold, applied, np.zeros(2),
                                     np.array([0.0, 0.4]))
    assert fresh.status[1] == HELD and old.status[1] == HELD and fresh.v[1] == 0.0
    assert old.v[0] < fresh.v[0]  # where it may be now is less known: less room for vehicle 0


def _reference_filter(lim, xy, theta, v, w, hold, v_lo, v_hi, w_lo, w_hi, tau1, cap):
    """The layer written as plain loops over every pair (no grid, no CSR): the same math."""
    n, he = len(xy), 0.5 * lim.eta
    fams = {}
    for i in range(n):
        for kind, (vc, wc, t1, hold_s) in {
                "law": (0.0 if hold[i] else v[i], 0.0 if hold[i] else w[i], tau1[i], lim.blind_s),
                "brk": (0.0, 0.0, tau1[i], lim.blind_s), "bl": (0.0, 0.0, cap[i], 0.0)}.items():
            f = np.empty(NF)
            family(f, theta[i], v_lo[i], v_hi[i], w_lo[i], w_hi[i], vc, wc, t1, cap[i], hold_s, he,
                   lim.accel_m_s2, lim.decel_m_s2, lim.turn_accel_rad_s2)
            fams[i, kind] = f
    rows = {i: [] for i in range(n)}
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy = xy[j] - xy[i]
            d = math.hypot(dx, dy)
            m = (dx / d, dy / d)
            adv = {(k, kind): advance(fams[k, kind], *(m if k == i else (-m[0], -m[1])))
                   for k in (i, j) for kind in ("law", "brk", "bl")}
            b_i, b_j = pair_budgets(d - lim.separation_m, adv[i, "law"], adv[i, "brk"], adv[i, "bl"],
                                    adv[j, "law"], adv[j, "brk"], adv[j, "bl"])
            rows[i].append((m[0], m[1], b_i, adv[i, "law"]))
            rows[j].append((-m[0], -m[1], b_j, adv[j, "law"]))
    out_v, out_w, status = v.copy(), w.copy(), np.where(hold, HELD, INACTIVE)
    for i in range(n):
        if hold[i] or all(law <= b + 1e-9 for _, _, b, law in rows[i]):
            continue
        cm0, cm1, cb = (np.array([r[k] for r in rows[i]]) for k in range(3))
        st, z0, z1 = solve_vehicle(i, v[i], he * w[i], theta, v_lo, v_hi, w_lo, w_hi, tau1, cap,
                                   lim.blind_s, he, lim.accel_m_s2, lim.decel_m_s2,
                                   lim.turn_accel_rad_s2, lim.v_max, he * lim.w_max, cm0, cm1, cb,
                                   0, len(rows[i]))
        status[i], out_v[i], out_w[i] = st, z0, z1 / he
    return out_v, out_w, status


def test_the_vectorised_filter_matches_a_brute_force_reference():
    """60 vehicles (over the brute-force threshold: the grid is used) in a tight random swarm
    with random commands: the same statuses and commands as plain loops over every pair."""
    rng = np.random.default_rng(11)
    n, lim = 60, limits()
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(0.0, 40.0, 2)
        if all(np.hypot(*(p - q)) > lim.separation_m + 0.05 for q in pts):
            pts.append(p)
    xy = np.array(pts)
    theta = rng.uniform(-math.pi, math.pi, n)
    v, w = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    hold = rng.random(n) < 0.1
    va, wa = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    age = rng.uniform(0.0, 0.1, n)
    filt = SafetyFilter(lim, n)
    res = filt.apply(0.0, xy, theta, v, w, hold, va, wa, age)
    assert 5 < int(res.intervened.sum()) < n - 5  # a mixed case: some pass, some are changed
    tau1 = age + lim.lag_s
    cap = np.maximum(0.0 - (0.0 - age) + lim.lag_s + lim.blind_s, 0.0)
    lo_v, hi_v = np.minimum(va, va), np.maximum(va, va)  # nothing sent before: the applied only
    lo_w, hi_w = np.minimum(wa, wa), np.maximum(wa, wa)
    ref_v, ref_w, ref_st = _reference_filter(lim, xy, theta, v, w, hold, lo_v, hi_v, lo_w, hi_w,
                                             tau1, cap)
    np.testing.assert_array_equal(res.status, ref_st)
    np.testing.assert_allclose(res.v, ref_v, atol=1e-9)
    np.testing.assert_allclose(res.w, ref_w, atol=1e-9)


def test_grid_neighbours_are_every_pair_within_reach():
    rng = np.random.default_rng(5)
    for n in (60, 700):
        xy = rng.uniform(0.0, 6.0 * math.sqrt(n), (n, 2))
        valid = rng.random(n) > 0.05
        reach = rng.exponential(1.0, n)
        reach[0] = 40.0  # one vehicle with a very old pose: cells grow, still every pair
        got = set(zip(*candidate_pairs(xy, valid, reach, 2.6)))
        want = set(zip(*_all_pairs(xy, valid, reach, 2.6)))
        assert got == want and len(got) > n // 2


def test_pair_shares_never_add_up_to_more_than_the_gap():
    rng = np.random.default_rng(2)
    for _ in range(2000):
        gap = rng.uniform(-0.5, 3.0)
        law_i, brk_i, bl_i, law_j, brk_j, bl_j = rng.exponential(0.5, 6)
        b_i, b_j = pair_budgets(gap, law_i, brk_i, bl_i, law_j, brk_j, bl_j)
        if gap > 0.0:
            assert b_i + b_j <= gap + 1e-12 and b_i >= 0.0 and b_j >= 0.0
            need_i, need_j = max(law_i, brk_i), max(law_j, brk_j)  # braking stays possible
            if need_i + need_j <= gap and law_i + bl_j <= gap and law_j + bl_i <= gap:
                assert law_i <= b_i + 1e-12 and law_j <= b_j + 1e-12  # a safe law is kept
        else:
            assert (b_i, b_j) == (brk_i, brk_j)  # inside the bound: no closer than braking


def test_limits_are_checked_naming_the_field():
    with pytest.raises(ValueError, match="decel_m_s2"):
        limits(decel_m_s2=0.0)
    with pytest.raises(ValueError, match="lag_s"):
        limits(lag_s=float("nan"))
