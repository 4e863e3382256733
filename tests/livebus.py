"""Test harness for integration tests: a Zenoh peer in the test process that every service
process connects to, on loopback with an explicit endpoint and multicast scouting off.

Services run as real OS processes (``python -m services.cli ...``); their output goes to a log
file that a failing test prints. Everything is stopped and the session closed at the end.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import zenoh

from interfaces.batches import commands_of, poses_of
from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import Command, CommandBatch, Pose, PoseBatch
from interfaces.session import Publisher, SessionConfig, open_session, subscribe_typed

ROOT = Path(__file__).resolve().parents[1]


def subscribe_vehicles(session: zenoh.Session, keys: Keys, key: str, cls: type, handler,
                       counter: RejectCounter) -> list:
    """Subscribe to ``key``; for the per-vehicle pose and command wildcards also to their
    swarm-wide form, each entry handed on as the per-vehicle message on its per-vehicle key.
    An instant (vehicle, stamp) already handed on in the other form is not handed on twice (a
    publisher may send both forms, and a restarted one only one of them)."""
    subs = [subscribe_typed(session, key, cls, handler, counter)]
    batch = {(keys.plant_pose_all, Pose): (keys.plant_poses, PoseBatch, poses_of, keys.plant_pose),
             (keys.pose_all, Pose): (keys.poses, PoseBatch, poses_of, keys.pose),
             (keys.command_all, Command): (keys.commands, CommandBatch, commands_of, keys.command)}.get((key, cls))
    if batch is None:
        return subs
    bkey, bcls, expand, vkey = batch
    seen: dict[str, set[tuple[str, int]]] = {"direct": set(), "batch": set()}
    lock = threading.Lock()

    def first_in(form: str, other: str, m) -> bool:
        instant = (m.vehicle_id, m.stamp_ns)
        with lock:
            seen[form].add(instant)
            return instant not in seen[other]

    def on_direct(msg, k, rx_ns):
        if first_in("direct", "batch", msg):
            handler(msg, k, rx_ns)

    def on_batch(msg, k, rx_ns):
        for m in expand(msg):
            if first_in("batch", "direct", m):
                handler(m, vkey(m.vehicle_id), rx_ns)

    subs[0].undeclare()
    return [subscribe_typed(session, key, cls, on_direct, counter),
            subscribe_typed(session, bkey, bcls, on_batch, counter)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str, interval_s: float = 0.02) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


SERVICE_OF_COMMAND = {"record": "recorder"}


class Bus:
    def __init__(self, log_dir: Path, prefix: str = "lbcs/test") -> None:
        self.log_dir = log_dir
        self.keys = Keys(prefix)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = open_session(SessionConfig(mode="peer", listen=(self.endpoint,)))
        self.procs: dict[str, subprocess.Popen] = {}
        self.alive: dict[str, int] = {}
        self._lock = threading.Lock()
        self._subs: list = []
        self._live = self.session.liveliness().declare_subscriber(
            self.keys.alive_all, self._on_alive, history=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).split("/")[-2]
        with self._lock:
            delta = 1 if sample.kind == zenoh.SampleKind.PUT else -1
            self.alive[name] = self.alive.get(name, 0) + delta

    def is_alive(self, name: str) -> bool:
        with self._lock:
            return self.alive.get(name, 0) > 0

    def args(self) -> list[str]:
        return ["--connect", self.endpoint, "--prefix", self.keys.prefix]

    def spawn(self, name: str, *argv: str, wait: bool = True, timeout_s: float = 60.0) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "ab")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        log.close()
        self.procs[name] = proc
        service = SERVICE_OF_COMMAND.get(argv[0], argv[0])
        if wait:
            wait_for(lambda: self.is_alive(service) or proc.poll() is not None, timeout_s,
                     f"{name} to declare its liveliness token")
            assert proc.poll() is None, f"{name} exited with {proc.returncode}:\n{self.log(name)}"
        return proc

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace")[-4000:] if path.exists() else ""

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> int:
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise AssertionError(f"{name} did not exit within {timeout_s} s of signal {sig}:\n{self.log(name)}")

    def subscribe(self, key: str, cls: type, handler) -> RejectCounter:
        counter = RejectCounter()
        self._subs.extend(subscribe_vehicles(self.session, self.keys, key, cls, handler, counter))
        return counter

    def publisher(self, key: str, cls: type) -> Publisher:
        return Publisher(self.session, key, cls)

    def put_raw(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def close(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for sub in self._subs:
            sub.undeclare()
        self._live.undeclare()
        self.session.close()


class Latest:
    """Keeps the latest message per key and every message in order (thread-safe)."""

    def __init__(self) -> None:
        self.by_key: dict[str, object] = {}
        self.all: list[tuple[str, object, int]] = []
        self._lock = threading.Lock()

    def __call__(self, msg, key: str, rx_ns: int) -> None:
        with self._lock:
            self.by_key[key] = msg
            self.all.append((key, msg, rx_ns))

    def snapshot(self) -> list[tuple[str, object, int]]:
        with self._lock:
            return list(self.all)

    def last(self, key: str):
        with self._lock:
            return self.by_key.get(key)


def assert_no_motion_on_stale_commands(poses: Latest, cmds: Latest, context: str = "", timeout_ns: int | None = None):
    """Every pose whose vehicle moved had a command for it stamped at most twice the timeout (by
    default the short mission's ``live.command_timeout_s``) before it, as docs/interfaces.md
    bounds it: a command is taken only if no older than the timeout on arrival, and lapses the
    timeout after its receipt. (Received at once, it would lapse one timeout after its stamp;
    but at x5 the 10 ms of a loaded bus are 50 ms of the plant's clock.) Plus one physics step."""
    if timeout_ns is None:
        from interfaces.scenario import load_scenario
        timeout_ns = round(load_scenario(SHORT).live.command_timeout_s * 1e9)
    cmd_stamps: dict[str, list[int]] = {}
    holds: dict[str, list[int]] = {}
    all_cmds = cmds.snapshot()
    for _, c, _ in all_cmds:
        (holds if c.hold else cmd_stamps).setdefault(c.vehicle_id, []).append(c.stamp_ns)
    for vid in cmd_stamps:
        cmd_stamps[vid].sort()
    import bisect
    all_poses = poses.snapshot()
    for _, p, rx in all_poses:
        if p.v_m_s == 0.0 and p.w_rad_s == 0.0:
            continue
        stamps = cmd_stamps.get(p.vehicle_id, [])
        k = bisect.bisect_right(stamps, p.stamp_ns)
        if not (k > 0 and p.stamp_ns - stamps[k - 1] <= 2 * timeout_ns + 10_000_000):
            raise AssertionError(
                f"{p.vehicle_id} moving at t = {p.stamp_ns * 1e-9:.2f} s on a stale command ({len(stamps)} "
                f"commands seen, the last at {stamps[-1] * 1e-9 if stamps else 0:.2f} s; "
                f"{len(holds.get(p.vehicle_id, []))} holds; {context})\n"
                + _around(p, rx, all_poses, all_cmds))


def _around(p, rx_ns: int, all_poses, all_cmds) -> str:
    """What the observer saw of that vehicle around the instant (stamps and receipt times)."""
    near = 400_000_000
    lines = [f"the pose: seq {p.seq}, v {p.v_m_s:.3g} m/s, w {p.w_rad_s:.3g} rad/s; rx: received, wall ms from "
             "the pose's receipt"]
    lines += [f"  pose  t = {m.stamp_ns * 1e-9:8.3f}  v = {m.v_m_s:9.2e}  w = {m.w_rad_s:9.2e}  rx = {(r - rx_ns) * 1e-6:+9.1f}"
              for _, m, r in all_poses if m.vehicle_id == p.vehicle_id and abs(r - rx_ns) < near][:80]
    lines += [f"  cmd   t = {m.stamp_ns * 1e-9:8.3f}  v = {m.v_m_s:6.3f}  hold = {m.hold}  rx = {(r - rx_ns) * 1e-6:+9.1f}"
              for _, m, r in all_cmds if m.vehicle_id == p.vehicle_id and abs(r - rx_ns) < near][:80]
    return "\n".join(lines)


def vehicles_scenario(directory: Path, ids: list[str]) -> str:
    """The default scenario with the vehicles ``ids`` (5 m apart on a line): a mission for a
    bridge or plant started by hand, path as text."""
    import tomllib

    import tomli_w

    root = Path(__file__).resolve().parents[1]
    data = tomllib.loads((root / "services" / "default_scenario.toml").read_text(encoding="utf-8"))
    data["vehicles"] = {"ids": list(ids), "poses": [[5.0 * i, -30.0, 0.0] for i in range(len(ids))]}
    path = directory / f"scenario-{'-'.join(ids)}.toml"
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return str(path)


# -- scenarios and docs --------------------------------------------------------------------------
SHORT = ROOT / "scenarios" / "short_mission.toml"
MAV_SHORT = ROOT / "scenarios" / "mavlink_short.toml"


def poses_arg(scenario) -> str:
    """``--poses=...`` for mavsim: the scenario's start poses."""
    return "--poses=" + ";".join(f"{x!r},{y!r},{t!r}" for x, y, t in scenario.poses.tolist())


def near_mission(directory: Path) -> str:
    """short_mission with the landmark and target close by: a wall-time run of ~20 s."""
    import tomllib

    import tomli_w

    data = tomllib.loads(SHORT.read_text(encoding="utf-8"))
    data["landmarks"] = [{"x": 8.0, "y": 3.0, "r": 4.0}]
    data["target"] = {"x": 14.0, "y": 3.0, "r": 3.0}
    data["simulation"]["t_end"] = 90.0
    path = directory / "near_mission.toml"
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return str(path)


def doc_python_block(doc: str, name: str, max_lines: int | None = None) -> str:
    """The python block of ``docs/<doc>`` that is the file ``name`` (it starts with its docstring)."""
    import re

    text = (ROOT / "docs" / doc).read_text(encoding="utf-8")
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, flags=re.S) if b.startswith(f'"""{name}')]
    assert len(blocks) == 1, f"docs/{doc} should hold one python block that is {name}"
    if max_lines is not None:
        assert len(blocks[0].splitlines()) <= max_lines, f"{name}: {len(blocks[0].splitlines())} lines"
    return blocks[0]


def start_system(bus, *, lockstep: bool = False, speedup: float = 10.0, scenario: str = str(SHORT),
                 mission_args: tuple[str, ...] = (), plant_args: tuple[str, ...] = ()) -> None:
    """mission, plant and controller on ``bus``, on simulated time."""
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", scenario, *common, *mission_args)
    plant = ["plant", *common, "--speedup", str(speedup), "--start-paused", *plant_args]
    bus.spawn("plant", *plant, *(["--lockstep"] if lockstep else []))
    bus.spawn("controller", "controller", *common, *(["--lockstep"] if lockstep else []))


# -- lbcs up and other whole commands -----------------------------------------------------------
def lbcs_up(tmp_path: Path, prefix: str, *argv: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    """``lbcs up ...`` on a free port (``proc.endpoint``), its logs and JSON summary in ``tmp_path``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", *argv, "--prefix", prefix, "--listen", endpoint,
         "--log-dir", str(tmp_path / "logs"), "--json", str(tmp_path / "summary.json")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    proc.endpoint = endpoint  # type: ignore[attr-defined]
    return proc


@contextmanager
def watching(endpoint: str, key: str, cls: type):
    """A session connected to ``endpoint`` keeping the latest ``cls`` on ``key`` (``latest.last(key)``)."""
    session = open_session(SessionConfig(connect=(endpoint,)))
    latest = Latest()
    sub = subscribe_typed(session, key, cls, latest, RejectCounter())
    try:
        yield latest
    finally:
        sub.undeclare()
        session.close()


def service_pid(service: str, prefix: str) -> int | None:
    """The pid of the ``lbcs SERVICE`` process started with ``--prefix PREFIX``, if one runs."""
    out = subprocess.run(["pgrep", "-f", f"services.cli {service} .*--prefix {prefix}( |$)"],
                         capture_output=True, text=True).stdout.split()
    return int(out[0]) if out else None


def finish(proc: subprocess.Popen, timeout_s: float = 400) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of a process given ``timeout_s`` to end (then interrupted)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        raise AssertionError(f"did not finish in {timeout_s} s:\n{out}\n{err}")
    return proc.returncode, out, err


# -- an injected transport for unit tests of the plant port and driver ---------------------------
class FakeService:
    """What the plant port and driver use of a Service, without a bus: ``sent`` holds every
    (key, message) published, ``handlers`` every subscription's callback by key."""

    def __init__(self, prefix: str = "lbcs/test") -> None:
        import argparse
        import logging

        self.keys = Keys(prefix)
        self.rejects = RejectCounter(logging.getLogger("test"))
        self.log = logging.getLogger("test")
        self.args = argparse.Namespace(stamp_tolerance=1.0)
        self.stop = threading.Event()
        self.sent: list[tuple[str, object]] = []
        self.handlers: dict[str, object] = {}
        self.detail, self.rate_hz, self.clock = "", 0.0, None
        self.instance, self.beats = "test-1", 0

    def beat(self) -> None:
        self.beats += 1

    def publisher(self, key: str, cls: type) -> "FakePublisher":
        return FakePublisher(self, key, cls)

    def subscribe(self, key: str, cls: type, handler) -> None:
        self.handlers[key] = handler


class FakePublisher:
    def __init__(self, svc: FakeService, key: str, cls: type) -> None:
        self.svc, self.key, self.cls = svc, key, cls

    def put(self, msg) -> None:
        self.svc.sent.append((self.key, msg))

    def publish(self, msg=None, **fields) -> None:
        self.put(self.cls(seq=0, **fields))


# -- the fuzzing budget ---------------------------------------------------------------------------
FUZZ_SHARE = {"quick": 20, "deep": 1}  # LBCS_FUZZ: the examples run are n / this


def fuzz_examples(n: int) -> int:
    """Hypothesis examples for a fuzz test whose deep budget is ``n``: a fifth of them (at least
    100) in the whole suite as CI runs it; a twentieth in the quick loop, ``LBCS_FUZZ=quick``,
    which ``./test.sh`` sets when given a subset of the tests; all of them with
    ``LBCS_FUZZ=deep`` (the soak: ``LBCS_FUZZ=deep ./test.sh tests/unit/interfaces``, ~8 min of
    CPU, run before a release and after any change to the codec or the scenario loader)."""
    return max(100, n // FUZZ_SHARE.get(os.environ.get("LBCS_FUZZ", ""), 5))


# -- mavsim in its own process (the MAVLink tests, and the mixed swarms of the live ones) ---------
@contextmanager
def mavsim_process(*args: str, timeout: float = 40.0) -> Iterator[dict]:
    """Start ``python -m services.mavlink.mavsim --base-port 0 ARGS``; yield its ready info (with
    'proc'); always stop it (SIGTERM, then SIGKILL) and check it exited 0."""
    cmd = [sys.executable, "-m", "services.mavlink.mavsim", "--base-port", "0", *args]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    clean_exit = None
    try:
        deadline = time.monotonic() + timeout
        line = ""
        while not line:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or proc.poll() is not None:
                raise RuntimeError(f"mavsim did not start: rc={proc.poll()} {proc.stderr.read() if proc.poll() is not None else ''}")
            ready, _, _ = select.select([proc.stdout], [], [], remaining)
            if ready:
                line = proc.stdout.readline()
        info = json.loads(line)
        info["proc"] = proc
        yield info
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            # Beside busy loops a clean exit took more than 5 s (the test's mission had passed): a
            # slow stop is waited for; one that never comes still fails here.
            clean_exit = proc.wait(timeout=30)
            info["stderr"] = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        for f in (proc.stdout, proc.stderr):
            f.close()
    if clean_exit is not None:
        assert clean_exit == 0
