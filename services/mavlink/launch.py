"""``lbcs up SCENARIO --plant mavlink``: the same mission through MAVLink.

Instead of the simulated plant, the launcher starts ``lbcs mavsim`` (one simulated ArduPilot
Rover per scenario vehicle, at the scenario's initial poses, MAVLink 2 on loopback ports the OS
picks) and ``lbcs bridge`` (one ``--vehicle ID=URL@SYSID`` per vehicle, ``--arm``) between the
rovers and the bus. Start order: recorder, mission, mavsim, bridge (then every vehicle must
report GUIDED and armed on its LinkHealth), controller. Stop order (``STOP_ORDER`` of
:mod:`services.launch.supervisor`): controller (hold commands), bridge (zero targets), mavsim, mission,
recorder.

Time: everything runs on wall time. The bridge stamps poses with the wall time of receipt and
the controller, mission and bridge time out on wall time; a MAVLink vehicle, real or simulated,
runs at 1x. ``mavsim --speedup K`` would run the vehicles K times faster than the controller's
wall-time tick (a K-fold loop gain and a K-fold command delay in vehicle time), which is not
the system under test, so ``--speedup`` other than 1 is refused here, as is ``--lockstep``
(which needs the simulated plant's clock).

Extra options of the MAVLink plant (declared here by :func:`add_mavlink_arguments`, which
``lbcs up`` adds to its own): ``--steering-limit`` (front-steered limits in the
simulator: no turning in place), ``--transport udp|tcp``, ``--signing-key``,
``--sim-param NAME=VALUE`` (a ``mavsim --param``), ``--link-timeout S``, ``--guid-timeout S|keep``
and ``--rearm-after-reboot`` (bridge), and ``--vehicle ID=URL[@SYSID]`` once per scenario
vehicle: vehicles already running elsewhere (SITL or real rovers), driven through the bridge
without starting ``lbcs mavsim``. The bridge sets every rover's GUID_TIMEOUT to the mission's
``live.command_timeout_s`` unless told otherwise; the controller starts only once every vehicle
is GUIDED, armed and has confirmed it.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from interfaces.codec import RejectCounter
from interfaces.messages import LinkHealth
from interfaces.scenario import ScenarioError, load_scenario
from interfaces.session import subscribe_typed

from services.core.args import UsageError, positive_duration_s
from services.core.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED
from services.launch.supervisor import Launcher

READY_TIMEOUT_S = 20.0   # mavsim's ready line
ARM_TIMEOUT_S = 30.0     # every vehicle GUIDED and armed after the bridge is up


def add_mavlink_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``lbcs up`` for the MAVLink plant (and ``--steering-limit`` for both)."""
    g = parser.add_argument_group("MAVLink plant (--plant mavlink)")
    g.add_argument("--steering-limit", action="store_true",
                   help="front-steered limits in the simulated plant or rovers (no turning in place)")
    g.add_argument("--transport", choices=("udp", "tcp"), default="udp", help="MAVLink transport")
    g.add_argument("--signing-key", default=None, help="MAVLink 2 signing key (simulator and bridge)")
    g.add_argument("--sim-param", action="append", default=[], metavar="NAME=VALUE",
                   help="initial rover parameter (mavsim --param), repeatable")
    g.add_argument("--link-timeout", type=positive_duration_s, default=None, metavar="S",
                   help="bridge: no heartbeat for S seconds -> link lost (default 3)")
    g.add_argument("--vehicle", dest="mav_vehicles", action="append", default=[], metavar="ID=URL[@SYSID]",
                   help="drive a vehicle already running elsewhere (SITL or real) instead of starting "
                        "lbcs mavsim; one per scenario vehicle, e.g. ugv0=tcp:127.0.0.1:5762@1")
    g.add_argument("--guid-timeout", default=None, metavar="S|keep",
                   help="bridge: GUID_TIMEOUT for every vehicle (default: the mission's "
                        "live.command_timeout_s); keep: leave each vehicle's own")
    g.add_argument("--rearm-after-reboot", action="store_true",
                   help="bridge: re-enter GUIDED and re-arm a vehicle whose autopilot rebooted "
                        "(default: the mission ends naming it)")


class MavlinkLauncher(Launcher):
    """:class:`services.launch.supervisor.Launcher` with mavsim + bridge in place of the plant, on wall time.

    ``on_session``, if set, is called with the launcher's Zenoh session once it is open (the
    benchmark subscribes to poses and commands there).
    """

    def __init__(self, args: argparse.Namespace, scenario_path: Path,
                 on_session: Callable[[Any], None] | None = None) -> None:
        super().__init__(args, scenario_path)
        self.scenario = load_scenario(scenario_path)
        self.on_session = on_session
        self.links: dict[str, LinkHealth] = {}
        self.lost: set[str] = set()  # vehicles whose link was up and went down
        self.sim_info: dict[str, Any] | None = None
        self.external = external_vehicles(args, self.scenario.vehicle_ids)

    # -- processes -----------------------------------------------------------------------------
    def common(self) -> list[str]:
        # wall time: no --sim-time (the vehicles are real-time; nobody publishes a Clock here)
        return ["--connect", self.endpoint, "--prefix", self.args.prefix, "--log-level", "INFO"]

    def mavsim_argv(self) -> list[str]:
        a, scn = self.args, self.scenario
        poses = ";".join(f"{x!r},{y!r},{th!r}" for x, y, th in scn.poses.tolist())
        # NAME=VALUE forms: a value starting with '-' must not look like an option
        argv = ["mavsim", "--vehicles", str(scn.n), "--base-port", "0", f"--poses={poses}",
                f"--eta={float(scn.geometry.eta)!r}", f"--phi-max={float(scn.geometry.phi_max)!r}",
                f"--physics-hz={float(scn.live.physics_rate_hz)!r}",
                "--transport", a.transport]
        if a.steering_limit:
            argv.append("--steering-limit")
        if a.signing_key:
            argv += ["--signing-key", a.signing_key]
        for p in a.sim_param:
            argv.append(f"--param={p}")
        return argv

    def vehicle_urls(self, info: dict[str, Any] | None) -> list[str]:
        """``ID=URL@SYSID`` per scenario vehicle: given ones (``--vehicle``), else mavsim's."""
        if info is None:
            return list(self.external)
        return [f"{vid}={v['client_url']}@{v['sysid']}" for vid, v in zip(self.scenario.vehicle_ids, info["vehicles"])]

    def bridge_argv(self, info: dict[str, Any] | None) -> list[str]:
        a = self.args
        argv = ["bridge", *self.common(), "--arm"]
        for spec in self.vehicle_urls(info):
            argv += ["--vehicle", spec]
        if a.signing_key:
            argv += ["--signing-key", a.signing_key]
        if a.link_timeout:
            argv += ["--link-timeout", str(a.link_timeout)]
        if a.guid_timeout is not None:
            argv += ["--guid-timeout", str(a.guid_timeout)]
        if a.rearm_after_reboot:
            argv.append("--rearm-after-reboot")
        return argv

    def wait_ready_line(self, name: str, timeout_s: float = READY_TIMEOUT_S) -> dict[str, Any] | None:
        """The JSON ``{"event": "ready", ...}`` line a child wrote to its log (None: not in time)."""
        child = next(c for c in self.children if c.name == name)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            try:
                text = child.log_path.read_text(errors="replace")
            except OSError:
                text = ""
            for line in text.splitlines():
                if line.startswith("{") and '"ready"' in line:
                    try:
                        info = json.loads(line)
                    except ValueError:
                        continue
                    if info.get("event") == "ready":
                        return info
            if child.proc.poll() is not None:
                return None
            time.sleep(0.05)
        return None

    def ready(self, h: LinkHealth | None) -> bool:
        """Connected, GUIDED, armed, and (unless --guid-timeout keep) GUID_TIMEOUT confirmed."""
        keep = str(self.args.guid_timeout).lower() == "keep"
        return (h is not None and h.connected and h.armed and h.mode == "GUIDED"
                and (keep or h.guid_timeout_s > 0))

    def wait_armed(self, timeout_s: float = ARM_TIMEOUT_S) -> list[str]:
        """Vehicle ids not yet ready (:meth:`ready`) after timeout_s (empty: all are)."""
        deadline = time.monotonic() + timeout_s
        while True:
            missing = [vid for vid in self.scenario.vehicle_ids if not self.ready(self.links.get(vid))]
            if not missing or time.monotonic() > deadline or self.stop.is_set() \
                    or self._dead_child() is not None:
                return missing
            time.sleep(0.05)

    # -- bus -----------------------------------------------------------------------------------
    def _on_link(self, msg: LinkHealth, key: str, rx_ns: int) -> None:
        old = self.links.get(msg.vehicle_id)
        self.links[msg.vehicle_id] = msg
        if old is not None and old.connected and not msg.connected:
            self.lost.add(msg.vehicle_id)
            print(f"lbcs up: {msg.vehicle_id}: MAVLink link lost (no heartbeat for "
                  f"{msg.heartbeat_age_s:.1f} s); the controller holds vehicles without fresh poses",
                  file=sys.stderr, flush=True)
        elif msg.connected and msg.vehicle_id in self.lost:
            self.lost.discard(msg.vehicle_id)
            print(f"lbcs up: {msg.vehicle_id}: MAVLink link back (mode {msg.mode}, "
                  f"{'armed' if msg.armed else 'disarmed'})", file=sys.stderr, flush=True)
        if old is not None and msg.reboots > old.reboots:
            then = ("the bridge re-enters GUIDED and re-arms it" if msg.rearm_after_reboot
                    else "not re-armed (--rearm-after-reboot would)")
            print(f"lbcs up: {msg.vehicle_id}: autopilot REBOOTED, back {msg.mode}, "
                  f"{'armed' if msg.armed else 'disarmed'}; {then}", file=sys.stderr, flush=True)

    # -- main ----------------------------------------------------------------------------------
    def _subscriptions(self, session) -> list:
        subs = super()._subscriptions(session)
        subs.append(subscribe_typed(session, self.keys.link_all, LinkHealth, self._on_link, RejectCounter()))
        if self.on_session is not None:
            self.on_session(session)
        return subs

    def _start_plant(self, common: list[str]) -> int | None:
        """mavsim (unless the vehicles run elsewhere), then the bridge, then every vehicle
        GUIDED and armed."""
        if self.external:
            if not self._start_and_wait("bridge", self.bridge_argv(None)):
                return self._failed_start("bridge")
            return self._wait_all_armed()
        self.start("mavsim", self.mavsim_argv())
        info = self.wait_ready_line("mavsim")
        if info is None:
            return self._failed_start("mavsim")
        self.sim_info = info
        if len(info.get("vehicles", ())) != self.scenario.n:
            print(f"lbcs up: mavsim serves {len(info.get('vehicles', ()))} rovers for "
                  f"{self.scenario.n} vehicles", file=sys.stderr)
            return EXIT_FAILED
        if not self._start_and_wait("bridge", self.bridge_argv(info)):
            return self._failed_start("bridge")
        return self._wait_all_armed()

    def _wait_all_armed(self) -> int | None:
        missing = self.wait_armed()
        if not missing:
            return None
        if self.stop.is_set():
            return EXIT_INTERRUPTED
        if self._dead_child() is not None:
            return self._failed_start("bridge")
        state = ", ".join(f"{vid}: " + (f"{h.mode}, {'armed' if h.armed else 'disarmed'}, "
                                         f"{'connected' if h.connected else 'no link'}, GUID_TIMEOUT "
                                         + (f"{h.guid_timeout_s:g} s" if h.guid_timeout_s > 0 else "not confirmed")
                                         if (h := self.links.get(vid)) else "no LinkHealth")
                          for vid in missing)
        print(f"lbcs up: vehicles not GUIDED, armed and with GUID_TIMEOUT confirmed within "
              f"{ARM_TIMEOUT_S:.0f} s ({state}); see {self.log_dir / 'bridge.log'}", file=sys.stderr)
        return EXIT_FAILED

    def _running_note(self) -> str:
        urls = ", ".join(self.vehicle_urls(self.sim_info))
        limited = "; steering-limited" if self.args.steering_limit else ""
        return f" over MAVLink ({urls}{limited})"


def external_vehicles(args: argparse.Namespace, vehicle_ids: Sequence[str]) -> list[str]:
    """The ``--vehicle ID=URL[@SYSID]`` list checked against the scenario (ValueError: unusable).
    Empty: start lbcs mavsim."""
    from services.mavlink.bridge import parse_vehicle

    given = list(args.mav_vehicles)
    if not given:
        return []
    specs = {}
    for text in given:
        spec = parse_vehicle(text)
        if spec.vid in specs:
            raise ValueError(f"--vehicle {spec.vid} given twice")
        specs[spec.vid] = text
    missing = [v for v in vehicle_ids if v not in specs]
    extra = [v for v in specs if v not in vehicle_ids]
    if missing or extra:
        raise ValueError(f"--vehicle must name every scenario vehicle ({', '.join(vehicle_ids)}) once"
                         + (f"; missing {', '.join(missing)}" if missing else "")
                         + (f"; not in the scenario: {', '.join(extra)}" if extra else ""))
    return [specs[v] for v in vehicle_ids]


def check_args(args: argparse.Namespace) -> str | None:
    """Why these options cannot run over MAVLink (None: they can)."""
    if args.speedup != 1.0:
        return (f"--speedup {args.speedup:g} with --plant mavlink: MAVLink vehicles run at 1x wall "
                "time (the bridge, controller and mission time out on wall time, and a sped-up "
                "simulator would scale the loop gain); drop --speedup")
    if args.lockstep:
        return "--lockstep needs the simulated plant's clock; it is not available with --plant mavlink"
    if args.mav_vehicles and (args.sim_param or args.steering_limit):
        return "--sim-param / --steering-limit configure lbcs mavsim, which --vehicle does not start"
    if args.guid_timeout is not None:
        from services.mavlink.bridge import guid_timeout_arg
        try:
            guid_timeout_arg(args.guid_timeout)
        except ValueError as exc:
            return str(exc)
    return None


def run_mavlink(args: argparse.Namespace, scenario_path: Path,
                on_session: Callable[[Any], None] | None = None) -> int:
    """``lbcs up --plant mavlink``: exit code 0 only when the mission succeeded."""
    why = check_args(args)
    if why:
        raise UsageError("", why)
    try:
        launcher = MavlinkLauncher(args, scenario_path, on_session)
    except (ScenarioError, ValueError) as exc:
        raise UsageError("", str(exc)) from None

    old = {s: signal.signal(s, launcher.on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return launcher.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
