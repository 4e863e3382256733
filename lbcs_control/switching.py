"""Which subsystem p is active: the paper's rule (18), an arrival rule, and stall detection.

(18) picks p from d = |x_C - x_C0|, the distance the centroid has moved from where it started.
It is memoryless; the paper's switching sequence is simple (p0 < p1 < ...), so the state
machine here latches p: it never switches back. The rules (``SwitchConfig.rule``):

- ``paper``: (18) as printed, nothing added (``rest_capture`` and ``pass_capture`` do not apply);
- ``distance``: (18), plus rest capture when ``rest_capture`` is on (the default);
- ``arrival``: switch from p to p + 1 when the centroid enters landmark p's disc, plus rest
  capture and pass capture when they are on (both are by default).

The additions (``NOTES.md`` points 2 and 6):

- ``rest_capture``: also switch once the law has kept the centroid at rest (below) within
  ``capture_margin_m`` of landmark p's disc. Each L_p has a stationary point offset from its
  landmark towards the target, so without this the swarm can wait at landmark p for ever.
- ``pass_capture`` (arrival rule): also switch once the centroid, within ``capture_margin_m``
  of landmark p's disc, has passed its closest approach (it moves away again by more than
  ``PASS_HYSTERESIS_M``). Every L_p vanishes at the target, so a swarm can sweep past a
  landmark just outside its disc and head on; without this, p would stay behind.

"At rest" comes from the law, not from observed motion: the caller passes the centroid velocity
the law commands (:func:`commanded_centroid_velocity`), held until the next call, and the swarm
is at rest over a window T when the law's net commanded centroid displacement over the last T
is below ``rest_speed_m_s * T``. A window, not the instantaneous command, because near the rest
point of L_p the law chatters: H is large away from the target, so the normalised field (27)
commands each vehicle back and forth at a good fraction of v_max around a point it never leaves
(seen: 0.5 m/s per vehicle, 0.09 m/s for the centroid, at 20 Hz). T = ``rest_time_s`` for
the rest capture and ``stall_time_s`` for a stall.

A swarm with any vehicle held (stale poses, hold commands, a dead plant) is *held*: its poses
may be stale and held vehicles do not follow the law, so while held nothing switches (no rule
at all), the rest windows restart and nothing is a stall.

A law-commanded rest anywhere no rule will switch from (not within capture of landmark p when
rest capture is on, not inside the target disc) is a stall: reported, never waited on
silently. Time is passed in: no clock here.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

RULES = ("paper", "distance", "arrival")
PASS_HYSTERESIS_M = 0.1


def commanded_centroid_velocity(velocity: np.ndarray) -> np.ndarray:
    """Mean of the commanded centre velocities, (n, 2) -> (2,): the law's velocity of x_C.

    With (24) and the kinematics (3) every centre moves as commanded ((25)), so this is how the
    law moves the centroid, whatever the plant or the poses did.
    """
    return np.asarray(velocity, dtype=np.float64).mean(axis=0)


def subsystem_by_distance(d: float, d_lm: np.ndarray) -> int:
    """(18): p = 1 while d < d_LM1, p = k + 1 while d_LMk <= d < d_LM(k+1); at most m + 1."""
    return 1 + int(np.count_nonzero(np.asarray(d_lm)[:-1] <= d))


def landmark_distances(c0: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    """(10): d_LMp = |x_C0 - x_LMp| for p = 1..m+1."""
    return np.hypot(waypoints[:, 0] - c0[0], waypoints[:, 1] - c0[1])


@dataclass(frozen=True)
class SwitchConfig:
    rule: str = "arrival"
    rest_capture: bool = True
    pass_capture: bool = True
    capture_margin_m: float = 5.0
    rest_speed_m_s: float = 0.01
    rest_time_s: float = 5.0
    stall_time_s: float = 30.0

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"switching rule must be one of {RULES}, got {self.rule!r}")
        # rest_time_s and stall_time_s are windows (0 would call a single slow sample a rest);
        # the others are thresholds where a negative or NaN value has no meaning.
        for name, lo_open in (("capture_margin_m", False), ("rest_speed_m_s", True),
                              ("rest_time_s", True), ("stall_time_s", True)):
            value = getattr(self, name)
            if not (math.isfinite(value) and (value > 0.0 if lo_open else value >= 0.0)):
                raise ValueError(f"{name} must be finite and {'>' if lo_open else '>='} 0, "
                                 f"got {value!r}")

    @property
    def rest_capture_on(self) -> bool:
        return self.rest_capture and self.rule != "paper"

    @property
    def pass_capture_on(self) -> bool:
        return self.pass_capture and self.rule == "arrival"


@dataclass(frozen=True)
class SwitchEvent:
    t_s: float
    p_from: int
    p_to: int
    reason: str  # "distance", "arrival", "passed" or "rest"


@dataclass
class SwitchingState:
    """Latched active subsystem, plus rest and stall tracking. ``waypoints`` is (m + 1, 3)."""

    waypoints: np.ndarray
    c0: np.ndarray
    config: SwitchConfig = field(default_factory=SwitchConfig)
    p: int = 1
    events: list[SwitchEvent] = field(default_factory=list)
    stalled: bool = False
    held: bool = False
    _closest: float = float("inf")  # closest approach to landmark p inside the capture zone
    # Rest windows: the law's commanded centroid velocity, held (t, vx, vy), integrated into
    # the net displacement _disp; each window keeps (t, displacement) samples over its span.
    _last: tuple[float, float, float] | None = None
    _disp: tuple[float, float] = (0.0, 0.0)
    _rest_win: deque[tuple[float, float, float]] = field(default_factory=deque)
    _stall_win: deque[tuple[float, float, float]] = field(default_factory=deque)
    _d_lm: tuple[tuple[float, float], list[float]] | None = None  # (c0 it was computed from, d_LM1..d_LMm)

    @property
    def n_subsystems(self) -> int:
        return int(self.waypoints.shape[0])

    @property
    def switch_times(self) -> list[float]:
        return [e.t_s for e in self.events]

    def at_target(self, centroid: np.ndarray) -> bool:
        tx, ty, tr = self.waypoints[-1]
        return bool(np.hypot(centroid[0] - tx, centroid[1] - ty) <= tr)

    def update(self, t_s: float, centroid: np.ndarray, commanded_velocity: np.ndarray,
               held: bool = False) -> SwitchEvent | None:
        """Advance at time t_s; return the switch made, if any.

        ``commanded_velocity`` (2,) is the centroid velocity the law commands from this state
        under the current p (:func:`commanded_centroid_velocity`), taken to act until the next
        call. ``held`` is True while any vehicle is held. Call before acting on the law, and
        evaluate it again if p changed, so that the new L_p acts from this step on.
        """
        cfg = self.config
        self.held = bool(held)
        if self.held:
            # Held poses may be stale and held vehicles stop because they are told to: neither
            # is the law at rest, and no geometric rule should act on stale positions.
            self._restart_windows()
            self.stalled = False
            return None
        if self._last is not None and t_s > self._last[0]:
            dt = t_s - self._last[0]
            self._disp = (self._disp[0] + self._last[1] * dt, self._disp[1] + self._last[2] * dt)
        self._last = (t_s, float(commanded_velocity[0]), float(commanded_velocity[1]))
        resting = self._at_rest(self._rest_win, t_s, cfg.rest_time_s)
        event = self._switch(t_s, centroid, resting)
        if event is not None:
            self.events.append(event)
            self._restart_windows()  # a new law acts from here: its rest is measured afresh
            self.stalled = False
            return event
        self.stalled = (self._at_rest(self._stall_win, t_s, cfg.stall_time_s)
                        and not self._resting_where_expected(centroid))
        return event

    def _restart_windows(self) -> None:
        self._last = None
        self._disp = (0.0, 0.0)
        self._rest_win.clear()
        self._stall_win.clear()

    def _at_rest(self, win: deque[tuple[float, float, float]], t_s: float, span: float) -> bool:
        """Net commanded displacement over the last ``span`` s below rest_speed * span?

        ``win`` holds (t, integrated displacement) samples; the oldest kept is the latest at or
        before t_s - span, so the window is full once that exists.
        """
        dx, dy = self._disp
        win.append((t_s, dx, dy))
        while len(win) > 1 and win[1][0] <= t_s - span:
            win.popleft()
        t0, x0, y0 = win[0]
        if t0 > t_s - span:
            return False
        return math.hypot(dx - x0, dy - y0) < self.config.rest_speed_m_s * (t_s - t0)

    def _switch(self, t_s: float, centroid: np.ndarray, resting: bool) -> SwitchEvent | None:
        m1 = self.n_subsystems
        if self.p >= m1:
            return None
        # Plain floats: this runs at every step of the offline simulator.
        cx, cy = float(centroid[0]), float(centroid[1])
        lx, ly, lr = self.waypoints[self.p - 1].tolist()
        gap = math.hypot(cx - lx, cy - ly)
        cfg = self.config
        if cfg.rule in ("paper", "distance"):
            c0x, c0y = float(self.c0[0]), float(self.c0[1])
            if self._d_lm is None or self._d_lm[0] != (c0x, c0y):
                self._d_lm = ((c0x, c0y), landmark_distances(self.c0, self.waypoints)[:-1].tolist())
            d = math.hypot(cx - c0x, cy - c0y)
            p_new = 1 + sum(1 for d_lm in self._d_lm[1] if d_lm <= d)  # (18), as subsystem_by_distance
            if p_new > self.p:
                return self._to(t_s, p_new, "distance")
        elif gap <= lr:
            return self._to(t_s, self.p + 1, "arrival")
        elif cfg.pass_capture_on and gap <= lr + cfg.capture_margin_m:
            if gap > self._closest + PASS_HYSTERESIS_M:
                return self._to(t_s, self.p + 1, "passed")
            self._closest = min(self._closest, gap)
        if cfg.rest_capture_on and resting and gap <= lr + cfg.capture_margin_m:
            return self._to(t_s, self.p + 1, "rest")
        return None

    def _to(self, t_s: float, p_new: int, reason: str) -> SwitchEvent:
        event = SwitchEvent(t_s, self.p, p_new, reason)
        self.p = p_new
        self._closest = float("inf")
        return event

    def _resting_where_expected(self, centroid: np.ndarray) -> bool:
        """Is a rest here one some rule will end (so not a stall)?"""
        # Every L_p vanishes at the target: a swarm resting there has arrived, whatever p is.
        if self.at_target(centroid):
            return True
        if self.p >= self.n_subsystems or not self.config.rest_capture_on:
            # Without rest capture nothing ends a rest: (18) needs motion, and the arrival rule
            # would already have switched inside the disc. Resting in the disc under (18) short
            # of d_LMp is a deadlock like any other.
            return False
        lx, ly, lr = self.waypoints[self.p - 1]
        return bool(np.hypot(centroid[0] - lx, centroid[1] - ly) <= lr + self.config.capture_margin_m)
