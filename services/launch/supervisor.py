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
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from interfaces.messages import ControllerStatus, MissionOutcome, MissionStatus
from interfaces.scenario import load_scenario
from interfaces.session import SessionConfig, SessionOpenError, open_session, subscribe_typed
from interfaces.codec import RejectCounter
from interfaces.keys import Keys

from services.core.service import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE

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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pick_endpoint(wanted: str) -> tuple[str, int]:
    """``wanted`` (a tcp/HOST:PORT endpoint) if its port is free, else the same host on a free port."""
    host, _, port_text = wanted.rpartition("/")[2].rpartition(":")
    port = int(port_text)
    try:
        with socket.socket() as s:
            s.bind((host.strip("[]"), port))
        return wanted, port
    except OSError:
        other = free_port()
        print(f"lbcs up: {wanted} is taken (another lbcs up?); listening on tcp/{host}:{other} instead: "
              f"give other commands --connect tcp/{host}:{other}", file=sys.stderr, flush=True)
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
        cmd = [sys.executable, "-m", "services.cli", *full]
        log = open(log_path, "ab")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        log.close()
        child = Child(name, proc, log_path, list(argv))  # as asked: a restart adds the role again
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

    def _on_status(self, msg: MissionStatus, key: str, rx_ns: int) -> None:
        self.status = msg
        self.speed.add(time.monotonic(), msg.elapsed_s)

    def _on_outcome(self, msg: MissionOutcome, key: str, rx_ns: int) -> None:
        self.outcome = msg

    def _on_ctrl_status(self, msg: ControllerStatus, key: str, rx_ns: int) -> None:
        self.ctrl_status = msg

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
                                self._on_ctrl_status, RejectCounter())]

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
        with session:
            subs = self._subscriptions(session)
            try:
                return self._run_services()
            finally:
                self.stop_all()
                for sub in subs:
                    sub.undeclare()

    def _run_services(self) -> int:
        """Recorder, mission, the plant side, then the controller; each up before the next."""
        a, common = self.args, self.common()
        if a.record and not self._start_and_wait("recorder", ["record", "--out", a.record, *common]):
            return self._failed_start("recorder")
        fox = getattr(a, "foxglove", None)  # lbcs up --foxglove [HOST:]PORT: the live view, from the start
        if fox is not None and not self._start_and_wait("foxglove", ["foxglove", "--bind", f"{fox[0]}:{fox[1]}",
                                                                     *common]):
            return self._failed_start("foxglove")
        mission = ["mission", str(self.scenario_path), *common]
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
            why = exit_reason(child.proc.returncode)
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
        if (x := self.speed.achieved) is not None and self._sim_time:
            line += f"  x{x:.1f} (asked {self.args.speedup:g})"
        cs = self.ctrl_status
        if cs is not None:
            line += f"  missed ticks {cs.missed_ticks}"
            ages = [a for a in cs.pose_age_ns if a >= 0]
            if ages:
                line += f"  pose age max {max(ages) * 1e-6:.0f} ms"
            if cs.stale:
                line += f"  held {len(cs.stale)}"
        if self.restarts:
            line += f"  restarts {len(self.restarts)}"
        return line + (f"  [{st.reason}]" if st.reason else "")

    @property
    def _sim_time(self) -> bool:
        return "--sim-time" in self.common()

    def _follow(self) -> int:
        pending: dict[str, tuple[float, Child]] = {}
        self.speed.still_since = time.monotonic()
        deadline = time.monotonic() + self.args.timeout if self.args.timeout else math.inf
        last_print, said_compiling = 0.0, False
        while not self.stop.wait(0.1):
            st = self.status
            now = time.monotonic()
            if st is not None and not self.args.quiet and now - last_print >= 1.0:
                last_print = now
                if st.elapsed_s == 0.0 and self.ctrl_status is None:
                    if not said_compiling and now - self.speed.still_since > 3.0:
                        said_compiling = True  # numba compiles on the first tick after an install
                        print("lbcs up: waiting for the controller's first tick (the first run after an "
                              "install compiles the control law, about 20 s)", flush=True)
                else:
                    print(self._progress_line(st), flush=True)
            if st is not None and st.state != "running":
                return self._finish(st)
            why = self._supervise(pending)
            if why is None and now - self.speed.still_since > SIM_TIME_STOPPED_S:
                why = (f"mission time stood still at {st.elapsed_s if st else 0.0:.1f} s for "
                       f"{SIM_TIME_STOPPED_S:.0f} s")
            if why is None and now > deadline:
                why = f"no outcome within --timeout {self.args.timeout:g} s"
            if why is not None:
                print(f"lbcs up: {why}", file=sys.stderr, flush=True)
                self._write_json("failed", why)
                return EXIT_FAILED
        self._write_json("aborted", "interrupted")
        return EXIT_INTERRUPTED

    def _finish(self, st: MissionStatus) -> int:
        deadline = time.monotonic() + 2.0  # the outcome follows the final status at once
        while (self.outcome is None or self.outcome.mission_id != st.mission_id) and time.monotonic() < deadline:
            time.sleep(0.05)
        achieved = self.speed.achieved
        speed = (f"; asked {self.args.speedup:g}x, achieved {achieved:.2f}x"
                 if achieved is not None and self._sim_time else "")
        restarts = ", ".join(f"{r.service} ({r.reason})" for r in self.restarts) or "none"
        print(f"lbcs up: mission {st.state}: {st.reason} (t = {st.elapsed_s:.1f} s{speed}; "
              f"restarts: {restarts})", flush=True)
        self._write_json(st.state, st.reason, st)
        return EXIT_OK if st.state == "succeeded" else EXIT_FAILED

    def summary(self, state: str, reason: str, st: MissionStatus | None = None) -> dict:
        """The final summary of the run (``--json``): a LiveRunSummary (docs/summaries.md)."""
        from sim_plant.analysis.summary import LiveRunSummary

        out = self.outcome if self.outcome is not None and st is not None \
            and self.outcome.mission_id == st.mission_id else None
        cs = self.ctrl_status
        return LiveRunSummary(
            state=state, reason=reason,
            mission_id=st.mission_id if st else None,
            mission_time_s=st.elapsed_s if st else None,
            wall_time_s=time.monotonic() - self.t0,
            speedup_asked=self.args.speedup if self._sim_time else None,
            speedup_achieved=self.speed.achieved if self._sim_time else None,
            landmark_index=st.landmark_index if st else None,
            min_separation_m=st.min_separation_m if st else None,
            collisions=st.collisions if st else None,
            missed_ticks=cs.missed_ticks if cs else None,
            arrival_radius_m=out.arrival_radius_m if out else None,
            centroid_distance_m=out.centroid_distance_m if out else None,
            vehicle_distance_to_target_m=dict(zip(out.vehicle_ids, out.distance_to_target_m)) if out else None,
            restarts=[r.__dict__ for r in self.restarts],
            recordings=self.recordings,
            log_dir=str(self.log_dir),
        ).to_json()

    def _write_json(self, state: str, reason: str, st: MissionStatus | None = None) -> None:
        if not self.args.json:
            return
        Path(self.args.json).parent.mkdir(parents=True, exist_ok=True)  # as --record and --log-dir
        with open(self.args.json, "w", encoding="utf-8") as f:
            json.dump(self.summary(state, reason, st), f, indent=2)
            f.write("\n")


def last_error_line(log_path: Path) -> str:
    """The service's own one-line reason (``error: ...``) from its log, if it wrote one."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    errors = [ln for ln in lines if ln.startswith("error:") or " ERROR " in ln]
    return errors[-1].removeprefix("error: ")[:300] if errors else ""
