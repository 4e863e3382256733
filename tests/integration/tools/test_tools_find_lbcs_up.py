"""Every tool finds a running `lbcs up` with no flag; docs/tools.md runs as written against it;
two systems are told apart by prefix; Ctrl-C says how far the mission got; `--listen P` twice
in a row gets P.

One `lbcs up` (the default mission, real time, on a free port, the runtime files in a private
directory) serves the module; the tools run as separate processes with no --connect.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from interfaces import discovery
from interfaces.messages import Health
from interfaces.session import Publisher
from livebus import ROOT, free_port, wait_for

DOC = ROOT / "docs" / "tools.md"


class Up:
    """A running `lbcs up` and what it printed."""

    def __init__(self, runtime: Path, tmp: Path, port: int, *extra: str) -> None:
        self.env = {**os.environ, discovery.ENV_DIR: str(runtime), "PYTHONUNBUFFERED": "1"}
        self.summary = tmp / "summary.json"
        self.port = port
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "up", "--listen", f"tcp/127.0.0.1:{port}", "--json",
             str(self.summary), "--log-dir", str(tmp / "logs"), *extra],
            cwd=ROOT, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            stdin=subprocess.DEVNULL)
        self.out: list[str] = []
        self.err: list[str] = []
        for stream, sink in ((self.proc.stdout, self.out), (self.proc.stderr, self.err)):
            threading.Thread(target=lambda s=stream, k=sink: k.extend(iter(s.readline, "")), daemon=True).start()

    def wait_running(self, timeout_s: float = 180.0) -> str:
        wait_for(lambda: any("all services running" in ln for ln in self.out) or self.proc.poll() is not None,
                 timeout_s, "lbcs up to start every service")
        assert self.proc.poll() is None, "".join(self.out + self.err)
        return next(ln for ln in self.out if "all services running" in ln)

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise


def lbcs(env: dict[str, str], *argv: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, env=env, capture_output=True,
                          text=True, stdin=subprocess.DEVNULL, timeout=timeout_s)


@pytest.fixture(scope="module")
def up(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("up")
    # At x0.4 the default mission lasts 6 minutes: it must outlast this module's tests, which
    # beside 3 busy loops outlasted its 145 s at x1 (the system had ended and gone from discovery).
    system = Up(tmp / "runtime", tmp, free_port(), "--speedup", "0.4")
    try:
        system.wait_running()
        wait_for(lambda: any(ln.startswith("t=") for ln in system.out), 120, "the first progress line")
        yield system
    finally:
        system.stop(signal.SIGINT)


@pytest.mark.integration
def test_every_command_finds_the_running_system_with_no_flag(up):
    (reg,) = discovery.running_systems(Path(up.env[discovery.ENV_DIR]))
    assert (reg.kind, reg.prefix, reg.endpoint, reg.pid) == ("up", "lbcs/default", f"tcp/127.0.0.1:{up.port}",
                                                             up.proc.pid)
    nodes = lbcs(up.env, "node", "list", "--json")
    assert nodes.returncode == 0, nodes.stderr
    assert {n["service"] for n in json.loads(nodes.stdout)["nodes"]} >= {"mission", "plant", "controller"}
    echo = lbcs(up.env, "topic", "echo", "vehicle/v2/cmd", "--count", "2", "--json", "--timeout", "20")
    assert echo.returncode == 0, echo.stderr
    msgs = [json.loads(line) for line in echo.stdout.splitlines()]
    assert [m["msg"]["vehicle_id"] for m in msgs] == ["v2", "v2"] and msgs[0]["via"] == "lbcs/default/vehicle/cmds"
    impair = lbcs(up.env, "impair", "--drop", "0.05")
    assert impair.returncode == 0 and "acknowledged by the mission" in impair.stdout, impair.stderr
    # the progress line shows what is in force (the next line after the change)
    wait_for(lambda: any("impaired: drop 0.05" in ln for ln in up.out[-5:]), 30, "the impairment on the progress line")
    assert lbcs(up.env, "impair", "--drop", "0").returncode == 0
    for ln in up.out:
        assert "Traceback" not in ln


@pytest.mark.integration
def test_a_recorder_started_by_hand_finds_it_too(up, tmp_path):
    from interfaces.recording import read_messages

    out = tmp_path / "by-hand.mcap"
    rec = subprocess.Popen([sys.executable, "-m", "services.cli", "record", "--out", str(out)], cwd=ROOT, env=up.env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    try:
        # it joined the system: its token is among the others
        def recorder_up() -> bool:
            r = lbcs(up.env, "node", "list", "--json")
            return r.returncode == 0 and "recorder" in {n["service"] for n in json.loads(r.stdout)["nodes"]}
        wait_for(recorder_up, 60, "the recorder in node list", interval_s=0.5)
    finally:
        rec.send_signal(signal.SIGINT)
        log, _ = rec.communicate(timeout=60)
    assert rec.returncode in (0, 130), log
    keys = {m.key for m in read_messages(out)}
    assert {"lbcs/default/plant/poses", "lbcs/default/mission/status"} <= keys, sorted(keys)


@pytest.mark.integration
def test_nothing_arrived_exits_1_saying_where_it_looked(up):
    for argv in (["topic", "echo", "plant/nobody/pose", "--timeout", "2"],
                 ["topic", "hz", "plant/nobody/pose", "--timeout", "2"],
                 ["topic", "info", "plant/nobody/x", "--timeout", "2"],
                 ["node", "list", "--prefix", "lbcs/nobody", "--connect", f"tcp/127.0.0.1:{up.port}",
                  "--timeout", "2"]):
        r = lbcs(up.env, *argv)
        assert r.returncode == 1, (argv, r.stdout, r.stderr)
        (line,) = r.stderr.strip().splitlines()
        assert "nobody" in line and "Traceback" not in r.stderr, line


def doc_commands() -> list[tuple[str, int]]:
    """Every `$ lbcs ...` line of docs/tools.md but `lbcs up`, with its documented exit code."""
    out = []
    for line in DOC.read_text().splitlines():
        m = re.match(r"^\$ (lbcs .*?)\s*(?:#\s*exit (\d+))?\s*$", line)
        if m and not m.group(1).startswith("lbcs up"):
            out.append((m.group(1), int(m.group(2) or 0)))
    return out


@pytest.mark.integration
def test_the_docs_commands_run_as_written(up):
    from concurrent.futures import ThreadPoolExecutor

    commands = doc_commands()
    assert len(commands) >= 12 and commands[0][0] == "lbcs topic echo plant/v0/pose --count 1"
    # The readers at once, as from several terminals (each waits on its own windows and counts);
    # `param set` then `param get` in the docs' order, as they change and read one value.
    def run(command: str) -> subprocess.CompletedProcess:
        return lbcs(up.env, *shlex.split(command)[1:])

    readers = [c for c in commands if not c[0].startswith("lbcs param")]
    params = [c for c in commands if c not in readers]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(run, [command for command, _ in readers]))
    results += [run(command) for command, _ in params]
    for (command, expected), r in zip(readers + params, results):
        argv = shlex.split(command)[1:]
        assert r.returncode == expected, f"{command}: exit {r.returncode}\n{r.stdout}\n{r.stderr}"
        assert "Traceback" not in r.stderr, f"{command}:\n{r.stderr}"
        if expected == 0:
            assert r.stdout.strip(), f"{command}: printed nothing\n{r.stderr}"
            if "--json" in argv:
                for line in r.stdout.splitlines():
                    json.loads(line)
        else:
            assert len(r.stderr.strip().splitlines()) == 1, f"{command}:\n{r.stderr}"
    first = lbcs(up.env, *shlex.split(commands[0][0])[1:])
    assert first.stdout.startswith("--- lbcs/default/plant/v0/pose  [Pose]"), first.stdout
    # `lbcs param set controller.beta 12` of the docs shows on the progress line
    wait_for(lambda: any("params beta=12" in ln for ln in up.out[-5:]), 30, "the parameter change on the progress line")
    assert any(re.search(r"~\d+ (s|min) left \(path \d+ m left at \d\.\d\d m/s\)", ln) for ln in up.out), up.out[-3:]


@pytest.mark.integration
def test_two_systems_are_told_apart_by_prefix(up, bus, monkeypatch):
    """A second system (a peer in this process under lbcs/b, registered as an lbcs up would be)."""
    monkeypatch.setenv(discovery.ENV_DIR, up.env[discovery.ENV_DIR])
    from interfaces.keys import Keys

    keys = Keys("lbcs/b")
    stop = threading.Event()
    pub = Publisher(bus.session, keys.health("fake"), Health)

    def beat() -> None:
        while not stop.wait(0.05):
            pub.publish(stamp_ns=time.time_ns(), service="fake", instance="one", state="running", received=0,
                        rejected=0, rejected_by_reason={}, rate_hz=20.0, detail="")

    threading.Thread(target=beat, daemon=True).start()
    try:
        with discovery.register("up", bus.endpoint, "lbcs/b"):
            both = lbcs(up.env, "topic", "list")
            assert both.returncode == 2, both.stderr
            (line,) = both.stderr.strip().splitlines()
            assert "2 systems are running" in line and "lbcs/default" in line and "lbcs/b" in line, line
            picked = lbcs(up.env, "topic", "list", "--prefix", "lbcs/b", "--json", "--window", "1")
            assert picked.returncode == 0, picked.stderr
            assert [t["key"] for t in json.loads(picked.stdout)["topics"]] == ["lbcs/b/health/fake"]
            default = lbcs(up.env, "topic", "echo", "mission/status", "--prefix", "lbcs/default", "--count", "1",
                           "--json", "--timeout", "20")
            assert default.returncode == 0 and json.loads(default.stdout)["type"] == "MissionStatus", default.stderr
        alone = lbcs(up.env, "node", "list", "--json")  # the second one gone: no flag needed again
        assert alone.returncode == 0 and json.loads(alone.stdout)["prefix"] == "lbcs/default", alone.stderr
    finally:
        stop.set()


@pytest.mark.integration
def test_ctrl_c_says_how_far_the_mission_got_and_listen_p_again_gets_p(up, tmp_path):
    runtime = Path(up.env[discovery.ENV_DIR])
    # a tool still connected when the run ends: the launcher's side closes first (TIME_WAIT on P)
    seen = tmp_path / "echo.out"
    with open(seen, "w") as sink:
        echo = subprocess.Popen([sys.executable, "-m", "services.cli", "topic", "echo", "mission/status"], cwd=ROOT,
                                env=up.env, stdout=sink, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    try:
        wait_for(lambda: seen.stat().st_size > 0, 90, "the echo to receive")  # 30 s ran out beside 3 busy loops
        rc = up.stop(signal.SIGINT)
    finally:
        echo.send_signal(signal.SIGINT)
        echo.wait(30)
    err = "".join(up.err)
    assert rc == 130, err
    assert "Traceback" not in err
    (line,) = [ln for ln in up.out if "mission aborted" in ln]
    assert re.match(r"lbcs up: mission aborted by the user \(Ctrl-C\) at t = \d+\.\d s, landmark \d/3, distance "
                    r"to target \d+\.\d\d m, min sep \d\.\d\d m, collisions 0", line), line
    summary = json.loads(up.summary.read_text())
    assert summary["state"] == "aborted" and "Ctrl-C" in summary["reason"]
    for name in ("mission_id", "mission_time_s", "landmark_index", "min_separation_m", "collisions", "missed_ticks",
                 "centroid_distance_m", "vehicle_distance_to_target_m", "arrival_radius_m"):
        assert summary[name] is not None, (name, summary)
    assert summary["mission_time_s"] > 1.0 and set(summary["vehicle_distance_to_target_m"]) == {f"v{i}" for i in range(6)}
    assert discovery.running_systems(runtime) == [] and not list(runtime.glob("*.json")), "runtime file left"

    again = Up(runtime, tmp_path, up.port)
    try:
        running = again.wait_running()
        assert f"on tcp/127.0.0.1:{up.port}," in running, running
        assert not any("is taken" in ln for ln in again.err), again.err
        (reg,) = discovery.running_systems(runtime)
        assert reg.endpoint == f"tcp/127.0.0.1:{up.port}"
    finally:
        rc = again.stop(signal.SIGTERM)
    assert rc == 130 and any("mission aborted by SIGTERM" in ln for ln in again.out), again.out + again.err
