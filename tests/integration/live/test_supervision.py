"""`lbcs up` as a supervisor, and on a busy machine: real processes, the README's command.

- a service killed with -9 is restarted with backoff and the mission completes; the restart and
  its reason are in the final JSON summary; a recorder is restarted into a new file;
- ``--no-respawn`` keeps the old behaviour: the run ends, naming the dead service;
- with three busy loops beside it (started and stopped here), the short mission and the default
  mission of ``./run.sh`` still succeed: the run slows down, the speed-up achieved is reported.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from interfaces.recording import read_messages
from interfaces.keys import Keys
from interfaces.messages import MissionStatus
from livebus import ROOT, SHORT as LIVE_SHORT, finish, lbcs_up, service_pid, wait_for, watching

pytestmark = pytest.mark.integration

SHORT = str(LIVE_SHORT)


def up(tmp_path: Path, prefix: str, *argv: str) -> subprocess.Popen:
    """``lbcs up ... --quiet`` on a port of its own (livebus.lbcs_up)."""
    return lbcs_up(tmp_path, prefix, *argv, "--quiet")


def test_a_killed_controller_is_restarted_and_the_mission_completes(tmp_path):
    prefix = "lbcs/sup1"
    proc = up(tmp_path, prefix, SHORT, "--speedup", "5", "--record", str(tmp_path / "s.mcap"))
    try:
        key = Keys(prefix).mission_status
        with watching(proc.endpoint, key, MissionStatus) as status:
            def mission_time() -> float:
                st = status.last(key)
                return st.elapsed_s if st is not None else -1.0

            wait_for(lambda: mission_time() > 10.0 or proc.poll() is not None, 120, "well into the mission")
            os.kill(service_pid("controller", prefix), signal.SIGKILL)
            killed_at = mission_time()
            # the restarted controller drives the mission on (and the recorder records it)
            wait_for(lambda: mission_time() > killed_at + 5.0 or proc.poll() is not None, 120, "the mission going on")
            wait_for(lambda: service_pid("record", prefix) is not None, 30, "the recorder")
            os.kill(service_pid("record", prefix), signal.SIGKILL)
        rc, out, err = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert rc == 0 and summary["state"] == "succeeded", (out, err, summary)
    reasons = {(r["service"], r["reason"]) for r in summary["restarts"]}
    assert ("controller", "killed by SIGKILL") in reasons and ("recorder", "killed by SIGKILL") in reasons
    assert "controller killed by SIGKILL; restarting" in err
    log = (tmp_path / "logs" / "controller.log").read_text()
    assert log.count("mission short_mission") >= 2, "the controller did not come back"
    # The first recording was cut by the kill; the new one is whole and has the rest of the run.
    assert len(summary["recordings"]) == 2
    second = Path(summary["recordings"][1])
    assert second.exists() and len(list(read_messages(second))) > 100


def test_no_respawn_ends_the_run_naming_the_dead_service(tmp_path):
    prefix = "lbcs/sup2"
    proc = up(tmp_path, prefix, SHORT, "--speedup", "5", "--no-respawn")
    try:
        wait_for(lambda: service_pid("plant", prefix) is not None and
                 (tmp_path / "logs" / "controller.log").exists() and
                 b"mission " in (tmp_path / "logs" / "controller.log").read_bytes(), 90, "the system running")
        os.kill(service_pid("plant", prefix), signal.SIGKILL)
        rc, out, err = finish(proc, 60)
    finally:
        if proc.poll() is None:
            proc.kill()
    summary = json.loads((tmp_path / "summary.json").read_text())
    # The launcher ended the run: the mission was aborted (its own outcome's word), exit code 1.
    assert rc == 1 and summary["state"] == "aborted" and "plant killed by SIGKILL" in summary["reason"], summary
    assert summary["ended_by"] == "launcher"


@contextmanager
def busy_loops(n: int = 3):
    """The machine made busy, as `shared/tools/loaded.sh` does: n CPU-bound processes."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for h in hogs:
            h.kill()
        for h in hogs:
            h.wait()


LOADED_RUNS = {"short_mission": SHORT, "run_sh_default": None}


@pytest.fixture(scope="module")
def loaded_runs(tmp_path_factory) -> dict[str, tuple[int, str, str, dict]]:
    """What `./run.sh` runs (`lbcs up --speedup 5`), on its default scenario and on the short
    mission, both at once beside three busy loops on the two cores (one set of busy loops for
    both: each is also the other's load)."""
    from concurrent.futures import ThreadPoolExecutor

    tmps = {name: tmp_path_factory.mktemp(f"loaded-{name}") for name in LOADED_RUNS}
    with busy_loops(3):
        procs = {name: up(tmps[name], f"lbcs/load{k}", *([scn] if scn else []), "--speedup", "5")
                 for k, (name, scn) in enumerate(LOADED_RUNS.items())}
        with ThreadPoolExecutor(len(procs)) as pool:
            done = {name: pool.submit(finish, proc, 600) for name, proc in procs.items()}
            results = {name: f.result() for name, f in done.items()}
    return {name: (*results[name], json.loads((tmps[name] / "summary.json").read_text())) for name in LOADED_RUNS}


@pytest.mark.parametrize("name", list(LOADED_RUNS))
def test_a_loaded_machine_slows_the_mission_down_and_never_fails_it(loaded_runs, name):
    rc, out, err, summary = loaded_runs[name]
    assert rc == 0 and summary["state"] == "succeeded", (out, err, summary)
    assert "achieved" in out and 0 < summary["speedup_achieved"] <= 5.0 * 1.05, summary
    assert summary["restarts"] == []
    print(f"\nunder load: asked 5x, achieved {summary['speedup_achieved']:.2f}x, "
          f"{summary['wall_time_s']:.1f} s wall, missed ticks {summary['missed_ticks']}")


def test_other_commands_find_a_local_lbcs_up_with_no_flags(tmp_path):
    """`lbcs up` listens on its stated default endpoint and prints it; `lbcs impair` with no
    --connect reaches it and is acknowledged; Ctrl-C then stops the run in order."""
    import socket

    def port_free() -> bool:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", 7447))
                return True
            except OSError:
                return False

    wait_for(port_free, 120, "port 7447 to be free (another lbcs up on this machine)")
    prefix = "lbcs/stated"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", SHORT, "--speedup", "2", "--prefix",
                             prefix, "--log-dir", str(tmp_path / "logs")], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        deadline = time.monotonic() + 120
        while "all services running" not in line and time.monotonic() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
        assert "on tcp/127.0.0.1:7447" in line, line
        imp = subprocess.run([sys.executable, "-m", "services.cli", "impair", "--prefix", prefix, "--xi", "0.1"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert imp.returncode == 0 and "acknowledged by the mission" in imp.stdout, imp.stdout + imp.stderr
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
