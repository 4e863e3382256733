"""``lbcs bridge``: MAVLink rovers (ArduPilot Rover, or ``lbcs mavsim``) as a plant backend.

``lbcs bridge`` is ``lbcs plant --backend mavlink`` (:mod:`services.plant.cli`): one plant verb,
one driver, one port; this module is the backend (``make_backend``) and its options
(``add_options``, ``check_options``). The vehicles are the mission's (``--scenario FILE``, or
asked of the mission service): each
``--vehicle ID=URL`` (or ``[[vehicles]]`` of ``--config``) says where one of them is reached; a
mission vehicle without a URL is left to another plant (a mixed swarm), a URL for a vehicle
the mission does not have is an error. Poses and commands go through the same
:class:`services.plant.port.PlantPort` as the simulated plant's: per-vehicle ``Pose`` by default
(``--pose-form``), commands in either form, the clamp to the mission's limits, and the command
timeout counted from receipt on the wall clock (``--command-timeout``, default the mission's
``live.command_timeout_s``).

Per vehicle: one MAVLink connection (any pymavlink URL: ``udpout:HOST:PORT`` for a rover or
SITL serving UDP, ``tcp:HOST:PORT``, a serial device...). The bridge

* sends a GCS heartbeat at 1 Hz and waits for the vehicle's heartbeat (autopilot != INVALID,
  type != GCS); the vehicle's system id is learned from it unless pinned (``ID=URL@SYSID``);
* asks for LOCAL_POSITION_NED and ATTITUDE (GLOBAL_POSITION_INT with ``--position global``) at
  ``--telemetry-hz`` with MAV_CMD_SET_MESSAGE_INTERVAL;
* sets GUIDED (``--guided``) and also arms (``--arm``) only when told, once, at the first
  heartbeat; it never re-arms by itself after a link loss;
* at ``--rate-hz`` (and a new command at once), sends
  SET_POSITION_TARGET_LOCAL_NED, frame BODY_OFFSET_NED, type_mask 0x05E7 (velocity + yaw rate):
  vx = v, vy = 0, yaw_rate = -w. vy stays 0 because ArduPilot Rover adds a lateral velocity to
  the speed magnitude (speed = sign(vx) |(vx, vy)|) instead of turning; the turn is carried by
  the yaw rate alone. No command for ``--command-timeout`` s (or ``hold``) -> zero velocity and
  zero yaw rate are sent instead (the rover stops and stays in GUIDED); so they are if the
  bridge's own loop stops applying commands for that long. A driving command is sent only while
  it is within the mission's ``safety.lag_s`` of its stamp (the port's ``fresh``): every target
  restarts the rover's GUID_TIMEOUT, so re-sent later it would keep the rover driving past what
  the safety layer certified; the rover's own timeout runs instead (docs/mavlink.md);
* publishes each position message as a pose in the ENU world frame (x = east = NED y,
  y = north = NED x, theta = pi/2 - yaw), stamped when the autopilot sent it: its
  ``time_boot_ms`` mapped to the system clock by TIMESYNC (:mod:`interfaces.mavlink_time`;
  requests every 0.2 s until synchronised, then every 1 s), so a pose's age includes the link's
  delay; at receipt while there is no mapping (``LinkHealth.pose_time`` says which);
  v_m_s / w_rad_s are what the rover measures, not what it is told: the message's ground
  velocity (vx, vy, NED) projected on the ATTITUDE heading (Rover's own forward speed,
  negative in reverse) and -ATTITUDE.yawspeed. A position without an ATTITUDE within 2
  telemetry periods (>= 0.5 s) of it in ``time_boot_ms`` is not published (counted: a Pose has
  no 'unknown' speed; the controller then sees the pose age grow). ``--position local`` (default) takes
  LOCAL_POSITION_NED as is: every rover must share one EKF origin (SITL/mavsim do; real rovers
  after SET_GPS_GLOBAL_ORIGIN). ``--position global`` converts GLOBAL_POSITION_INT around
  ``--origin LAT,LON``, which puts rovers with different EKF origins into one frame;
* publishes ``LinkHealth`` on ``keys.link(id)`` at 1 Hz and on every change of connected / mode /
  armed / system id: connected = heartbeats within ``--link-timeout`` on an open connection;
  mode and armed as the last heartbeat says. A TCP link that is lost (or not listening yet) is
  retried forever with backoff (0.5 s doubling to 5 s); only the receive thread opens and
  closes a connection, so nothing closes a socket under a reader;
* sends zero targets while the vehicle is not connected, not in GUIDED (a pilot chose MANUAL or
  HOLD) or disarmed, whatever the controller says; targets go out from one sender thread per
  vehicle that does nothing else (non-blocking sockets, no bus I/O), so nothing delays them;
* rejects and counts NaN/inf positions and positions beyond ``POSITION_BOUND_M`` (1e6 m) in x or
  y, never publishing them; logs STATUSTEXT at most 5 lines per vehicle per 10 s;
* re-sends its SET_MESSAGE_INTERVAL requests every 5 s (a relay such as MAVProxy lowers the
  rates about 10 s after it starts, unless run with ``--streamrate -1``);
* stamps in the service clock: wall time, or with ``--sim-time`` the simulated ``Clock`` (the
  TIMESYNC mapping is then to simulated time; the vehicles' clocks must run at its rate, as
  ``lbcs mavsim --speedup K`` does beside a Clock at speedup K: otherwise the samples disagree
  and poses are stamped at receipt, in the simulated clock, with a warning). Link, command and
  heartbeat timeouts stay on the monotonic wall clock (the radio is real time);
* bounds the blind time: at each link-up (and after a reboot) sets the vehicle's GUID_TIMEOUT
  (how long Rover drives on its last target without a new one) by PARAM_SET to the command
  timeout (default the mission's ``live.command_timeout_s``; ``--guid-timeout S`` another value)
  and checks the PARAM_VALUE answer; a vehicle that does not confirm it is held (zero targets)
  and the error says so. ``--guid-timeout keep`` leaves the vehicle's value (read and reported).
  The confirmed value is ``LinkHealth.guid_timeout_s``; the value found first is restored on exit;
* names a reboot at once: ``time_boot_ms`` going back means the autopilot restarted (disarmed,
  in its initial mode): a warning, ``LinkHealth.reboots`` + 1; it is re-entered in GUIDED and
  re-armed only with ``--rearm-after-reboot``.

On SIGINT/SIGTERM the bridge sends zero targets to every vehicle (and with ``--on-exit hold``
or ``disarm`` also switches to HOLD or disarms), restores GUID_TIMEOUT where it changed it, and
closes.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
import tomllib
from pathlib import Path
from typing import Any

import threading

import numpy as np

from interfaces.keys import validate_id
from interfaces.scenario import Scenario

from services.core.args import non_negative, positive_duration_s, rate_hz, system_id
from services.mavlink.link import KEEP, VehicleLink, VehicleSpec
from services.plant.api import POSE_FORMS, BackendOptions, CommandSet, PoseSample
from services.core.service import Service
from services.core.timing import RateMeter

DEFAULTS: dict[str, Any] = {
    "arm": False, "guided": False, "rate_hz": 20.0, "telemetry_hz": 20.0, "command_timeout_s": None,
    "link_timeout_s": 3.0, "signing_key": None, "source_system": 255, "source_component": 191,
    "position": "local", "origin": None, "on_exit": "stop", "guid_timeout_s": None, "pose_form": "vehicle",
    "rearm_after_reboot": False,
}


def guid_timeout_arg(text: str) -> float | str:
    """``--guid-timeout``: seconds within 0.1..60, or ``keep``."""
    if str(text).strip().lower() == KEEP:
        return KEEP
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0.1 <= value <= 60.0):
        raise ValueError(f"--guid-timeout {text!r}: seconds within 0.1..60, or 'keep'")
    return value


def _guid_timeout_type(text: str) -> float | str:
    try:
        return guid_timeout_arg(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None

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


def add_options(parser: argparse.ArgumentParser) -> None:
    """The options of the MAVLink backend (``lbcs bridge``, ``lbcs plant --backend mavlink``)."""
    g = parser.add_argument_group("MAVLink backend (--backend mavlink; lbcs bridge)")
    g.add_argument("--vehicle", action="append", type=_vehicle_arg, default=[], metavar="ID=URL[@SYSID]",
                   help="a vehicle and its MAVLink URL, e.g. ugv0=udpout:127.0.0.1:14550 (repeatable)")
    g.add_argument("--config", metavar="FILE", default=None,
                   help="TOML/JSON file with the options and [[vehicles]] (command line wins)")
    g.add_argument("--arm", action="store_const", const=True, default=None,
                   help="set GUIDED and arm each vehicle at its first heartbeat")
    g.add_argument("--guided", action="store_const", const=True, default=None,
                   help="set GUIDED (without arming) at the first heartbeat")
    g.add_argument("--rate-hz", type=rate_hz, default=None, help="target renewal rate (default 20)")
    g.add_argument("--telemetry-hz", type=non_negative, default=None,
                   help="position/attitude rate asked of the vehicle (default 20; 0: do not ask)")
    g.add_argument("--link-timeout", dest="link_timeout_s", type=positive_duration_s, default=None, metavar="S",
                   help="no heartbeat for S seconds -> link lost (default 3)")
    g.add_argument("--signing-key", default=None, help="MAVLink 2 signing key (64 hex digits)")
    g.add_argument("--source-system", type=system_id, default=None, help="our MAVLink system id (default 255)")
    g.add_argument("--source-component", type=system_id, default=None,
                   help="our MAVLink component id (default 191, onboard computer)")
    g.add_argument("--position", choices=("local", "global"), default=None,
                   help="pose from LOCAL_POSITION_NED (default) or GLOBAL_POSITION_INT around --origin")
    g.add_argument("--origin", default=None, metavar="LAT,LON", help="world origin for --position global")
    g.add_argument("--on-exit", choices=("stop", "hold", "disarm"), default=None,
                   help="on exit: zero velocity (default), also HOLD mode, or also disarm")
    g.add_argument("--guid-timeout", dest="guid_timeout_s", type=_guid_timeout_type, default=None,
                   metavar="S|keep",
                   help="GUID_TIMEOUT set on every vehicle (PARAM_SET, confirmed by PARAM_VALUE, at "
                        "every link-up; restored on exit): how long a rover drives blind on its last "
                        "target (default: the command timeout, i.e. the mission's "
                        "live.command_timeout_s); keep: leave the vehicle's own value")
    g.add_argument("--rearm-after-reboot", action="store_const", const=True, default=None,
                   help="after an autopilot reboot (it comes back disarmed in its initial mode), "
                        "re-enter GUIDED and re-arm it (needs --arm); default: hold it and say so")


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
    if not all(opts[k] is None or math.isfinite(opts[k]) and opts[k] > 0
               for k in ("rate_hz", "command_timeout_s", "link_timeout_s")):
        raise ValueError("--rate-hz, --command-timeout and --link-timeout must be > 0")
    if opts["guid_timeout_s"] is not None:
        opts["guid_timeout_s"] = guid_timeout_arg(opts["guid_timeout_s"])
    if opts["position"] == "global":
        if not opts["origin"]:
            raise ValueError("--position global needs --origin LAT,LON")
        lat, lon = (float(x) for x in str(opts["origin"]).split(",")[:2])
        opts["origin"] = (lat, lon)
    if opts["pose_form"] not in POSE_FORMS:
        raise ValueError(f"pose_form = {opts['pose_form']!r}: one of {', '.join(POSE_FORMS)}")
    opts["arm"] = bool(opts["arm"])
    opts["guided"] = bool(opts["guided"]) or opts["arm"]
    opts["rearm_after_reboot"] = bool(opts["rearm_after_reboot"])
    if opts["rearm_after_reboot"] and not opts["arm"]:
        raise ValueError("--rearm-after-reboot re-arms a rebooted vehicle: it needs --arm")
    return opts, list(vehicles.values())


class MavlinkBackend:
    """MAVLink rovers as a plant backend: one :class:`VehicleLink` each; ``sample`` takes the
    positions received since the last call (and does the links' housekeeping every 0.1 s),
    ``apply`` hands each link what to drive at (its sender thread sends it at ``--rate-hz``)."""

    HOUSEKEEPING_S = 0.1  # heartbeats, link health, telemetry re-requests
    pose_form = "vehicle"  # the plant port's defaults for it (the --config file may say otherwise)
    command_timeout_s: float | None = None

    def __init__(self, specs: list[VehicleSpec], opts: dict[str, Any], svc: Service) -> None:
        self.svc = svc
        self._new = threading.Event()
        self.links = [VehicleLink(spec, opts, svc, on_pose=self._new) for spec in specs]
        self.ids = tuple(spec.vid for spec in specs)
        self._next_housekeeping = time.monotonic()
        self._poses_rate = RateMeter()

    def start(self) -> None:
        for link in self.links:
            link.start()

    def apply(self, commands: CommandSet) -> None:
        for i, link in enumerate(self.links):
            link.set_command(float(commands.v_m_s[i]), float(commands.w_rad_s[i]), commands.reason(i),
                             commands.is_fresh(i))

    def sample(self, timeout_s: float) -> PoseSample | None:
        self._housekeeping()
        if self._new.wait(timeout_s):
            self._new.clear()
        got = [(i, p) for i, link in enumerate(self.links) if (p := link.take_pose()) is not None]
        if not got:
            return None
        index = np.array([i for i, _ in got], dtype=np.int64)
        rows = np.array([p[1:] for _, p in got], dtype=np.float64)
        stamps = np.array([p[0] for _, p in got], dtype=np.int64)
        return PoseSample(index, stamps, rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4])

    def _housekeeping(self) -> None:
        now = time.monotonic()
        if now < self._next_housekeeping:
            return
        self._next_housekeeping = max(self._next_housekeeping + self.HOUSEKEEPING_S, now)
        for link in self.links:
            try:
                link.tick(now)
            except Exception:  # never let one vehicle's bookkeeping stop the others
                self.svc.log.exception("%s: tick", link.vid)
        rate = self._poses_rate.update(sum(link.st.poses for link in self.links))
        if rate is not None:
            self.svc.rate_hz = rate
            self.svc.detail = " ".join(link.detail() for link in self.links)[:256]

    def close(self) -> None:
        """Zero targets (and HOLD / disarm as asked) to every vehicle, then close the links."""
        for link in self.links:
            link.thread.join(timeout=1.0)
            link.sender.join(timeout=1.0)
            if link.setup_thread is not None:  # a link-up's PARAM_SET must not cross the restore's
                link.setup_thread.join(timeout=1.0)
        for link in self.links:
            link.stop_vehicle()
        self._restore_guid_timeouts()
        for link in self.links:
            link.close(publish=False)  # the bridge going away is not a vehicle's link loss
            c = link.timesync.counts
            self.svc.log.info("%s: %s, %d not re-sent (the command past safety.lag_s); %d positions rejected, "
                              "%d without a fresh ATTITUDE; TIMESYNC %d samples taken, %d rejected "
                              "(%d outliers, %d not ours, %d bad round trips), %d clock jumps, %d reboots",
                              link.vid, link.send_stats.summary(), link.st.not_resent, link.st.rejected_positions,
                              link.st.stale_attitude, c.accepted,
                              c.rejected(), c.outliers, c.not_ours, c.bad_rtt, c.resyncs, link.st.reboots)


    RESTORE_TRIES = 3
    RESTORE_WAIT_S = 2.0  # per try: a slow link's round trip

    def _restore_guid_timeouts(self) -> None:
        """GUID_TIMEOUT back to what each vehicle had, all vehicles at once (a few tries)."""
        waiting = [link for link in self.links if link.setup.begin_restore()]
        for attempt in range(self.RESTORE_TRIES):
            left = []
            for link in waiting:
                if link.setup.finish_restore(self.RESTORE_WAIT_S / max(len(waiting), 1)) is None:
                    left.append(link)
            waiting = left
            if not waiting or attempt == self.RESTORE_TRIES - 1:
                break
            waiting = [link for link in waiting if link.setup.begin_restore()]
        for link in waiting:
            self.svc.log.error("%s: GUID_TIMEOUT not restored to %g s (no PARAM_VALUE); it stays %g s",
                               link.vid, link.st.guid_original_s, link.setup.guid_wanted())


def check_options(args: argparse.Namespace) -> None:
    """The MAVLink options (command line > ``--config`` file > defaults) usable: ValueError or
    OSError says why not, before anything connects."""
    resolve(args)


def make_backend(scenario: Scenario, ids: tuple[str, ...], options: BackendOptions) -> MavlinkBackend:
    """The rovers of ``--vehicle ID=URL`` (or the ``--config`` file), their links started; each
    must be one of ``ids`` (the mission's vehicles, or ``--vehicles``). With ``--sim-time`` the
    bridge follows the plant's simulated clock (TIMESYNC maps each autopilot's clock to it)."""
    opts, specs = resolve(options.args)
    opts["sim_time"] = bool(getattr(options.args, "sim_time", False))
    if opts["command_timeout_s"] is None:
        opts["command_timeout_s"] = scenario.live.command_timeout_s
    if opts["guid_timeout_s"] is None:
        # the blind time bounded by default: the autopilot stops as soon as the bridge would
        opts["guid_timeout_s"] = max(float(opts["command_timeout_s"]), 0.1)
    outside = [spec.vid for spec in specs if spec.vid not in ids]
    if outside:
        raise ValueError(f"--vehicle {', '.join(outside)}: not among the mission's vehicles "
                         f"served here ({', '.join(ids)})")
    # pymavlink logs every badly signed packet at INFO (tens a second with a wrong key).
    logging.getLogger("pymavlink").setLevel(logging.WARNING)
    backend = MavlinkBackend(specs, opts, options.service)
    backend.pose_form, backend.command_timeout_s = opts["pose_form"], opts["command_timeout_s"]
    backend.start()
    gt = opts["guid_timeout_s"]
    options.log.info("bridging %d vehicles at %.0f Hz: %s; GUID_TIMEOUT %s", len(specs), opts["rate_hz"],
                     ", ".join(f"{s.vid}={s.url}" for s in specs),
                     "left as each vehicle has it" if gt == KEEP else f"set to {gt:g} s")
    return backend
