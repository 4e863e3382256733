"""Potentials (12)-(16) and the multiple Lyapunov functions (17)/(31), vectorised numpy.

This module is the readable reference: every function is one equation of the paper. The
fast path (:mod:`lbcs_control.kernels`) computes the same quantities in one fused pass and is
tested against these.
"""

from __future__ import annotations

import numpy as np

from .params import ControlParams, Noise


def centroid(xy: np.ndarray) -> np.ndarray:
    """(2): x_C = mean of the positions, (n, 2) -> (2,)."""
    return xy.mean(axis=0)


def attraction_to_centroid(xy: np.ndarray, zeta: float) -> np.ndarray:
    """(12): R_i = 1/2 [(x_i - x_C)^2 + zeta (y_i - y_C)^2], shape (n,)."""
    d = xy - centroid(xy)
    return 0.5 * (d[:, 0] ** 2 + zeta * d[:, 1] ** 2)


def landmark_attraction(xy: np.ndarray, landmark: np.ndarray) -> float:
    """(13): V_p = 1/2 |x_C - x_LMp|^2."""
    d = centroid(xy) - landmark[:2]
    return 0.5 * float(d @ d)


def target_attraction(xy: np.ndarray, target: np.ndarray) -> float:
    """(14): H = 1/2 |x_C - x_tau|^2."""
    return landmark_attraction(xy, target)


def pair_avoidance(xy: np.ndarray, r_v: float) -> np.ndarray:
    """(15): Q_ij = 1/2 [|x_i - x_j|^2 - (2 r_V)^2], shape (n, n); the diagonal is meaningless."""
    d = xy[:, None, :] - xy[None, :, :]
    return 0.5 * ((d ** 2).sum(axis=-1) - (2.0 * r_v) ** 2)


def obstacle_avoidance(xy: np.ndarray, obstacles: np.ndarray, r_v: float) -> np.ndarray:
    """(16): W_ik = 1/2 [|x_i - x_Ok|^2 - (r_Ok + r_V)^2], shape (n, q)."""
    d = xy[:, None, :] - obstacles[None, :, :2]
    return 0.5 * ((d ** 2).sum(axis=-1) - (obstacles[None, :, 2] + r_v) ** 2)


def noisy_denominators(xy: np.ndarray, params: ControlParams,
                       noise: Noise | None) -> tuple[np.ndarray, np.ndarray]:
    """Q_ij + xi varpi_ij and W_ik + xi rho_ik of (31), floored at half the noise-free value.

    The floor keeps a noisy reading inside the domain D(L_p) (a denominator at or below zero
    would turn repulsion into attraction); it only acts when xi exceeds Q/2 or W/2. The
    ``exact`` form differentiates the floored value (slope 1/2 in Q or W where it acts), so it
    stays the gradient of the L_p computed here; ``paper`` keeps the printed dQ/dx, dW/dx.
    """
    q_pair, w_obs, _, _ = _floored_denominators(xy, params, noise)
    return q_pair, w_obs


def _floored_denominators(xy: np.ndarray, params: ControlParams, noise: Noise | None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`noisy_denominators` and their slopes in Q_ij, W_ik: 1, or 1/2 where floored."""
    q_pair = pair_avoidance(xy, params.r_v)
    w_obs = obstacle_avoidance(xy, params.obstacles, params.r_v)
    if noise is None or noise.xi == 0.0:
        return q_pair, w_obs, np.ones_like(q_pair), np.ones_like(w_obs)
    q_noisy, w_noisy = q_pair + noise.xi * noise.varpi, w_obs + noise.xi * noise.rho
    q_floor, w_floor = q_noisy < 0.5 * q_pair, w_noisy < 0.5 * w_obs
    return (np.where(q_floor, 0.5 * q_pair, q_noisy), np.where(w_floor, 0.5 * w_obs, w_noisy),
            np.where(q_floor, 0.5, 1.0), np.where(w_floor, 0.5, 1.0))


def lyapunov_all(xy: np.ndarray, params: ControlParams, noise: Noise | None = None) -> np.ndarray:
    """(17) (or (31) with noise): L_p for every subsystem p = 1..m+1, shape (m + 1,)."""
    n = xy.shape[0]
    c = centroid(xy)
    h = target_attraction(xy, params.target)
    v = 0.5 * ((c - params.waypoints) ** 2).sum(axis=1)
    q_pair, w_obs = noisy_denominators(xy, params, noise)
    off = ~np.eye(n, dtype=bool)
    s_q = float((params.beta[off] / q_pair[off]).sum())
    s_w = float((params.lam / w_obs).sum()) if w_obs.size else 0.0
    s_r = float((params.gamma * attraction_to_centroid(xy, params.zeta)).sum())
    return h * (params.alpha + params.delta * v + s_r + s_q) + h * s_w


def lyapunov(xy: np.ndarray, p: int, params: ControlParams, noise: Noise | None = None) -> float:
    """L_p of (17) for one 1-based subsystem p."""
    return float(lyapunov_all(xy, params, noise)[p - 1])


def gradient_reference(xy: np.ndarray, p: int, params: ControlParams,
                       noise: Noise | None = None, form: str | None = None) -> np.ndarray:
    """f_ip, g_ip as an (n, 2) array: ``form="exact"`` is dL_p/dx_i, ``"paper"`` is (20)-(21)/(33)-(34).

    O(n^2) memory; the kernels do the same in O(n).
    """
    form = form or params.form
    n = xy.shape[0]
    c = centroid(xy)
    tau, lm = params.target, params.waypoints[p - 1]
    h = target_attraction(xy, tau)
    v_p = 0.5 * float((c - lm) @ (c - lm))
    delta_p = float(params.delta[p - 1])
    q_pair, w_obs, q_slope, w_slope = _floored_denominators(xy, params, noise)
    off = ~np.eye(n, dtype=bool)
    inv_q = np.where(off, 1.0 / np.where(off, q_pair, 1.0), 0.0)
    inv_w = 1.0 / w_obs if w_obs.size else np.zeros((n, 0))
    d_ij = xy[:, None, :] - xy[None, :, :]
    d_ik = xy[:, None, :] - params.obstacles[None, :, :2]
    dc = xy - c
    r_i = 0.5 * (dc[:, 0] ** 2 + params.zeta * dc[:, 1] ** 2)
    if form == "exact":
        # The gradient of L_p as computed: where the floor acts, d(0.5 Q)/dx is half dQ/dx.
        obstacle_push = ((params.lam * inv_w ** 2 * w_slope)[:, :, None] * d_ik).sum(axis=1)
        bracket = (params.alpha + delta_p * v_p + float((params.gamma * r_i).sum())
                   + float((params.beta * inv_q).sum()) + float((params.lam * inv_w).sum()))
        cohesion = params.gamma[:, None] * dc - (params.gamma[:, None] * dc).mean(axis=0)
        cohesion = cohesion * np.array([1.0, params.zeta])
        b_sym = params.beta + params.beta.T
        pair_push = ((b_sym * inv_q ** 2 * q_slope)[:, :, None] * d_ij).sum(axis=1)
        first = np.outer(np.full(n, bracket), (c - tau) / n)
    elif form == "paper":
        # (33)-(34) as printed differentiate Q and W, whatever the floor does to the reading.
        obstacle_push = ((params.lam * inv_w ** 2)[:, :, None] * d_ik).sum(axis=1)
        bracket_i = (params.alpha + delta_p * v_p + params.gamma * r_i
                     + (params.beta * inv_q).sum(axis=1) + (params.lam * inv_w).sum(axis=1))
        cohesion = params.gamma[:, None] * dc
        pair_push = 2.0 * ((params.beta * inv_q ** 2)[:, :, None] * d_ij).sum(axis=1)
        first = np.outer(bracket_i, (c - tau) / n)
    else:
        raise ValueError(f"form must be 'paper' or 'exact', got {form!r}")
    return first + h * (delta_p * (c - lm) / n + cohesion - pair_push - obstacle_push)
