"""Which subsystem p is active: the paper's rule (18), an arrival rule, and stall detection.

(18) picks p from d = |x_C - x_C0|, the distance the centroid has moved from where it started.
It is memoryless; the paper's switching sequence is simple (p0 < p1 < ...), so the state
machine here latches p: it never switches back. Two additions (``NOTES.md`` points 2 and 6):

- ``arrival``: switch from p to p + 1 when the centroid enters landmark p's disc;
- ``rest_capture``: with either rule, also switch once the centroid has come to rest within
  ``capture_margin_m`` of landmark p's disc. Each L_p has a stationary point offset from its
  landmark towards the target, so without this the swarm can wait at landmark p for ever.
- ``pass_capture`` (arrival rule): also switch once the centroid, within ``capture_margin_m``
  of landmark p's disc, has passed its closest approach (it moves away again by more than
  ``PASS_HYSTERESIS_M``). Every L_p vanishes at the target, so a swarm can sweep past a
  landmark just outside its disc and head on; without this, p would stay behind.

A centroid at rest elsewhere (not within capture of landmark p, not inside the target disc)
is a stall: reported, never waited on silently. Time is passed in: no clock here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RULES = ("distance", "arrival")
PASS_HYSTERESIS_M = 0.1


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
    _rest_since: float | None = None
    _closest: float = float("inf")  # closest approach to landmark p inside the capture zone

    @property
    def n_subsystems(self) -> int:
        return int(self.waypoints.shape[0])

    @property
    def switch_times(self) -> list[float]:
        return [e.t_s for e in self.events]

    def at_target(self, centroid: np.ndarray) -> bool:
        tx, ty, tr = self.waypoints[-1]
        return bool(np.hypot(centroid[0] - tx, centroid[1] - ty) <= tr)

    def update(self, t_s: float, centroid: np.ndarray, centroid_speed_m_s: float) -> SwitchEvent | None:
        """Advance with the centroid at time t_s; return the switch made, if any."""
        cfg = self.config
        if centroid_speed_m_s < cfg.rest_speed_m_s:
            if self._rest_since is None:
                self._rest_since = t_s
        else:
            self._rest_since = None
        rest_for = 0.0 if self._rest_since is None else t_s - self._rest_since
        event = self._switch(t_s, centroid, rest_for)
        if event is not None:
            self.events.append(event)
            self._rest_since = None
            rest_for = 0.0
        self.stalled = rest_for >= cfg.stall_time_s and not self._resting_where_expected(centroid)
        return event

    def _switch(self, t_s: float, centroid: np.ndarray, rest_for: float) -> SwitchEvent | None:
        m1 = self.n_subsystems
        if self.p >= m1:
            return None
        lx, ly, lr = self.waypoints[self.p - 1]
        gap = float(np.hypot(centroid[0] - lx, centroid[1] - ly))
        cfg = self.config
        if cfg.rule == "distance":
            d = float(np.hypot(centroid[0] - self.c0[0], centroid[1] - self.c0[1]))
            p_new = subsystem_by_distance(d, landmark_distances(self.c0, self.waypoints))
            if p_new > self.p:
                return self._to(t_s, p_new, "distance")
        elif gap <= lr:
            return self._to(t_s, self.p + 1, "arrival")
        elif cfg.pass_capture and gap <= lr + cfg.capture_margin_m:
            if gap > self._closest + PASS_HYSTERESIS_M:
                return self._to(t_s, self.p + 1, "passed")
            self._closest = min(self._closest, gap)
        if cfg.rest_capture and rest_for >= cfg.rest_time_s and gap <= lr + cfg.capture_margin_m:
            return self._to(t_s, self.p + 1, "rest")
        return None

    def _to(self, t_s: float, p_new: int, reason: str) -> SwitchEvent:
        event = SwitchEvent(t_s, self.p, p_new, reason)
        self.p = p_new
        self._closest = float("inf")
        return event

    def _resting_where_expected(self, centroid: np.ndarray) -> bool:
        # Every L_p vanishes at the target: a swarm resting there has arrived, whatever p is.
        if self.p >= self.n_subsystems or self.at_target(centroid):
            return self.at_target(centroid)
        lx, ly, lr = self.waypoints[self.p - 1]
        # Resting within capture of landmark p is not a stall: the rest rule switches on from there.
        margin = self.config.capture_margin_m if self.config.rest_capture else 0.0
        return bool(np.hypot(centroid[0] - lx, centroid[1] - ly) <= lr + margin)
