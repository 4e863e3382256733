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

Large n (:func:`field_kernel_large`, what :func:`lbcs_control.evaluate` uses from
``LARGE_MIN_N`` vehicles on): the same law; with a scalar beta the pair term is summed vehicle
by vehicle in SIMD lanes, and it can be split over numba's threads. Thread counts come from
the caller: ``numba.get_num_threads()`` inside a kernel is a ctypes call, which keeps it out of
the on-disk cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, fastmath=False, nogil=True)
def field_kernel(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta, r_v,
                 exact, xi, varpi, rho, fg, lyap):
    """Write f_ip, g_ip into ``fg`` (n, 2) and every L_p (17)/(31) into ``lyap`` (m + 1,).

    ``p_idx`` is the 0-based subsystem index. Returns (H, sum gamma R, sum beta/Q, sum lambda/W).
    One thread; :func:`field_kernel_large` is the same law for large n.
    """
    n = xy.shape[0]
    # own[i]: vehicle i's share of the bracket (paper form); push[i]: repulsion gradient.
    own = np.empty(n)
    push = np.zeros((n, 2))
    cx, cy, s_r, mean_gx, mean_gy = _field_start(xy, gamma, zeta, own)
    s_q = _pair_rows(xy, beta, 4.0 * r_v * r_v, exact, xi != 0.0, xi, varpi, 0, n, own, push)
    return _field_end(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, lam, zeta, r_v,
                      exact, xi, rho, fg, lyap, own, push, cx, cy, s_r, s_q, mean_gx, mean_gy)


def field_kernel_large(xy: np.ndarray, p_idx: int, waypoints: np.ndarray, obstacles: np.ndarray,
                       alpha: float, delta: np.ndarray, gamma: np.ndarray, beta: np.ndarray,
                       lam: np.ndarray, zeta: float, r_v: float, exact: bool, xi: float,
                       varpi: np.ndarray, rho: np.ndarray, fg: np.ndarray, lyap: np.ndarray,
                       threads: int) -> tuple[float, float, float, float]:
    """:func:`field_kernel` for large n, the pair term on ``threads`` of numba's threads (1: this
    thread only). Equal to it to rounding: the same terms, added in another order.

    With a scalar beta (every pair alike), each vehicle sums over all the others
    (:func:`_row_sums`): twice the pair evaluations, but in SIMD lanes, ~7x fewer cycles each,
    and no two rows write the same vehicle. With a per-pair beta, bands of rows each sum both
    ends of their pairs into buffers of their own (:func:`_pairs_banded`): reading beta_ji a
    column at a time would cost more than it saves. ``varpi`` must be symmetric (as
    :class:`lbcs_control.params.Noise` guarantees): the rows read all of it.

    Python around compiled steps, not one kernel: a cached kernel that calls a ``parallel=True``
    one aborts the process (LLVM: symbol ``allocate_sched`` not found) unless numba's threads
    were started first; the parallel kernels called from here start them themselves.
    """
    n = xy.shape[0]
    own = np.empty(n)
    push = np.zeros((n, 2))
    cx, cy, s_r, mean_gx, mean_gy = _field_start(xy, gamma, zeta, own)
    four_r2 = 4.0 * r_v * r_v
    noisy = xi != 0.0
    if beta.strides == (0, 0):  # a scalar broadcast to (n, n) (ControlParams.create)
        x = np.ascontiguousarray(xy[:, 0])
        y = np.ascontiguousarray(xy[:, 1])
        b = float(beta[0, 0])
        if threads > 1:
            s_q = _row_sums_parallel(x, y, b, four_r2, exact, noisy, xi, varpi, own, push, threads)
        else:
            s_q = _row_sums(x, y, b, four_r2, exact, noisy, xi, varpi, 0, n, own, push)
    elif threads > 1:
        s_q = _pairs_banded(xy, beta, four_r2, exact, noisy, xi, varpi, own, push, threads)
    else:
        s_q = _pair_rows(xy, beta, four_r2, exact, noisy, xi, varpi, 0, n, own, push)
    return _field_end(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, lam, zeta, r_v,
                      exact, xi, rho, fg, lyap, own, push, cx, cy, s_r, s_q, mean_gx, mean_gy)


@njit(cache=True, fastmath=False, nogil=True)
def _field_start(xy, gamma, zeta, own):
    """Centroid, own[i] = gamma_i R_i, and the sums the gradient needs before the pairs."""
    n = xy.shape[0]
    cx = 0.0
    cy = 0.0
    for i in range(n):
        cx += xy[i, 0]
        cy += xy[i, 1]
    cx /= n
    cy /= n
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
    return cx, cy, s_r, mean_gx, mean_gy


@njit(cache=True, fastmath=False, nogil=True)
def _field_end(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, lam, zeta, r_v, exact, xi,
               rho, fg, lyap, own, push, cx, cy, s_r, s_q, mean_gx, mean_gy):
    """After the pairs: the obstacle terms, then f, g into ``fg`` and every L_p into ``lyap``."""
    n = xy.shape[0]
    q = obstacles.shape[0]
    ax = waypoints[waypoints.shape[0] - 1, 0]
    ay = waypoints[waypoints.shape[0] - 1, 1]
    lx = waypoints[p_idx, 0]
    ly = waypoints[p_idx, 1]
    h = 0.5 * ((cx - ax) ** 2 + (cy - ay) ** 2)
    v_p = 0.5 * ((cx - lx) ** 2 + (cy - ly) ** 2)
    d_p = delta[p_idx]
    noisy = xi != 0.0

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


# error_model="numpy": a division by zero gives inf (as numpy and the reference do) instead of
# raising, which drops the branch that keeps LLVM from vectorising the loop; reassoc lets it
# split each sum into SIMD lanes (so the sums are rounded in another order).
@njit(cache=True, fastmath={"reassoc"}, error_model="numpy", nogil=True)
def _row_sums(x, y, b, four_r2, exact, noisy, xi, varpi, i0, i1, own, push):
    """The pair term with one beta ``b`` for every pair, row by row for i0 <= i < i1:
    own[i] += sum_j b / Q_ij and push[i] += sum_j c_ij (x_i - x_j) over all j != i, writing
    vehicle i only. Returns the rows' share of sum_ij b / Q_ij. Reads varpi[i, j] for every j.
    """
    n = x.shape[0]
    b2 = b + b
    s_q = 0.0
    for i in range(i0, i1):
        x_i = x[i]
        y_i = y[i]
        own_i = 0.0
        push_x = 0.0
        push_y = 0.0
        for j in range(n):
            dx = x_i - x[j]
            dy = y_i - y[j]
            qq = 0.5 * (dx * dx + dy * dy - four_r2)
            slope = 1.0
            if noisy:
                qn = qq + xi * varpi[i, j]
                floor = qn < 0.5 * qq
                qq = 0.5 * qq if floor else qn
                slope = 0.5 if floor else 1.0
            inv = 0.0 if j == i else 1.0 / qq  # j = i: a select, not a branch out of the lanes
            own_i += b * inv
            if exact:  # beta_ij + beta_ji = 2 b; the floor halves dQ/dx where it acts
                c = b2 * inv * inv * slope
            else:  # (20)-(21): 2 beta_ij / Q_ij^2, the printed dQ/dx
                c = b2 * inv * inv
            push_x += c * dx
            push_y += c * dy
        own[i] += own_i
        push[i, 0] += push_x
        push[i, 1] += push_y
        s_q += own_i
    return s_q


@njit(cache=True, nogil=True, parallel=True)
def _row_sums_parallel(x, y, b, four_r2, exact, noisy, xi, varpi, own, push, bands):
    """:func:`_row_sums` over all rows in ``bands`` equal bands, one per thread."""
    n = x.shape[0]
    s_b = np.zeros(bands)
    for k in prange(bands):
        s_b[k] = _row_sums(x, y, b, four_r2, exact, noisy, xi, varpi, k * n // bands,
                           (k + 1) * n // bands, own, push)
    s_q = 0.0
    for k in range(bands):
        s_q += s_b[k]
    return s_q


@njit(cache=True, fastmath=False, nogil=True, parallel=True)
def _pairs_banded(xy, beta, four_r2, exact, noisy, xi, varpi, own, push, bands):
    """:func:`_pair_rows` over all rows, split into ``bands`` bands of rows with about the same
    number of pairs each, one per thread. Every band sums into its own (n,) and (n, 2) buffers
    (a pair writes both ends, so bands would race on shared ones); they are added at the end.
    """
    n = xy.shape[0]
    bounds = _balanced_rows(n, bands)
    own_b = np.zeros((bands, n))
    push_b = np.zeros((bands, n, 2))
    s_b = np.zeros(bands)
    for b in prange(bands):
        s_b[b] = _pair_rows(xy, beta, four_r2, exact, noisy, xi, varpi, bounds[b], bounds[b + 1],
                            own_b[b], push_b[b])
    s_q = 0.0
    for b in range(bands):
        s_q += s_b[b]
        for i in range(n):
            own[i] += own_b[b, i]
            push[i, 0] += push_b[b, i, 0]
            push[i, 1] += push_b[b, i, 1]
    return s_q


@njit(cache=True, nogil=True)
def _balanced_rows(n, bands):
    """Row bounds (bands + 1,) splitting the n (n - 1) / 2 pairs (row i has n - 1 - i of them)
    into ``bands`` contiguous bands of about equal size."""
    bounds = np.empty(bands + 1, dtype=np.int64)
    bounds[0] = 0
    total = 0.5 * n * (n - 1)
    done = 0.0
    row = 0
    for b in range(1, bands):
        goal = total * b / bands
        while row < n and done + (n - 1 - row) <= goal:
            done += n - 1 - row
            row += 1
        bounds[b] = row
    bounds[bands] = n
    return bounds


@njit(cache=True, fastmath=False, nogil=True)
def _pair_rows(xy, beta, four_r2, exact, noisy, xi, varpi, i0, i1, own, push):
    """The pair term for every unordered pair (i, j), i0 <= i < i1, i < j < n: add both ends'
    shares into ``own`` (n,) and ``push`` (n, 2); return the rows' share of sum beta/Q.

    Vehicle i's sums live in locals over its row (j > i never aliases i): the same additions
    in the same order as accumulating into ``own[i]``, ``push[i]``, without a store and reload
    per pair. Reads ``varpi[i, j]`` for i < j only.
    """
    n = xy.shape[0]
    s_q = 0.0
    for i in range(i0, i1):
        xi_ = xy[i, 0]
        yi_ = xy[i, 1]
        own_i = own[i]
        push_x = push[i, 0]
        push_y = push[i, 1]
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
            own_i += b_ij * inv
            own[j] += b_ji * inv
            if exact:
                # Differentiate what is floored, so exact stays the gradient of (31) as computed.
                c_i = (b_ij + b_ji) * inv * inv * slope
                c_j = c_i
            else:
                c_i = 2.0 * b_ij * inv * inv
                c_j = 2.0 * b_ji * inv * inv
            push_x += c_i * dx
            push_y += c_i * dy
            push[j, 0] -= c_j * dx
            push[j, 1] -= c_j * dy
        own[i] = own_i
        push[i, 0] = push_x
        push[i, 1] = push_y
    return s_q


@njit(cache=True, fastmath=False, nogil=True)
def mirror_upper(a):
    """Make ``a`` (n, n) symmetric from its upper triangle, zero on the diagonal (varpi of
    :meth:`lbcs_control.params.Noise.draw`). In 16 x 16 tiles, so that writing the transpose
    does not miss the cache on every element (~2x faster than 64 at n = 10,000)."""
    n = a.shape[0]
    tile = 16
    for ib in range(0, n, tile):
        i_end = min(ib + tile, n)
        for jb in range(ib, n, tile):
            j_end = min(jb + tile, n)
            for i in range(ib, i_end):
                for j in range(max(jb, i + 1), j_end):
                    a[j, i] = a[i, j]
    for i in range(n):
        a[i, i] = 0.0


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
