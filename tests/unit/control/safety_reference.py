"""The safety layer's filter as first written (lbcs_control.safety_bound and safety_kernels
before they were made fast), in plain Python: the reference the compiled kernels are checked
against (test_safety_fast_path.py). The same math line for line, interpreted, so slow: for
small swarms only. Do not "fix" it to follow the kernels; it is what they must agree with."""

from __future__ import annotations

import math

import numpy as np

# Family record layout.
F_I1 = 0  # 4: phase 1 integrals: v+, v-, l+, l-
F_J = 4  # 4: phase BC integrals (hold, then brake): v+, v-, l+, l-
F_A1 = 8  # 5: phase 1 heading arc: e_lo (x, y), e_hi (x, y), width (rad)
F_ABC = 13  # 5: phase BC heading arc
F_REACH = 18  # sum of all integrals: an upper bound of the distance travelled
F_OFF = 19  # 4: heading offsets from theta0: phase 1 lo, hi; phase BC lo, hi (rad)
F_Q0 = 23  # 4: where phase BC starts, per signed axis: v+, v-, l+, l- (for the gradient)
NF = 27

RATE_CAP = 1e9  # an "instantaneous" rate, kept finite so that 0 * rate never makes NaN


def _ramp_integral(q0, q1, t_hold, up, down):
    """A 1-D actuator axis, signed so that positive is the direction of interest, starts at q0
    and moves toward q1 at exactly the bounds (|q| rising at ``up``, falling at ``down``); q1 is
    held until ``t_hold``, then the axis brakes to 0 at ``down``. Returns (integral of the
    positive part over the hold, positive part at the end of the hold): the worst case over
    every hold duration in [0, t_hold] is their combination, see :func:`_axis_bound`."""
    if q1 >= q0:
        if q1 <= 0.0:
            return 0.0, 0.0
        t0 = (-q0) / down if q0 < 0.0 else 0.0
        if t_hold <= t0:
            return 0.0, 0.0
        tau = t_hold - t0
        p0 = q0 if q0 > 0.0 else 0.0
        t_r = (q1 - p0) / up
        if tau <= t_r:
            return p0 * tau + 0.5 * up * tau * tau, p0 + up * tau
        return p0 * t_r + 0.5 * up * t_r * t_r + q1 * (tau - t_r), q1
    # q1 < q0: falling
    if q0 <= 0.0:
        return 0.0, 0.0
    floor = q1 if q1 > 0.0 else 0.0
    t_d = (q0 - floor) / down
    if t_hold <= t_d:
        q_end = q0 - down * t_hold
        return q0 * t_hold - 0.5 * down * t_hold * t_hold, q_end if q_end > 0.0 else 0.0
    return q0 * t_d - 0.5 * down * t_d * t_d + floor * (t_hold - t_d), floor


def _axis_bound(q0, q1, t_hold, up, down):
    """Sup over hold durations h in [0, t_hold] of the positive-part integral of the axis,
    hold then brake: the integral up to h plus the braking tail from q(h). It grows with h
    (a falling ramp followed by braking at the same rate is the braking curve itself), so
    the sup is at h = t_hold."""
    i_hold, q_end = _ramp_integral(q0, q1, t_hold, up, down)
    return i_hold + q_end * q_end / (2.0 * down)


def _unit(c0, s0, off):
    """e(theta0 + off) from cos, sin of theta0 (no trig when off = 0)."""
    if off == 0.0:
        return c0, s0
    c, s = math.cos(off), math.sin(off)
    return c0 * c - s0 * s, s0 * c + c0 * s


def family_arcs(out, c0, s0):
    """The heading arcs of a family whose offsets :func:`family_integrals` filled; c0, s0 are
    cos and sin of the pose heading."""
    for k, off in ((F_A1, F_OFF), (F_ABC, F_OFF + 2)):
        lo, hi = out[off], out[off + 1]
        out[k], out[k + 1] = _unit(c0, s0, lo)
        out[k + 2], out[k + 3] = _unit(c0, s0, hi)
        out[k + 4] = hi - lo


def family(out, theta0, v_lo, v_hi, w_lo, w_hi, vc, wc, tau1, cap, t_hold, half_eta,
           a_up, a_dn, w_rate):
    """:func:`family_integrals` and :func:`family_arcs`: the whole record."""
    family_integrals(out, v_lo, v_hi, w_lo, w_hi, vc, wc, tau1, cap, t_hold, half_eta, a_up,
                     a_dn, w_rate)
    family_arcs(out, math.cos(theta0), math.sin(theta0))


def family_integrals(out, v_lo, v_hi, w_lo, w_hi, vc, wc, tau1, cap, t_hold, half_eta,
                     a_up, a_dn, w_rate):
    """Fill ``out`` (NF,) with the worst-case family of one vehicle, all but the heading arcs.

    Phase 1, ``tau1`` s from the pose (its age + the lag): the actuator's forward speed stays
    within [v_lo, v_hi] and its turn rate within [w_lo, w_hi] (the hull of what the pose says is
    applied and every command that may still act); it can keep moving no longer than ``cap`` s
    after the pose (then it brakes: the last moving command's hold has run out). Then it moves
    toward the command (vc, wc) at the bounds, holds it for up to ``t_hold`` s and brakes to a
    stop: the speed falls at ``a_dn`` and rises at most at ``a_up``, the turn rate changes at
    ``w_rate``. The lateral centre speed is l = half_eta * w.
    """
    capped = tau1 > cap
    t1 = cap if capped else tau1
    if t1 < 0.0:
        t1 = 0.0
    extra = tau1 - t1  # braking time inside phase 1 once the hold has run out
    l_rate = half_eta * w_rate
    reach = 0.0
    for s in range(2):
        # signed ranges: the largest value of s * axis over phase 1
        top_v = v_hi if s == 0 else -v_lo
        top_l = half_eta * (w_hi if s == 0 else -w_lo)
        sg = 1.0 if s == 0 else -1.0
        qv = max(top_v, 0.0)
        ql = max(top_l, 0.0)
        iv = qv * t1
        il = ql * t1
        if capped:
            iv += min(qv * qv / (2.0 * a_dn), qv * extra)
            il += min(ql * ql / (2.0 * l_rate), ql * extra)
        out[F_I1 + s] = iv
        out[F_I1 + 2 + s] = il
        reach += iv + il
        # Phase BC: from the largest start phase 1 can leave, toward the command.
        q0v = qv if capped else top_v
        q0l = ql if capped else top_l
        jv = _axis_bound(q0v, sg * vc, t_hold, a_up, a_dn)
        jl = _axis_bound(q0l, sg * half_eta * wc, t_hold, l_rate, l_rate)
        out[F_Q0 + s] = q0v
        out[F_Q0 + 2 + s] = q0l
        out[F_J + s] = jv
        out[F_J + 2 + s] = jl
        reach += jv + jl
    out[F_REACH] = reach
    # Heading ranges (relative to theta0): phase 1, then hold, then the turn-rate brake.
    w_lo1 = min(w_lo, 0.0) if capped else w_lo
    w_hi1 = max(w_hi, 0.0) if capped else w_hi
    lo1 = min(0.0, tau1 * w_lo1)
    hi1 = max(0.0, tau1 * w_hi1)
    w_lo2 = min(w_lo1, wc)
    w_hi2 = max(w_hi1, wc)
    lo = lo1 + min(0.0, t_hold * w_lo2)
    hi = hi1 + max(0.0, t_hold * w_hi2)
    if w_lo2 < 0.0:
        lo -= w_lo2 * w_lo2 / (2.0 * w_rate)
    if w_hi2 > 0.0:
        hi += w_hi2 * w_hi2 / (2.0 * w_rate)
    out[F_OFF], out[F_OFF + 1], out[F_OFF + 2], out[F_OFF + 3] = lo1, hi1, lo, hi


def _arc_max(ux, uy, fam, k):
    """max over the heading arc k of (u . e(theta))_+, u a unit vector."""
    if fam[k + 4] >= math.pi:
        return 1.0
    ax, ay, bx, by = fam[k], fam[k + 1], fam[k + 2], fam[k + 3]
    # u on the arc (narrower than pi): between its ends, on the side of its middle
    if (ax * uy - ay * ux >= 0.0 and ux * by - uy * bx >= 0.0
            and ux * (ax + bx) + uy * (ay + by) > 0.0):
        return 1.0
    best = ux * ax + uy * ay
    other = ux * bx + uy * by
    if other > best:
        best = other
    return best if best > 0.0 else 0.0


def _phase_advance(fam, base, arc, mx, my):
    total = 0.0
    # v axis: factor m . e(theta); lateral axis: m . n(theta) = (R(-90) m) . e(theta)
    if fam[base] > 0.0:
        total += fam[base] * _arc_max(mx, my, fam, arc)
    if fam[base + 1] > 0.0:
        total += fam[base + 1] * _arc_max(-mx, -my, fam, arc)
    if fam[base + 2] > 0.0:
        total += fam[base + 2] * _arc_max(my, -mx, fam, arc)
    if fam[base + 3] > 0.0:
        total += fam[base + 3] * _arc_max(-my, mx, fam, arc)
    return total


def advance(fam, mx, my):
    """Upper bound of sup_t m . (x(t) - x_pose) over the family, m = (mx, my) a unit vector."""
    return _phase_advance(fam, F_I1, F_A1, mx, my) + _phase_advance(fam, F_J, F_ABC, mx, my)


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


def _push(pi, pj, k, i, j):
    if k == pi.shape[0]:
        pi2 = np.empty(2 * k, dtype=np.int64)
        pj2 = np.empty(2 * k, dtype=np.int64)
        pi2[:k] = pi
        pj2[:k] = pj
        pi, pj = pi2, pj2
    pi[k] = i
    pj[k] = j
    return pi, pj, k + 1


BRUTE_MAX_N = 48  # up to here every pair is looked at (cheaper than sorting into cells)
MAX_CELLS_PER_VEHICLE = 8  # a denser grid than this falls back to one cell row per vehicle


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
                        pi, pj, k = _push(pi, pj, k, i, j)
    return pi[:k], pj[:k]


# ----------------------------------------------------------------------------------------------
# Budgets: each pair's gap shared so that the two shares never add up to more than the gap.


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


def _feasible(z0, z1, a0, a1, b, k):
    for c in range(k):
        if a0[c] * z0 + a1[c] * z1 > b[c] + 1e-12 * (1.0 + abs(b[c])):
            return False
    return True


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


def _family_for(out, i, z0, z1, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap, t_hold, half_eta,
                a_up, a_dn, w_rate):
    family(out, theta[i], v_lo[i], v_hi[i], w_lo[i], w_hi[i], z0, z1 / half_eta, tau1[i],
           cap[i], t_hold, half_eta, a_up, a_dn, w_rate)


def _fits(fam, cm0, cm1, cb, lo, hi):
    """Every constraint lo..hi within its budget (stops at the first that is not)."""
    for c in range(lo, hi):
        if advance(fam, cm0[c], cm1[c]) > cb[c] + TOL:
            return False
    return True


def _gradient(fam, mx, my, z0, z1, t_hold, a_up, a_dn, l_rate):
    """d advance / d (v, l) of the command, the heading arcs held: only the hold-and-brake
    integrals depend on the command; each one's slope by a difference of the scalar bound."""
    g = np.zeros(2)
    for axis in range(2):
        z = z0 if axis == 0 else z1
        up, dn = (a_up, a_dn) if axis == 0 else (l_rate, l_rate)
        for s in range(2):
            sg = 1.0 if s == 0 else -1.0
            k = 2 * axis + s
            ux, uy = (sg * mx, sg * my) if axis == 0 else (sg * my, -sg * mx)
            f = _arc_max(ux, uy, fam, F_ABC)
            if f <= 0.0:
                continue
            q0 = fam[F_Q0 + k]
            d = (_axis_bound(q0, sg * z + FD_STEP, t_hold, up, dn)
                 - _axis_bound(q0, sg * z, t_hold, up, dn)) / FD_STEP
            g[axis] += sg * f * d
    return g[0], g[1]


def solve_vehicle(i, h0, h1, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap, t_hold, half_eta,
                  a_up, a_dn, w_rate, v_max, l_max, cm0, cm1, cb, lo, hi):
    """The command z = (v, l) closest to the law's h = (h0, h1) whose advance along every
    constraint direction of vehicle i (cm0/cm1, budgets cb, rows lo..hi) is within budget.
    Linearised projections (exact 2-D QPs), each checked against the exact bound; failing
    that, the largest safe fraction of the way from braking (0, 0) to the last projection.
    Returns (status, z0, z1)."""
    fam = np.empty(NF)
    kmax = hi - lo + 4
    a0 = np.empty(kmax)
    a1 = np.empty(kmax)
    bb = np.empty(kmax)
    l_rate = half_eta * w_rate
    z0, z1 = h0, h1
    _family_for(fam, i, z0, z1, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap, t_hold, half_eta,
                a_up, a_dn, w_rate)
    for _ in range(LIN_ITERATIONS):
        k = 0
        for c in range(lo, hi):
            adv = advance(fam, cm0[c], cm1[c])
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
        _family_for(fam, i, z0, z1, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap, t_hold, half_eta,
                    a_up, a_dn, w_rate)
        if _fits(fam, cm0, cm1, cb, lo, hi):
            return MODIFIED, z0, z1
        if moved < 1e-9:
            break
    _family_for(fam, i, 0.0, 0.0, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap, t_hold, half_eta,
                a_up, a_dn, w_rate)
    if not _fits(fam, cm0, cm1, cb, lo, hi):
        return BRAKING, 0.0, 0.0
    good, bad = 0.0, 1.0  # fraction of the way to (z0, z1): good is safe
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (good + bad)
        _family_for(fam, i, mid * z0, mid * z1, theta, v_lo, v_hi, w_lo, w_hi, tau1, cap,
                    t_hold, half_eta, a_up, a_dn, w_rate)
        if _fits(fam, cm0, cm1, cb, lo, hi):
            good = mid
        else:
            bad = mid
    return MODIFIED, good * z0, good * z1


# ----------------------------------------------------------------------------------------------
# The whole swarm.


def _arcs(fam_law, fam_brk, fam_bl, theta, i):
    c0, s0 = math.cos(theta[i]), math.sin(theta[i])
    family_arcs(fam_law[i], c0, s0)
    family_arcs(fam_brk[i], c0, s0)
    family_arcs(fam_bl[i], c0, s0)


def _pair_rows(fam_law, fam_brk, fam_bl, i, j, mx, my, gap, ri, rj, cb, cc, cl):
    """The shares of pair (i, j) (m from i toward j) into rows ri, rj (-1: not wanted)."""
    law_i = advance(fam_law[i], mx, my)
    law_j = advance(fam_law[j], -mx, -my)
    brk_i = advance(fam_brk[i], mx, my)
    brk_j = advance(fam_brk[j], -mx, -my)
    bl_i = advance(fam_bl[i], mx, my)
    bl_j = advance(fam_bl[j], -mx, -my)
    b_i, b_j = pair_budgets(gap, law_i, brk_i, bl_i, law_j, brk_j, bl_j)
    if ri >= 0:
        cb[ri], cc[ri], cl[ri] = b_i, gap - bl_j, law_i
    if rj >= 0:
        cb[rj], cc[rj], cl[rj] = b_j, gap - bl_i, law_j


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
    # The slack rows of every vehicle that needs a new command, worked out now.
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
            ra, rb = (r, -1) if a == i else (-1, r)
            _pair_rows(fam_law, fam_brk, fam_bl, a, b, mx, my, pd[k] - sep, ra, rb, cb, cc, cl)
            cpair[r] = -1
    for i in range(n):
        if not bad[i] or held[i] or not valid[i]:
            continue
        st, z0, z1 = solve_vehicle(i, v_law[i], half_eta * w_law[i], theta, v_lo, v_hi, w_lo,
                                   w_hi, tau1, cap, t_hold, half_eta, a_up, a_dn, w_rate, v_max,
                                   l_max, cm0, cm1, cb, count[i], count[i + 1])
        status[i] = st
        v_out[i] = min(max(z0, -v_max), v_max)
        w_out[i] = min(max(z1 / half_eta, -w_max), w_max)
    fam = np.empty(NF)
    for i in range(n):
        if not valid[i]:
            continue
        if status[i] == MODIFIED or status[i] == BRAKING:
            family(fam, theta[i], v_lo[i], v_hi[i], w_lo[i], w_hi[i], v_out[i], w_out[i], tau1[i],
                   cap[i], t_hold, half_eta, a_up, a_dn, w_rate)
        for r in range(count[i], count[i + 1]):
            if cc[r] == math.inf:
                continue
            adv = cl[r] if status[i] == INACTIVE or status[i] == HELD else advance(fam, cm0[r], cm1[r])
            if adv > cc[r] + TOL:
                exposed[i] += 1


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
