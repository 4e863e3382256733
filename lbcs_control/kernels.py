"""Fused, compiled kernels of the control law: one pass over all pairs of vehicles.

Why numba: a plain numpy version costs ~110 us at n = 10 (dozens of small temporaries, each
a numpy call) and ~50 ms at n = 1000 (n x n temporaries). One loop over the n (n - 1) / 2
unordered pairs, accumulating both ends, needs no temporaries and halves the divisions.
``cache=True`` keeps the compiled code on disk, so only the first run of a fresh checkout pays
the compile (a few seconds).

Both forms share the loop: ``exact`` (the gradient of L_p) sums the brackets over every vehicle,
``paper`` ((20)-(21)) keeps vehicle i's own terms. Results match :mod:`lbcs_control.potentials`.
With noise, the denominators are floored at half their noise-free value (see
:func:`lbcs_control.potentials.noisy_denominators`); ``exact`` differentiates the floored value
(slope 1/2 in Q_ij or W_ik where the floor acts), so it is the gradient of L_p as computed.
``varpi`` is read for i < j only: :class:`lbcs_control.params.Noise` guarantees it is symmetric.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, fastmath=False, nogil=True)
def field_kernel(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta, r_v,
                 exact, xi, varpi, rho, fg, lyap):
    """Write f_ip, g_ip into ``fg`` (n, 2) and every L_p (17)/(31) into ``lyap`` (m + 1,).

    ``p_idx`` is the 0-based subsystem index. Returns (H, sum gamma R, sum beta/Q, sum lambda/W).
    """
    n = xy.shape[0]
    q = obstacles.shape[0]
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += xy[i, 0]
        cy += xy[i, 1]
    cx /= n
    cy /= n
    ax = waypoints[waypoints.shape[0] - 1, 0]
    ay = waypoints[waypoints.shape[0] - 1, 1]
    lx = waypoints[p_idx, 0]
    ly = waypoints[p_idx, 1]
    h = 0.5 * ((cx - ax) ** 2 + (cy - ay) ** 2)
    v_p = 0.5 * ((cx - lx) ** 2 + (cy - ly) ** 2)
    d_p = delta[p_idx]
    four_r2 = 4.0 * r_v * r_v
    noisy = xi != 0.0

    # own[i]: vehicle i's share of the bracket (paper form); push[i]: repulsion gradient.
    own = np.empty(n)
    push = np.zeros((n, 2))
    s_r = 0.0
    mean_gx = 0.0
    mean_gy = 0.0
    for i in range(n):
        dx = xy[i, 0] - cx
        dy = xy[i, 1] - cy
        r_i = 0.5 * (dx * dx + zeta * dy * dy)
        own[i] = gamma[i] * r_i
        s_r += gamma[i] * r_i
        mean_gx += gamma[i] * dx
        mean_gy += gamma[i] * dy
    mean_gx /= n
    mean_gy /= n

    s_q = 0.0
    for i in range(n):
        xi_ = xy[i, 0]
        yi_ = xy[i, 1]
        for j in range(i + 1, n):
            dx = xi_ - xy[j, 0]
            dy = yi_ - xy[j, 1]
            qq = 0.5 * (dx * dx + dy * dy - four_r2)
            slope = 1.0  # d(denominator)/dQ_ij: 1.0, or 0.5 where the floor 0.5 Q_ij acts
            if noisy:
                qn = qq + xi * varpi[i, j]
                if qn < 0.5 * qq:
                    qn = 0.5 * qq
                    slope = 0.5
                qq = qn
            inv = 1.0 / qq
            b_ij = beta[i, j]
            b_ji = beta[j, i]
            s_q += (b_ij + b_ji) * inv
            own[i] += b_ij * inv
            own[j] += b_ji * inv
            if exact:
                # Differentiate what is floored, so exact stays the gradient of (31) as computed.
                c_i = (b_ij + b_ji) * inv * inv * slope
                c_j = c_i
            else:
                c_i = 2.0 * b_ij * inv * inv
                c_j = 2.0 * b_ji * inv * inv
            push[i, 0] += c_i * dx
            push[i, 1] += c_i * dy
            push[j, 0] -= c_j * dx
            push[j, 1] -= c_j * dy

    s_w = 0.0
    for i in range(n):
        for k in range(q):
            dx = xy[i, 0] - obstacles[k, 0]
            dy = xy[i, 1] - obstacles[k, 1]
            rr = obstacles[k, 2] + r_v
            ww = 0.5 * (dx * dx + dy * dy - rr * rr)
            slope = 1.0
            if noisy:
                wn = ww + xi * rho[i, k]
                if wn < 0.5 * ww:
                    wn = 0.5 * ww
                    if exact:  # the printed form (33)-(34) keeps dW/dx_i as it is
                        slope = 0.5
                ww = wn
            inv = 1.0 / ww
            l_ik = lam[i, k]
            s_w += l_ik * inv
            own[i] += l_ik * inv
            c_w = l_ik * inv * inv * slope
            push[i, 0] += c_w * dx
            push[i, 1] += c_w * dy

    base = alpha + d_p * v_p
    bracket_all = base + s_r + s_q + s_w
    tx = (cx - ax) / n
    ty = (cy - ay) / n
    lmx = d_p * (cx - lx) / n
    lmy = d_p * (cy - ly) / n
    for i in range(n):
        dx = xy[i, 0] - cx
        dy = xy[i, 1] - cy
        if exact:
            bracket = bracket_all
            coh_x = gamma[i] * dx - mean_gx
            coh_y = zeta * (gamma[i] * dy - mean_gy)
        else:
            bracket = base + own[i]
            coh_x = gamma[i] * dx
            coh_y = gamma[i] * dy
        fg[i, 0] = tx * bracket + h * (lmx + coh_x - push[i, 0])
        fg[i, 1] = ty * bracket + h * (lmy + coh_y - push[i, 1])
    for p in range(waypoints.shape[0]):
        v = 0.5 * ((cx - waypoints[p, 0]) ** 2 + (cy - waypoints[p, 1]) ** 2)
        lyap[p] = h * (alpha + delta[p] * v + s_r + s_q) + h * s_w
    return h, s_r, s_q, s_w


@njit(cache=True, fastmath=False, nogil=True)
def steering_kernel(fg, theta, eta, v_max, chi, v, w, kappa):
    """(27) kappa_i and the steering laws (24): fill v, w, kappa (n,)."""
    for i in range(fg.shape[0]):
        f = fg[i, 0]
        g = fg[i, 1]
        k = v_max / (chi + abs(f) + abs(g))
        c = math.cos(theta[i])
        s = math.sin(theta[i])
        kappa[i] = k
        v[i] = -k * (f * c + g * s)
        w[i] = (2.0 * k / eta) * (f * s - g * c)
