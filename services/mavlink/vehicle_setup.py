"""What the bridge sets on one vehicle, and restores: GUID_TIMEOUT, GUIDED and arming.

Run off the link's receive thread (it waits for the answers that thread delivers): at every
link-up and after a reboot (:meth:`VehicleSetup.run`). GUID_TIMEOUT, how long ArduPilot Rover
drives on its last GUIDED target without a new one (``Rover/mode_guided.cpp``), is set by
PARAM_SET to the command timeout unless ``--guid-timeout`` says otherwise, confirmed by the
PARAM_VALUE the vehicle answers with (``GCS_Param.cpp`` ``handle_param_set``); the value found
first (PARAM_REQUEST_READ) is restored on exit. A vehicle that does not confirm it is held by
the link (zero targets). Modes and arming by COMMAND_LONG, confirmed by COMMAND_ACK or the
heartbeat. See docs/mavlink.md, *What the bridge sets on a rover, and restores*.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Protocol

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink



class RoverLink(Protocol):
    """What the setup needs of a rover's link (services.mavlink.link.VehicleLink implements it;
    a protocol, so that this module does not import the link that imports it)."""

    st: Any
    lock: Any
    vid: str
    svc: Any
    opts: dict[str, Any]
    conn: Any

    def _send(self, fn: Any, *a: Any, **kw: Any) -> bool: ...

    def _read_once(self, conn: Any, timeout_s: float) -> None: ...

    def publish_link(self, force: bool = False) -> None: ...

GUID_TIMEOUT = "GUID_TIMEOUT"
KEEP = "keep"                    # --guid-timeout keep: leave the vehicle's value alone
PARAM_TRIES = 5                  # PARAM_SET / PARAM_REQUEST_READ attempts, PARAM_WAIT_S each
PARAM_WAIT_S = 2.0               # a PARAM_VALUE answer within this (a slow link's round trip)


class VehicleSetup:
    """The settings one :class:`~services.mavlink.link.VehicleLink` makes on its vehicle."""

    def __init__(self, link: RoverLink) -> None:
        self.link = link
        self.st, self.lock, self.vid = link.st, link.lock, link.vid
        self.log, self.stop = link.svc.log, link.svc.stop

    def run(self, arm: bool) -> None:
        """GUID_TIMEOUT (every link-up and reboot), then GUIDED and arming when asked."""
        wanted = self.guid_wanted()
        if wanted is None:
            self.read_guid_timeout()
        else:
            self.set_guid_timeout(wanted)
        if arm and (self.link.opts["guided"] or self.link.opts["arm"]):
            self._guided_and_arm()

    def guid_wanted(self) -> float | None:
        """The GUID_TIMEOUT this bridge sets (None: --guid-timeout keep)."""
        value = self.link.opts["guid_timeout_s"]
        return None if value == KEEP or value is None else float(value)

    def _param_exchange(self, send, tries: int = PARAM_TRIES) -> float | None:
        """Send (PARAM_SET or PARAM_REQUEST_READ) until a PARAM_VALUE for GUID_TIMEOUT comes."""
        for _ in range(tries):
            with self.lock:
                self.st.params.pop(GUID_TIMEOUT, None)
            send()
            deadline = time.monotonic() + PARAM_WAIT_S
            while time.monotonic() < deadline and not self.stop.is_set():
                with self.lock:
                    got = self.st.params.get(GUID_TIMEOUT)
                if got is not None:
                    return got
                self.stop.wait(0.02)
            if self.stop.is_set():
                return None
        return None

    def read_guid_timeout(self, tries: int = PARAM_TRIES, report: bool = True) -> float | None:
        """PARAM_REQUEST_READ GUID_TIMEOUT; with ``report`` it is what LinkHealth says (keep)."""
        sysid = self.st.sysid
        got = self._param_exchange(lambda: self.link._send(mv.param_request_read, sysid, GUID_TIMEOUT), tries)
        if not report:
            return got
        with self.lock:
            self.st.guid_timeout_s = -1.0 if got is None else got
        if got is None:
            self.log.warning("%s: GUID_TIMEOUT unknown (no PARAM_VALUE; firmware without the "
                             "parameter stops after a fixed 3 s)", self.vid)
        else:
            self.log.info("%s: GUID_TIMEOUT = %g s (the vehicle's own, --guid-timeout keep)", self.vid, got)
        self.link.publish_link(force=True)
        return got

    def set_guid_timeout(self, value: float) -> bool:
        """PARAM_SET GUID_TIMEOUT, confirmed by the PARAM_VALUE the vehicle answers with; the value
        it had first is kept to restore on exit. Unconfirmed, the vehicle is held (zero targets)."""
        if self.st.guid_original_s is None:
            original = self.read_guid_timeout(tries=2, report=False)
            with self.lock:
                self.st.guid_original_s = original
        sysid = self.st.sysid
        with self.lock:
            self.st.guid_set_sent = True  # from now on the vehicle may hold our value: restore it
        got = self._param_exchange(lambda: self.link._send(mv.param_set, sysid, GUID_TIMEOUT, value))
        if self.stop.is_set() and got is None:
            return False  # stopping: no answer is no news (the restore asks again)
        ok = got is not None and abs(got - value) < 1e-3
        with self.lock:
            self.st.guid_timeout_ok = ok
            self.st.guid_timeout_s = -1.0 if got is None else got
        if self.stop.is_set():
            return False
        if ok:
            self.log.info("%s: GUID_TIMEOUT = %g s (confirmed by PARAM_VALUE): the vehicle stops "
                          "within %g s of its last target", self.vid, got, got)
        elif got is not None:
            self.log.error("%s: GUID_TIMEOUT is %g s, not the %g s asked: HOLDING this vehicle "
                           "(zero targets)", self.vid, got, value)
        else:
            self.log.error("%s: GUID_TIMEOUT not confirmed (no PARAM_VALUE; firmware without the "
                           "parameter stops after a fixed 3 s): HOLDING this vehicle (zero targets); "
                           "--guid-timeout keep drives it on its own timeout", self.vid)
        self.link.publish_link(force=True)
        return ok

    def begin_restore(self) -> bool:
        """On exit: ask to put back the GUID_TIMEOUT the vehicle had, where this bridge changed
        it; True when an answer is awaited (:meth:`finish_restore`)."""
        st = self.st
        original, wanted = st.guid_original_s, self.guid_wanted()
        # Whether it was confirmed last does not matter: a bridge stopped while it re-sets the
        # value at a link-up has still changed it (CI once saw it skip the restore, silently).
        if original is None or wanted is None or not st.guid_set_sent or abs(original - wanted) < 1e-6:
            return False
        if self.link.conn is None or st.sysid is None:
            self.log.warning("%s: GUID_TIMEOUT left at %g s (was %g s): no link to restore it",
                                 self.vid, wanted, original)
            return False
        with self.lock:
            st.params.pop(GUID_TIMEOUT, None)
        self.link._send(mv.param_set, st.sysid, GUID_TIMEOUT, original)
        return True

    def finish_restore(self, timeout_s: float) -> bool | None:
        """Read answers for up to timeout_s (the receive thread has stopped: they are read
        here); True restored, False the vehicle has another value, None no answer yet."""
        conn, st = self.link.conn, self.st
        deadline = time.monotonic() + timeout_s
        while conn is not None and st.params.get(GUID_TIMEOUT) is None and time.monotonic() < deadline:
            self.link._read_once(conn, 0.05)
        got, original = st.params.get(GUID_TIMEOUT), st.guid_original_s
        if got is None or original is None:
            return None
        ok = abs(got - original) < 1e-3
        self.log.log(logging.INFO if ok else logging.ERROR, "%s: GUID_TIMEOUT restored to %g s "
                     "(confirmed %g s)", self.vid, original, got)
        return ok

    def _command_until(self, command: int, send, done, what: str, tries: int = 5) -> bool:
        """Send a command until it is acked ACCEPTED or ``done()`` holds (seen in a heartbeat);
        a few tries, 1.5 s each."""
        for _ in range(tries):
            if self.stop.is_set():
                return False
            with self.lock:
                self.st.acks.pop(command, None)
            send()
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline and not self.stop.is_set():
                with self.lock:
                    result = self.st.acks.get(command)
                if done() or result == mavlink.MAV_RESULT_ACCEPTED:
                    self.log.info("%s: %s", self.vid, what)
                    return True
                if result not in (None, mavlink.MAV_RESULT_IN_PROGRESS):
                    self.log.error("%s: %s refused (MAV_RESULT %d)", self.vid, what, result)
                    return False
                self.stop.wait(0.02)
        self.log.error("%s: %s: no confirmation", self.vid, what)
        return False

    def _guided_and_arm(self) -> None:
        sysid = self.st.sysid
        ok = self._command_until(mavlink.MAV_CMD_DO_SET_MODE,
                                 lambda: self.link._send(mv.set_mode_command, sysid, mv.GUIDED),
                                 lambda: self.st.mode == mv.GUIDED, "mode GUIDED")
        if ok and self.link.opts["arm"]:
            self._command_until(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                lambda: self.link._send(mv.arm_command, sysid, True),
                                lambda: self.st.armed, "armed")
