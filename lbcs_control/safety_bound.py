"""The safety layer's bound: how far a vehicle can get along a direction over every future of
the worst case it covers (:mod:`lbcs_control.safety` states the case).

A vehicle's worst-case future is summarised by a *family* record (``F_*`` offsets below): for
each phase (1: from the pose until the new command acts; BC: hold the command, then brake) and
each actuator axis (forward speed v, lateral centre speed l = (eta / 2) w) and sign, the largest
integral of that axis's positive part, plus the range of headings the phase can have. The
advance of the vehicle along any unit direction m, sup over all future times of m . (x(t) - x0),
is then bounded by :func:`advance` with a handful of dot products: m . u = v (m . e(theta)) +
l (m . n(theta)) and each factor is at most its maximum over the phase's heading interval.
Compiled (numba), pure, ``cache=True``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Family record layout.
F_I1 = 0  # 4: phase 1 integrals: v+, v-, l+, l-
F_J = 4  # 4: phase BC integrals (hold, then brake): v+, v-, l+, l-
# 7 per arc: e_lo (x, y), e_hi (x, y), width (rad), e_lo + e_hi (x, y)
F_A1 = 8  # phase 1 heading arc
F_ABC = 15  # phase BC heading arc
F_REACH = 22  # sum of all integrals: an upper bound of the distance travelled
F_OFF = 23  # 4: heading offsets from theta0: phase 1 lo, hi; phase BC lo, hi (rad)
F_Q0 = 27  # 4: where phase BC starts, per signed axis: v+, v-, l+, l- (for the gradient)
F_W1 = 31  # 2: the turn-rate range phase BC starts from (lo, hi), rad/s
NF = 33

RATE_CAP = 1e9  # an "instantaneous" rate, kept finite so that 0 * rate never makes NaN


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def _axis_bound(q0, q1, t_hold, up, down):
    """Sup over hold durations h in [0, t_hold] of the positive-part integral of the axis,
    hold then brake: the integral up to h plus the braking tail from q(h). It grows with h
    (a falling ramp followed by braking at the same rate is the braking curve itself), so
    the sup is at h = t_hold."""
    i_hold, q_end = _ramp_integral(q0, q1, t_hold, up, down)
    return i_hold + q_end * q_end / (2.0 * down)


@njit(cache=True, nogil=True)
def _unit(c0, s0, off):
    """e(theta0 + off) from cos, sin of theta0 (no trig when off = 0)."""
    if off == 0.0:
        return c0, s0
    c, s = math.cos(off), math.sin(off)
    return c0 * c - s0 * s, s0 * c + c0 * s


@njit(cache=True, nogil=True)
def family_arcs(out, c0, s0):
    """The heading arcs of a family whose offsets :func:`family_integrals` filled; c0, s0 are
    cos and sin of the pose heading."""
    for k, off in ((F_A1, F_OFF), (F_ABC, F_OFF + 2)):
        lo, hi = out[off], out[off + 1]
        out[k], out[k + 1] = _unit(c0, s0, lo)
        out[k + 2], out[k + 3] = _unit(c0, s0, hi)
        out[k + 4] = hi - lo
        out[k + 5] = out[k] + out[k + 2]
        out[k + 6] = out[k + 1] + out[k + 3]


@njit(cache=True, nogil=True)
def family(out, theta0, v_lo, v_hi, w_lo, w_hi, vc, wc, tau1, cap, t_hold, half_eta,
           a_up, a_dn, w_rate):
    """:func:`family_integrals` and :func:`family_arcs`: the whole record."""
    family_integrals(out, v_lo, v_hi, w_lo, w_hi, vc, wc, tau1, cap, t_hold, half_eta, a_up,
                     a_dn, w_rate)
    family_arcs(out, math.cos(theta0), math.sin(theta0))


@njit(cache=True, nogil=True)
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
    out[F_OFF] = min(0.0, tau1 * w_lo1)
    out[F_OFF + 1] = max(0.0, tau1 * w_hi1)
    out[F_W1], out[F_W1 + 1] = w_lo1, w_hi1
    _bc_offsets(out, wc, t_hold, w_rate)


@njit(cache=True, nogil=True)
def _bc_offsets(out, wc, t_hold, w_rate):
    """Phase BC's heading offsets for the command's turn rate ``wc``, from phase 1's."""
    lo1, hi1, w_lo1, w_hi1 = out[F_OFF], out[F_OFF + 1], out[F_W1], out[F_W1 + 1]
    w_lo2 = min(w_lo1, wc)
    w_hi2 = max(w_hi1, wc)
    lo = lo1 + min(0.0, t_hold * w_lo2)
    hi = hi1 + max(0.0, t_hold * w_hi2)
    if w_lo2 < 0.0:
        lo -= w_lo2 * w_lo2 / (2.0 * w_rate)
    if w_hi2 > 0.0:
        hi += w_hi2 * w_hi2 / (2.0 * w_rate)
    out[F_OFF + 2], out[F_OFF + 3] = lo, hi


@njit(cache=True, nogil=True)
def retarget(out, vc, wc, t_hold, half_eta, a_up, a_dn, w_rate, c0, s0):
    """Rewrite a whole family record (:func:`family`) for another command (vc, wc): only phase BC
    depends on it (its integrals, heading offsets and arc; F_REACH is left stale). The same
    arithmetic as :func:`family`, so the same record to the bit; c0, s0 are cos and sin of the
    pose heading."""
    l_rate = half_eta * w_rate
    for s in range(2):
        sg = 1.0 if s == 0 else -1.0
        out[F_J + s] = _axis_bound(out[F_Q0 + s], sg * vc, t_hold, a_up, a_dn)
        out[F_J + 2 + s] = _axis_bound(out[F_Q0 + 2 + s], sg * half_eta * wc, t_hold, l_rate, l_rate)
    _bc_offsets(out, wc, t_hold, w_rate)
    bc_arc(out, c0, s0)


@njit(cache=True, nogil=True)
def bc_arc(out, c0, s0):
    """Phase BC's heading arc from its offsets (the second half of :func:`family_arcs`)."""
    lo, hi = out[F_OFF + 2], out[F_OFF + 3]
    out[F_ABC], out[F_ABC + 1] = _unit(c0, s0, lo)
    out[F_ABC + 2], out[F_ABC + 3] = _unit(c0, s0, hi)
    out[F_ABC + 4] = hi - lo
    out[F_ABC + 5] = out[F_ABC] + out[F_ABC + 2]
    out[F_ABC + 6] = out[F_ABC + 1] + out[F_ABC + 3]


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def arc_factors(fam, k, mx, my):
    """:func:`_arc_max` over arc k for the four directions an advance along m needs, u = m, -m,
    R m = (my, -mx) and -R m, from four products shared between them. Every comparison and
    product is the one :func:`_arc_max` makes (negation and commutation are exact in IEEE
    arithmetic), so the same values to the bit."""
    if fam[k + 4] >= math.pi:
        return 1.0, 1.0, 1.0, 1.0
    ax, ay, bx, by, sx, sy = fam[k], fam[k + 1], fam[k + 2], fam[k + 3], fam[k + 5], fam[k + 6]
    p = mx * ax + my * ay  # m . e_lo
    q = mx * bx + my * by  # m . e_hi
    ca = ax * my - ay * mx  # e_lo x m
    cb = mx * by - my * bx  # m x e_hi
    pm = mx * sx + my * sy  # m . (e_lo + e_hi)
    cm = my * sx - mx * sy  # R m . (e_lo + e_hi)
    return (_inside_or_end(ca, cb, pm, p, q), _inside_or_end(-ca, -cb, -pm, -p, -q),
            _inside_or_end(-p, q, cm, ca, -cb), _inside_or_end(p, -q, -cm, -ca, cb))


@njit(cache=True, nogil=True)
def _inside_or_end(t1, t2, mid, end_a, end_b):
    if t1 >= 0.0 and t2 >= 0.0 and mid > 0.0:
        return 1.0
    best = end_b if end_b > end_a else end_a
    return best if best > 0.0 else 0.0


@njit(cache=True, nogil=True)
def _phase_advance(fam, base, arc, mx, my):
    f0, f1, f2, f3 = arc_factors(fam, arc, mx, my)
    total = 0.0
    # v axis: factor m . e(theta); lateral axis: m . n(theta) = (R(-90) m) . e(theta)
    if fam[base] > 0.0:
        total += fam[base] * f0
    if fam[base + 1] > 0.0:
        total += fam[base + 1] * f1
    if fam[base + 2] > 0.0:
        total += fam[base + 2] * f2
    if fam[base + 3] > 0.0:
        total += fam[base + 3] * f3
    return total


@njit(cache=True, nogil=True)
def phase1_advance(fam, mx, my):
    """The first term of :func:`advance`: phase 1 alone (it does not depend on the command)."""
    return _phase_advance(fam, F_I1, F_A1, mx, my)


@njit(cache=True, nogil=True)
def bc_advance(fam, mx, my):
    """The second term of :func:`advance`: phase BC alone."""
    return _phase_advance(fam, F_J, F_ABC, mx, my)


@njit(cache=True, nogil=True)
def bc_sum(fam):
    """An upper bound of :func:`bc_advance` along any direction: its positive integrals summed
    in its order (each of its terms is an integral times a factor of at most 1, rounding is
    monotone), raised by 1e-9 for a factor a rounding above 1 (a dot product of unit vectors)."""
    total = 0.0
    for k in range(F_J, F_J + 4):
        if fam[k] > 0.0:
            total += fam[k]
    return total * (1.0 + 1e-9)


@njit(cache=True, nogil=True)
def advance(fam, mx, my):
    """Upper bound of sup_t m . (x(t) - x_pose) over the family, m = (mx, my) a unit vector."""
    return _phase_advance(fam, F_I1, F_A1, mx, my) + _phase_advance(fam, F_J, F_ABC, mx, my)
