"""An autopilot reboot, as the mission sees it in LinkHealth (issue 19).

A rebooted ArduPilot comes back disarmed in its initial mode (MANUAL); the bridge names the
reboot in ``LinkHealth.reboots`` at once. Unless the bridge re-arms such a vehicle (``lbcs
bridge --rearm-after-reboot``, ``LinkHealth.rearm_after_reboot``), the mission cannot go on
and must say so at once, not hold the swarm until its time limit. Pure: no bus, no clock.
"""

from __future__ import annotations

from interfaces.messages import LinkHealth


class RebootWatch:
    """Per vehicle, the reboots count first seen (a mission started after a reboot does not
    end for it) and the reason to end the mission, once one has rebooted for good."""

    def __init__(self) -> None:
        self._seen: dict[str, int] = {}
        self.reason: str | None = None   # set once; the mission ends with it
        self.notes: list[str] = []       # reboots the bridge recovers from (re-arming)

    def update(self, msg: LinkHealth) -> str | None:
        """Take one LinkHealth; returns a new reason to end the mission, or None."""
        before = self._seen.setdefault(msg.vehicle_id, msg.reboots)
        if msg.reboots < before:  # a restarted bridge counts from zero again
            self._seen[msg.vehicle_id] = msg.reboots
        if msg.reboots <= before:
            return None
        self._seen[msg.vehicle_id] = msg.reboots
        state = f"{msg.mode}, {'armed' if msg.armed else 'disarmed'}"
        if msg.rearm_after_reboot:
            self.notes.append(f"{msg.vehicle_id} rebooted (back {state}); the bridge re-arms it")
            return None
        if self.reason is None:
            self.reason = (f"vehicle {msg.vehicle_id} rebooted: its autopilot came back {state} "
                           f"(the bridge re-arms only with --rearm-after-reboot)")
            return self.reason
        return None
