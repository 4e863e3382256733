"""What ``lbcs up`` tells the user while a mission runs: the time left, the impairments and the
run-time parameter changes in force, and the outcome line (also after Ctrl-C). Pure: the
launcher feeds it the messages it follows, with their receipt times.

The time left is estimated from the mission's progress along its path: the centroid's distance
to the active landmark plus the lengths of the legs still ahead (landmark to landmark, then to
the target), divided by the rate at which that remaining path shrank over the last
``window_s`` mission seconds; in wall time it is divided by the speed-up achieved. The line
states that basis (``path 31 m left at 0.82 m/s``); it says nothing until the swarm has been
moving for a while, and it does not count the final settling in the target.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from interfaces.messages import Impairment, MissionStatus, ParamChange


@dataclass(frozen=True)
class Estimate:
    remaining_m: float
    speed_m_s: float   # of the remaining path's decrease, mission time
    mission_s: float   # mission seconds left at that speed

    def text(self, speedup: float | None) -> str:
        wall = f"~{_duration(self.mission_s / speedup)} left" if speedup and speedup > 0 else \
            f"~{_duration(self.mission_s)} of mission time left"
        return f"{wall} (path {self.remaining_m:.0f} m left at {self.speed_m_s:.2f} m/s)"


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 120:
        return f"{seconds / 60:.0f} min"
    return f"{seconds:.0f} s"


class TimeLeft:
    """The time left from the remaining path and its recent rate of decrease (mission time)."""

    def __init__(self, landmarks_xy: Any, target_xy: Any,
                 window_s: float = 20.0, min_span_s: float = 5.0) -> None:
        points = np.asarray([*landmarks_xy, target_xy], dtype=float).reshape(-1, 2)
        self._points = points
        legs = np.linalg.norm(np.diff(points, axis=0), axis=1) if len(points) > 1 else np.zeros(0)
        # ahead[k - 1]: the legs after subsystem k's goal, to the target
        self._ahead = np.concatenate([np.cumsum(legs[::-1])[::-1], [0.0]])
        self._window_s, self._min_span_s = window_s, min_span_s
        self._history: deque[tuple[float, float]] = deque()

    def remaining(self, subsystem: int, centroid_xy: tuple[float, float]) -> float:
        """Path left from the centroid: to subsystem ``subsystem``'s goal (1-based), then on."""
        k = min(max(subsystem, 1), len(self._points)) - 1
        gap = math.hypot(centroid_xy[0] - self._points[k][0], centroid_xy[1] - self._points[k][1])
        return float(gap + self._ahead[k])

    def add(self, mission_s: float, subsystem: int, centroid_xy: tuple[float, float]) -> None:
        if self._history and mission_s <= self._history[-1][0]:
            return
        self._history.append((mission_s, self.remaining(subsystem, centroid_xy)))
        while self._history and self._history[0][0] < mission_s - self._window_s:
            self._history.popleft()

    def estimate(self) -> Estimate | None:
        if len(self._history) < 2:
            return None
        (t0, r0), (t1, r1) = self._history[0], self._history[-1]
        if t1 - t0 < self._min_span_s or r0 - r1 <= 0.0:
            return None  # not moving towards the target (yet): no honest estimate
        speed = (r0 - r1) / (t1 - t0)
        return Estimate(r1, speed, r1 / speed)


def impairment_text(imp: Impairment | None) -> str:
    """The impairments in force, as the options that set them (empty when there are none)."""
    if imp is None:
        return ""
    parts = [(imp.xi, f"xi {imp.xi:g}"), (imp.pos_sigma_m, f"pos-sigma {imp.pos_sigma_m:g} m"),
             (imp.heading_sigma_rad, f"heading-sigma {imp.heading_sigma_rad:g} rad"),
             (imp.delay_ms, f"delay {imp.delay_ms:g} ms"), (imp.jitter_ms, f"jitter {imp.jitter_ms:g} ms"),
             (imp.drop_prob, f"drop {imp.drop_prob:g}")]
    return ", ".join(text for value, text in parts if value > 0.0)


class RunTimeChanges:
    """The impairment levels and parameter changes seen during the run, for the progress line."""

    def __init__(self) -> None:
        self.impairment: Impairment | None = None
        self.params: dict[str, Any] = {}  # name -> value in force, in order of change
        self.param_times: list[tuple[float, str]] = []  # (mission s, "name = value")

    def on_impairment(self, msg: Impairment) -> None:
        self.impairment = msg

    def on_param(self, msg: ParamChange, mission_s: float) -> None:
        """An applied change (``controller/param``); rejections are not in force."""
        if not msg.applied:
            return
        self.params.pop(msg.name, None)
        self.params[msg.name] = msg.value_json
        self.param_times.append((mission_s, f"{msg.name} = {msg.value_json}"))

    def text(self) -> str:
        parts = []
        imp = impairment_text(self.impairment)
        if imp:
            parts.append(f"impaired: {imp}")
        if self.params:
            shown = [f"{k.removeprefix('controller.')}={_short(v)}" for k, v in list(self.params.items())[-3:]]
            more = f" (+{len(self.params) - 3})" if len(self.params) > 3 else ""
            parts.append("params " + ", ".join(shown) + more)
        return "  ".join(parts)


def _short(value: Any) -> str:
    text = value if isinstance(value, str) else repr(value)
    return text if len(text) <= 24 else text[:21] + "..."



def outcome_line(state: str, reason: str, st: MissionStatus | None, *, speed: str = "", restarts: str = "none",
                 interrupted_by: str | None = None) -> str:
    """The line ``lbcs up`` ends with: how the mission ended and the figures seen
    (``interrupted_by``: who stopped it before its end, e.g. "the user (Ctrl-C)")."""
    if st is None:
        figures = "before the mission started"
    else:
        sep = f"{st.min_separation_m:.2f} m" if st.min_separation_m >= 0 else "-"
        figures = (f"t = {st.elapsed_s:.1f} s, landmark {min(st.landmark_index, st.n_landmarks + 1)}/"
                   f"{st.n_landmarks + 1}, distance to target {st.distance_to_target_m:.2f} m, min sep {sep}, "
                   f"collisions {st.collisions}")
    if interrupted_by is not None:
        return f"lbcs up: mission aborted by {interrupted_by} at {figures}{speed}; restarts: {restarts}"
    return f"lbcs up: mission {state}: {reason} ({figures}{speed}; restarts: {restarts})"
