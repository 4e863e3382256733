"""Link state of MAVLink vehicles as their consumers see it: who is not under our control, and why.

The bridge publishes each vehicle's ``LinkHealth``; the controller and the mission hold the
swarm while a vehicle is not connected, not in GUIDED or disarmed (docs/interfaces.md, *Meaning
checks*). A report that is too old no longer counts.
"""

from __future__ import annotations

import threading

# A LinkHealth older than this (s, service clock) no longer says anything about its vehicle.
LINK_REPORT_MAX_AGE_S = 3.0


def not_controlled_reason(connected: bool, mode: str, armed: bool) -> str:
    """Why a vehicle's autopilot is not taking our commands ('' when it is)."""
    if not connected:
        return "link lost"
    if mode != "GUIDED":
        return f"in {mode}"
    return "" if armed else "disarmed"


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
