"""The compiled safety layer against its reference: the filter as first written, in plain Python
(safety_reference.py). On random swarms, sparse to packed, with held vehicles, old poses, commands
in flight, link-cut caps and obstacles, the fast path gives the same commands, to the bit, the same
statuses and the same exposures."""

from __future__ import annotations

import math

import numpy as np
import pytest

import safety_reference as ref
from lbcs_control.safety import BRAKING, HELD, INACTIVE, MODIFIED, SafetyFilter, SafetyLimits
from lbcs_control.safety_kernels import filter_tick

ETA, R_V, V_MAX, W_MAX = 2.0, 1.253, 1.0, 1.0


def _swarm(rng: np.random.Generator, n: int, spacing: float) -> np.ndarray:
    """n points at least 2 r_V apart, packed about ``spacing`` m apart."""
    side = spacing * math.sqrt(n)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(0.0, side, 2)
        if all(np.hypot(*(p - q)) > 2 * R_V + 0.02 for q in pts):
            pts.append(p)
    return np.array(pts)


def _case(seed: int, n: int, spacing: float):
    """A filter with a few ticks of memory and this tick's inputs."""
    rng = np.random.default_rng(seed)
    obstacles = np.array([[rng.uniform(0, spacing * math.sqrt(n)), rng.uniform(0, spacing * math.sqrt(n)),
                           rng.uniform(1.0, 3.0)] for _ in range(2)])
    lim = SafetyLimits(r_v=R_V, eta=ETA, v_max=V_MAX, w_max=W_MAX, margin_m=0.1,
                       accel_m_s2=rng.uniform(0.5, 2.0), decel_m_s2=rng.uniform(0.5, 2.0),
                       turn_accel_rad_s2=rng.uniform(1.0, 4.0), lag_s=rng.uniform(0.0, 0.2),
                       blind_s=rng.uniform(0.2, 0.8), obstacles=obstacles)
    filt = SafetyFilter(lim, n, history=8)
    xy = _swarm(rng, n, spacing)
    xy = xy[np.hypot(*(xy[:, None, :] - obstacles[None, :, :2]).transpose(2, 0, 1)).min(axis=1)
            > obstacles[:, 2].max() + R_V] if n > 4 else xy
    n = len(xy)
    filt = SafetyFilter(lim, n, history=8)
    for k in range(3):  # memory: commands sent at earlier ticks (some never moving)
        v, w = rng.uniform(-V_MAX, V_MAX, n), rng.uniform(-W_MAX, W_MAX, n)
        v[rng.random(n) < 0.2] = 0.0
        filt._hist_t[k], filt._hist_v[k], filt._hist_w[k] = 0.05 * k, v, w
    filt._count = 3
    filt.last_moving_s[:] = np.where(rng.random(n) < 0.8, rng.uniform(-0.5, 0.1, n), math.nan)
    theta = rng.uniform(-math.pi, math.pi, n)
    v, w = rng.uniform(-V_MAX, V_MAX, n), rng.uniform(-W_MAX, W_MAX, n)
    hold = rng.random(n) < 0.1
    # applied: near the last command sent, as a vehicle following it
    va = np.clip(filt._hist_v[2] + rng.normal(0.0, 0.1, n), -V_MAX, V_MAX)
    wa = np.clip(filt._hist_w[2] + rng.normal(0.0, 0.1, n), -W_MAX, W_MAX)
    age = rng.uniform(0.0, 0.1, n)
    lost = rng.random(n) < 0.03  # never seen
    xy[lost], theta[lost], age[lost] = math.nan, math.nan, math.nan
    return filt, (0.15, xy, theta, v, w, hold, va, wa, age)


def _run(fn, filt: SafetyFilter, inputs):
    lim, n = filt.limits, filt.n
    t_s, xy, theta, v, w, hold, va, wa, age = inputs
    out = (np.empty(n), np.empty(n), np.empty(n, dtype=np.int8), np.empty(n, dtype=np.int64))
    fn(t_s, xy, theta, v, w, hold, va, wa, age, filt._hist_t.copy(), filt._hist_v.copy(),
       filt._hist_w.copy(), filt._count, filt.last_moving_s.copy(), lim.obstacles, lim.separation_m,
       lim.obstacle_clearance_m, lim.lag_s, lim.blind_s, lim.eta, lim.v_max, lim.w_max,
       lim.accel_m_s2, lim.decel_m_s2, lim.turn_accel_rad_s2, *out)
    return out


@pytest.mark.parametrize("n, spacing, seeds", [(8, 4.5, range(12)), (30, 5.0, range(4)),
                                                (60, 5.5, range(2))])
def test_the_fast_path_gives_the_reference_commands_on_random_swarms(n, spacing, seeds):
    seen = {INACTIVE: 0, MODIFIED: 0, BRAKING: 0, HELD: 0}
    for seed in seeds:
        filt, inputs = _case(1000 * n + seed, n, spacing)
        fast = _run(filter_tick, filt, inputs)
        slow = _run(ref.filter_tick, filt, inputs)
        for name, a, b in zip(("v", "w", "status", "exposed"), fast, slow):
            np.testing.assert_array_equal(a, b, err_msg=f"n = {n}, seed {seed}: {name}")
        for s in seen:
            seen[s] += int((fast[2] == s).sum())
    assert min(seen.values()) >= 5, seen  # every path is taken
