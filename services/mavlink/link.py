"""One MAVLink rover as seen by ``lbcs bridge``: its connection, its threads and its state.

A :class:`VehicleLink` owns one pymavlink connection: a receive thread (heartbeats, telemetry,
STATUSTEXT; the only thread that opens and closes the connection, reconnecting with backoff), a
sender thread that only sends targets, and the LinkHealth it publishes. Its poses and commands
go through the plant port (:class:`services.mavlink.bridge.MavlinkBackend`): the link keeps the latest
position it received and drives at what the port last applied. What it does on the wire is
described in :mod:`services.mavlink.bridge`.
"""

from __future__ import annotations

import logging
import math
import select
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from interfaces.mavlink_time import TimeSync
from interfaces.messages import LinkHealth

from services.mavlink.vehicle_setup import KEEP, VehicleSetup  # noqa: F401 (KEEP re-exported)

from services.core.service import Service

_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
_TYPE_GCS = mavlink.MAV_TYPE_GCS


@dataclass
class VehicleSpec:
    """One rover on the command line: ``ID=URL[@SYSID]`` (and its signing key, if any)."""

    vid: str
    url: str
    sysid: int | None = None
    signing_key: str | None = None


POSITION_BOUND_M = 1e6
RECONNECT_MIN_S = 0.5            # first retry after a failed open / lost TCP link
RECONNECT_MAX_S = 5.0            # backoff doubles up to this, and retries go on forever
TELEMETRY_REREQUEST_S = 5.0      # a relay (MAVProxy) lowers our rates after ~10 s: ask again
STATUSTEXT_BURST = 5             # STATUSTEXT lines logged per vehicle per window...
STATUSTEXT_WINDOW_S = 10.0       # ...the rest are counted and summarised
TIMESYNC_SYNCED_S = 1.0          # TIMESYNC request period once synchronised (MAVROS: 10 Hz max)
TIMESYNC_UNSYNCED_S = 0.2        # ... and while not (at link-up, after a reboot or a jump)
SIM_CLOCK_TOLERANCE_S = 0.025    # --sim-time: the Clock advances in plant steps (10-20 ms)
ATTITUDE_SKEW_MIN_S = 0.5        # a pose combines a position and the ATTITUDE at most this far
# A command counts as fresh only while the plant loop applied it this recently (wall s): the loop
# applies every few ms, and a stalled loop must not keep re-sending a command that went stale.
FRESH_APPLIED_S = 0.05
ATTITUDE_SKEW_PERIODS = 2.0      # ... (or this many telemetry periods) from it in time_boot_ms


def attitude_skew_max_ms(telemetry_hz: float) -> int:
    """How far (ms of the autopilot's clock) the ATTITUDE whose heading and turn rate go into a
    pose may be from the position's time: two telemetry periods, at least 0.5 s (1 s when the
    bridge does not set the rates)."""
    if telemetry_hz <= 0:
        return 1000
    return int(1000 * max(ATTITUDE_SKEW_MIN_S, ATTITUDE_SKEW_PERIODS / telemetry_hz))


@dataclass
class _State:
    """What the bridge knows about one vehicle (guarded by VehicleLink.lock)."""

    sysid: int | None = None
    last_hb: float | None = None       # monotonic time of the last vehicle heartbeat
    mode: int = -1
    armed: bool = False
    connected: bool = False            # heartbeats within --link-timeout on an open connection
    att_yaw: float | None = None       # the latest ATTITUDE: yaw (NED), yawspeed, its time_boot_ms
    att_rate: float = 0.0
    att_boot_ms: int | None = None
    cmd_v: float = 0.0
    cmd_w: float = 0.0
    cmd_applied: float | None = None   # monotonic time the plant loop last applied a command
    cmd_why: str = "no command"        # why the port says not to drive ('' = drive)
    cmd_fresh: bool = False            # the command is within the safety layer's lag of its stamp
    not_resent: int = 0                # sends skipped: a driving command past that (GUID_TIMEOUT runs)
    holding: str = ""                  # why zero targets are sent ("" = the controller's command)
    poses: int = 0
    pose: tuple[int, float, float, float, float, float] | None = None  # stamp_ns, x, y, theta, v, w
    pose_new: bool = False
    rejected_positions: int = 0
    stale_attitude: int = 0            # positions not published: no ATTITUDE near their time
    acks: dict[int, int] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    guid_timeout_ok: bool | None = None   # the value asked for is confirmed (None: not yet asked)
    guid_timeout_s: float = -1.0          # what the vehicle confirmed it has (-1: unknown)
    guid_original_s: float | None = None  # what it had before this bridge changed it
    guid_set_sent: bool = False           # this bridge sent the vehicle a PARAM_SET of it (restore on exit)
    boot_ms: int | None = None            # the latest telemetry time_boot_ms
    reboots: int = 0


class _SendStats:
    """Gaps between consecutive targets sent (the figure that matters for GUID_TIMEOUT)."""

    def __init__(self) -> None:
        self.last: float | None = None
        self.n = 0
        self.max_gap = 0.0
        self.over_100ms = 0
        self.over_250ms = 0

    def sent(self, now: float) -> None:
        if self.last is not None:
            gap = now - self.last
            self.max_gap = max(self.max_gap, gap)
            self.over_100ms += gap > 0.1
            self.over_250ms += gap > 0.25
        self.last = now
        self.n += 1

    def summary(self) -> str:
        return (f"{self.n} targets, max gap {1000 * self.max_gap:.0f} ms, "
                f"{self.over_100ms} gaps > 100 ms, {self.over_250ms} > 250 ms")


def position_ok(x: float, y: float) -> bool:
    """A vehicle position worth publishing: finite and within POSITION_BOUND_M."""
    return math.isfinite(x) and math.isfinite(y) and abs(x) <= POSITION_BOUND_M and abs(y) <= POSITION_BOUND_M


class VehicleLink:
    """One vehicle: its MAVLink connection, a receive thread (which alone opens and closes the
    connection), a sender thread (targets at --rate-hz, nothing else), and the service loop's
    heartbeat / link-health / telemetry duties (:meth:`tick`)."""

    def __init__(self, spec: VehicleSpec, opts: dict[str, Any], svc: Service,
                 on_pose: threading.Event | None = None) -> None:
        """``on_pose`` is set at every new pose (the backend's loop waits on it)."""
        self.spec, self.opts, self.svc = spec, opts, svc
        self.on_pose = on_pose
        self.vid = spec.vid
        self.key = spec.signing_key or opts["signing_key"]
        self.tcp = spec.url.startswith("tcp:")
        self.lock = threading.RLock()      # state
        self.send_lock = threading.Lock()  # the connection's writes (and its close)
        self.st = _State(sysid=spec.sysid)
        self.conn: Any = None
        self.setup_done = False
        self.link_pub = svc.publisher(svc.keys.link(self.vid), LinkHealth)
        self._last_link_pub = 0.0
        self._last_link_state: tuple | None = None
        self._last_gcs_hb = 0.0
        self._last_telemetry_req = 0.0
        self._next_open = 0.0
        self._backoff = RECONNECT_MIN_S
        self._open_failures = 0
        self._reopen = threading.Event()   # set by tick on a TCP link timeout; the rx thread acts
        self._wake = threading.Event()     # set by a new command: the sender sends it at once
        self._last_reject_log = -math.inf
        self._text_window = (-math.inf, 0, 0)  # (window start, logged, suppressed)
        self.send_stats = _SendStats()
        self.now_ns = svc.clock.now_ns     # the system clock poses are stamped in
        # the autopilot's boot clock -> now_ns (guarded by lock); a simulated Clock ticks in steps
        self.timesync = TimeSync(tolerance_s=SIM_CLOCK_TOLERANCE_S if opts.get("sim_time") else 0.002)
        self._last_timesync_req = -math.inf
        self._pose_time = "receipt"
        self._att_skew_max_ms = attitude_skew_max_ms(float(opts["telemetry_hz"]))
        self._last_telemetry_rx = -math.inf   # monotonic receipt of the last telemetry message
        self._reboot_pending: tuple[int, int] | None = None  # (before, after) ms, until a heartbeat
        self.setup = VehicleSetup(self)
        self.thread = threading.Thread(target=self._rx_loop, name=f"bridge-{self.vid}-rx", daemon=True)
        self.sender = threading.Thread(target=self._tx_loop, name=f"bridge-{self.vid}-tx", daemon=True)
        self.setup_thread: threading.Thread | None = None  # the latest link-up's (it waits for answers)

    def start(self) -> None:
        self.thread.start()
        self.sender.start()

    # ---- connection (receive thread only) ----------------------------------------------------
    def _open(self) -> bool:
        try:
            kw: dict[str, Any] = {"retries": 0} if self.tcp else {}
            conn = mv.mavlink_connection(self.spec.url, source_system=self.opts["source_system"],
                                         source_component=self.opts["source_component"],
                                         signing_key=self.key, **kw)
        except (OSError, ValueError) as exc:
            self._open_failures += 1
            # first failure and then every 10th: a vehicle that is not up yet is not an error
            if self._open_failures == 1 or self._open_failures % 10 == 0:
                self.svc.log.warning("%s: cannot open %s (%s); retry %d, every <= %.0f s", self.vid,
                                     self.spec.url, exc, self._open_failures, RECONNECT_MAX_S)
            return False
        with self.lock:
            self.conn = conn
        self.svc.log.info("%s: opened %s", self.vid, self.spec.url)
        self._send_gcs_heartbeat(force=True)
        return True

    def close(self, publish: bool = True) -> None:
        """Close the connection; ``publish=False`` when the bridge goes away (not a link loss)."""
        with self.send_lock:  # never under a write in progress
            with self.lock:
                conn, self.conn = self.conn, None
            if conn is not None:
                try:
                    conn.close()
                except OSError:
                    pass
        if publish:
            self._mark_down("connection closed")

    def _mark_down(self, why: str) -> None:
        with self.lock:
            was = self.st.connected
            self.st.connected = False
        if was:
            self.svc.log.warning("%s: link down (%s)", self.vid, why)
            self.publish_link(force=True)

    def _send(self, fn, *a, **kw) -> bool:
        with self.send_lock:
            conn = self.conn
            if conn is None:
                return False
            try:
                fn(conn, *a, **kw)
                return True
            except (OSError, ValueError) as exc:  # non-blocking sockets: a full buffer drops
                self.svc.log.debug("%s: send failed: %s", self.vid, exc)
                return False

    def _send_gcs_heartbeat(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_gcs_hb >= 1.0:
            self._last_gcs_hb = now
            self._send(mv.send_gcs_heartbeat)

    # ---- receive -----------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        stop = self.svc.stop
        while not stop.is_set():
            if self._reopen.is_set():
                self._reopen.clear()
                if self.conn is not None:
                    self.close()
                    self._schedule_reopen()
            if self.conn is None:
                # the retry time is set only by a failed attempt (an idle loop must not push it on)
                if time.monotonic() < self._next_open:
                    stop.wait(min(0.1, max(self._next_open - time.monotonic(), 0.0)))
                    continue
                if not self._open():
                    self._schedule_reopen()
                    continue
            conn = self.conn
            try:
                ready, _, _ = select.select([conn.fd], [], [], 0.1)
                if not ready:
                    continue
                # TCP: read the socket ourselves, pymavlink would print on EOF and retry
                data = conn.port.recv(65536) if self.tcp else conn.recv()
            except (BlockingIOError, InterruptedError):
                continue
            except (OSError, ValueError) as exc:
                self.svc.log.warning("%s: link error: %s", self.vid, exc)
                self.close()
                self._schedule_reopen()
                continue
            if not data:
                if self.tcp:  # EOF: the vehicle closed the connection
                    self.svc.log.warning("%s: TCP connection closed by the vehicle", self.vid)
                    self.close()
                    self._schedule_reopen()
                continue
            self._parse_and_handle(conn, data, self.now_ns())

    def _parse_and_handle(self, conn: Any, data: bytes, rx_ns: int) -> None:
        try:
            msgs = conn.mav.parse_buffer(data) or []
        except Exception as exc:  # a parser error must not end the receive thread
            self.svc.log.warning("%s: unparsable data: %r", self.vid, exc)
            return
        for msg in msgs:
            try:
                self._handle(msg, rx_ns)
            except Exception:
                self.svc.log.exception("%s: handling %s", self.vid, msg.get_type())

    def _schedule_reopen(self) -> None:
        self._next_open = time.monotonic() + self._backoff
        self._backoff = min(self._backoff * 2.0, RECONNECT_MAX_S)

    def _reject(self, what: str) -> None:
        with self.lock:
            self.st.rejected_positions += 1
            n = self.st.rejected_positions
        now = time.monotonic()
        if now - self._last_reject_log >= 5.0:
            self._last_reject_log = now
            self.svc.log.warning("%s: rejected %s (%d rejected so far; bound |x|,|y| <= %.0e m)",
                                 self.vid, what, n, POSITION_BOUND_M)

    def _handle(self, msg: Any, rx_ns: int | None = None) -> None:
        """One message from the link, received at ``rx_ns`` (system clock; default now)."""
        rx_ns = self.now_ns() if rx_ns is None else rx_ns
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        src = msg.get_srcSystem()
        st = self.st
        if mtype == "HEARTBEAT":
            if msg.autopilot == _AUTOPILOT_INVALID or msg.type == _TYPE_GCS or msg.get_srcComponent() != 1:
                return
            with self.lock:
                if st.sysid is None:
                    st.sysid = src
                    self.svc.log.info("%s: vehicle system id %d (%s)", self.vid, src,
                                      mv.mode_name(msg.custom_mode))
                if src != st.sysid:
                    return
                st.last_hb = time.monotonic()
                old = (st.mode, st.armed)
                st.mode, st.armed = int(msg.custom_mode), mv.is_armed(msg.base_mode)
                up = not st.connected
                reboot, self._reboot_pending = self._reboot_pending, None
            self._backoff = RECONNECT_MIN_S
            self._open_failures = 0
            if reboot is not None:
                self._on_reboot(*reboot)
            if up:
                self._on_link_up()
            elif old != (st.mode, st.armed):
                drivable = st.mode == mv.GUIDED and st.armed
                self.svc.log.log(logging.INFO if drivable else logging.WARNING, "%s: vehicle now %s, %s",
                                 self.vid, mv.mode_name(st.mode), "armed" if st.armed else "disarmed")
                self.publish_link(force=True)
            return
        if st.sysid is None or src != st.sysid:
            return
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None and mtype in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
            self._note_boot_ms(int(boot_ms))
        if mtype == "ATTITUDE":
            if not (math.isfinite(msg.yaw) and math.isfinite(msg.yawspeed)):
                self._reject(f"ATTITUDE yaw {msg.yaw}, yawspeed {msg.yawspeed}")
                return
            with self.lock:
                st.att_yaw, st.att_rate, st.att_boot_ms = msg.yaw, msg.yawspeed, int(msg.time_boot_ms)
        elif mtype == "LOCAL_POSITION_NED" and self.opts["position"] == "local":
            if not position_ok(msg.x, msg.y):
                self._reject(f"LOCAL_POSITION_NED ({msg.x}, {msg.y})")
                return
            self._publish_pose(msg.x, msg.y, msg.vx, msg.vy, msg.time_boot_ms, rx_ns)
        elif mtype == "GLOBAL_POSITION_INT" and self.opts["position"] == "global":
            lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self._reject(f"GLOBAL_POSITION_INT ({lat}, {lon})")
                return
            lat0, lon0 = self.opts["origin"]
            x_n, y_e = mv.latlon_to_ned(lat, lon, lat0, lon0)
            if not position_ok(x_n, y_e):
                self._reject(f"GLOBAL_POSITION_INT {x_n:.0f} m N, {y_e:.0f} m E of the origin")
                return
            self._publish_pose(x_n, y_e, msg.vx * 0.01, msg.vy * 0.01, msg.time_boot_ms, rx_ns)
        elif mtype == "TIMESYNC":
            self._on_timesync(int(msg.tc1), int(msg.ts1), rx_ns)
        elif mtype == "COMMAND_ACK":
            with self.lock:
                st.acks[msg.command] = msg.result
        elif mtype == "PARAM_VALUE":
            with self.lock:
                st.params[str(msg.param_id)] = float(msg.param_value)
        elif mtype == "STATUSTEXT":
            self._log_statustext(msg.severity, msg.text)

    def _log_statustext(self, severity: int, text: str) -> None:
        """At most STATUSTEXT_BURST lines per STATUSTEXT_WINDOW_S; the rest counted."""
        text = "".join(c if c.isprintable() else "?" for c in str(text))[:64]
        now = time.monotonic()
        start, logged, suppressed = self._text_window
        if now - start >= STATUSTEXT_WINDOW_S:
            if suppressed:
                self.svc.log.warning("%s: %d more STATUSTEXT not logged in the last %.0f s", self.vid,
                                     suppressed, STATUSTEXT_WINDOW_S)
            start, logged, suppressed = now, 0, 0
        if logged < STATUSTEXT_BURST:
            level = logging.WARNING if severity <= mavlink.MAV_SEVERITY_WARNING else logging.INFO
            self.svc.log.log(level, "%s: vehicle says: %s", self.vid, text)
            logged += 1
        else:
            suppressed += 1
        self._text_window = (start, logged, suppressed)

    # ---- time: TIMESYNC and time_boot_ms (interfaces.mavlink_time) -------------------------
    def _on_timesync(self, tc1: int, ts1: int, rx_ns: int) -> None:
        if tc1 == 0:  # the autopilot asks (GCS_MAVLINK::send_timesync): answer as MAVROS does
            self._send(lambda c: c.mav.timesync_send(self.now_ns(), ts1))
            return
        with self.lock:
            verdict = self.timesync.on_reply(tc1, ts1, rx_ns)
            rtt = self.timesync.rtt_ns
        if verdict == "synced":
            self.svc.log.info("%s: autopilot clock mapped by TIMESYNC (round trip %.1f ms)", self.vid,
                              (rtt or 0) * 1e-6)
        elif verdict == "resynced":
            self.svc.log.warning("%s: the autopilot's clock jumped: TIMESYNC mapping rebuilt", self.vid)
        if verdict in ("synced", "resynced"):
            self.publish_link(force=True)

    def _request_timesync(self, now: float) -> None:
        with self.lock:
            synced = self.timesync.synced
        period = TIMESYNC_SYNCED_S if synced else TIMESYNC_UNSYNCED_S
        if now - self._last_timesync_req < period:
            return
        self._last_timesync_req = now
        with self.lock:
            ts1 = self.timesync.request(self.now_ns())
        self._send(lambda c: c.mav.timesync_send(0, ts1))

    def _note_boot_ms(self, boot_ms: int) -> None:
        """A reboot shows as time_boot_ms going back. The vehicle is disarmed from then on (zero
        targets at once); it is named with the mode of the first heartbeat after the reboot
        (the one that came before this message if it is newer than the last telemetry)."""
        now = time.monotonic()
        with self.lock:
            rebooted = self.timesync.on_boot_ms(boot_ms)
            before, self.st.boot_ms = self.st.boot_ms, boot_ms
            heard_since = self.st.last_hb is not None and self.st.last_hb > self._last_telemetry_rx
            self._last_telemetry_rx = now
            if not rebooted:
                return
            self.st.armed = False
            if not heard_since:
                self._reboot_pending = (before or 0, boot_ms)
                return
        self._on_reboot(before or 0, boot_ms)

    def _on_reboot(self, before_ms: int, after_ms: int) -> None:
        """The autopilot restarted: it is disarmed, in its initial mode, with default stream
        rates. Name it at once (log, LinkHealth.reboots); set it up again."""
        st = self.st
        with self.lock:
            st.reboots += 1
        rearm = self.opts["rearm_after_reboot"]
        self.svc.log.warning("%s: autopilot REBOOTED (time_boot_ms %.1f s -> %.1f s; reboot %d): back in "
                             "%s, %s; %s", self.vid, before_ms * 1e-3, after_ms * 1e-3, st.reboots,
                             mv.mode_name(st.mode), "armed" if st.armed else "disarmed",
                             "re-entering GUIDED and re-arming (--rearm-after-reboot)" if rearm
                             else "not re-armed (only with --rearm-after-reboot)")
        with self.lock:
            st.guid_timeout_ok = None if self.setup.guid_wanted() is not None else st.guid_timeout_ok
        self._last_timesync_req = -math.inf
        self._request_telemetry()
        self.publish_link(force=True)
        threading.Thread(target=self.setup.run, args=(rearm,), name=f"bridge-{self.vid}-reboot",
                         daemon=True).start()

    def _publish_pose(self, x_n: float, y_e: float, v_n: float, v_e: float, boot_ms: int,
                      rx_ns: int) -> None:
        """Keep the position (ENU) for the next sample, stamped when the autopilot sent it (its
        time_boot_ms mapped by TIMESYNC), or at receipt while the mapping is not there, with
        the heading and the (v, w) the rover measures: the message's ground velocity (NED)
        on the ATTITUDE heading, and ATTITUDE.yawspeed. Without an ATTITUDE within
        :func:`attitude_skew_max_ms` of the position there is no pose (counted): a Pose has
        no 'unknown' speed, and a stale heading or turn rate is not the vehicle's."""
        with self.lock:
            mapped = self.timesync.stamp_ns(boot_ms, rx_ns)
        stamp_ns = rx_ns if mapped is None else mapped
        pose_time = "receipt" if mapped is None else "timesync"
        if pose_time != self._pose_time:
            self._pose_time = pose_time
            if pose_time == "receipt":
                self.svc.log.warning("%s: poses stamped at receipt (no TIMESYNC mapping): their age "
                                     "leaves out the link delay", self.vid)
            self.publish_link(force=True)
        x_e, y_n, _ = mv.ned_to_enu(x_n, y_e, 0.0)
        with self.lock:
            yaw, yawspeed, att_ms = self.st.att_yaw, self.st.att_rate, self.st.att_boot_ms
        if yaw is None or att_ms is None:  # no heading yet
            return
        skew_ms = mv.boot_ms_after(int(boot_ms), att_ms)
        if abs(skew_ms) > self._att_skew_max_ms:
            self._stale_attitude(skew_ms)
            return
        motion = mv.measured_motion(float(v_n), float(v_e), float(yaw), float(yawspeed))
        if motion is None:
            self._reject(f"velocity ({v_n}, {v_e}) m/s N, E")
            return
        with self.lock:
            self.st.poses += 1
            self.st.pose = (stamp_ns, float(x_e), float(y_n), float(mv.yaw_to_theta(yaw))) + motion
            self.st.pose_new = True
        if self.on_pose is not None:
            self.on_pose.set()

    def _stale_attitude(self, skew_ms: int) -> None:
        with self.lock:
            self.st.stale_attitude += 1
        self.svc.rejects.add("MAVLink: position without a fresh ATTITUDE, no pose",
                             f"{self.vid}: the latest ATTITUDE is {abs(skew_ms)} ms "
                             f"{'older' if skew_ms > 0 else 'newer'} than the position "
                             f"(at most {self._att_skew_max_ms} ms)")

    def take_pose(self) -> tuple[int, float, float, float, float, float] | None:
        """The position received since the last call (None if none)."""
        with self.lock:
            if not self.st.pose_new:
                return None
            self.st.pose_new = False
            return self.st.pose

    def _on_link_up(self) -> None:
        st = self.st
        with self.lock:
            was_lost = self.setup_done
            st.connected = True
        if was_lost:
            self.svc.log.warning("%s: link back (mode %s, %s)", self.vid, mv.mode_name(st.mode),
                                 "armed" if st.armed else "disarmed")
        self._request_telemetry()
        self._last_timesync_req = -math.inf
        self.publish_link(force=True)
        first = not self.setup_done
        self.setup_done = True
        # off the receive thread: these wait for answers that this thread delivers
        self.setup_thread = threading.Thread(target=self.setup.run, args=(first,), name=f"bridge-{self.vid}-setup",
                                             daemon=True)
        self.setup_thread.start()

    def _read_once(self, conn: Any, timeout_s: float) -> None:
        """Read and handle what the link has within timeout_s (only with the receive thread stopped)."""
        try:
            ready, _, _ = select.select([conn.fd], [], [], timeout_s)
            if not ready:
                return
            data = conn.port.recv(65536) if self.tcp else conn.recv()
        except (OSError, ValueError, BlockingIOError):
            return
        if data:
            self._parse_and_handle(conn, data, self.now_ns())

    def _request_telemetry(self) -> None:
        self._last_telemetry_req = time.monotonic()
        hz = self.opts["telemetry_hz"]
        if hz <= 0:
            return
        sysid = self.st.sysid
        ids = [mavlink.MAVLINK_MSG_ID_ATTITUDE,
               mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED if self.opts["position"] == "local"
               else mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
        for mid in ids:
            self._send(mv.set_message_interval, sysid, mid, hz)

    # ---- commands ----------------------------------------------------------------------------
    def set_command(self, v_m_s: float, w_rad_s: float, why: str, fresh: bool = True) -> None:
        """What the plant port says this vehicle should drive at now (``why`` non-empty: not at
        all, and why: no command, command timeout, hold); ``fresh``: the command is still within
        the safety layer's lag of its stamp, so it may be sent. A new command is sent at once."""
        st = self.st
        with self.lock:
            new = (v_m_s, w_rad_s, why, fresh) != (st.cmd_v, st.cmd_w, st.cmd_why, st.cmd_fresh)
            st.cmd_v, st.cmd_w, st.cmd_why, st.cmd_fresh = v_m_s, w_rad_s, why, fresh
            st.cmd_applied = time.monotonic()
        if new:
            self._wake.set()

    def target(self, now: float) -> tuple[int | None, float, float]:
        """(sysid, v, w) to send now: the command the port applied, or zero while the port says
        not to drive, while the bridge's loop has stopped applying (a stalled process must not
        leave a rover driving), or while the vehicle is not connected, not in GUIDED, or disarmed."""
        st = self.st
        with self.lock:
            stalled = st.cmd_applied is not None and now - st.cmd_applied > self.opts["command_timeout_s"]
            if not st.connected:
                why = "no link"
            elif st.mode != mv.GUIDED:
                why = f"mode {mv.mode_name(st.mode)}"
            elif not st.armed:
                why = "disarmed"
            elif self.setup.guid_wanted() is not None and not st.guid_timeout_ok:
                why = "GUID_TIMEOUT not confirmed"
            elif stalled:
                why = "bridge loop stalled"
            else:
                why = st.cmd_why
            applied = st.cmd_applied if st.cmd_applied is not None else -math.inf
            if not why and not (st.cmd_fresh and now - applied <= FRESH_APPLIED_S):
                # Re-sent now, the target would keep the rover driving for another GUID_TIMEOUT,
                # past what the safety layer certified: let the rover's own timeout run instead.
                st.not_resent += 1
                return None, 0.0, 0.0
            v, w = (st.cmd_v, st.cmd_w) if not why else (0.0, 0.0)
            quiet = ("no command", "hold", "no link", "GUID_TIMEOUT not confirmed")  # logged elsewhere
            if why != st.holding and why not in quiet:
                if why:
                    self.svc.log.warning("%s: sending zero targets (%s)", self.vid, why)
                elif st.holding:
                    self.svc.log.info("%s: sending the controller's targets again", self.vid)
            st.holding = why
            return st.sysid, v, w

    def _tx_loop(self) -> None:
        """Targets at --rate-hz. Nothing else runs here: no bus I/O, no waiting on acks, and the
        sockets are non-blocking, so a slow consumer or a busy service loop cannot delay it."""
        stop = self.svc.stop
        period = 1.0 / self.opts["rate_hz"]
        next_t = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            sysid, v, w = self.target(now)
            if sysid is not None and self._send(mv.send_velocity_target, sysid, v, 0.0,
                                                float(mv.w_to_yaw_rate(w)),
                                                frame=mavlink.MAV_FRAME_BODY_OFFSET_NED):
                self.send_stats.sent(now)
            next_t += period
            if next_t < now:  # overrun: skip, never burst
                next_t = now + period
            if self._wake.wait(max(next_t - time.monotonic(), 0.0)):  # a new command: send it now
                self._wake.clear()
                next_t = time.monotonic()

    def tick(self, now: float) -> None:
        """Service loop: GCS heartbeat, link timeout, telemetry re-requests, link health."""
        self._send_gcs_heartbeat()
        st = self.st
        with self.lock:
            lost = st.connected and st.last_hb is not None and now - st.last_hb > self.opts["link_timeout_s"]
            age = now - st.last_hb if st.last_hb is not None else -1.0
            connected = st.connected
        if lost:
            self._mark_down(f"no heartbeat for {age:.1f} s")
            if self.tcp:
                self._reopen.set()  # the receive thread closes and reopens: it owns the socket
        elif connected:
            if now - self._last_telemetry_req >= TELEMETRY_REREQUEST_S:
                self._request_telemetry()
            self._request_timesync(now)
        self.publish_link()

    def publish_link(self, force: bool = False) -> None:
        now = time.monotonic()
        st = self.st
        with self.lock:
            age = -1.0 if st.last_hb is None else now - st.last_hb
            rtt = self.timesync.rtt_ns
            state = (st.connected, st.mode, st.armed, st.sysid, st.guid_timeout_s, self._pose_time,
                     st.reboots)
            if not force and state == self._last_link_state and now - self._last_link_pub < 1.0:
                return
            self._last_link_state, self._last_link_pub = state, now
        pub = self.link_pub
        pub.publish(stamp_ns=self.now_ns(), vehicle_id=self.vid,
                    connected=state[0], heartbeat_age_s=float(age),
                    mode=mv.mode_name(state[1]) if state[1] >= 0 else "UNKNOWN",
                    armed=state[2], system_id=int(state[3] or 0), guid_timeout_s=float(state[4]),
                    pose_time=state[5], timesync_rtt_s=-1.0 if rtt is None else rtt * 1e-9,
                    reboots=int(state[6]), rearm_after_reboot=bool(self.opts["rearm_after_reboot"]),
                    instance=self.svc.instance)

    def detail(self) -> str:
        st = self.st
        link = "up" if st.connected else "down"
        extra = f",hold={st.holding.replace(' ', '_')}" if st.holding else ""
        bad = f",rejected={st.rejected_positions}" if st.rejected_positions else ""
        bad += f",stale_attitude={st.stale_attitude}" if st.stale_attitude else ""
        c = self.timesync.counts
        sync = "" if self._pose_time == "timesync" else ",t=receipt"
        sync += f",timesync_rejected={c.rejected()}" if c.rejected() else ""
        sync += f",reboots={st.reboots}" if st.reboots else ""
        return f"{self.vid}:{link}{extra}{bad}{sync}"

    def stop_vehicle(self) -> None:
        """Zero targets (and HOLD / disarm as asked) on the way out."""
        sysid = self.st.sysid
        if sysid is None or self.conn is None:
            return
        for _ in range(3):
            self._send(mv.send_velocity_target, sysid, 0.0, 0.0, 0.0, frame=mavlink.MAV_FRAME_BODY_OFFSET_NED)
        if self.opts["on_exit"] == "hold":
            self._send(mv.set_mode_command, sysid, mv.HOLD)
        elif self.opts["on_exit"] == "disarm":
            self._send(mv.arm_command, sysid, False)
