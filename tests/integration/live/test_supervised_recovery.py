"""Issue 20 §4-§7 under `lbcs up`, real processes:

- a SIGSTOPped controller (alive, holding its sockets, doing nothing) is named and replaced by the
  watchdog, and a mission service killed with -9 carries its statistics over: the summary's
  min separation is the smallest the mission ever saw, and it says what was carried over;
- a replay of that run's recording onto a live run's prefix changes nothing there (the launcher
  warns), a run-time parameter change gives the live outcome and `lbcs report` the same arrival
  radius, a recording begun mid-mission is reported and re-run with a warning that it is partial;
- `lbcs replay --prefix P` moves every recorded key under P.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import Health, MissionStatus
from interfaces.scenario import load_scenario
from interfaces.session import SessionConfig, open_session, subscribe_typed
from livebus import ROOT, free_port, wait_for
from services.launch.watchdog import DEFAULT_WATCHDOG_S, Watchdog
from services.tools.analysis import MOVED_M
from sim_plant.analysis.arrival import scenario_arrival_radius_m

pytestmark = pytest.mark.integration

SHORT = str(ROOT / "scenarios" / "short_mission.toml")
SCN = load_scenario(SHORT)
CLI = [sys.executable, "-m", "services.cli"]


class Up:
    """`lbcs up` on its own endpoint, its output in files, its mission status followed."""

    def __init__(self, tmp: Path, prefix: str, *argv: str) -> None:
        self.tmp, self.prefix = tmp, prefix
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.out, self.err = open(tmp / "up.out", "w"), open(tmp / "up.err", "w")
        self.proc = subprocess.Popen(
            [*CLI, "up", SHORT, *argv, "--prefix", prefix, "--listen", self.endpoint,
             "--log-dir", str(tmp / "logs"), "--json", str(tmp / "summary.json")],
            cwd=ROOT, stdout=self.out, stderr=self.err, text=True)
        self.status: MissionStatus | None = None
        self.start_distance_m: float | None = None  # the centroid's distance to the target, first heard
        wait_for(lambda: self._log("controller").count("mission ") >= 1 or self.proc.poll() is not None, 120,
                 "the controller running")
        self.session = open_session(SessionConfig(mode="client", connect=(self.endpoint,)))
        self.sub = subscribe_typed(self.session, Keys(prefix).mission_status, MissionStatus, self._on_status,
                                   RejectCounter())
        # The launcher's watchdog rules, fed the same Health: whom it holds to --watchdog yet
        self.watchdog, self.instances = Watchdog(DEFAULT_WATCHDOG_S), {}
        self.health_sub = subscribe_typed(self.session, Keys(prefix).health_all, Health, self._on_health,
                                          RejectCounter())

    def _on_health(self, msg: Health, key: str, rx_ns: int) -> None:
        self.instances[msg.service] = msg.instance
        self.watchdog.on_health(msg.instance, msg.progress, time.monotonic())

    def wait_watched(self, service: str, timeout_s: float = 120.0) -> None:
        """Until the launcher's watchdog holds ``service`` to --watchdog, not to its start-up
        allowance (before, a stopped service is caught only after that allowance)."""
        def watched() -> bool:
            inst = self.instances.get(service)
            return inst is not None and self.watchdog.limit_s(inst) == self.watchdog.timeout_s
        wait_for(lambda: watched() or self.proc.poll() is not None, timeout_s, f"{service} watched")
        assert self.proc.poll() is None, self.stderr()

    def _on_status(self, msg: MissionStatus, key: str, rx_ns: int) -> None:
        if self.status is None or msg.mission_id == self.status.mission_id or msg.mission_id.endswith(
                self.prefix_run()):
            self.status = msg
            if self.start_distance_m is None:
                self.start_distance_m = msg.distance_to_target_m

    def prefix_run(self) -> str:
        return ""  # the first mission id seen is this run's (a replay starts later)

    def _log(self, name: str) -> str:
        path = self.tmp / "logs" / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def elapsed(self) -> float:
        return self.status.elapsed_s if self.status else 0.0

    def wait_elapsed(self, t_s: float, timeout_s: float = 180.0, still_running: bool = True) -> None:
        """Until the mission time reaches ``t_s`` (or the run ends: then, if ``still_running``, fail)."""
        wait_for(lambda: self.elapsed() >= t_s or self.proc.poll() is not None, timeout_s, f"mission time {t_s} s")
        if still_running:
            assert self.proc.poll() is None, self.stderr()

    def wait_moved(self, distance_m: float, timeout_s: float = 180.0) -> None:
        """Until the centroid's distance to the target has changed by ``distance_m`` since first
        heard (so the centroid, and some vehicle, moved at least that far)."""
        def moved() -> bool:
            s, d0 = self.status, self.start_distance_m
            return s is not None and d0 is not None and abs(d0 - s.distance_to_target_m) >= distance_m
        wait_for(lambda: moved() or self.proc.poll() is not None, timeout_s, f"the swarm to move {distance_m} m")
        assert self.proc.poll() is None, self.stderr()

    def pid(self, service: str) -> int | None:
        out = subprocess.run(["pgrep", "-f", f"services.cli {service} .*--prefix {self.prefix}( |$)"],
                             capture_output=True, text=True).stdout.split()
        return int(out[0]) if out else None

    def stderr(self) -> str:
        self.err.flush()
        return (self.tmp / "up.err").read_text(errors="replace")

    def finish(self, timeout_s: float = 400.0) -> dict:
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(30)
            raise AssertionError(f"lbcs up did not finish in {timeout_s} s:\n{self.stderr()}")
        finally:
            self.sub.undeclare()
            self.health_sub.undeclare()
            self.session.close()
        return json.loads((self.tmp / "summary.json").read_text())

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def run_a(tmp_path_factory):
    """A run whose controller is SIGSTOPped at t = 5 s and whose mission is killed at t >= 25 s,
    once the new controller ticks. (At 2x: while a controller is away the plant's time runs on
    with the swarm held, and a restart on a loaded machine takes seconds of wall time.)"""
    tmp = tmp_path_factory.mktemp("run_a")
    up = Up(tmp, "lbcs/recA", "--speedup", "2", "--watchdog", "3", "--record", str(tmp / "a.mcap"))
    try:
        up.wait_elapsed(5.0)
        up.wait_watched("controller")
        stopped = up.pid("controller")
        os.kill(stopped, signal.SIGSTOP)
        wait_for(lambda: up._log("controller").count("vehicles at") >= 2 or up.proc.poll() is not None, 120,
                 "a new controller ticking")
        up.wait_elapsed(max(25.0, up.elapsed() + 5.0))
        before = up.status.min_separation_m
        os.kill(up.pid("mission"), signal.SIGKILL)
        summary = up.finish()
    finally:
        up.kill()
    return {"summary": summary, "stderr": up.stderr(), "before": before, "stdout": (tmp / "up.out").read_text(),
            "mcap": tmp / "a.mcap", "stopped": stopped}


def test_a_hung_controller_is_replaced_and_a_restarted_mission_forgets_nothing(run_a):
    s, err = run_a["summary"], run_a["stderr"]
    assert s["state"] == "succeeded" and s["ended_by"] == "mission", (s, err)
    reasons = [(r["service"], r["reason"]) for r in s["restarts"]]
    assert any(svc == "controller" and why.startswith("watchdog: no progress") for svc, why in reasons), reasons
    assert ("mission", "killed by SIGKILL") in reasons, reasons
    assert "controller made no progress" in err, err
    with pytest.raises(ProcessLookupError):
        os.kill(run_a["stopped"], 0)  # the stopped one is gone, not left behind
    # The summary's min separation is the smallest the mission ever saw (before the kill too).
    assert s["min_separation_m"] <= run_a["before"] + 1e-9, (s["min_separation_m"], run_a["before"])
    # Each restart of the mission the launcher made, the mission counts (carried over). Beside other
    # work the 3 s watchdog may also replace a mission that was slow, not hung (CI: 2 restarts).
    mission_restarts = sum(svc == "mission" for svc, _ in reasons)
    assert s["mission_restarts"] == mission_restarts >= 1 and "min_separation_m" in s["carried_over"], (s, reasons)
    assert "missed_ticks" in s["carried_over"]


def test_a_replay_onto_a_live_run_changes_nothing_and_report_agrees(run_a, tmp_path):
    # x2, and each tool started on the run waited for before the next (each takes seconds of wall
    # time to start on a loaded machine, tens of mission seconds): the parameter set, a recorder
    # begun mid-mission, then the replay, all while the run goes on.
    up = Up(tmp_path, "lbcs/liveB", "--speedup", "2", "--record", str(tmp_path / "b.mcap"))
    replay = rec = None
    try:
        up.wait_elapsed(3.0)
        for _ in range(3):  # a controller the watchdog is replacing (a loaded machine) has no queryable yet
            param = subprocess.run([*CLI, "param", "set", "controller.beta", "12", "--prefix", up.prefix,
                                    "--connect", up.endpoint], cwd=ROOT, capture_output=True, text=True, timeout=60)
            if param.returncode == 0 or "no controller is running" not in param.stderr:
                break
        state = "ended" if up.proc.poll() is not None else "runs"
        assert param.returncode == 0, (f"{param.stdout}{param.stderr}lbcs up {state} at mission time "
                                       f"{up.elapsed():.1f} s\n{up.stderr()}")
        # The late recording must begin mid-mission to be partial: after the vehicles moved (a loaded
        # machine may hold them at the start while the watchdog replaces a controller).
        up.wait_moved(2 * MOVED_M)
        rec = subprocess.Popen([*CLI, "record", "--out", str(tmp_path / "c.mcap"), "--prefix", up.prefix,
                                "--connect", up.endpoint], cwd=ROOT, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        # The recording of run A, with its own (same-scenario) mission, onto this run's keys; begun
        # beside the late recorder, not after it: both start for seconds on a loaded machine, and
        # the run must outlast them (CI once saw it end first).
        replay = subprocess.Popen([*CLI, "replay", str(run_a["mcap"]), "--prefix", up.prefix, "--connect",
                                   up.endpoint, "--start", "10", "--end", "15", "--sync-timeout", "0"], cwd=ROOT,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_for(lambda: (tmp_path / "c.mcap").exists() or rec.poll() is not None, 60, "the late recorder")
        assert rec.poll() is None and up.proc.poll() is None, \
            f"the run ended before the late recorder began\n{up.stderr()}"
        assert replay.wait(120) == 0
        assert up.proc.poll() is None, \
            f"the run ended before the replay did (mission time {up.elapsed():.1f} s)\n{up.stderr()}"
        up.wait_elapsed(up.elapsed() + 3.0, still_running=False)
        rec.send_signal(signal.SIGINT)
        rec.wait(30)
        summary = up.finish()
    finally:
        up.kill()
        for p in (replay, rec):
            if p is not None and p.poll() is None:
                p.kill()
    err = up.stderr()
    assert summary["state"] == "succeeded", (summary, err)
    assert summary["foreign_missions"], summary  # run A's statuses came in, and were not taken
    assert "of another mission or run" in err, err
    assert summary["collisions"] == 0 and summary["min_separation_m"] >= 2 * SCN.geometry.r_v
    assert summary["arrival_radius_m"] != pytest.approx(scenario_arrival_radius_m(SCN))  # beta changed it
    report = subprocess.run([*CLI, "report", str(tmp_path / "b.mcap"), "--json", str(tmp_path / "b.json"),
                             "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stderr
    b = json.loads((tmp_path / "b.json").read_text())
    assert b["arrival_radius_m"] == pytest.approx(summary["arrival_radius_m"], abs=1e-9)
    assert not b["partial"]
    held = b["applied_speeds"]
    assert held["most_held_vehicle"] is None or held["most_held_fraction"] > 0
    partial = subprocess.run([*CLI, "report", str(tmp_path / "c.mcap"), "--json", str(tmp_path / "c.json"),
                              "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert "a partial run" in partial.stderr, partial.stderr
    assert json.loads((tmp_path / "c.json").read_text())["partial"] is True
    rerun = subprocess.run([*CLI, "rerun", str(tmp_path / "c.mcap")], cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
    assert "a partial run" in rerun.stderr, rerun.stderr


def test_replay_prefix_moves_every_recorded_key(run_a, bus):
    got: dict[str, int] = {"lbcs/recA": 0, "lbcs/moved": 0}
    lock = threading.Lock()

    def counter(prefix):
        def on(sample):
            with lock:
                got[prefix] += 1
        return on

    subs = [bus.session.declare_subscriber(f"{p}/**", counter(p)) for p in got]
    try:
        proc = subprocess.run([*CLI, "replay", str(run_a["mcap"]), "--prefix", "lbcs/moved", *bus.args()[:2],
                               "--end", "5", "--wait-subscribers", "5", "--sync-timeout", "0"],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        sent = int(re.search(r"replayed (\d+) messages", proc.stderr).group(1))
        assert sent > 0, proc.stderr
        wait_for(lambda: got["lbcs/moved"] >= sent, 10, f"the {sent} messages on the moved keys ({got})")
        time.sleep(0.5)
    finally:
        for sub in subs:
            sub.undeclare()
    assert got["lbcs/recA"] == 0, got
