"""The supervisor behind ``lbcs up``: starts each service as its own OS process on one Zenoh
peer, waits for its liveliness, follows the mission, restarts what dies, and stops in order.

:class:`Launcher` runs the simulated plant; ``services.mavlink.launch.MavlinkLauncher`` swaps in
mavsim + bridge. ``services.launch.up`` is the command line that picks one (its backend table).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from interfaces import discovery
from interfaces.messages import ControllerStatus, Health, Impairment, MissionOutcome, MissionStatus, ParamChange
from interfaces.scenario import ScenarioError, load_scenario
from interfaces.session import SessionConfig, SessionConfigError, SessionOpenError, open_session, subscribe_typed
from interfaces.codec import RejectCounter
from interfaces.keys import Keys

from services.core.clock_check import EXPECTED_REJECTIONS
from services.core.ports import free_port, port_is_free  # noqa: F401 (port_is_free: re-exported)
from services.core.service import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE
from services.launch.progress import RunTimeChanges, TimeLeft, outcome_line
from services.launch.watchdog import DEFAULT_WATCHDOG_S, Watchdog

if TYPE_CHECKING:
    from services.launch.secure_profile import SecureProfile

STOP_ORDER = ("controller", "bridge", "plant", "mavsim", "mission", "foxglove", "ros2", "recorder", "router")
MAX_BACKOFF_S = 8.0
# Simulated time that stands still this long (wall s) while services run ends the run.
SIM_TIME_STOPPED_S = 120.0


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    argv: list[str] = field(default_factory=list)
    instance: str = ""  # its --instance (its liveliness token, its Health)
    killed_why: str = ""  # the launcher killed it (the watchdog): why, for the restart's reason


@dataclass
class Restart:
    service: str
    reason: str
    wall_s: float  # since the launcher started
    mission_s: float


def exit_reason(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class SpeedTracker:
    """The speed-up achieved: mission seconds per wall second, from the mission's status."""

    def __init__(self) -> None:
        self.first: tuple[float, float] | None = None
        self.last: tuple[float, float] | None = None
        self.still_since = time.monotonic()

    def add(self, wall_s: float, mission_s: float) -> None:
        if self.first is None and mission_s > 0.0:  # not the start-up pause at t = 0
            self.first = (wall_s, mission_s)
        if self.last is None or mission_s > self.last[1]:
            self.still_since = wall_s
        self.last = (wall_s, mission_s)

    @property
    def achieved(self) -> float | None:
        if self.first is None or self.last is None or self.last[0] - self.first[0] < 0.5:
            return None
        return (self.last[1] - self.first[1]) / (self.last[0] - self.first[0])


def pick_endpoint(wanted: str) -> tuple[str, int]:
    """``wanted`` (a tcp/HOST:PORT endpoint) if its port is free, else the same host on a free port."""
    host, _, port_text = wanted.rpartition("/")[2].rpartition(":")
    port = int(port_text)
    if port == 0 or port_is_free(host, port):
        return wanted, port
    other = free_port()
    print(f"lbcs up: {wanted} is taken (another lbcs up, or another program); listening on tcp/{host}:{other} "
          "instead (other lbcs commands find it with no flag)", file=sys.stderr, flush=True)
    return f"tcp/{host}:{other}", other


class Launcher:
    def __init__(self, args: argparse.Namespace, scenario_path: Path) -> None:
        self.args = args
        self.scenario_path = scenario_path
        self.keys = Keys(args.prefix)
        self.endpoint, self.port = pick_endpoint(getattr(args, "listen", None) or f"tcp/127.0.0.1:{free_port()}")
        self.children: list[Child] = []
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.log_dir = Path(args.log_dir or Path("out") / "logs" / stamp)
        self.stop = threading.Event()
        self.status: MissionStatus | None = None
        self.outcome: MissionOutcome | None = None
        self.ctrl_status: ControllerStatus | None = None
        self.alive: set[str] = set()
        self._alive_cond = threading.Condition()
        self.restarts: list[Restart] = []
        self.recordings: list[str] = [args.record] if getattr(args, "record", None) else []
        self.speed = SpeedTracker()
        self.t0 = time.monotonic()
        self.secure: SecureProfile | None = None  # with --secure
        # This run's identity: its mission id (the scenario's, plus the run) and its services'
        # instances; a message of another mission or instance on the prefix (a replay, another
        # lbcs up) is not this run's, and is ignored and named.
        self.run_id = f"{stamp}-{os.getpid():x}"
        self.mission_id = f"{_scenario_mission_id(scenario_path)}.{self.run_id}"
        self.watchdog = Watchdog(getattr(args, "watchdog", DEFAULT_WATCHDOG_S))
        self.foreign: dict[str, int] = {}  # mission ids not ours seen, and how often
        self._warned: set[tuple[str, str]] = set()
        self._banked_missed = 0  # missed ticks of controllers that were restarted
        self._starts: dict[str, int] = {}
        self.changes = RunTimeChanges()  # impairments and parameter changes, for the progress line
        self.time_left = self._time_left(scenario_path)
        self.stopped_by: int = signal.SIGINT  # the signal that stopped the run (on_signal)

    @staticmethod
    def _time_left(path: Path) -> TimeLeft | None:
        try:
            scn = load_scenario(path)
        except Exception:  # checked by the caller; a launcher without an estimate still runs
            return None
        return TimeLeft(scn.landmarks[:, :2], scn.target[:2])

    # -- processes -----------------------------------------------------------------------------
    def common(self) -> list[str]:
        return ["--connect", self.endpoint, "--prefix", self.args.prefix,
                "--log-level", "INFO", "--sim-time"]

    def start(self, name: str, argv: list[str]) -> Child:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        full = list(argv)
        if self.secure is not None and name != "router" and name != "mavsim":
            full += self.secure.service_args(name)  # its own role's certificate and password
        instance = ""
        if name in self.INSTANCED:
            self._starts[name] = self._starts.get(name, 0) + 1
            instance = f"{name}-{self.run_id}-{self._starts[name]}"
            full += ["--instance", instance]
        cmd = [sys.executable, "-m", "services.cli", *full]
        log = open(log_path, "ab")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        log.close()
        child = Child(name, proc, log_path, list(argv), instance)  # as asked: a restart adds the role again
        self.children.append(child)
        return child

    def wait_alive(self, name: str, timeout_s: float = 60.0) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._alive_cond:
            while name not in self.alive:
                left = deadline - time.monotonic()
                if left <= 0 or self.stop.is_set() or self._dead_child() is not None:
                    return False
                self._alive_cond.wait(min(left, 0.1))
        return True

    def _dead_child(self) -> Child | None:
        return next((c for c in self.children if c.proc.poll() is not None), None)

    def stop_all(self) -> None:
        for name in STOP_ORDER:
            for child in [c for c in self.children if c.name == name]:
                self._stop_child(child)

    def _stop_child(self, child: Child, timeout_s: float = 10.0) -> None:
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                print(f"lbcs up: {child.name} did not stop in {timeout_s:.0f} s; killing it", file=sys.stderr)
                child.proc.kill()
                child.proc.wait()

    # -- bus -----------------------------------------------------------------------------------
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        name = parts[-2] if len(parts) >= 2 else ""
        with self._alive_cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            self._alive_cond.notify_all()

    def _ours(self, mission_id: str, what: str) -> bool:
        if mission_id == self.mission_id:
            return True
        n = self.foreign[mission_id] = self.foreign.get(mission_id, 0) + 1
        if n == 1:
            print(f"lbcs up: warning: {what} of another mission or run on prefix {self.args.prefix} "
                  f"(mission id {mission_id!r}, this run's is {self.mission_id!r}): a replay or another "
                  f"lbcs up? ignored", file=sys.stderr, flush=True)
        return False

    def _on_status(self, msg: MissionStatus, key: str, rx_ns: int) -> None:
        if self._ours(msg.mission_id, "a MissionStatus"):
            self.status = msg
            self.speed.add(time.monotonic(), msg.elapsed_s)

    def _on_outcome(self, msg: MissionOutcome, key: str, rx_ns: int) -> None:
        if self._ours(msg.mission_id, "a MissionOutcome"):
            self.outcome = msg

    def _on_ctrl_status(self, msg: ControllerStatus, key: str, rx_ns: int) -> None:
        if self._ours(msg.mission_id, "a ControllerStatus"):
            self.ctrl_status = msg
            st = self.status
            if self.time_left is not None and st is not None:
                self.time_left.add(st.elapsed_s, msg.subsystem, (msg.centroid_x_m, msg.centroid_y_m))

    def _on_impairment(self, msg: Impairment, key: str, rx_ns: int) -> None:
        if not msg.mission_id or self._ours(msg.mission_id, "an Impairment"):
            self.changes.on_impairment(msg)

    def _on_param(self, msg: ParamChange, key: str, rx_ns: int) -> None:
        if self._ours(msg.mission_id, "a ParamChange"):
            self.changes.on_param(msg, self.status.elapsed_s if self.status else 0.0)

    def _on_health(self, msg: Health, key: str, rx_ns: int) -> None:
        """The watchdog's input, and the rejections of our services, named once each."""
        child = next((c for c in self.children if c.instance == msg.instance), None)
        if child is None:
            return  # not a service of this run (a replayed Health, another run's)
        self.watchdog.on_health(msg.instance, msg.progress, time.monotonic())
        for reason, n in msg.rejected_by_reason.items():
            if (msg.service, reason) not in self._warned and not reason.startswith("handler_error") \
                    and reason not in EXPECTED_REJECTIONS:
                self._warned.add((msg.service, reason))
                print(f"lbcs up: warning: {msg.service} rejected input: {reason!r} ({n} so far; see its "
                      f"health or log)", file=sys.stderr, flush=True)

    # -- main ----------------------------------------------------------------------------------
    def _subscriptions(self, session) -> list:
        """What the launcher follows on the bus; subclasses add theirs."""
        return [session.liveliness().declare_subscriber(self.keys.alive_all, self._on_liveliness,
                                                        history=True),
                subscribe_typed(session, self.keys.mission_status, MissionStatus, self._on_status,
                                RejectCounter()),
                subscribe_typed(session, self.keys.mission_outcome, MissionOutcome, self._on_outcome,
                                RejectCounter()),
                subscribe_typed(session, self.keys.controller_status, ControllerStatus,
                                self._on_ctrl_status, RejectCounter()),
                subscribe_typed(session, self.keys.impairment, Impairment, self._on_impairment, RejectCounter()),
                subscribe_typed(session, self.keys.param, ParamChange, self._on_param, RejectCounter()),
                subscribe_typed(session, self.keys.health_all, Health, self._on_health, RejectCounter())]

    def run(self) -> int:
        if getattr(self.args, "secure", False):
            return self._run_secure()
        return self._run_on(SessionConfig(mode="peer", listen=(self.endpoint,)))

    def _run_secure(self) -> int:
        """A throwaway secure profile, ``lbcs router`` on it, the services as its clients."""
        from services.launch.secure_profile import ProfileError, create_secure_profile

        try:
            self.secure = create_secure_profile(load_scenario(self.scenario_path).vehicle_ids,
                                                keep_dir=self.args.keep_credentials, port=self.port)
        except (ProfileError, OSError) as exc:
            print(f"lbcs up: cannot create the secure profile: {exc}", file=sys.stderr)
            return EXIT_USAGE
        self.endpoint = self.secure.endpoint
        try:
            if self.secure.keep and not self.args.quiet:
                print(f"lbcs up: credentials in {self.secure.directory} (e.g. lbcs impair --prefix "
                      f"{self.args.prefix} --zenoh-config {self.secure.config_for('impair')})", flush=True)
            router = self.start("router", ["router", "--zenoh-config", str(self.secure.router_config)])
            deadline = time.monotonic() + 30
            while b" up (listen" not in router.log_path.read_bytes():
                if router.proc.poll() is not None or time.monotonic() > deadline or self.stop.wait(0.05):
                    return self._failed_start("router")
            return self._run_on(SessionConfig(config_file=str(self.secure.config_for("launcher"))))
        finally:
            self.stop_all()
            self.secure.cleanup()

    def _run_on(self, cfg: SessionConfig) -> int:
        try:
            session = open_session(cfg)
        except SessionOpenError as exc:  # says why in one line
            print(f"lbcs up: {exc}", file=sys.stderr)
            return EXIT_FAILED
        except SessionConfigError as exc:  # cannot listen there
            print(f"lbcs up: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        with session:
            subs = self._subscriptions(session)
            registration = self._register()
            try:
                return self._run_services()
            finally:
                self.stop_all()
                for sub in subs:
                    sub.undeclare()
                if registration is not None:
                    registration.close()

    def _register(self) -> discovery.Registration | None:
        """The runtime file by which every other command finds this system (with no flag)."""
        prefix = self.args.prefix
        for other in discovery.others_with_prefix(prefix):
            print(f"lbcs up: another system runs with prefix {prefix} ({other.describe()}); commands "
                  "without --connect will ask which one is meant: give this one its own --prefix",
                  file=sys.stderr, flush=True)
        kept = self.secure.directory if self.secure is not None and self.secure.keep else None
        try:
            return discovery.register("up", self.endpoint, prefix, secure=self.secure is not None,
                                      credentials=str(kept) if kept else None)
        except OSError as exc:  # the system runs all the same; others then need --connect
            print(f"lbcs up: cannot write the runtime file in {discovery.runtime_dir()} ({exc}); other "
                  f"commands need --connect {self.endpoint}", file=sys.stderr, flush=True)
            return None

    def _run_services(self) -> int:
        """Recorder, mission, the plant side, then the controller; each up before the next."""
        a, common = self.args, self.common()
        if a.record and not self._start_and_wait("recorder", ["record", "--out", a.record, *common]):
            return self._failed_start("recorder")
        fox = getattr(a, "foxglove", None)  # lbcs up --foxglove [HOST:]PORT: the live view, from the start
        if fox is not None and not self._start_and_wait("foxglove", ["foxglove", "--bind", f"{fox[0]}:{fox[1]}",
                                                                     *common]):
            return self._failed_start("foxglove")
        mission = ["mission", str(self.scenario_path), *common, "--mission-id", self.mission_id,
                   "--state-file", str(self.log_dir / "mission-state.json")]
        for flag, value in (("--xi", a.xi), ("--pos-sigma", a.pos_sigma), ("--delay-ms", a.delay_ms),
                            ("--jitter-ms", a.jitter_ms), ("--drop", a.drop)):
            if value is not None:
                mission += [flag, str(value)]
        if not self._start_and_wait("mission", mission):
            return self._failed_start("mission")
        failed = self._start_plant(common)
        if failed is not None:
            return failed
        ctrl = ["controller", *common] + (["--lockstep"] if a.lockstep else [])
        ctrl += ["--form", a.form] if a.form else []
        # (the rovers' GUID_TIMEOUT reaches the controller's safety layer on their LinkHealth)
        ctrl += ["--no-safety-filter"] if getattr(a, "no_safety_filter", False) else []
        if not self._start_and_wait("controller", ctrl):
            return self._failed_start("controller")
        if getattr(a, "ros2", False) and not self._start_and_wait("ros2", self._ros2_argv(common)):
            return self._failed_start("ros2")
        if not a.quiet:
            print(f"lbcs up: all services running{self._running_note()} on {self.endpoint}, prefix "
                  f"{a.prefix} (logs in {self.log_dir})", flush=True)
        return self._follow()

    def _ros2_argv(self, common: list[str]) -> list[str]:
        """``lbcs ros2`` beside the system (``--ros2``): its ROS side as asked, or the default
        (rmw_zenohd at 7447, or its own router when this system holds 7447: said once here)."""
        from services.nodes.ros2.endpoints import resolve_ros_side

        a = self.args
        side = resolve_ros_side(tuple(a.ros_connect), tuple(a.ros_listen), (self.endpoint,))
        if side.note and not a.quiet:
            print(f"lbcs up: ROS 2: {side.note}", flush=True)
        argv = ["ros2", *common, *(["--ros-domain-id", str(a.ros_domain_id)] if a.ros_domain_id is not None else [])]
        argv += [x for ep in side.connect for x in ("--ros-connect", ep)]
        return argv + [x for ep in side.listen for x in ("--ros-listen", ep)]

    def _start_and_wait(self, name: str, argv: list[str]) -> bool:
        self.start(name, argv)
        return self.wait_alive(name)

    def _start_plant(self, common: list[str]) -> int | None:
        """Start what publishes poses and takes commands; an exit code if that failed."""
        a = self.args
        plant = ["plant", *common, "--speedup", str(a.speedup), "--start-paused"]
        plant += ["--lockstep"] if a.lockstep else []
        plant += ["--steering-limit"] if a.steering_limit else []
        return None if self._start_and_wait("plant", plant) else self._failed_start("plant")

    def _running_note(self) -> str:
        return ""

    def _failed_start(self, name: str) -> int:
        if self.stop.is_set():
            return EXIT_INTERRUPTED
        dead = self._dead_child()
        what = f"{dead.name} exited with code {dead.proc.returncode}" if dead else f"{name} did not come up"
        why = last_error_line(dead.log_path) if dead else ""
        print(f"lbcs up: {what}{': ' + why if why else ''}; see {self.log_dir}", file=sys.stderr)
        return EXIT_USAGE if dead is not None and dead.proc.returncode == EXIT_USAGE else EXIT_FAILED

    # -- supervision ---------------------------------------------------------------------------
    RESPAWN = frozenset({"controller", "plant", "mission", "recorder", "bridge", "foxglove", "ros2"})
    # Services given an --instance of this run (and watched by the watchdog).
    INSTANCED = frozenset({"controller", "plant", "mission", "recorder", "bridge"})

    def _watch(self) -> None:
        """Kill a service that made no progress for --watchdog seconds; _supervise restarts it."""
        now = time.monotonic()
        for child in self.children:
            if child.instance and not child.killed_why and child.proc.poll() is None \
                    and self.watchdog.hung(child.instance, now):
                stalled = self.watchdog.stalled_s(child.instance, now)
                limit_s = self.watchdog.limit_s(child.instance)
                child.killed_why = f"watchdog: no progress for {stalled:.1f} s"
                print(f"lbcs up: {child.name} made no progress for {stalled:.1f} s (hung: stopped, "
                      f"deadlocked or blocked); killing it (--watchdog {self.watchdog.timeout_s:g}"
                      f"{'' if limit_s == self.watchdog.timeout_s else f', {limit_s:g} s while starting'})",
                      file=sys.stderr, flush=True)
                try:
                    os.killpg(child.proc.pid, signal.SIGKILL)  # a stopped process takes no SIGTERM
                except OSError:
                    child.proc.kill()

    def _stalled_note(self) -> str:
        """Services not progressing for more than half the watchdog time, for the progress line."""
        now, half = time.monotonic(), self.watchdog.timeout_s / 2
        late = [(c.name, self.watchdog.stalled_s(c.instance, now)) for c in self.children if c.instance]
        return "".join(f"  {name} not progressing {t:.0f} s" for name, t in late if half > 0 and t > half)

    def _respawn_argv(self, child: Child) -> list[str]:
        """The argv of a restart: a recorder writes a new file (the old one stays readable)."""
        if child.name != "recorder":
            return child.argv
        argv = list(child.argv)
        k = argv.index("--out") + 1
        base = Path(self.args.record)
        argv[k] = str(base.with_name(f"{base.stem}.restart{len(self.recordings)}{base.suffix}"))
        self.recordings.append(argv[k])
        return argv

    def _supervise(self, pending: dict[str, tuple[float, Child]]) -> str | None:
        """Restart dead services (with backoff); why the run must end instead, if it must."""
        now = time.monotonic()
        for child in [c for c in self.children if c.proc.poll() is not None]:
            self.children.remove(child)
            self.watchdog.forget(child.instance)
            why = child.killed_why or exit_reason(child.proc.returncode)
            if child.name == "controller" and self.ctrl_status is not None:
                self._banked_missed += self.ctrl_status.missed_ticks  # its successor counts from 0
                self.ctrl_status = None
            count = sum(r.service == child.name for r in self.restarts)
            if self.args.no_respawn or child.name not in self.RESPAWN:
                return f"{child.name} {why}; see {child.log_path}"
            if count >= self.args.max_restarts:
                return f"{child.name} {why} after {count} restarts; see {child.log_path}"
            delay = min(0.5 * 2 ** count, MAX_BACKOFF_S)
            mission_s = self.status.elapsed_s if self.status else 0.0
            self.restarts.append(Restart(child.name, why, now - self.t0, mission_s))
            print(f"lbcs up: {child.name} {why}; restarting in {delay:.1f} s "
                  f"(restart {count + 1} of at most {self.args.max_restarts})", file=sys.stderr, flush=True)
            pending[child.name] = (now + delay, child)
        for name, (due, child) in list(pending.items()):
            if now >= due:
                del pending[name]
                new = self.start(name, self._respawn_argv(child))
                extra = f" into {new.argv[new.argv.index('--out') + 1]}" if name == "recorder" else ""
                print(f"lbcs up: {name} restarted{extra}", file=sys.stderr, flush=True)
        return None

    def _progress_line(self, st: MissionStatus) -> str:
        sep = f"{st.min_separation_m:.2f}" if st.min_separation_m >= 0 else "-"
        line = (f"t={st.elapsed_s:7.1f}s  landmark {min(st.landmark_index, st.n_landmarks + 1)}"
                f"/{st.n_landmarks + 1}  distance {st.distance_to_target_m:8.2f} m  "
                f"min sep {sep} m  collisions {st.collisions}")
        achieved = self.speed.achieved if self._sim_time else None
        if achieved is not None:
            line += f"  x{achieved:.1f} (asked {self.args.speedup:g})"
        cs = self.ctrl_status
        if cs is not None:
            line += f"  missed ticks {cs.missed_ticks + self._banked_missed}"
            ages = [a for a in cs.pose_age_ns if a >= 0]
            if ages:
                line += f"  pose age max {max(ages) * 1e-6:.0f} ms"
            if cs.stale:
                line += f"  held {len(cs.stale)}"
            line += _safety_note(cs)
        if self.restarts:
            line += f"  restarts {len(self.restarts)}"
        changes = self.changes.text()
        if changes:
            line += f"  {changes}"
        estimate = self.time_left.estimate() if self.time_left is not None and st.state == "running" else None
        if estimate is not None:
            line += f"  {estimate.text(achieved if self._sim_time else 1.0)}"
        line += self._stalled_note()
        return line + (f"  [{st.reason}]" if st.reason else "")

    @property
    def _sim_time(self) -> bool:
        return "--sim-time" in self.common()

    def on_signal(self, signum: int, frame: object = None) -> None:
        """SIGINT (Ctrl-C) or SIGTERM: end the run in order, saying how far it got."""
        self.stopped_by = signum
        self.stop.set()

    def _follow(self) -> int:
        pending: dict[str, tuple[float, Child]] = {}
        self.speed.still_since = time.monotonic()
        deadline = time.monotonic() + self.args.timeout if self.args.timeout else math.inf
        last_print, waiting_said = 0.0, 0.0
        while not self.stop.wait(0.1):
            st = self.status
            now = time.monotonic()
            if st is not None and not self.args.quiet and now - last_print >= 1.0:
                last_print = now
                if st.elapsed_s == 0.0 and self.ctrl_status is None:
                    waited = now - self.speed.still_since
                    if waited > 3.0 and now - waiting_said >= 5.0:
                        waiting_said = now  # numba compiles on the first tick after an install
                        print(f"lbcs up: waiting for the controller's first tick: {waited:.0f} s so far (the "
                              "first run after an install compiles the control law, about 20 s)", flush=True)
                else:
                    print(self._progress_line(st), flush=True)
            if st is not None and st.state != "running":
                return self._finish(st)
            self._watch()
            why = self._supervise(pending)
            if why is None and now - self.speed.still_since > SIM_TIME_STOPPED_S:
                why = (f"mission time stood still at {st.elapsed_s if st else 0.0:.1f} s for "
                       f"{SIM_TIME_STOPPED_S:.0f} s")
            if why is None and now > deadline:
                why = f"no outcome within --timeout {self.args.timeout:g} s"
            if why is not None:
                print(f"lbcs up: {why}", file=sys.stderr, flush=True)
                self._end_run(why, "launcher")
                return EXIT_FAILED
        return self._interrupted()

    def _interrupted(self) -> int:
        """Stopped by a signal: stop the services in order (the mission says 'aborted' with its
        final figures as it stops), then the outcome line and the summary with every figure seen."""
        self.stop_all()
        st = self.status
        if st is not None:  # the aborted outcome comes with the mission's last status
            deadline = time.monotonic() + 1.0
            while (self.outcome is None or self.outcome.mission_id != st.mission_id) and time.monotonic() < deadline:
                time.sleep(0.02)
            st = self.status
        who = "the user (Ctrl-C)" if self.stopped_by == signal.SIGINT else signal.Signals(self.stopped_by).name
        print(outcome_line("aborted", "", st, speed=self._speed_text(), restarts=self._restarts_text(),
                           interrupted_by=who), flush=True)
        self._write_json("aborted", f"interrupted by {who}", st, ended_by="interrupt")
        return EXIT_INTERRUPTED

    def _end_run(self, why: str, ended_by: str) -> None:
        """The launcher ends the run before the mission reached its own outcome: the services are
        stopped in order, and the mission's last word (aborted, or an outcome it reached while
        stopping) is the summary's state; ``why`` is the reason."""
        self.stop_all()
        out = self.outcome
        state, reason = (out.state, out.reason) if out is not None and out.state != "aborted" else ("aborted", why)
        self._write_json(state, reason, self.status, ended_by=ended_by)

    def _speed_text(self) -> str:
        achieved = self.speed.achieved
        return (f"; asked {self.args.speedup:g}x, achieved {achieved:.2f}x"
                if achieved is not None and self._sim_time else "")

    def _restarts_text(self) -> str:
        return ", ".join(f"{r.service} ({r.reason})" for r in self.restarts) or "none"

    def _finish(self, st: MissionStatus) -> int:
        deadline = time.monotonic() + 2.0  # the outcome follows the final status at once
        while (self.outcome is None or self.outcome.mission_id != st.mission_id) and time.monotonic() < deadline:
            time.sleep(0.05)
        out = self.outcome if self.outcome is not None and self.outcome.mission_id == st.mission_id else None
        state, reason = (out.state, out.reason) if out is not None else (st.state, st.reason)
        print(f"lbcs up: mission {state}: {reason} (t = {st.elapsed_s:.1f} s{self._speed_text()}; "
              f"restarts: {self._restarts_text()})", flush=True)
        self._write_json(state, reason, st, ended_by="mission")
        return EXIT_OK if state == "succeeded" else EXIT_FAILED

    def summary(self, state: str, reason: str, st: MissionStatus | None = None, ended_by: str = "mission") -> dict:
        """The final summary of the run (``--json``): a LiveRunSummary (docs/summaries.md). Every
        figure the launcher saw is kept, however the run ended (the mission's outcome, else its
        last status)."""
        from sim_plant.analysis.summary import LiveRunSummary

        st = st or self.status
        out = self.outcome if self.outcome is not None and self.outcome.mission_id == self.mission_id else None
        cs = self.ctrl_status
        carried = self._carried_over()
        centroid = out.centroid_distance_m if out is not None and out.centroid_distance_m >= 0 else \
            (st.distance_to_target_m if st else None)
        return LiveRunSummary(
            state=state, reason=reason,
            mission_id=st.mission_id if st else None,
            mission_time_s=st.elapsed_s if st else None,
            wall_time_s=time.monotonic() - self.t0,
            speedup_asked=self.args.speedup if self._sim_time else None,
            speedup_achieved=self.speed.achieved if self._sim_time else None,
            landmark_index=st.landmark_index if st else None,
            min_separation_m=out.min_separation_m if out else (st.min_separation_m if st else None),
            collisions=out.collisions if out else (st.collisions if st else None),
            missed_ticks=(cs.missed_ticks if cs else 0) + self._banked_missed if (cs or self._banked_missed) else None,
            arrival_radius_m=out.arrival_radius_m if out else None,
            centroid_distance_m=centroid,
            vehicle_distance_to_target_m=dict(zip(out.vehicle_ids, out.distance_to_target_m)) if out else None,
            restarts=[r.__dict__ for r in self.restarts],
            recordings=self.recordings,
            log_dir=str(self.log_dir),
            ended_by=ended_by,
            mission_restarts=out.restarts if out else None,
            carried_over=carried,
            foreign_missions=dict(self.foreign),
            **_safety_summary(out, cs, self._vehicle_ids()),
        ).to_json()

    def _vehicle_ids(self) -> tuple[str, ...]:
        try:
            return load_scenario(self.scenario_path).vehicle_ids
        except ScenarioError:  # checked at start: only if the file changed since
            return ()

    def _carried_over(self) -> list[str]:
        """The statistics a restarted service carried over (the mission's, from its state file;
        the controller's missed ticks, banked here)."""
        from services.nodes.mission_state import load_state

        state, _ = load_state(self.log_dir / "mission-state.json", self.mission_id)
        names = list(state.carried_over) if state is not None and state.restarts else []
        if self._banked_missed or any(r.service == "controller" for r in self.restarts):
            names.append("missed_ticks")
        return names

    def _write_json(self, state: str, reason: str, st: MissionStatus | None = None, ended_by: str = "mission") -> None:
        if not self.args.json:
            return
        Path(self.args.json).parent.mkdir(parents=True, exist_ok=True)  # as --record and --log-dir
        with open(self.args.json, "w", encoding="utf-8") as f:
            json.dump(self.summary(state, reason, st, ended_by), f, indent=2)
            f.write("\n")


def _safety_note(cs) -> str:
    """The progress line's word on the safety layer: always there when it is off."""
    if not cs.safety_filter:
        return "  SAFETY LAYER OFF"
    note = f"  interventions {sum(cs.interventions)}"
    if cs.safety_braking:
        note += f" (braking: {', '.join(cs.safety_braking[:3])}{' ...' if len(cs.safety_braking) > 3 else ''})"
    return note


def _safety_summary(out, cs, ids: tuple[str, ...]) -> dict:
    """safety_filter and safety_interventions of the summary: the mission's outcome (summed over
    controller restarts) when there is one, else the last controller status."""
    if out is not None and out.safety_filter != "unknown":
        ids = out.vehicle_ids
        counts = dict(zip(ids, out.interventions)) if out.interventions else None
        return dict(safety_filter={"on": True, "off": False}.get(out.safety_filter),
                    safety_interventions=counts)
    if cs is not None:
        known = bool(ids) and len(cs.interventions) == len(ids)
        return dict(safety_filter=cs.safety_filter,
                    safety_interventions=dict(zip(ids, cs.interventions)) if known else None)
    return dict(safety_filter=None, safety_interventions=None)


def _scenario_mission_id(path: Path) -> str:
    """The mission id `lbcs mission` derives from the scenario (its name and content hash)."""
    from interfaces.scenario import mission_id_for

    return mission_id_for(load_scenario(path))


def last_error_line(log_path: Path) -> str:
    """The service's own one-line reason (``error: ...``) from its log, if it wrote one."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    errors = [ln for ln in lines if ln.startswith("error:") or " ERROR " in ln
              or (ln.startswith("lbcs ") and ": error: " in ln)]
    return errors[-1].removeprefix("error: ")[:300] if errors else ""
