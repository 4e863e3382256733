"""The safety layer: the law's commands changed as little as possible so that no two vehicles
come within 2 r_V + margin and no vehicle within r_V + margin of an obstacle, whatever happens
next under the worst case it covers. Pure: no I/O, no clock (time is passed in).

The reference is the control-barrier-function *safety barrier certificate* (Wang, Ames and
Egerstedt 2017; the Robotarium's ``create_unicycle_barrier_certificate``): a minimally invasive
projection of the nominal command onto constraints that keep a barrier non-negative. As in the
paper's kinematics (3), the vehicle centre is fully actuated: its world velocity is
u = v e(theta) + (eta / 2) w n(theta), an invertible map of (v, w) (det eta / 2), so a
constraint on centres maps to (v, w) exactly; we work in z = (v, l), l = (eta / 2) w, the
centre's velocity in the body frame (m/s: the projection is Euclidean in centre velocity).
With actuator limits and delays a barrier on the commanded velocity alone is not enough (a
rover at 1 m/s with 1 m/s^2 of braking needs 0.5 m to stop whatever it is told), so the
barrier here is a braking-distance barrier on the vehicle's real state:

*The worst case covered.* From its pose (position, heading, the v and w being applied, the
pose's true age a) each vehicle
  1. goes on executing what it was doing (between the applied (v, w) and the last command
     sent) for a + lag, when this tick's command starts to act;
  2. moves toward the new command at its limits (speed up at most ``accel_m_s2``, slow down at
     ``decel_m_s2``, turn rate changing at ``turn_accel_rad_s2``) and holds it for any time up
     to ``blind_s`` (the command timeout of the plant, or a rover's GUID_TIMEOUT) without a
     new one;
  3. then brakes to a stop at those rates.
Any vehicle may also never receive this tick's command (a link cut of one vehicle or all): it
then holds what it executes until ``blind_s`` after the last command it may have received and
brakes. The filter guarantees: if every vehicle's future is one of these, every pair stays
>= 2 r_V + margin apart and every vehicle >= r_V + margin from every obstacle.

*How.* Each vehicle's advance along a direction m (sup over future times of m . x) is bounded
in closed form (:mod:`lbcs_control.safety_kernels`); a pair is safe when the two advances
toward each other add up to no more than the gap d - (2 r_V + margin), because then the
projection of the relative position on the line of centres never falls below the bound (the
half-plane argument of the CBF certificates). The gap is shared: each vehicle first gets what
braking now needs, the rest in proportion to what the law's commands want, and each share
leaves room for the other vehicle to go on blind. A vehicle whose law command fits every share
is passed through unchanged, to the bit (status INACTIVE); otherwise the closest (v, w) that
fits is found by linearised projections (exact 2-D QPs) checked against the exact bound
(MODIFIED); when nothing fits, not even braking, it brakes and says so (BRAKING). Neighbours
come from a grid of cells (no n x n anywhere). A vehicle the law holds (stale pose) keeps its
hold (HELD) and its uncertain whereabouts shrink its neighbours' shares.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .safety_bound import RATE_CAP
from .safety_kernels import BRAKING, HELD, INACTIVE, MODIFIED, filter_tick, remember

STATUS_NAMES = {INACTIVE: "inactive", MODIFIED: "modified", BRAKING: "braking", HELD: "held"}

__all__ = ["BRAKING", "HELD", "INACTIVE", "MODIFIED", "STATUS_NAMES", "SafetyFilter",
           "SafetyLimits", "SafetyResult"]


@dataclass(frozen=True)
class SafetyLimits:
    """What the layer assumes of the vehicles, the plant and the link (SI units).

    ``accel_m_s2`` bounds how fast a vehicle can speed up (its limiter, e.g. ArduPilot's
    ATC_ACCEL_MAX); ``decel_m_s2`` is the deceleration it is sure to achieve when braking;
    ``turn_accel_rad_s2`` the rate its turn rate changes (ATC_STR_ACC_MAX); ``lag_s`` the time
    from the tick to the actuator starting to follow (link latency + actuator dead time);
    ``blind_s`` the longest a vehicle keeps its last command without a new one.
    """

    r_v: float
    eta: float
    v_max: float
    w_max: float
    margin_m: float = 0.1
    accel_m_s2: float = 1.0
    decel_m_s2: float = 1.0
    turn_accel_rad_s2: float = math.radians(120.0)
    lag_s: float = 0.1
    blind_s: float = 0.5
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self) -> None:
        for name in ("r_v", "eta", "v_max", "w_max", "accel_m_s2", "decel_m_s2",
                     "turn_accel_rad_s2", "blind_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"SafetyLimits.{name} must be a finite number > 0, got {value!r}")
        for name in ("margin_m", "lag_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"SafetyLimits.{name} must be a finite number >= 0, got {value!r}")
        obs = np.ascontiguousarray(np.asarray(self.obstacles, dtype=np.float64).reshape(-1, 3))
        object.__setattr__(self, "obstacles", obs)

    @property
    def separation_m(self) -> float:
        """The pair bound: 2 r_V + margin."""
        return 2.0 * self.r_v + self.margin_m

    @property
    def obstacle_clearance_m(self) -> float:
        """The bound to an obstacle's edge: r_V + margin."""
        return self.r_v + self.margin_m

    @classmethod
    def ideal(cls, *, r_v: float, eta: float, v_max: float, w_max: float, step_s: float,
              margin_m: float = 0.1, obstacles: np.ndarray | None = None) -> "SafetyLimits":
        """An ideal plant re-commanded every ``step_s``: no lag, instantaneous speed and turn-rate
        changes, exact poses (the offline RK4 simulation)."""
        return cls(r_v=r_v, eta=eta, v_max=v_max, w_max=w_max, margin_m=margin_m,
                   accel_m_s2=RATE_CAP, decel_m_s2=RATE_CAP, turn_accel_rad_s2=RATE_CAP,
                   lag_s=0.0, blind_s=step_s,
                   obstacles=np.zeros((0, 3)) if obstacles is None else obstacles)

    def braking_distance_m(self, v_m_s: float, w_rad_s: float = 0.0) -> float:
        """Distance the centre can travel while braking from (v, w): v^2 / 2 decel plus the
        lateral part (eta / 2) w^2 / 2 turn_accel."""
        return (v_m_s * v_m_s / (2.0 * self.decel_m_s2)
                + 0.5 * self.eta * w_rad_s * w_rad_s / (2.0 * self.turn_accel_rad_s2))


@dataclass(frozen=True)
class SafetyResult:
    v: np.ndarray  # (n,) m/s: the commands to send
    w: np.ndarray  # (n,) rad/s
    status: np.ndarray  # (n,) int8: INACTIVE, MODIFIED, BRAKING, HELD
    # (n,) partners against whose blind future (a partial link loss) the command is not certified
    exposed: np.ndarray

    @property
    def modified(self) -> np.ndarray:
        return self.status == MODIFIED

    @property
    def braking(self) -> np.ndarray:
        return self.status == BRAKING

    @property
    def intervened(self) -> np.ndarray:
        """(n,) bool: the layer changed the law's command (modified, or braking)."""
        return (self.status == MODIFIED) | (self.status == BRAKING)


class SafetyFilter:
    """The layer for a swarm of ``n`` vehicles. It remembers what it sent over the last
    ``history`` ticks (the commands a vehicle may still be executing: with a lag, several are in
    flight) and when it last sent each vehicle a command that moves, and counts interventions.
    ``history`` must cover lag + the oldest pose age used, in ticks (a vehicle whose window
    the history does not reach is assumed to be executing anything within its limits)."""

    def __init__(self, limits: SafetyLimits, n: int, history: int = 64) -> None:
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        self.limits = limits
        self.n = int(n)
        self._hist_t = np.full(history, -math.inf)
        self._hist_v = np.zeros((history, self.n))
        self._hist_w = np.zeros((history, self.n))
        self._count = 0  # ticks remembered so far (the ring holds the last `history`)
        self.last_moving_s = np.full(self.n, math.nan)  # NaN: unknown (first tick, a restart)
        self.interventions = np.zeros(self.n, dtype=np.int64)  # ticks modified or braking
        self.braking_ticks = np.zeros(self.n, dtype=np.int64)  # of which: no safe command
        self.ticks = 0

    @property
    def limits(self) -> SafetyLimits:
        return self._limits

    @limits.setter
    def limits(self, limits: SafetyLimits) -> None:
        """Replaced whole (a longer blind time learnt live); the kernel's arguments follow."""
        self._limits = limits
        lim = limits
        self._kernel_limits = (
            lim.obstacles, float(lim.separation_m), float(lim.obstacle_clearance_m), float(lim.lag_s),
            float(lim.blind_s), float(lim.eta), float(lim.v_max), float(lim.w_max),
            float(min(lim.accel_m_s2, RATE_CAP)), float(min(lim.decel_m_s2, RATE_CAP)),
            float(min(lim.turn_accel_rad_s2, RATE_CAP)))

    def reset_memory(self) -> None:
        """Forget what was sent (commands may have been lost or replaced): assume the worst."""
        self._count = 0
        self._hist_t[:] = -math.inf
        self.last_moving_s[:] = math.nan

    def apply(self, t_s: float, xy: np.ndarray, theta: np.ndarray, v: np.ndarray, w: np.ndarray,
              hold: np.ndarray, v_applied: np.ndarray, w_applied: np.ndarray,
              pose_age_s: np.ndarray) -> SafetyResult:
        """Filter this tick's commands and remember them. ``xy`` (n, 2), ``theta`` (n,) the
        latest poses (NaN: never seen), ``v``, ``w`` the law's commands, ``hold`` the vehicles
        the law holds, ``v_applied``/``w_applied`` what each pose says is being applied,
        ``pose_age_s`` each pose's age at ``t_s``."""
        res = self.check(t_s, xy, theta, v, w, hold, v_applied, w_applied, pose_age_s)
        remember(self._hist_t, self._hist_v, self._hist_w, self._count, float(t_s), res.v, res.w,
                 res.status, self.last_moving_s, self.interventions, self.braking_ticks)
        self._count += 1
        self.ticks += 1
        return res

    def check(self, t_s: float, xy: np.ndarray, theta: np.ndarray, v: np.ndarray, w: np.ndarray,
              hold: np.ndarray, v_applied: np.ndarray, w_applied: np.ndarray,
              pose_age_s: np.ndarray) -> SafetyResult:
        """:meth:`apply` without remembering anything (what the layer would do)."""
        n = self.n
        v_out, w_out = np.empty(n), np.empty(n)
        status = np.empty(n, dtype=np.int8)
        exposed = np.empty(n, dtype=np.int64)
        filter_tick(float(t_s), _vec(xy, (n, 2)), _vec(theta, (n,)), _vec(v, (n,)), _vec(w, (n,)),
                    _flags(hold, n), _vec(v_applied, (n,)), _vec(w_applied, (n,)),
                    _vec(pose_age_s, (n,)), self._hist_t, self._hist_v, self._hist_w, self._count,
                    self.last_moving_s, *self._kernel_limits, v_out, w_out, status, exposed)
        return SafetyResult(v_out, w_out, status, exposed)


def _vec(values: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if (type(values) is np.ndarray and values.dtype == np.float64 and values.shape == shape
            and values.flags.c_contiguous):
        return values  # as the kernel takes it (the usual case: no copy, no view)
    return np.ascontiguousarray(values, dtype=np.float64).reshape(shape)


def _flags(values: np.ndarray, n: int) -> np.ndarray:
    if type(values) is np.ndarray and values.dtype == np.bool_ and values.shape == (n,):
        return values if values.flags.c_contiguous else np.ascontiguousarray(values)
    return np.ascontiguousarray(values, dtype=np.bool_).reshape(n)
