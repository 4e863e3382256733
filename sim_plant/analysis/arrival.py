"""When has a swarm arrived? Judged from where the vehicles are, not from what a controller believed.

The paper's criterion is the centroid converging to the target (L_{m+1} -> 0). A centroid can sit
in the target disc while one vehicle is far away (a controller fed a stale or forged pose of it,
a vehicle stuck behind an obstacle) and the others balance it. So a run, offline or live, counts
as arrived only when

- the centroid is within the target radius r_tau, and
- every vehicle is within the *arrival radius* r_tau + ``SPREAD_MARGIN`` * s of the target centre.

s is the formation's spread the scenario implies: the largest distance from the centroid in the
rest formation of the bracket of (17), i.e. the formation that minimises
sum_i gamma_i R_i + sum_i sum_{j != i} beta_ij / Q_ij (translation-invariant, so the centroid
stays put), found by gradient descent from the scenario's initial formation. Every L_p is H times
that bracket (plus the obstacle terms), so the swarm comes to rest close to this formation: on
the 10-vehicle examples s matches the final spread of the offline runs to 0.1 m (9.43 m; 18.5 m
for the linear formation with zeta = 60), on the small ones the swarm rests up to 19 % wider
(4 vehicles: 5.02 m against 5.87 m), which the margin of 1.5 covers.

Speeds settling is the caller's part (it needs time). Pure numpy; no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_plant.from_scenario import control_params

SPREAD_MARGIN = 1.5
# Above this many vehicles the n x n descent is too costly at start-up: s is bounded instead by
# the spread of the initial formation or a hexagonal packing at 2 r_V spacing, whichever is larger,
# times 1.5 (documented as an estimate).
MAX_N_FOR_DESCENT = 400


@dataclass(frozen=True)
class Arrival:
    """The verdict on one set of final positions (mission order)."""

    arrived: bool
    reason: str
    distance_to_target_m: tuple[float, ...]  # per vehicle; NaN where never seen
    centroid_distance_m: float
    arrival_radius_m: float


def _bracket_gradient(xy: np.ndarray, gamma: np.ndarray, beta: np.ndarray, zeta: float,
                      r_v: float) -> tuple[np.ndarray, float]:
    """Gradient of sum gamma_i R_i + sum_{i != j} beta_ij / Q_ij over positions (n, 2), and min Q."""
    d = xy - xy.mean(axis=0)
    scale = np.array([1.0, zeta])
    g = gamma[:, None] * d * scale
    g -= (gamma[:, None] * d * scale).sum(axis=0) / xy.shape[0]
    diff = xy[:, None, :] - xy[None, :, :]
    q = 0.5 * ((diff ** 2).sum(axis=-1) - 4.0 * r_v * r_v)
    np.fill_diagonal(q, np.inf)
    # d/dx_k of sum_i sum_{j != i} beta_ij / Q_ij: each pair appears twice.
    g -= 2.0 * ((beta / q ** 2)[..., None] * diff).sum(axis=1)
    return g, float(q.min())


def rest_spread_m(initial_xy: np.ndarray, gamma: np.ndarray, beta: np.ndarray, zeta: float,
                  r_v: float, max_iter: int = 20_000, tol: float = 1e-6) -> float:
    """s: the largest distance from the centroid in the bracket's rest formation (see module doc)."""
    xy = np.asarray(initial_xy, dtype=np.float64).copy()
    n = xy.shape[0]
    if n < 2:
        return 0.0
    # Without pair repulsion (beta = 0) the bracket's rest is every vehicle on the centroid: the
    # descent would only halve its step against the contact for max_iter iterations (seconds).
    if n > MAX_N_FOR_DESCENT or not np.any(np.asarray(beta) > 0.0):
        start = float(np.hypot(*(xy - xy.mean(axis=0)).T).max())
        packing = r_v * math.sqrt(n / 0.9069)  # hexagonal packing density pi / sqrt(12)
        return 1.5 * max(start, packing)
    gamma = np.broadcast_to(np.asarray(gamma, dtype=np.float64), (n,))
    beta = np.broadcast_to(np.asarray(beta, dtype=np.float64), (n, n))
    g, q_min = _bracket_gradient(xy, gamma, beta, zeta, r_v)
    step = 0.01
    for _ in range(max_iter):
        if np.abs(g).max() < tol:
            break
        # At most 0.5 m per iteration: the repulsion is stiff near contact.
        move = -step * g
        longest = float(np.abs(move).max())
        if longest > 0.5:
            move *= 0.5 / longest
        trial = xy + move
        g_new, q_new = _bracket_gradient(trial, gamma, beta, zeta, r_v)
        if q_new <= 0.0 or not np.all(np.isfinite(g_new)):
            step *= 0.5
            continue
        # Barzilai-Borwein step from the last move (positive curvature only).
        dg = (g_new - g).ravel()
        curv = float(move.ravel() @ dg)
        step = float(move.ravel() @ move.ravel()) / curv if curv > 0 else step * 2.0
        xy, g = trial, g_new
    return float(np.hypot(*(xy - xy.mean(axis=0)).T).max())


def arrival_radius_m(target_r_m: float, spread_m: float) -> float:
    return float(target_r_m + SPREAD_MARGIN * spread_m)


def scenario_arrival_radius_m(scenario) -> float:
    """The arrival radius a scenario implies (its target radius, law parameters and vehicles)."""
    params = control_params(scenario)
    spread = rest_spread_m(scenario.poses[:, :2], params.gamma, params.beta, params.zeta,
                           scenario.geometry.r_v)
    return arrival_radius_m(float(scenario.target[2]), spread)


def judge_arrival(xy: np.ndarray, target: np.ndarray, radius_m: float,
                  ids: tuple[str, ...]) -> Arrival:
    """Centroid in the target disc and every vehicle within ``radius_m`` of its centre?

    ``xy`` (n, 2), NaN rows for vehicles never seen; ``target`` (x, y, r).
    """
    xy = np.asarray(xy, dtype=np.float64)
    tx, ty, tr = (float(v) for v in target)
    dist = np.hypot(xy[:, 0] - tx, xy[:, 1] - ty)
    dist_t = tuple(float(d) for d in dist)
    unseen = [ids[i] for i in np.nonzero(~np.isfinite(dist))[0]]
    if unseen:
        return Arrival(False, f"no position of {', '.join(unseen[:5])}", dist_t, math.nan, radius_m)
    c = xy.mean(axis=0)
    dc = float(math.hypot(c[0] - tx, c[1] - ty))
    if dc > tr:
        return Arrival(False, f"centroid {dc:.2f} m from the target centre (radius {tr:g} m)", dist_t, dc, radius_m)
    far = np.nonzero(dist > radius_m)[0]
    if far.size:
        worst = int(far[np.argmax(dist[far])])
        others = f" and {far.size - 1} more" if far.size > 1 else ""
        return Arrival(False, f"{ids[worst]}{others} outside the arrival radius: {dist[worst]:.2f} m from "
                              f"the target centre > {radius_m:.2f} m", dist_t, dc, radius_m)
    return Arrival(True, f"every vehicle within {radius_m:.2f} m of the target centre "
                         f"(farthest {ids[int(np.argmax(dist))]} at {dist.max():.2f} m), centroid "
                         f"{dc:.2f} m from it", dist_t, dc, radius_m)
