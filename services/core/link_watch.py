"""Link state of MAVLink vehicles as their consumers see it: who is not under our control, and why.

The bridge publishes each vehicle's ``LinkHealth``; the controller and the mission hold the
swarm while a vehicle is not connected, not in GUIDED or disarmed (docs/interfaces.md, *Meaning
checks*). A report that is too old no longer counts.
"""

from __future__ import annotations

import threading
from typing import Callable

# A LinkHealth older than this (s, service clock) no longer says anything about its vehicle.
LINK_REPORT_MAX_AGE_S = 3.0


def not_controlled_reason(connected: bool, mode: str, armed: bool) -> str:
    """Why a vehicle's autopilot is not taking our commands ('' when it is)."""
    if not connected:
        return "link lost"
    if mode != "GUIDED":
        return f"in {mode}"
    return "" if armed else "disarmed"


LINK_OWNER_SERVICE = "bridge"


class LinkOwners:
    """Whose LinkHealth is believed for each vehicle: the live bridge that serves it.

    ``LinkHealth.instance`` names the bridge (its liveliness token ``alive/bridge/<instance>``).
    The first live bridge that reports a vehicle owns it until its token goes (a restarted
    bridge then takes it over); a report from no live bridge (a replay, a stray tool, a plant of
    simulated vehicles that has no link) or from another bridge is refused with a reason. The
    controller and the mission also refuse it for a vehicle whose poses come in a plant's
    swarm-wide PoseBatch, not on its own key as a bridge publishes them (``LinkHealth: vehicle not
    served by a bridge``); before any pose of the vehicle, a report is ignored uncounted."""

    def __init__(self, live: Callable[[str], bool]) -> None:
        self.live = live
        self._owner: dict[str, str] = {}
        self._lock = threading.Lock()

    def refuse(self, vehicle_id: str, instance: str) -> tuple[str, str] | None:
        """None to believe the report, else (counting key, detail)."""
        if not self.live(instance):
            return ("LinkHealth: not from a live bridge",
                    f"{vehicle_id}: instance {instance!r} has no live token alive/{LINK_OWNER_SERVICE}/<instance>")
        with self._lock:
            owner = self._owner.get(vehicle_id)
            if owner is None or owner == instance or not self.live(owner):
                self._owner[vehicle_id] = instance
                return None
        return ("LinkHealth: not the vehicle's bridge", f"{vehicle_id}: from {instance!r}, served by {owner!r}")


class LinkWatch:
    """Vehicles whose latest LinkHealth says they are not under our control, and why.

    A report older than ``max_age_s`` (service clock) no longer counts: a dead bridge publishes
    nothing, and its vehicles are held by their stale poses instead."""

    def __init__(self, max_age_s: float) -> None:
        self.max_age_ns = round(max_age_s * 1e9)
        self._bad: dict[str, tuple[int, str]] = {}
        self._lock = threading.Lock()

    def update(self, vehicle_id: str, why: str, now_ns: int) -> bool:
        """Record the latest report; True when the vehicle's state (controlled or not) changed."""
        with self._lock:
            was = self._bad.pop(vehicle_id, None)
            if why:
                self._bad[vehicle_id] = (now_ns, why)
        return bool(why) != (was is not None)

    def current(self, now_ns: int) -> list[tuple[str, str]]:
        """(vehicle, why) for every recent report of a vehicle not under control, sorted."""
        with self._lock:
            if not self._bad:
                return []
            return sorted((vid, why) for vid, (t, why) in self._bad.items() if now_ns - t <= self.max_age_ns)


class LinkDelay:
    """How late each rover's poses arrive now: the largest arrival lag (receipt minus stamp, ns)
    of its poses over the last one to two ``window_ns`` (two buckets, so an old spike ages out).

    A bridge stamps a pose with the autopilot's own time (TIMESYNC), so the lag is the rover ->
    bridge delay plus the hop to us: an upper bound on how late the rover gets the targets the
    bridge sends it, if the link is symmetric, as TIMESYNC itself assumes. Unlike the TIMESYNC
    round trip the mapping rests on (the best one seen), it follows a link that slows down."""

    def __init__(self, n: int, window_ns: int = 1_000_000_000) -> None:
        self.window_ns = int(window_ns)
        self._bucket = [-1] * n          # index of each vehicle's current bucket (time // window)
        self._now_max = [0] * n          # the largest lag in it
        self._before_max = [0] * n       # ... and in the bucket before it
        self._lock = threading.Lock()

    def add(self, i: int, lag_ns: int, now_ns: int) -> None:
        b = now_ns // self.window_ns
        with self._lock:
            if b != self._bucket[i]:
                self._before_max[i] = self._now_max[i] if b == self._bucket[i] + 1 else 0
                self._bucket[i], self._now_max[i] = b, 0
            self._now_max[i] = max(self._now_max[i], lag_ns)

    def recent_s(self, i: int, now_ns: int) -> float:
        """The largest lag of vehicle ``i``'s poses in its current and previous window (s; 0: none)."""
        b = now_ns // self.window_ns
        with self._lock:
            if b == self._bucket[i]:
                return max(self._now_max[i], self._before_max[i]) / 1e9
            return self._now_max[i] / 1e9 if b == self._bucket[i] + 1 else 0.0
