"""Compiled kernels of the safety layer's filter (:mod:`lbcs_control.safety` explains the model):
the neighbours (a grid of cells), each pair's shares of its gap, each vehicle's projection, and
one tick for the whole swarm. The bound they use is :mod:`lbcs_control.safety_bound`.

Every kernel is pure (no I/O, no clock) and allocation-light; ``cache=True`` keeps them on disk.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .safety_bound import (  # noqa: F401 (advance, family, NF, RATE_CAP: re-exported for callers)
    F_A1, F_ABC, F_I1, F_J, F_Q0, F_REACH, NF, RATE_CAP, _axis_bound, advance, arc_factors,
    bc_advance, bc_arc, bc_sum, family, family_arcs, family_integrals, phase1_advance, retarget,
)

# Filter status per vehicle.
INACTIVE, MODIFIED, BRAKING, HELD = 0, 1, 2, 3

LIN_ITERATIONS = 4  # linearise-and-project rounds before the exact check
BISECT_STEPS = 10
FD_STEP = 1e-6  # m/s: finite-difference step of the advance's gradient
RELEVANT_M = 0.05  # a constraint within this of its budget joins the projection
AIM_INSIDE_M = 1e-4  # projections aim this far inside the budgets, then the exact check
TOL = 1e-9


# ----------------------------------------------------------------------------------------------
# Neighbours: a grid of square cells, vehicles sorted by cell.


BRUTE_MAX_N = 48  # up to here every pair is looked at (cheaper than sorting into cells)
MAX_CELLS_PER_VEHICLE = 8  # a denser grid than this falls back to one cell row per vehicle


@njit(cache=True, nogil=True)
def _all_pairs(xy, valid, reach, sep):
    n = xy.shape[0]
    k = 0
    pi = np.empty(max(n * (n - 1) // 2, 1), dtype=np.int64)
    pj = np.empty(max(n * (n - 1) // 2, 1), dtype=np.int64)
    for i in range(n):
        if not valid[i]:
            continue
        for j in range(i + 1, n):
            if not valid[j]:
                continue
            ex = xy[j, 0] - xy[i, 0]
            ey = xy[j, 1] - xy[i, 1]
            lim = sep + reach[i] + reach[j]
            if ex * ex + ey * ey < lim * lim:
                pi[k] = i
                pj[k] = j
                k += 1
    return pi[:k], pj[:k]


@njit(cache=True, nogil=True)
def candidate_pairs(xy, valid, reach, sep):
    """Every pair (i < j) of valid vehicles closer than sep + reach_i + reach_j. Beyond
    BRUTE_MAX_N vehicles, a grid of cells sep + 2 max(reach) wide, filled by counting sort:
    O(n) for a bounded density, no n x n. Returns (pi, pj)."""
    n = xy.shape[0]
    if n <= BRUTE_MAX_N:
        return _all_pairs(xy, valid, reach, sep)
    rmax = 0.0
    x0 = y0 = math.inf
    x1 = y1 = -math.inf
    for i in range(n):
        if valid[i]:
            rmax = max(rmax, reach[i])
            x0, x1 = min(x0, xy[i, 0]), max(x1, xy[i, 0])
            y0, y1 = min(y0, xy[i, 1]), max(y1, xy[i, 1])
    if not x0 <= x1:
        return _all_pairs(xy, valid, reach, sep)
    size = sep + 2.0 * rmax
    if not size > 0.0:
        size = 1.0
    # Cells (gx, gy); when the box would need too many, coarser cells (still correct: the
    # 3 x 3 block around a vehicle's cell covers every partner closer than a cell).
    span = max(x1 - x0, y1 - y0)
    if (span / size + 1.0) ** 2 > MAX_CELLS_PER_VEHICLE * n:
        size = span / (math.sqrt(MAX_CELLS_PER_VEHICLE * n) - 1.0)
    nx = int((x1 - x0) / size) + 1
    ny = int((y1 - y0) / size) + 1
    cell = np.full(n, -1, dtype=np.int64)
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    for i in range(n):
        if valid[i]:
            c = int((xy[i, 0] - x0) / size) * ny + int((xy[i, 1] - y0) / size)
            cell[i] = c
            start[c + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    members = np.empty(n, dtype=np.int64)
    fill = start[:-1].copy()
    for i in range(n):
        if cell[i] >= 0:
            members[fill[cell[i]]] = i
            fill[cell[i]] += 1
    pi = np.empty(8 * n, dtype=np.int64)
    pj = np.empty(8 * n, dtype=np.int64)
    k = 0
    for i in range(n):
        if cell[i] < 0:
            continue
        gx, gy = cell[i] // ny, cell[i] % ny
        for dx in range(-1, 2):
            ax = gx + dx
            if ax < 0 or ax >= nx:
                continue
            for dy in range(-1, 2):
                ay = gy + dy
                if ay < 0 or ay >= ny:
                    continue
                c = ax * ny + ay
                for b in range(start[c], start[c + 1]):
                    j = members[b]
                    if j <= i:
                        continue
                    ex = xy[j, 0] - xy[i, 0]
                    ey = xy[j, 1] - xy[i, 1]
                    lim = sep + reach[i] + reach[j]
                    if ex * ex + ey * ey < lim * lim:
                        if k == pi.shape[0]:  # grown here, not in a function returning arrays
                            pi2 = np.empty(2 * k, dtype=np.int64)
                            pj2 = np.empty(2 * k, dtype=np.int64)
                            pi2[:k] = pi
                            pj2[:k] = pj
                            pi, pj = pi2, pj2
                        pi[k] = i
                        pj[k] = j
                        k += 1
    return pi[:k], pj[:k]


# ----------------------------------------------------------------------------------------------
# Budgets: each pair's gap shared so that the two shares never add up to more than the gap.


@njit(cache=True, nogil=True)
def pair_budgets(gap, law_i, brk_i, bl_i, law_j, brk_j, bl_j):
    """Shares (B_i, B_j) of ``gap`` (the distance beyond the separation bound) for the advances
    of i and j toward each other. Each vehicle first gets what braking now needs, then what the
    law's command needs beyond that and half of what is left, or, when the law's commands do
    not fit together, the rest in proportion to those needs: B_i + B_j <= gap, and both cover
    the law when its commands fit. A share also leaves room for the other vehicle to
    go on blind (it may never receive this tick's command), but never drops below what the
    vehicle is already committed to (its own blind advance, which the previous tick certified
    against the other's): the layer never makes a vehicle's worst case worse than it is. A pair
    already inside the bound gets each vehicle's braking advance: no closer than braking."""
    if gap <= 0.0:
        return brk_i, brk_j
    free = gap - brk_i - brk_j
    if free >= 0.0:
        e_i = max(law_i - brk_i, 0.0)
        e_j = max(law_j - brk_j, 0.0)
        tot = e_i + e_j
        if tot <= free:  # the law's commands fit: each its need, the slack halved
            b_i = brk_i + e_i + 0.5 * (free - tot)
            b_j = brk_j + e_j + 0.5 * (free - tot)
        else:
            b_i = brk_i + free * (e_i / tot)
            b_j = brk_j + free * (e_j / tot)
    else:  # even braking cannot be certified: shares in proportion to the braking needs
        tot = brk_i + brk_j
        b_i = gap * brk_i / tot
        b_j = gap - b_i
    r_i = max(min(b_i, gap - bl_j), min(b_i, bl_i))
    r_j = max(min(b_j, gap - bl_i), min(b_j, bl_j))
    return max(r_i, 0.0), max(r_j, 0.0)


# ----------------------------------------------------------------------------------------------
# One vehicle's projection.


@njit(cache=True, nogil=True)
def _feasible(z0, z1, a0, a1, b, k):
    for c in range(k):
        if a0[c] * z0 + a1[c] * z1 > b[c] + 1e-12 * (1.0 + abs(b[c])):
            return False
    return True


@njit(cache=True, nogil=True)
def project_halfplanes(h0, h1, a0, a1, b, k):
    """argmin |z - h| over {z : a_c . z <= b_c, c < k} in 2-D, exactly, incrementally (as RVO2's
    linearProgram2 for ORCA): when constraint c cuts off the optimum so far, the new optimum is
    on its line, the point closest to h there within the constraints before c. O(k^2) at worst.
    Returns (ok, z0, z1); not ok: the constraints have no common point."""
    z0, z1 = h0, h1
    for c in range(k):
        nn = a0[c] * a0[c] + a1[c] * a1[c]
        if a0[c] * z0 + a1[c] * z1 <= b[c] + 1e-12 * (1.0 + abs(b[c])):
            continue
        if nn <= 0.0:
            return False, 0.0, 0.0  # 0 . z <= b < 0
        t = (a0[c] * h0 + a1[c] * h1 - b[c]) / nn
        p0, p1 = h0 - t * a0[c], h1 - t * a1[c]  # on the line, closest to h
        norm = math.sqrt(nn)
        d0, d1 = -a1[c] / norm, a0[c] / norm  # along the line
        t_lo, t_hi = -math.inf, math.inf
        for e in range(c):
            den = a0[e] * d0 + a1[e] * d1
            num = b[e] - (a0[e] * p0 + a1[e] * p1)
            if abs(den) < 1e-14:
                if num < -1e-12 * (1.0 + abs(b[e])):
                    return False, 0.0, 0.0  # parallel and cut off
                continue
            if den > 0.0:
                t_hi = min(t_hi, num / den)
            else:
                t_lo = max(t_lo, num / den)
        if t_lo > t_hi + 1e-12:
            return False, 0.0, 0.0
        u = min(max(0.0, t_lo), t_hi)
        z0, z1 = p0 + u * d0, p1 + u * d1
    return True, z0, z1


@njit(cache=True, nogil=True)
def _fits(fam, cm0, cm1, cb, adv1, lo, hi):
    """Every constraint lo..hi within its budget (stops at the first that is not). ``adv1`` holds
    each row's phase-1 advance; a row whose bound with every factor at 1 fits is not looked at."""
    jsum = bc_sum(fam)
    for c in range(lo, hi):
        r = c - lo
        if adv1[r] + jsum <= cb[c] + TOL:
            continue
        if adv1[r] + bc_advance(fam, cm0[c], cm1[c]) > cb[c] + TOL:
            return False
    return True


@njit(cache=True, nogil=True)
def _gradient(fam, mx, my, z0, z1, t_hold, a_up, a_dn, l_rate):
    """d advance / d (v, l) of the command, the heading arcs held: only the hold-and-brake
    integrals depend on the command; each one's slope by a difference of the scalar bound."""
    f = arc_factors(fam, F_ABC, mx, my)  # u = m, -m, R m, -R m: v+, v-, l+, l-
    g0 = 0.0
    g1 = 0.0
    for axis in range(2):
        z = z0 if axis == 0 else z1
        up, dn = (a_up, a_dn) if axis == 0 else (l_rate, l_rate)
        for s in range(2):
            sg = 1.0 if s == 0 else -1.0
            k = 2 * axis + s
            if f[k] <= 0.0:
                continue
            q0 = fam[F_Q0 + k]
            d = (_axis_bound(q0, sg * z + FD_STEP, t_hold, up, dn)
                 - _axis_bound(q0, sg * z, t_hold, up, dn)) / FD_STEP
            if axis == 0:
                g0 += sg * f[k] * d
            else:
                g1 += sg * f[k] * d
    return g0, g1


@njit(cache=True, nogil=True)
def solve_vehicle(i, h0, h1, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap, t_hold, half_eta,
                  a_up, a_dn, w_rate, v_max, l_max, cm0, cm1, cb, lo, hi):
    """The command z = (v, l) closest to the law's h = (h0, h1) whose advance along every
    constraint direction of vehicle i (cm0/cm1, budgets cb, rows lo..hi) is within budget.
    Linearised projections (exact 2-D QPs), each checked against the exact bound; failing
    that, the largest safe fraction of the way from braking (0, 0) to the last projection.
    Returns (status, z0, z1)."""
    scratch = np.empty((4, hi - lo + 4))
    return _solve(i, h0, h1, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap, t_hold, half_eta, a_up,
                  a_dn, w_rate, v_max, l_max, cm0, cm1, cb, lo, hi, np.empty(NF), scratch)


@njit(cache=True, nogil=True)
def _solve(i, h0, h1, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap, t_hold, half_eta, a_up, a_dn,
           w_rate, v_max, l_max, cm0, cm1, cb, lo, hi, fam, scratch):
    """:func:`solve_vehicle` with its scratch given (fam: NF, scratch: 4 x rows + 4); on return
    ``fam`` holds the vehicle's phase 1 and ``scratch[3]`` each row's phase-1 advance. What does
    not depend on the command is worked out once: phase 1 of the family and its advance along
    every row; each candidate command then rewrites phase BC only (:func:`retarget`), and a row
    whose bound with every heading factor at 1 is slack is not evaluated. The same decisions and
    commands as evaluating everything each time, to the bit."""
    a0, a1, bb, adv1 = scratch[0], scratch[1], scratch[2], scratch[3]
    l_rate = half_eta * w_rate
    z0, z1 = h0, h1
    family(fam, theta[i], v_lo[i], v_hi[i], w_lo[i], w_hi[i], z0, z1 / half_eta, tau1[i], cap[i],
           t_hold, half_eta, a_up, a_dn, w_rate)
    c0, s0 = math.cos(theta[i]), math.sin(theta[i])
    for c in range(lo, hi):
        adv1[c - lo] = phase1_advance(fam, cm0[c], cm1[c])
    for _ in range(LIN_ITERATIONS):
        k = 0
        jsum = bc_sum(fam)
        for c in range(lo, hi):
            if adv1[c - lo] + jsum < cb[c] - RELEVANT_M:
                continue  # its advance is below that bound: not relevant
            adv = adv1[c - lo] + bc_advance(fam, cm0[c], cm1[c])
            if adv < cb[c] - RELEVANT_M:
                continue
            g0, g1 = _gradient(fam, cm0[c], cm1[c], z0, z1, t_hold, a_up, a_dn, l_rate)
            # aimed a little inside: the bound is convex-like, its tangent lies below it
            a0[k], a1[k], bb[k] = g0, g1, cb[c] - AIM_INSIDE_M - adv + g0 * z0 + g1 * z1
            k += 1
        for sgn in range(2):  # the vehicle's limits
            s = 1.0 if sgn == 0 else -1.0
            a0[k], a1[k], bb[k] = s, 0.0, v_max
            k += 1
            a0[k], a1[k], bb[k] = 0.0, s, l_max
            k += 1
        ok, n0, n1 = project_halfplanes(h0, h1, a0, a1, bb, k)
        if not ok:
            break
        moved = abs(n0 - z0) + abs(n1 - z1)
        z0, z1 = n0, n1
        retarget(fam, z0, z1 / half_eta, t_hold, half_eta, a_up, a_dn, w_rate, c0, s0)
        if _fits(fam, cm0, cm1, cb, adv1, lo, hi):
            return MODIFIED, z0, z1
        if moved < 1e-9:
            break
    retarget(fam, 0.0, 0.0 / half_eta, t_hold, half_eta, a_up, a_dn, w_rate, c0, s0)
    if not _fits(fam, cm0, cm1, cb, adv1, lo, hi):
        return BRAKING, 0.0, 0.0
    good, bad = 0.0, 1.0  # fraction of the way to (z0, z1): good is safe
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (good + bad)
        retarget(fam, mid * z0, mid * z1 / half_eta, t_hold, half_eta, a_up, a_dn, w_rate, c0, s0)
        if _fits(fam, cm0, cm1, cb, adv1, lo, hi):
            good = mid
        else:
            bad = mid
    return MODIFIED, good * z0, good * z1


# ----------------------------------------------------------------------------------------------
# The whole swarm.


@njit(cache=True, nogil=True)
def _arcs(fam_law, fam_brk, fam_bl, theta, i):
    c0, s0 = math.cos(theta[i]), math.sin(theta[i])
    family_arcs(fam_law[i], c0, s0)
    fam_brk[i, F_A1:F_A1 + 7] = fam_law[i, F_A1:F_A1 + 7]  # the same phase 1 as the law's
    bc_arc(fam_brk[i], c0, s0)
    family_arcs(fam_bl[i], c0, s0)


@njit(cache=True, nogil=True)
def _pair_rows(fam_law, fam_brk, fam_bl, i, j, mx, my, gap, ri, rj, cb, cc, cl):
    """The shares of pair (i, j) (m from i toward j) into rows ri, rj (-1: not wanted). The law's
    and braking's families share phase 1: its advance is worked out once."""
    p_i = phase1_advance(fam_law[i], mx, my)
    p_j = phase1_advance(fam_law[j], -mx, -my)
    law_i = p_i + bc_advance(fam_law[i], mx, my)
    law_j = p_j + bc_advance(fam_law[j], -mx, -my)
    brk_i = p_i + bc_advance(fam_brk[i], mx, my)
    brk_j = p_j + bc_advance(fam_brk[j], -mx, -my)
    bl_i = advance(fam_bl[i], mx, my)
    bl_j = advance(fam_bl[j], -mx, -my)
    b_i, b_j = pair_budgets(gap, law_i, brk_i, bl_i, law_j, brk_j, bl_j)
    if ri >= 0:
        cb[ri], cc[ri], cl[ri] = b_i, gap - bl_j, law_i
    if rj >= 0:
        cb[rj], cc[rj], cl[rj] = b_j, gap - bl_i, law_j


@njit(cache=True, nogil=True)
def filter_commands(xy, theta, valid, v_law, w_law, held, v_lo, v_hi, w_lo, w_hi,
                    tau1, cap, obstacles, sep, obs_extra, t_hold, eta, v_max, w_max,
                    a_up, a_dn, w_rate, v_out, w_out, status, exposed):
    """Filter the law's commands of every vehicle (see :class:`lbcs_control.safety.SafetyFilter`).

    Per vehicle: the pose (xy, theta, valid), the law's command (v_law, w_law; held: the law
    holds it), the ranges of v and w the actuator can have until this tick's command acts
    (v_lo..v_hi, w_lo..w_hi), that time (tau1, from the pose) and how long after the pose it can
    keep moving without a new command (cap). Writes v_out, w_out (the commands to send),
    status (INACTIVE, MODIFIED, BRAKING, HELD) and exposed: per vehicle, the partners against
    whose blind future (they miss this tick's command) its command is not certified, because
    its share was floored at what it is already committed to."""
    n = xy.shape[0]
    half_eta = 0.5 * eta
    l_max = half_eta * w_max
    fam_law = np.empty((n, NF))
    fam_brk = np.empty((n, NF))
    fam_bl = np.empty((n, NF))
    l_rate = half_eta * w_rate
    reach = np.zeros(n)
    for i in range(n):
        v_out[i] = v_law[i]
        w_out[i] = w_law[i]
        exposed[i] = 0
        status[i] = HELD if held[i] else INACTIVE
        if not valid[i]:
            continue
        vc = 0.0 if held[i] else v_law[i]
        wc = 0.0 if held[i] else w_law[i]
        family_integrals(fam_law[i], v_lo[i], v_hi[i], w_lo[i], w_hi[i], vc, wc, tau1[i], cap[i],
                         t_hold, half_eta, a_up, a_dn, w_rate)
        family_integrals(fam_brk[i], v_lo[i], v_hi[i], w_lo[i], w_hi[i], 0.0, 0.0, tau1[i],
                         cap[i], t_hold, half_eta, a_up, a_dn, w_rate)
        # Blind: no command from now on; it goes on with what it executes until its hold runs out.
        family_integrals(fam_bl[i], v_lo[i], v_hi[i], w_lo[i], w_hi[i], 0.0, 0.0, cap[i], cap[i],
                         0.0, half_eta, a_up, a_dn, w_rate)
        # Any command the solver may choose: each signed axis at most its limit (the bound
        # grows with the command), from the same start.
        f = fam_law[i]
        box = f[F_I1] + f[F_I1 + 1] + f[F_I1 + 2] + f[F_I1 + 3]
        for s in range(2):
            box += _axis_bound(f[F_Q0 + s], v_max, t_hold, a_up, a_dn)
            box += _axis_bound(f[F_Q0 + 2 + s], l_max, t_hold, l_rate, l_rate)
        reach[i] = max(f[F_REACH], fam_brk[i, F_REACH], fam_bl[i, F_REACH], box)
    pi, pj = candidate_pairs(xy, valid, reach, sep)
    q = obstacles.shape[0]
    npairs = pi.shape[0]
    # A pair whose direction-free reaches already fit (laws together, each against the other
    # blind) is slack: its directions and shares are worked out only if one of its vehicles
    # turns out to need a new command (most pairs of a spread-out swarm).
    lazy = np.zeros(npairs, dtype=np.bool_)
    pd = np.empty(npairs)
    near = np.zeros(n, dtype=np.bool_)  # needs its heading arcs now
    for k in range(npairs):
        i, j = pi[k], pj[k]
        pd[k] = math.sqrt((xy[j, 0] - xy[i, 0]) ** 2 + (xy[j, 1] - xy[i, 1]) ** 2)
        gap = pd[k] - sep
        rl_i, rb_i, rx_i = fam_law[i, F_REACH], fam_brk[i, F_REACH], fam_bl[i, F_REACH]
        rl_j, rb_j, rx_j = fam_law[j, F_REACH], fam_brk[j, F_REACH], fam_bl[j, F_REACH]
        if (max(rl_i, rb_i) + max(rl_j, rb_j) <= gap and rl_i + rx_j <= gap
                and rl_j + rx_i <= gap):
            lazy[k] = True
        else:
            near[i] = True
            near[j] = True
    # Constraint rows per vehicle (CSR): direction of approach, budget, the partner.
    count = np.zeros(n + 1, dtype=np.int64)
    for k in range(npairs):
        count[pi[k] + 1] += 1
        count[pj[k] + 1] += 1
    for i in range(n):
        if valid[i]:
            for o in range(q):
                dx = obstacles[o, 0] - xy[i, 0]
                dy = obstacles[o, 1] - xy[i, 1]
                lim = obstacles[o, 2] + obs_extra + reach[i]
                if dx * dx + dy * dy < lim * lim:
                    count[i + 1] += 1
                    near[i] = True
    arcs = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        count[i + 1] += count[i]
        if near[i]:
            _arcs(fam_law, fam_brk, fam_bl, theta, i)
            arcs[i] = True
    rows = count[n]
    cm0 = np.empty(rows)
    cm1 = np.empty(rows)
    cb = np.empty(rows)
    cc = np.full(rows, math.inf)  # the advance certified against the partner going on blind
    cl = np.empty(rows)  # the law's advance
    cpair = np.full(rows, -1, dtype=np.int64)  # the pair of a lazy row (-1: worked out)
    prow = np.empty((npairs, 2), dtype=np.int64)  # each pair's rows: i's, j's
    fill = count[:n].copy()
    bad = np.zeros(n, dtype=np.bool_)
    for k in range(npairs):
        i, j = pi[k], pj[k]
        d = pd[k]
        if d > 0.0:
            mx, my = (xy[j, 0] - xy[i, 0]) / d, (xy[j, 1] - xy[i, 1]) / d
        else:
            mx, my = 1.0, 0.0
        ri, rj = fill[i], fill[j]
        prow[k, 0], prow[k, 1] = ri, rj
        fill[i] += 1
        fill[j] += 1
        cm0[ri], cm1[ri], cm0[rj], cm1[rj] = mx, my, -mx, -my
        if lazy[k]:
            cpair[ri] = cpair[rj] = k
            cb[ri] = cb[rj] = math.inf  # the law fits: worked out if a vehicle changes
            cl[ri], cl[rj] = fam_law[i, F_REACH], fam_law[j, F_REACH]
            continue
        _pair_rows(fam_law, fam_brk, fam_bl, i, j, mx, my, d - sep, ri, rj, cb, cc, cl)
        if cl[ri] > cb[ri] + TOL:
            bad[i] = True
        if cl[rj] > cb[rj] + TOL:
            bad[j] = True
    for i in range(n):
        if not valid[i]:
            continue
        for o in range(q):
            dx = obstacles[o, 0] - xy[i, 0]
            dy = obstacles[o, 1] - xy[i, 1]
            lim = obstacles[o, 2] + obs_extra + reach[i]
            d2 = dx * dx + dy * dy
            if d2 >= lim * lim:
                continue
            d = math.sqrt(d2)
            mx, my = (dx / d, dy / d) if d > 0.0 else (1.0, 0.0)
            b = max(d - obstacles[o, 2] - obs_extra, 0.0)
            r = fill[i]
            cl[r] = advance(fam_law[i], mx, my)
            cm0[r], cm1[r], cb[r] = mx, my, b
            fill[i] += 1
            if cl[r] > b + TOL:
                bad[i] = True
    # The slack rows of every vehicle that needs a new command, worked out now (both rows of a
    # pair at once when both vehicles need one).
    for i in range(n):
        if not bad[i] or held[i] or not valid[i]:
            continue
        for r in range(count[i], count[i + 1]):
            k = cpair[r]
            if k < 0:
                continue
            a, b = pi[k], pj[k]
            for x in (a, b):
                if not arcs[x]:
                    _arcs(fam_law, fam_brk, fam_bl, theta, x)
                    arcs[x] = True
            mx, my = (cm0[r], cm1[r]) if a == i else (-cm0[r], -cm1[r])
            other = b if a == i else a
            both = bad[other] and not held[other]
            ra = prow[k, 0] if a == i or both else -1
            rb = prow[k, 1] if b == i or both else -1
            _pair_rows(fam_law, fam_brk, fam_bl, a, b, mx, my, pd[k] - sep, ra, rb, cb, cc, cl)
            if ra >= 0:
                cpair[ra] = -1
            if rb >= 0:
                cpair[rb] = -1
    most = 0
    for i in range(n):
        most = max(most, count[i + 1] - count[i])
    fam_s = np.empty(NF)
    scratch = np.empty((4, most + 4))
    for i in range(n):
        if not bad[i] or held[i] or not valid[i]:
            continue
        st, z0, z1 = _solve(i, v_law[i], half_eta * w_law[i], theta, v_lo, v_hi, w_lo, w_hi, tau1,
                            cap, t_hold, half_eta, a_up, a_dn, w_rate, v_max, l_max, cm0, cm1, cb,
                            count[i], count[i + 1], fam_s, scratch)
        status[i] = st
        v_out[i] = min(max(z0, -v_max), v_max)
        w_out[i] = min(max(z1 / half_eta, -w_max), w_max)
        # Exposure of the command sent: the solver's phase 1 (family and per-row advance) reused.
        retarget(fam_s, v_out[i], w_out[i], t_hold, half_eta, a_up, a_dn, w_rate,
                 math.cos(theta[i]), math.sin(theta[i]))
        for r in range(count[i], count[i + 1]):
            if cc[r] == math.inf:
                continue
            if scratch[3, r - count[i]] + bc_advance(fam_s, cm0[r], cm1[r]) > cc[r] + TOL:
                exposed[i] += 1
    for i in range(n):  # a command passed unchanged: the law's advance against the blind partner
        if not valid[i] or status[i] == MODIFIED or status[i] == BRAKING:
            continue
        for r in range(count[i], count[i + 1]):
            if cc[r] != math.inf and cl[r] > cc[r] + TOL:
                exposed[i] += 1


@njit(cache=True, nogil=True)
def command_ranges(hist_t, hist_v, hist_w, count, t_from, v_app, w_app, v_max, w_max,
                   v_lo, v_hi, w_lo, w_hi):
    """Per vehicle, the hull of the applied (v, w) and every command sent that may still act
    after ``t_from[i]`` (the pose time minus the lag): those sent since, and the last one sent
    before (the one acting at t_from). ``hist_*`` is a ring of the last ``count`` ticks' outputs
    (times hist_t, rows of hist_v, hist_w). When the ring does not reach back to t_from, the
    vehicle's whole range of commands."""
    k_max = hist_t.shape[0]
    m = min(count, k_max)
    n = v_app.shape[0]
    for i in range(n):
        lo_v = hi_v = v_app[i]
        lo_w = hi_w = w_app[i]
        before = -1
        t_before = -math.inf
        oldest = math.inf
        for k in range(m):
            t = hist_t[k]
            oldest = min(oldest, t)
            if t >= t_from[i]:
                lo_v, hi_v = min(lo_v, hist_v[k, i]), max(hi_v, hist_v[k, i])
                lo_w, hi_w = min(lo_w, hist_w[k, i]), max(hi_w, hist_w[k, i])
            elif t > t_before:
                before, t_before = k, t
        if before >= 0:
            lo_v, hi_v = min(lo_v, hist_v[before, i]), max(hi_v, hist_v[before, i])
            lo_w, hi_w = min(lo_w, hist_w[before, i]), max(hi_w, hist_w[before, i])
        elif count > k_max and oldest >= t_from[i]:  # the ring forgot what acted then
            lo_v, hi_v, lo_w, hi_w = -v_max, v_max, -w_max, w_max
        v_lo[i], v_hi[i], w_lo[i], w_hi[i] = lo_v, hi_v, lo_w, hi_w


@njit(cache=True, nogil=True)
def filter_tick(t_s, xy, theta, v, w, hold, v_applied, w_applied, pose_age_s, hist_t, hist_v,
                hist_w, count, last_moving_s, obstacles, sep, obs_extra, lag, blind, eta, v_max,
                w_max, a_up, a_dn, w_rate, v_out, w_out, status, exposed):
    """One tick of :class:`lbcs_control.safety.SafetyFilter` from its inputs and memory: the
    applied (v, w) and ages taken as 0 where not finite (never seen), the ranges of what may
    still act, when each vehicle may stop moving without a new command; then
    :func:`filter_commands`."""
    n = xy.shape[0]
    valid = np.empty(n, dtype=np.bool_)
    va = np.empty(n)
    wa = np.empty(n)
    t_from = np.empty(n)
    tau1 = np.empty(n)
    cap = np.empty(n)
    for i in range(n):
        valid[i] = math.isfinite(xy[i, 0]) and math.isfinite(xy[i, 1]) and math.isfinite(theta[i])
        va[i] = v_applied[i] if math.isfinite(v_applied[i]) else 0.0
        wa[i] = w_applied[i] if math.isfinite(w_applied[i]) else 0.0
        age = pose_age_s[i] if math.isfinite(pose_age_s[i]) and pose_age_s[i] > 0.0 else 0.0
        t_pose = t_s - age
        t_from[i] = t_pose - lag
        tau1[i] = age + lag
        # moving commands may have been sent up to now (unknown: assume just now)
        last = last_moving_s[i] if math.isfinite(last_moving_s[i]) else t_s
        cap[i] = max(last - t_pose + lag + blind, 0.0)
    v_lo = np.empty(n)
    v_hi = np.empty(n)
    w_lo = np.empty(n)
    w_hi = np.empty(n)
    command_ranges(hist_t, hist_v, hist_w, count, t_from, va, wa, v_max, w_max, v_lo, v_hi, w_lo,
                   w_hi)
    filter_commands(xy, theta, valid, v, w, hold, v_lo, v_hi, w_lo, w_hi, tau1, cap, obstacles,
                    sep, obs_extra, blind, eta, v_max, w_max, a_up, a_dn, w_rate, v_out, w_out,
                    status, exposed)


@njit(cache=True)  # microseconds: keeps the GIL (releasing it could cost the tick a switch interval)
def remember(hist_t, hist_v, hist_w, count, t_s, v, w, status, last_moving_s, interventions,
             braking_ticks):
    """What :meth:`lbcs_control.safety.SafetyFilter.apply` keeps of a tick: the commands sent
    (ring row ``count`` mod its length), when each vehicle was last sent one that moves, and
    the counts of interventions (modified or braking) and of braking."""
    k = count % hist_t.shape[0]
    hist_t[k] = t_s
    for i in range(v.shape[0]):
        hist_v[k, i] = v[i]
        hist_w[k, i] = w[i]
        if v[i] != 0.0 or w[i] != 0.0:
            last_moving_s[i] = t_s
        if status[i] == MODIFIED or status[i] == BRAKING:
            interventions[i] += 1
        if status[i] == BRAKING:
            braking_ticks[i] += 1
