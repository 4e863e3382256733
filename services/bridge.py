"""``lbcs bridge``: MAVLink rovers (ArduPilot Rover, or ``lbcs mavsim``) behind the plant's
Zenoh interface.

Per vehicle: one MAVLink connection (any pymavlink URL: ``udpout:HOST:PORT`` for a rover or
SITL serving UDP, ``tcp:HOST:PORT``, a serial device...). The bridge

* sends a GCS heartbeat at 1 Hz and waits for the vehicle's heartbeat (autopilot != INVALID,
  type != GCS); the vehicle's system id is learned from it unless pinned (``ID=URL@SYSID``);
* asks for LOCAL_POSITION_NED and ATTITUDE (GLOBAL_POSITION_INT with ``--position global``) at
  ``--telemetry-hz`` with MAV_CMD_SET_MESSAGE_INTERVAL;
* sets GUIDED (``--guided``) and also arms (``--arm``) only when told, once, at the first
  heartbeat; it never re-arms by itself after a link loss;
* subscribes ``Command`` on ``keys.command(id)`` and, at ``--rate-hz``, sends
  SET_POSITION_TARGET_LOCAL_NED, frame BODY_OFFSET_NED, type_mask 0x05E7 (velocity + yaw rate):
  vx = v, vy = 0, yaw_rate = -w. vy stays 0 because ArduPilot Rover adds a lateral velocity to
  the speed magnitude (speed = sign(vx) |(vx, vy)|) instead of turning; the turn is carried by
  the yaw rate alone. No command for ``--command-timeout`` s (or ``hold``) -> zero velocity and
  zero yaw rate are sent instead (the rover stops and stays in GUIDED);
* publishes ``Pose`` on ``keys.plant_pose(id)`` in the ENU world frame at each position message
  (x = east = NED y, y = north = NED x, theta = pi/2 - yaw), stamped with the wall time of
  receipt; v_m_s / w_rad_s are the command being sent. ``--position local`` (default) takes
  LOCAL_POSITION_NED as is: every rover must share one EKF origin (SITL/mavsim do; real rovers
  after SET_GPS_GLOBAL_ORIGIN). ``--position global`` converts GLOBAL_POSITION_INT around
  ``--origin LAT,LON``, which puts rovers with different EKF origins into one frame;
* publishes ``LinkHealth`` on ``keys.link(id)`` at 1 Hz and on every change; a vehicle with no
  heartbeat for ``--link-timeout`` s is reported lost (connected = false); a TCP link is then
  reopened every second until it comes back.

On SIGINT/SIGTERM the bridge sends zero targets to every vehicle (and with ``--on-exit hold``
or ``disarm`` also switches to HOLD or disarms) before it closes.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import select
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from interfaces import mavlink as mv
from interfaces.keys import validate_id
from interfaces.mavlink import mavlink
from interfaces.messages import Command, LinkHealth, Pose

from .runtime import EXIT_FAILED, EXIT_OK, EXIT_USAGE, Service, add_common_args

DEFAULTS: dict[str, Any] = {
    "arm": False, "guided": False, "rate_hz": 20.0, "telemetry_hz": 20.0, "command_timeout_s": 0.5,
    "link_timeout_s": 3.0, "signing_key": None, "source_system": 255, "source_component": 191,
    "position": "local", "origin": None, "on_exit": "stop",
}
_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
_TYPE_GCS = mavlink.MAV_TYPE_GCS


@dataclass
class VehicleSpec:
    vid: str
    url: str
    sysid: int | None = None
    signing_key: str | None = None


def parse_vehicle(text: str) -> VehicleSpec:
    """``ID=URL`` or ``ID=URL@SYSID``."""
    vid, sep, url = text.partition("=")
    if not sep or not url:
        raise ValueError(f"--vehicle {text!r}: expected ID=URL[@SYSID], e.g. ugv0=udpout:127.0.0.1:14550")
    validate_id(vid, "vehicle id")
    sysid = None
    if "@" in url:
        url, _, s = url.rpartition("@")
        sysid = int(s)
        if not 1 <= sysid <= 255:
            raise ValueError(f"--vehicle {text!r}: system id must be 1..255")
    return VehicleSpec(vid, url, sysid)


def load_config(path: str) -> dict[str, Any]:
    """TOML (``.toml``) or JSON config: the option names with '_' (``rate_hz``, ``arm``...) and
    ``[[vehicles]]`` tables with ``id``, ``url`` and optionally ``sysid``, ``signing_key``."""
    text = Path(path).read_text(encoding="utf-8")
    data = tomllib.loads(text) if path.endswith(".toml") else json.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: top level must be a table/object")
    unknown = set(data) - set(DEFAULTS) - {"vehicles"}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}")
    return data


def _vehicle_arg(text: str) -> VehicleSpec:
    try:
        return parse_vehicle(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    g = parser.add_argument_group("MAVLink bridge")
    g.add_argument("--vehicle", action="append", type=_vehicle_arg, default=[], metavar="ID=URL[@SYSID]",
                   help="a vehicle and its MAVLink URL, e.g. ugv0=udpout:127.0.0.1:14550 (repeatable)")
    g.add_argument("--config", metavar="FILE", default=None,
                   help="TOML/JSON file with the options and [[vehicles]] (command line wins)")
    g.add_argument("--arm", action="store_const", const=True, default=None,
                   help="set GUIDED and arm each vehicle at its first heartbeat")
    g.add_argument("--guided", action="store_const", const=True, default=None,
                   help="set GUIDED (without arming) at the first heartbeat")
    g.add_argument("--rate-hz", type=float, default=None, help="target renewal rate (default 20)")
    g.add_argument("--telemetry-hz", type=float, default=None,
                   help="position/attitude rate asked of the vehicle (default 20; 0: do not ask)")
    g.add_argument("--command-timeout", dest="command_timeout_s", type=float, default=None, metavar="S",
                   help="no Command for S seconds -> send zero velocity (default 0.5)")
    g.add_argument("--link-timeout", dest="link_timeout_s", type=float, default=None, metavar="S",
                   help="no heartbeat for S seconds -> link lost (default 3)")
    g.add_argument("--signing-key", default=None, help="MAVLink 2 signing key (64 hex digits)")
    g.add_argument("--source-system", type=int, default=None, help="our MAVLink system id (default 255)")
    g.add_argument("--source-component", type=int, default=None,
                   help="our MAVLink component id (default 191, onboard computer)")
    g.add_argument("--position", choices=("local", "global"), default=None,
                   help="pose from LOCAL_POSITION_NED (default) or GLOBAL_POSITION_INT around --origin")
    g.add_argument("--origin", default=None, metavar="LAT,LON", help="world origin for --position global")
    g.add_argument("--on-exit", choices=("stop", "hold", "disarm"), default=None,
                   help="on exit: zero velocity (default), also HOLD mode, or also disarm")


def resolve(args: argparse.Namespace) -> tuple[dict[str, Any], list[VehicleSpec]]:
    """Options (command line > config file > defaults) and the vehicle list."""
    cfg = load_config(args.config) if args.config else {}
    opts = {k: (getattr(args, k) if getattr(args, k, None) is not None else cfg.get(k, d))
            for k, d in DEFAULTS.items()}
    vehicles: dict[str, VehicleSpec] = {}
    for row in cfg.get("vehicles", []):
        if not isinstance(row, dict) or "id" not in row or "url" not in row:
            raise ValueError(f"{args.config}: each [[vehicles]] needs id and url")
        spec = VehicleSpec(validate_id(str(row["id"]), "vehicle id"), str(row["url"]),
                           int(row["sysid"]) if "sysid" in row else None, row.get("signing_key"))
        vehicles[spec.vid] = spec
    for spec in args.vehicle:
        vehicles[spec.vid] = spec
    if not vehicles:
        raise ValueError("no vehicles: give --vehicle ID=URL or a --config with [[vehicles]]")
    if opts["rate_hz"] <= 0 or opts["command_timeout_s"] <= 0 or opts["link_timeout_s"] <= 0:
        raise ValueError("--rate-hz, --command-timeout and --link-timeout must be > 0")
    if opts["position"] == "global":
        if not opts["origin"]:
            raise ValueError("--position global needs --origin LAT,LON")
        lat, lon = (float(x) for x in str(opts["origin"]).split(",")[:2])
        opts["origin"] = (lat, lon)
    opts["arm"] = bool(opts["arm"])
    opts["guided"] = bool(opts["guided"]) or opts["arm"]
    return opts, list(vehicles.values())


@dataclass
class _State:
    """What the bridge knows about one vehicle (guarded by VehicleLink.lock)."""

    sysid: int | None = None
    last_hb: float | None = None       # monotonic time of the last vehicle heartbeat
    mode: int = -1
    armed: bool = False
    connected: bool = False
    att_yaw: float | None = None
    att_rate: float = 0.0
    cmd_v: float = 0.0
    cmd_w: float = 0.0
    cmd_rx: float | None = None        # monotonic time of the last Command
    cmd_hold: bool = False
    sent_v: float = 0.0
    sent_w: float = 0.0
    poses: int = 0
    acks: dict[int, int] = field(default_factory=dict)


class VehicleLink:
    """One vehicle: its MAVLink connection, a receive thread, and what the tick sends."""

    def __init__(self, spec: VehicleSpec, opts: dict[str, Any], svc: Service) -> None:
        self.spec, self.opts, self.svc = spec, opts, svc
        self.vid = spec.vid
        self.key = spec.signing_key or opts["signing_key"]
        self.tcp = spec.url.startswith("tcp:")
        self.lock = threading.RLock()
        self.st = _State(sysid=spec.sysid)
        self.conn: Any = None
        self.setup_done = False
        self.pose_pub = svc.publisher(svc.keys.plant_pose(self.vid), Pose)
        self.link_pub = svc.publisher(svc.keys.link(self.vid), LinkHealth)
        svc.subscribe(svc.keys.command(self.vid), Command, self._on_command)
        self._last_link_pub = 0.0
        self._last_link_state: tuple | None = None
        self._last_gcs_hb = 0.0
        self._last_reconnect = 0.0
        self.thread = threading.Thread(target=self._rx_loop, name=f"bridge-{self.vid}", daemon=True)

    # ---- connection --------------------------------------------------------------------------
    def _open(self) -> bool:
        try:
            kw = {"retries": 0} if self.tcp else {}
            conn = mv.mavlink_connection(self.spec.url, source_system=self.opts["source_system"],
                                         source_component=self.opts["source_component"],
                                         signing_key=self.key, **kw)
        except OSError as exc:
            self.svc.log.debug("%s: cannot open %s: %s", self.vid, self.spec.url, exc)
            return False
        with self.lock:
            self.conn = conn
        self.svc.log.info("%s: opened %s", self.vid, self.spec.url)
        self._send_gcs_heartbeat(force=True)
        return True

    def _close(self) -> None:
        with self.lock:
            conn, self.conn = self.conn, None
        if conn is not None:
            try:
                conn.close()
            except OSError:
                pass

    def _send(self, fn, *a, **kw) -> None:
        with self.lock:
            if self.conn is None:
                return
            try:
                fn(self.conn, *a, **kw)
            except OSError as exc:
                self.svc.log.debug("%s: send failed: %s", self.vid, exc)

    def _send_gcs_heartbeat(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_gcs_hb >= 1.0:
            self._last_gcs_hb = now
            self._send(mv.send_gcs_heartbeat)

    # ---- receive -----------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        stop = self.svc.stop
        while not stop.is_set():
            if self.conn is None:
                if time.monotonic() - self._last_reconnect < 1.0 or not self._open():
                    self._last_reconnect = time.monotonic()
                    stop.wait(0.2)
                    continue
            conn = self.conn
            try:
                ready, _, _ = select.select([conn.fd], [], [], 0.1)
                if not ready:
                    continue
                # TCP: read the socket ourselves, pymavlink would print on EOF and retry
                data = conn.port.recv(65536) if self.tcp else conn.recv()
            except (OSError, ValueError) as exc:
                self.svc.log.warning("%s: link error: %s", self.vid, exc)
                self._close()
                continue
            if not data:
                if self.tcp:  # EOF: the vehicle closed the connection
                    self.svc.log.warning("%s: TCP connection closed by the vehicle", self.vid)
                    self._close()
                continue
            for msg in conn.mav.parse_buffer(data) or []:
                try:
                    self._handle(msg)
                except Exception:
                    self.svc.log.exception("%s: handling %s", self.vid, msg.get_type())

    def _handle(self, msg: Any) -> None:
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
                first = st.last_hb is None
                st.last_hb = time.monotonic()
                st.mode, st.armed = msg.custom_mode, mv.is_armed(msg.base_mode)
            if first or not st.connected:
                self._on_link_up()
            return
        if st.sysid is None or src != st.sysid:
            return
        if mtype == "ATTITUDE":
            with self.lock:
                st.att_yaw, st.att_rate = msg.yaw, msg.yawspeed
        elif mtype == "LOCAL_POSITION_NED" and self.opts["position"] == "local":
            self._publish_pose(msg.x, msg.y)
        elif mtype == "GLOBAL_POSITION_INT" and self.opts["position"] == "global":
            lat0, lon0 = self.opts["origin"]
            x_n, y_e = mv.latlon_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, lat0, lon0)
            if st.att_yaw is None and msg.hdg != 65535:
                with self.lock:
                    st.att_yaw = mv.wrap_pi(math.radians(msg.hdg * 0.01))
            self._publish_pose(x_n, y_e)
        elif mtype == "COMMAND_ACK":
            with self.lock:
                st.acks[msg.command] = msg.result
        elif mtype == "STATUSTEXT":
            self.svc.log.info("%s: vehicle says: %s", self.vid, msg.text)

    def _publish_pose(self, x_n: float, y_e: float) -> None:
        with self.lock:
            yaw = self.st.att_yaw
            v, w = self.st.sent_v, self.st.sent_w
            if yaw is not None:
                self.st.poses += 1
        if yaw is None:  # no heading yet
            return
        x_e, y_n, _ = mv.ned_to_enu(x_n, y_e, 0.0)
        pub = self.pose_pub
        pub.put(Pose(vehicle_id=self.vid, seq=pub.next_seq(), stamp_ns=time.time_ns(),
                     x_m=float(x_e), y_m=float(y_n), theta_rad=float(mv.yaw_to_theta(yaw)),
                     v_m_s=float(v), w_rad_s=float(w)))

    def _on_link_up(self) -> None:
        st = self.st
        with self.lock:
            was_lost = st.last_hb is not None and self.setup_done
            st.connected = True
        if was_lost:
            self.svc.log.warning("%s: link back (mode %s, %s)", self.vid, mv.mode_name(st.mode),
                                 "armed" if st.armed else "disarmed")
        self._request_telemetry()
        self.publish_link(force=True)
        if not self.setup_done:
            self.setup_done = True
            if self.opts["guided"] or self.opts["arm"]:
                threading.Thread(target=self._guided_and_arm, name=f"bridge-{self.vid}-arm",
                                 daemon=True).start()

    def _request_telemetry(self) -> None:
        hz = self.opts["telemetry_hz"]
        if hz <= 0:
            return
        sysid = self.st.sysid
        ids = [mavlink.MAVLINK_MSG_ID_ATTITUDE,
               mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED if self.opts["position"] == "local"
               else mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
        for mid in ids:
            self._send(mv.set_message_interval, sysid, mid, hz)

    def _command_until(self, command: int, send, done, what: str, tries: int = 5) -> bool:
        """Send a command until it is acked ACCEPTED or ``done()`` holds (seen in a heartbeat);
        a few tries, 1.5 s each."""
        for _ in range(tries):
            if self.svc.stop.is_set():
                return False
            with self.lock:
                self.st.acks.pop(command, None)
            send()
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline and not self.svc.stop.is_set():
                with self.lock:
                    result = self.st.acks.get(command)
                if done() or result == mavlink.MAV_RESULT_ACCEPTED:
                    self.svc.log.info("%s: %s", self.vid, what)
                    return True
                if result not in (None, mavlink.MAV_RESULT_IN_PROGRESS):
                    self.svc.log.error("%s: %s refused (MAV_RESULT %d)", self.vid, what, result)
                    return False
                self.svc.stop.wait(0.02)
        self.svc.log.error("%s: %s: no confirmation", self.vid, what)
        return False

    def _guided_and_arm(self) -> None:
        sysid = self.st.sysid
        ok = self._command_until(mavlink.MAV_CMD_DO_SET_MODE,
                                 lambda: self._send(mv.set_mode_command, sysid, mv.GUIDED),
                                 lambda: self.st.mode == mv.GUIDED, "mode GUIDED")
        if ok and self.opts["arm"]:
            self._command_until(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                lambda: self._send(mv.arm_command, sysid, True),
                                lambda: self.st.armed, "armed")

    # ---- commands ----------------------------------------------------------------------------
    def _on_command(self, cmd: Command, key: str, rx_ns: int) -> None:
        if not (math.isfinite(cmd.v_m_s) and math.isfinite(cmd.w_rad_s)):
            return
        with self.lock:
            self.st.cmd_v, self.st.cmd_w = cmd.v_m_s, cmd.w_rad_s
            self.st.cmd_hold = cmd.hold
            self.st.cmd_rx = time.monotonic()

    def tick(self, now: float) -> None:
        """Renew the target (zero when the controller is silent), heartbeats, link health."""
        self._send_gcs_heartbeat()
        st = self.st
        with self.lock:
            fresh = st.cmd_rx is not None and now - st.cmd_rx <= self.opts["command_timeout_s"]
            v, w = (st.cmd_v, st.cmd_w) if fresh and not st.cmd_hold else (0.0, 0.0)
            if st.cmd_rx is not None and not fresh and (st.sent_v or st.sent_w):
                self.svc.log.warning("%s: no command for %.2f s: stopping", self.vid, now - st.cmd_rx)
            st.sent_v, st.sent_w = v, w
            sysid = st.sysid
            if st.connected and st.last_hb is not None and now - st.last_hb > self.opts["link_timeout_s"]:
                st.connected = False
                self.svc.log.warning("%s: link lost (no heartbeat for %.1f s)", self.vid, now - st.last_hb)
                lost = True
            else:
                lost = False
        if sysid is not None:
            self._send(mv.send_velocity_target, sysid, v, 0.0, float(mv.w_to_yaw_rate(w)),
                       frame=mavlink.MAV_FRAME_BODY_OFFSET_NED)
        if lost and self.tcp:
            self._close()  # reopened by the receive thread
        self.publish_link(force=lost)

    def publish_link(self, force: bool = False) -> None:
        now = time.monotonic()
        st = self.st
        with self.lock:
            age = -1.0 if st.last_hb is None else now - st.last_hb
            state = (st.connected, st.mode, st.armed, st.sysid)
        if not force and state == self._last_link_state and now - self._last_link_pub < 1.0:
            return
        self._last_link_state, self._last_link_pub = state, now
        pub = self.link_pub
        pub.put(LinkHealth(seq=pub.next_seq(), stamp_ns=time.time_ns(), vehicle_id=self.vid,
                           connected=state[0], heartbeat_age_s=float(age),
                           mode=mv.mode_name(st.mode) if st.mode >= 0 else "UNKNOWN",
                           armed=state[2], system_id=int(st.sysid or 0)))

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


def run(args: argparse.Namespace) -> int:
    if getattr(args, "sim_time", False):
        print("error: the bridge runs on wall time (vehicles are real); drop --sim-time")
        return EXIT_USAGE
    try:
        opts, specs = resolve(args)
    except (ValueError, OSError, tomllib.TOMLDecodeError) as exc:
        print(f"error: {exc}")
        return EXIT_USAGE
    # pymavlink logs every badly signed packet at INFO (tens a second with a wrong key).
    logging.getLogger("pymavlink").setLevel(logging.WARNING)
    with Service("bridge", args) as svc:
        links = [VehicleLink(spec, opts, svc) for spec in specs]

        def on_stop() -> None:
            for link in links:
                link.thread.join(timeout=1.0)
            for link in links:
                link.stop_vehicle()
                link._close()

        svc.on_stop(on_stop)
        for link in links:
            link.thread.start()
        svc.running()
        svc.log.info("bridging %d vehicles at %.0f Hz: %s", len(links), opts["rate_hz"],
                     ", ".join(f"{s.vid}={s.url}" for s in specs))
        period = 1.0 / opts["rate_hz"]
        next_t = time.monotonic()
        last_rate = (time.monotonic(), 0)
        while not svc.stop.is_set():
            now = time.monotonic()
            for link in links:
                link.tick(now)
            if now - last_rate[0] >= 1.0:
                poses = sum(link.st.poses for link in links)
                svc.rate_hz = (poses - last_rate[1]) / (now - last_rate[0])
                svc.detail = " ".join(f"{l.vid}:{'up' if l.st.connected else 'down'}" for l in links)[:256]
                last_rate = (now, poses)
            next_t += period
            if next_t < now:  # overrun: skip, never burst
                next_t = now + period
            svc.stop.wait(max(next_t - time.monotonic(), 0.0))
        return EXIT_OK
    return EXIT_FAILED
