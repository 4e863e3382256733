"""The offline closed loop compiled whole: RK4, switching, noise, metrics and log in one kernel.

:func:`sim_plant.simulate.simulate` with ``engine="python"`` is the readable reference: a Python
loop around one compiled RK4 step, with the switching state machine
(:class:`lbcs_control.switching.SwitchingState`) and the running metrics in Python. At n = 10
that loop costs ~30 us a step, most of it in the Python around the kernels. This module runs the
same steps, in the same order, with the same arithmetic, inside one numba kernel that advances
many steps per call (``engine="compiled"``, the default when :func:`unsupported` finds nothing).

What is replicated, and how exactly:

- the RK4 step is the same compiled :func:`sim_plant.kinematics.closed_loop_rk4`, so positions
  are bit-identical as long as the switching decisions are;
- the noise (31): :meth:`lbcs_control.params.Noise.draw` takes (n, n) then (n, q) uniforms from
  the generator at every step and keeps the upper triangle of the first (the kernel reads
  varpi_ij for i < j only). One ``rng.uniform(size=(steps, n n + n q))`` consumes the same
  stream in the same order, so a chunk of steps is drawn up front in Python and handed in;
- the switching rules, rest and stall windows and captures of ``SwitchingState.update``, line
  by line (the windows are ring buffers instead of deques). One difference is in the last bit:
  ``SwitchingState`` measures gaps with Python's ``math.hypot``, which differs from the C
  library's ``hypot`` (what numba and ``np.hypot`` call) by one ulp in about 0.5 % of calls;
  a decision can differ only if a distance lands within one ulp of its threshold;
- the metrics of :class:`sim_plant.analysis.metrics.RunningMetrics`, with its compiled helpers;
- the safety layer (``safety_filter=True``): the same kernel
  :func:`lbcs_control.safety_kernels.filter_commands` with the memory
  :class:`lbcs_control.safety.SafetyFilter` keeps, in the same arithmetic. Off, none of it runs.

numba's on-disk cache keys this module's compiled loop on this file alone: after editing a kernel
it calls in another module (``lbcs_control.kernels``, ``lbcs_control.safety_bound``,
``lbcs_control.safety_kernels``, ``sim_plant.kinematics``), clear ``__pycache__`` (or touch this
file), or the loop runs the old kernel (``tests/unit/control/test_safety_closed_loop.py`` then
sees the engines disagree, unless the edit kept every result, as the safety kernels' speed-up of
issue 19 did: then the loop is only slower until recompiled).

The kernel is pure (no I/O, no clock): Python keeps the generator and the progress callback and
calls it once per chunk (chunks are aligned so that every ``k % 1000 == 0`` starts one).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from interfaces.scenario import Scenario
from lbcs_control import ControlParams, SwitchEvent, SwitchingState, landmark_distances
from lbcs_control import switching as reference_switching

from lbcs_control.safety_bound import RATE_CAP
from lbcs_control.safety_kernels import BRAKING, MODIFIED, filter_commands

from .kinematics import closed_loop_rk4, closed_loop_rk4_held
from sim_plant.analysis.metrics import RunningMetrics, min_obstacle_clearance, min_pair_distance, steering_stats

SUPPORTED_RULES = ("paper", "distance", "arrival")
RULE_CODES = {"paper": 0, "distance": 1, "arrival": 2}
RULE_ARRIVAL = 2
SUPPORTED_FORMS = ("paper", "exact")
REASONS = ("distance", "arrival", "passed", "rest")
# lbcs_control.switching.PASS_HYSTERESIS_M as a literal: numba's on-disk cache does not notice
# a change in another module, so unsupported() compares the two instead.
PASS_HYSTERESIS_M = 0.1
PROGRESS_EVERY = 1000  # steps between progress calls, as the Python loop
NOISE_CHUNK_BYTES = 8 << 20  # pre-drawn noise held at once

# Loop state carried between chunks: floats in `fs`, integers in `ist`.
F_T_LAST, F_VX_LAST, F_VY_LAST, F_DISP_X, F_DISP_Y, F_CLOSEST = 0, 1, 2, 3, 4, 5
F_PREV_LYAP, F_CONV_SINCE, F_CNX, F_CNY, F_T = 6, 7, 8, 9, 10
F_MIN_SEP, F_MIN_CLEAR, F_MAX_SPEED, F_MAX_TURN, F_MAX_ANGLE, F_LYAP_INC = 11, 12, 13, 14, 15, 16
N_FS = 17
I_P, I_PREV_P, I_HAS_LAST, I_HAS_CNEXT, I_CONVERGED, I_STALLED, I_K = 0, 1, 2, 3, 4, 5, 6
I_REC, I_NEV, I_MOVING, I_ABOVE, I_VIOL, I_STOP, I_P_FIRST = 7, 8, 9, 10, 11, 12, 13
I_HEAD, I_LEN = 14, 16  # ring buffers: rest window at +0, stall window at +1
N_IST = 18
STOP_RUNNING, STOP_T_END, STOP_CONVERGED, STOP_STALLED = 0, 1, 2, 3
STOP_NAMES = ("running", "t_end", "converged", "stalled")
# Configuration: floats in `cf`, integers in `ci`.
C_DT, C_SPEED_EPS, C_ETA, C_PHI_MAX, C_MARGIN, C_REST_SPEED, C_REST_T, C_STALL_T = range(8)
N_CF = 8
K_STEPS, K_LOG_EVERY, K_STOP_CONV, K_RULE, K_REST_ON, K_PASS_ON, K_EXACT = range(7)
N_CI = 7


def unsupported(scenario: Scenario, params: ControlParams, rule: str) -> str | None:
    """Why the compiled loop cannot run this closed loop (None: it can)."""
    if rule not in SUPPORTED_RULES:
        return f"switching rule {rule!r} (compiled: {', '.join(SUPPORTED_RULES)})"
    if params.form not in SUPPORTED_FORMS:
        return f"controller form {params.form!r} (compiled: {', '.join(SUPPORTED_FORMS)})"
    if reference_switching.PASS_HYSTERESIS_M != PASS_HYSTERESIS_M:
        return "pass-capture hysteresis changed in lbcs_control.switching"
    if scenario.n < 1:
        return "no vehicles"
    return None


@njit(cache=True, nogil=True)
def _centroid(state):
    """Mean of the positions, summed in the order numpy's ``mean(axis=0)`` sums them."""
    n = state.shape[0]
    sx = 0.0
    sy = 0.0
    for i in range(n):
        sx += state[i, 0]
        sy += state[i, 1]
    return sx / n, sy / n


@njit(cache=True, nogil=True)
def _at_rest(wins, ist, fs, w, t_s, span, rest_speed):
    """``SwitchingState._at_rest`` on ring buffer ``w`` (0 rest, 1 stall) of ``wins``."""
    cap = wins.shape[1]
    head, length = ist[I_HEAD + w], ist[I_LEN + w]
    if length == cap:
        raise RuntimeError("compiled loop: rest window overflow")
    dx, dy = fs[F_DISP_X], fs[F_DISP_Y]
    tail = (head + length) % cap
    wins[w, tail, 0], wins[w, tail, 1], wins[w, tail, 2] = t_s, dx, dy
    length += 1
    while length > 1 and wins[w, (head + 1) % cap, 0] <= t_s - span:
        head = (head + 1) % cap
        length -= 1
    ist[I_HEAD + w], ist[I_LEN + w] = head, length
    t0, x0, y0 = wins[w, head, 0], wins[w, head, 1], wins[w, head, 2]
    if t0 > t_s - span:
        return False
    return math.hypot(dx - x0, dy - y0) < rest_speed * (t_s - t0)


@njit(cache=True, nogil=True)
def _restart_windows(ist, fs):
    ist[I_HAS_LAST] = 0
    fs[F_DISP_X] = 0.0
    fs[F_DISP_Y] = 0.0
    ist[I_LEN] = 0
    ist[I_LEN + 1] = 0


@njit(cache=True, nogil=True)
def _switch_to(ist, fs, events, t_s, p_new, reason):
    e = ist[I_NEV]
    events[e, 0], events[e, 1], events[e, 2], events[e, 3] = t_s, ist[I_P], p_new, reason
    ist[I_NEV] = e + 1
    ist[I_P] = p_new
    fs[F_CLOSEST] = np.inf
    return True


@njit(cache=True, nogil=True)
def _at_target(wp3, cx, cy):
    m = wp3.shape[0] - 1
    return math.hypot(cx - wp3[m, 0], cy - wp3[m, 1]) <= wp3[m, 2]


@njit(cache=True, nogil=True)
def _switch(ist, fs, cf, ci, wp3, c0, d_lm, events, t_s, cx, cy, resting):
    """``SwitchingState._switch``: True if p changed."""
    p = ist[I_P]
    if p >= wp3.shape[0]:
        return False
    lx, ly, lr = wp3[p - 1, 0], wp3[p - 1, 1], wp3[p - 1, 2]
    gap = math.hypot(cx - lx, cy - ly)
    margin = cf[C_MARGIN]
    if ci[K_RULE] != RULE_ARRIVAL:  # paper, distance: (18)
        d = math.hypot(cx - c0[0], cy - c0[1])
        p_new = 1
        for j in range(d_lm.shape[0]):
            if d_lm[j] <= d:
                p_new += 1
        if p_new > p:
            return _switch_to(ist, fs, events, t_s, p_new, 0)
    elif gap <= lr:
        return _switch_to(ist, fs, events, t_s, p + 1, 1)
    elif ci[K_PASS_ON] != 0 and gap <= lr + margin:
        if gap > fs[F_CLOSEST] + PASS_HYSTERESIS_M:
            return _switch_to(ist, fs, events, t_s, p + 1, 2)
        fs[F_CLOSEST] = min(fs[F_CLOSEST], gap)
    if ci[K_REST_ON] != 0 and resting and gap <= lr + margin:
        return _switch_to(ist, fs, events, t_s, p + 1, 3)
    return False


@njit(cache=True, nogil=True)
def _resting_where_expected(ist, cf, ci, wp3, cx, cy):
    if _at_target(wp3, cx, cy):
        return True
    p = ist[I_P]
    if p >= wp3.shape[0] or ci[K_REST_ON] == 0:
        return False
    return math.hypot(cx - wp3[p - 1, 0], cy - wp3[p - 1, 1]) <= wp3[p - 1, 2] + cf[C_MARGIN]


@njit(cache=True, nogil=True)
def _switch_update(ist, fs, cf, ci, wp3, c0, d_lm, wins, events, t_s, cx, cy, vx, vy):
    """``SwitchingState.update`` (never held offline): True if p changed."""
    if ist[I_HAS_LAST] != 0 and t_s > fs[F_T_LAST]:
        dt = t_s - fs[F_T_LAST]
        fs[F_DISP_X] = fs[F_DISP_X] + fs[F_VX_LAST] * dt
        fs[F_DISP_Y] = fs[F_DISP_Y] + fs[F_VY_LAST] * dt
    fs[F_T_LAST], fs[F_VX_LAST], fs[F_VY_LAST] = t_s, vx, vy
    ist[I_HAS_LAST] = 1
    resting = _at_rest(wins, ist, fs, 0, t_s, cf[C_REST_T], cf[C_REST_SPEED])
    if _switch(ist, fs, cf, ci, wp3, c0, d_lm, events, t_s, cx, cy, resting):
        _restart_windows(ist, fs)
        ist[I_STALLED] = 0
        return True
    stalled = (_at_rest(wins, ist, fs, 1, t_s, cf[C_STALL_T], cf[C_REST_SPEED])
               and not _resting_where_expected(ist, cf, ci, wp3, cx, cy))
    ist[I_STALLED] = 1 if stalled else 0
    return False


@njit(cache=True, nogil=True)
def _add_metrics(fs, ist, cf, state, obstacles, wp3, cx, cy, closest, v, w):
    """``RunningMetrics.add_state`` and ``add_commands`` for one step."""
    xy = state[:, :2]
    d = min_pair_distance(xy)
    if d < fs[F_MIN_SEP]:
        fs[F_MIN_SEP] = d
    if obstacles.shape[0]:
        d = min_obstacle_clearance(xy, obstacles)
        if d < fs[F_MIN_CLEAR]:
            fs[F_MIN_CLEAR] = d
    for j in range(wp3.shape[0]):
        gap = math.hypot(wp3[j, 0] - cx, wp3[j, 1] - cy)
        if math.isnan(gap) or math.isnan(closest[j]):  # np.minimum propagates NaN
            closest[j] = math.nan
        elif gap < closest[j]:
            closest[j] = gap
    vm, wm, am, moving, above = steering_stats(v, w, cf[C_ETA], cf[C_SPEED_EPS], cf[C_PHI_MAX])
    if vm > fs[F_MAX_SPEED]:
        fs[F_MAX_SPEED] = vm
    if wm > fs[F_MAX_TURN]:
        fs[F_MAX_TURN] = wm
    if am > fs[F_MAX_ANGLE]:
        fs[F_MAX_ANGLE] = am
    ist[I_MOVING] += moving
    ist[I_ABOVE] += above


@njit(cache=True, nogil=True)
def _settled(v, w, half_eta, speed_eps):
    """max |centre speed| < speed_eps, NaN counting as not settled (as np.max would)."""
    top = -np.inf
    for i in range(v.shape[0]):
        s = math.hypot(v[i], half_eta * w[i])
        if math.isnan(s):
            return False
        if s > top:
            top = s
    return top < speed_eps


# The safety layer's configuration (floats in `sf`) and memory (rows of `sm`).
S_ON, S_SEP, S_OBS, S_BLIND, S_LAG, S_VMAX, S_WMAX, S_AUP, S_ADN, S_WRATE = range(10)
N_SF = 10
M_PREV_V, M_PREV_W, M_LAST, M_APP_V, M_APP_W = range(5)
N_SM = 5


@njit(cache=True, nogil=True)
def _safety_step(t, state, v, w, sf, sm, eta, obstacles, counts, scratch, status):
    """:meth:`lbcs_control.safety.SafetyFilter.apply` on the step's law commands (poses exact,
    age 0, no lag: what may still act is the previous step's command): fills scratch[0],
    scratch[1] with the commands and returns True if any changed."""
    n = state.shape[0]
    xy = np.ascontiguousarray(state[:, :2])
    theta = np.ascontiguousarray(state[:, 2])
    valid = np.empty(n, dtype=np.bool_)
    held = np.zeros(n, dtype=np.bool_)
    rng = np.empty((4, n))
    tau1 = np.empty(n)
    cap = np.empty(n)
    for i in range(n):
        valid[i] = (math.isfinite(xy[i, 0]) and math.isfinite(xy[i, 1])
                    and math.isfinite(theta[i]))
        va, wa = sm[M_APP_V, i], sm[M_APP_W, i]
        rng[0, i] = rng[1, i] = va
        rng[2, i] = rng[3, i] = wa
        if math.isfinite(sm[M_PREV_V, i]):
            rng[0, i], rng[1, i] = min(va, sm[M_PREV_V, i]), max(va, sm[M_PREV_V, i])
            rng[2, i], rng[3, i] = min(wa, sm[M_PREV_W, i]), max(wa, sm[M_PREV_W, i])
        last = sm[M_LAST, i] if math.isfinite(sm[M_LAST, i]) else t
        tau1[i] = 0.0 + sf[S_LAG]
        cap[i] = max(last - (t - 0.0) + sf[S_LAG] + sf[S_BLIND], 0.0)
    v_out = scratch[0]
    w_out = scratch[1]
    filter_commands(xy, theta, valid, v, w, held, rng[0], rng[1], rng[2], rng[3], tau1, cap,
                    obstacles, sf[S_SEP], sf[S_OBS], sf[S_BLIND], eta, sf[S_VMAX], sf[S_WMAX],
                    sf[S_AUP], sf[S_ADN], sf[S_WRATE], v_out, w_out, status,
                    np.empty(n, dtype=np.int64))
    changed = False
    for i in range(n):
        sm[M_PREV_V, i] = v_out[i]
        sm[M_PREV_W, i] = w_out[i]
        if v_out[i] != 0.0 or w_out[i] != 0.0:
            sm[M_LAST, i] = t
        if status[i] == MODIFIED or status[i] == BRAKING:
            changed = True
            counts[0, i] += 1
            if status[i] == BRAKING:
                counts[1, i] += 1
    return changed


@njit(cache=True, nogil=True)
def run_steps(k_end, state, cf, ci, fs, ist, wp3, c0, d_lm, wins, events, closest,
              waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta, r_v, xi, varpi_u, rho_u,
              v_max, chi, rec_t, rec_poses, rec_v, rec_w, rec_lyap, rec_p, rec_c,
              sf, sm, counts):
    """Advance the closed loop from step ``ist[I_K]`` up to (not including) ``k_end``.

    ``state`` (n, 3) is updated in place; ``varpi_u[j]``, ``rho_u[j]`` are the uniforms of
    step ``ist[I_K] + j`` (read only when xi > 0). Stops early on convergence (when asked),
    a stall or the last step, and says so in ``ist[I_STOP]``.
    """
    n = state.shape[0]
    m1 = waypoints.shape[0]
    dt, eta, speed_eps = cf[C_DT], cf[C_ETA], cf[C_SPEED_EPS]
    steps, log_every, exact = ci[K_STEPS], ci[K_LOG_EVERY], ci[K_EXACT] != 0
    fg, v, w, kap, lyap = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n), np.empty(m1)
    safety = sf[S_ON] != 0.0
    scratch = np.empty((2, n))
    status = np.empty(n, dtype=np.int8)
    changed = np.empty(n, dtype=np.bool_)
    k0 = ist[I_K]
    k = k0
    t = 0.0
    cx = cy = 0.0
    while k < k_end:
        t = k * dt
        j = k - k0 if xi > 0.0 else 0
        varpi, rho = varpi_u[j], rho_u[j]
        p = ist[I_P]
        new_state, _ = closed_loop_rk4(state, dt, p - 1, waypoints, obstacles, alpha, delta, gamma,
                                       beta, lam, zeta, r_v, exact, xi, varpi, rho, eta, v_max,
                                       chi, fg, v, w, kap, lyap)
        if ist[I_HAS_CNEXT] != 0:
            cx, cy = fs[F_CNX], fs[F_CNY]
        else:
            cx, cy = _centroid(state)
        cnx, cny = _centroid(new_state)
        vx, vy = (cnx - cx) / dt, (cny - cy) / dt
        if _switch_update(ist, fs, cf, ci, wp3, c0, d_lm, wins, events, t, cx, cy, vx, vy):
            new_state, _ = closed_loop_rk4(state, dt, ist[I_P] - 1, waypoints, obstacles, alpha,
                                           delta, gamma, beta, lam, zeta, r_v, exact, xi, varpi,
                                           rho, eta, v_max, chi, fg, v, w, kap, lyap)
            cnx, cny = _centroid(new_state)
        if safety and _safety_step(t, state, v, w, sf, sm, eta, obstacles, counts, scratch, status):
            for i in range(n):
                changed[i] = status[i] == MODIFIED or status[i] == BRAKING
            new_state = closed_loop_rk4_held(state, dt, ist[I_P] - 1, waypoints, obstacles, alpha,
                                             delta, gamma, beta, lam, zeta, r_v, exact, xi, varpi,
                                             rho, eta, v_max, chi, changed, scratch[0], scratch[1],
                                             fg, v, w, kap, lyap)
            cnx, cny = _centroid(new_state)
        if safety:
            sm[M_APP_V, :] = v
            sm[M_APP_W, :] = w
        fs[F_CNX], fs[F_CNY] = cnx, cny
        ist[I_HAS_CNEXT] = 1
        p = ist[I_P]
        if p == ist[I_PREV_P]:
            before, after = fs[F_PREV_LYAP], lyap[p - 1]
            increase = (after - before) / max(abs(before), 1e-300)
            if increase > 1e-9:
                ist[I_VIOL] += 1
                fs[F_LYAP_INC] = max(fs[F_LYAP_INC], increase)
        fs[F_PREV_LYAP], ist[I_PREV_P] = lyap[p - 1], p
        _add_metrics(fs, ist, cf, state, obstacles, wp3, cx, cy, closest, v, w)
        if k % log_every == 0:
            _record(ist, state, v, w, lyap, t, cx, cy, rec_t, rec_poses, rec_v, rec_w, rec_lyap,
                    rec_p, rec_c)
        done = _at_target(wp3, cx, cy) and _settled(v, w, 0.5 * eta, speed_eps)
        if done:
            if ist[I_CONVERGED] == 0:
                ist[I_CONVERGED], fs[F_CONV_SINCE] = 1, t
        else:
            ist[I_CONVERGED] = 0
        if k == k0:
            ist[I_P_FIRST] = p
        stop = STOP_RUNNING
        if ci[K_STOP_CONV] != 0 and ist[I_CONVERGED] != 0:
            stop = STOP_CONVERGED
        elif ist[I_STALLED] != 0:
            stop = STOP_STALLED
        elif k == steps:
            stop = STOP_T_END
        if stop != STOP_RUNNING:
            ist[I_STOP] = stop
            if k % log_every != 0:
                _record(ist, state, v, w, lyap, t, cx, cy, rec_t, rec_poses, rec_v, rec_w,
                        rec_lyap, rec_p, rec_c)
            break
        state[:, :] = new_state
        k += 1
    ist[I_K] = k
    fs[F_T] = t


@njit(cache=True, nogil=True)
def _record(ist, state, v, w, lyap, t, cx, cy, rec_t, rec_poses, rec_v, rec_w, rec_lyap, rec_p,
            rec_c):
    r = ist[I_REC]
    rec_t[r] = t
    rec_poses[r, :, :] = state
    rec_v[r, :] = v
    rec_w[r, :] = w
    rec_lyap[r, :] = lyap
    rec_p[r] = ist[I_P]
    rec_c[r, 0], rec_c[r, 1] = cx, cy
    ist[I_REC] = r + 1


def _chunk_steps(per_step_doubles: int, noisy: bool, with_progress: bool, total: int) -> int:
    """Steps per kernel call: every progress point starts a chunk; noise memory stays bounded."""
    if not noisy and not with_progress:
        return total
    if not noisy:
        return PROGRESS_EVERY
    fit = max(1, NOISE_CHUNK_BYTES // (8 * max(per_step_doubles, 1)))
    if fit >= PROGRESS_EVERY and not with_progress:
        return (fit // PROGRESS_EVERY) * PROGRESS_EVERY
    return max(d for d in range(1, PROGRESS_EVERY + 1) if PROGRESS_EVERY % d == 0 and d <= fit)


def _safety_config(scenario: Scenario, dt: float, on: bool) -> tuple[np.ndarray, np.ndarray]:
    from .from_scenario import safety_limits

    n = scenario.n
    sf = np.zeros(N_SF)
    sm = np.full((N_SM, n), math.nan)
    sm[M_APP_V], sm[M_APP_W] = 0.0, 0.0
    if on:
        lim = safety_limits(scenario, ideal_step_s=dt)
        sf[S_ON], sf[S_SEP], sf[S_OBS] = 1.0, lim.separation_m, lim.obstacle_clearance_m
        sf[S_BLIND], sf[S_LAG], sf[S_VMAX], sf[S_WMAX] = lim.blind_s, lim.lag_s, lim.v_max, lim.w_max
        sf[S_AUP], sf[S_ADN] = min(lim.accel_m_s2, RATE_CAP), min(lim.decel_m_s2, RATE_CAP)
        sf[S_WRATE] = min(lim.turn_accel_rad_s2, RATE_CAP)
    return sf, sm


def run_compiled(scenario: Scenario, params: ControlParams, switcher: SwitchingState,
                 metrics: RunningMetrics, rec, xi: float, rng: np.random.Generator,
                 progress=None, counts=None) -> tuple[int, float, str, float | None]:
    """Run the closed loop of :func:`sim_plant.simulate.simulate` compiled.

    Fills ``rec`` (the simulator's recorder), ``metrics`` and ``switcher`` (p, events, stalled)
    as the Python loop would, and ``counts`` (a :class:`sim_plant.simulate.SafetyCounts`: the
    safety layer runs) ; returns (last step, its time, stop reason, converged since).
    """
    sim, geo = scenario.simulation, scenario.geometry
    cfg = switcher.config
    n, q, m1 = scenario.n, params.obstacles.shape[0], params.n_subsystems
    steps = int(round(sim.t_end / sim.dt))
    cf = np.zeros(N_CF)
    cf[C_DT], cf[C_SPEED_EPS] = sim.dt, 1e-3 * geo.v_max
    cf[C_ETA], cf[C_PHI_MAX] = geo.eta, geo.phi_max
    cf[C_MARGIN], cf[C_REST_SPEED] = cfg.capture_margin_m, cfg.rest_speed_m_s
    cf[C_REST_T], cf[C_STALL_T] = cfg.rest_time_s, cfg.stall_time_s
    ci = np.zeros(N_CI, dtype=np.int64)
    ci[K_STEPS], ci[K_LOG_EVERY], ci[K_STOP_CONV] = steps, sim.log_every, sim.stop_on_convergence
    ci[K_RULE] = RULE_CODES[cfg.rule]
    ci[K_REST_ON], ci[K_PASS_ON] = cfg.rest_capture_on, cfg.pass_capture_on
    ci[K_EXACT] = params.form == "exact"
    fs = np.zeros(N_FS)
    fs[F_CLOSEST], fs[F_PREV_LYAP] = math.inf, math.nan
    fs[F_MIN_SEP], fs[F_MIN_CLEAR] = math.inf, math.inf
    ist = np.zeros(N_IST, dtype=np.int64)
    ist[I_P] = switcher.p
    # A window holds one sample per step over its span plus one older sample.
    span = max(cfg.rest_time_s, cfg.stall_time_s)
    wins = np.zeros((2, int(span / sim.dt * (1.0 + 1e-9)) + 16, 3))
    events = np.zeros((m1 + 1, 4))
    closest = np.full(m1, math.inf)
    wp3 = np.ascontiguousarray(switcher.waypoints, dtype=np.float64)
    c0 = np.ascontiguousarray(switcher.c0, dtype=np.float64)
    d_lm = np.ascontiguousarray(landmark_distances(switcher.c0, switcher.waypoints)[:-1])
    state = np.ascontiguousarray(scenario.poses, dtype=np.float64).copy()
    noisy = xi > 0.0
    chunk = _chunk_steps(n * n + n * q, noisy, progress is not None, steps + 1)
    quiet_varpi, quiet_rho = np.zeros((1, n, n)), np.zeros((1, n, q))
    sf, sm = _safety_config(scenario, sim.dt, counts is not None)
    tallies = np.zeros((2, n), dtype=np.int64)
    while ist[I_STOP] == STOP_RUNNING:
        k0 = int(ist[I_K])
        k_end = min(k0 + chunk, steps + 1)
        varpi_u, rho_u = _draw(rng, k_end - k0, n, q) if noisy else (quiet_varpi, quiet_rho)
        run_steps(k_end, state, cf, ci, fs, ist, wp3, c0, d_lm, wins, events, closest,
                  params.waypoints, params.obstacles, params.alpha, params.delta, params.gamma,
                  params.beta, params.lam, params.zeta, params.r_v, float(xi), varpi_u, rho_u,
                  params.v_max, params.chi, rec.t, rec.poses, rec.v, rec.w, rec.lyap, rec.p,
                  rec.c, sf, sm, tallies)
        if progress is not None and k0 % PROGRESS_EVERY == 0:
            progress(k0 * sim.dt, sim.t_end, int(ist[I_P_FIRST]))
    rec.k = int(ist[I_REC])
    if counts is not None:
        counts.interventions[:] = tallies[0]
        counts.braking[:] = tallies[1]
    _fill_metrics(metrics, fs, ist, closest)
    switcher.p, switcher.stalled = int(ist[I_P]), bool(ist[I_STALLED])
    switcher.events.extend(SwitchEvent(float(t), int(a), int(b), REASONS[int(r)])
                           for t, a, b, r in events[:int(ist[I_NEV])])
    converged_since = float(fs[F_CONV_SINCE]) if ist[I_CONVERGED] else None
    return int(ist[I_K]), float(fs[F_T]), STOP_NAMES[int(ist[I_STOP])], converged_since


def _draw(rng: np.random.Generator, count: int, n: int, q: int) -> tuple[np.ndarray, np.ndarray]:
    """The uniforms ``Noise.draw`` would take at ``count`` consecutive steps, in its order."""
    u = rng.uniform(-1.0, 1.0, size=(count, n * n + n * q))
    return (np.ascontiguousarray(u[:, :n * n]).reshape(count, n, n),
            np.ascontiguousarray(u[:, n * n:]).reshape(count, n, q))


def _fill_metrics(metrics: RunningMetrics, fs: np.ndarray, ist: np.ndarray,
                  closest: np.ndarray) -> None:
    metrics.min_separation = float(fs[F_MIN_SEP])
    metrics.min_obstacle_clearance = float(fs[F_MIN_CLEAR])
    metrics.max_speed, metrics.max_turn_rate = float(fs[F_MAX_SPEED]), float(fs[F_MAX_TURN])
    metrics.max_steering_angle = float(fs[F_MAX_ANGLE])
    metrics.moving_samples, metrics.steering_exceeded = int(ist[I_MOVING]), int(ist[I_ABOVE])
    metrics.lyapunov_violations = int(ist[I_VIOL])
    metrics.lyapunov_max_rel_increase = float(fs[F_LYAP_INC])
    metrics.landmark_closest = closest.tolist()
