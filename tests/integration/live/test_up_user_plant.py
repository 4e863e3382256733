"""``lbcs up --plant MODULE:FACTORY``: a user's plant backend under the supervisor, run from the
docs as written: the real-time example on wall time, the stepping example on simulated time
(lockstep, and a speed-up with its plant killed and restarted mid-run). Real processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from interfaces.keys import Keys
from interfaces.messages import MissionStatus
from livebus import ROOT, doc_python_block, finish, lbcs_up, near_mission, service_pid, wait_for, watching

pytestmark = pytest.mark.integration


@pytest.fixture
def user_modules(tmp_path):
    """Both examples of docs/plant_backends.md as importable files, and the environment to find them."""
    (tmp_path / "my_rovers.py").write_text(doc_python_block("plant_backends.md", "my_rovers.py", 32), encoding="utf-8")
    (tmp_path / "my_sim.py").write_text(doc_python_block("plant_backends.md", "my_sim.py"), encoding="utf-8")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}


def summary_of(tmp_path) -> dict:
    return json.loads((tmp_path / "summary.json").read_text())


def test_the_examples_import_nothing_from_zenoh(user_modules):
    code = ("import sys, my_rovers, my_sim; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'services.core')); print(bad)")
    out = subprocess.run([sys.executable, "-c", code], env=user_modules, cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stderr


@pytest.mark.timeout(240)
def test_a_real_time_backend_runs_a_mission_on_wall_time(tmp_path, user_modules):
    proc = lbcs_up(tmp_path, "lbcs/userrt", near_mission(tmp_path), "--plant", "my_rovers:Rovers",
                   env=user_modules)
    rc, out, err = finish(proc, 200)
    summary = summary_of(tmp_path)
    assert rc == 0 and summary["state"] == "succeeded", (out, err)
    assert "with plant backend my_rovers:Rovers (wall time)" in out
    assert "t=" in out and "landmark" in out  # the progress lines
    assert summary["speedup_asked"] is None and summary["collisions"] == 0  # wall time: no speed-up
    plant_log = (tmp_path / "logs" / "plant.log").read_text()
    assert "on backend my_rovers:Rovers, in the backend's own real time" in plant_log
    mission_log = (tmp_path / "logs" / "mission.log").read_text()
    assert "--sim-time" not in mission_log  # every service on wall time


def test_a_real_time_backend_is_refused_simulated_time(tmp_path, user_modules):
    for extra in (["--lockstep"], ["--speedup", "3"]):
        proc = lbcs_up(tmp_path, "lbcs/userno", "--plant", "my_rovers:Rovers", *extra, env=user_modules)
        rc, out, err = finish(proc, 60)
        assert rc == 2 and "need a backend that steps" in err and "Traceback" not in err, err
    proc = lbcs_up(tmp_path, "lbcs/userno", "--plant", "my_rovers:Nothing", env=user_modules)
    rc, out, err = finish(proc, 60)
    assert rc == 2 and "has no callable 'Nothing'" in err


@pytest.mark.timeout(240)
def test_a_stepping_backend_runs_in_lockstep_as_fast_as_the_loop_allows(tmp_path, user_modules):
    proc = lbcs_up(tmp_path, "lbcs/userls", near_mission(tmp_path), "--plant", "my_sim:Unicycles",
                   "--lockstep", "--speedup", "0", env=user_modules)
    rc, out, err = finish(proc, 200)
    summary = summary_of(tmp_path)
    assert rc == 0 and summary["state"] == "succeeded", (out, err)
    assert "with plant backend my_sim:Unicycles (simulated time)" in out
    plant_log = (tmp_path / "logs" / "plant.log").read_text()
    assert "on backend my_sim:Unicycles, physics 100 Hz, poses 50 Hz, lockstep" in plant_log
    assert summary["missed_ticks"] == 0  # lockstep: every tick computed on its poses


@pytest.mark.timeout(300)
def test_a_stepping_backend_is_supervised_and_resumes_where_its_vehicles_are(tmp_path, user_modules):
    prefix = "lbcs/userkill"
    proc = lbcs_up(tmp_path, prefix, near_mission(tmp_path), "--plant", "my_sim:Unicycles", "--speedup", "2",
                   env=user_modules)
    try:
        with watching(proc.endpoint, Keys(prefix).mission_status, MissionStatus) as status:
            # well into the mission: the vehicles have moved, the mission knows poses to resume from
            wait_for(lambda: proc.poll() is not None or (s := status.last(Keys(prefix).mission_status)) is not None
                     and s.elapsed_s > 4.0, 150, "mission time past 4 s")
            moved_at = status.last(Keys(prefix).mission_status)
        pid = service_pid("plant", prefix)
        assert pid is not None and proc.poll() is None, proc.communicate() if proc.poll() is not None else ""
        os.kill(pid, signal.SIGKILL)
        rc, out, err = finish(proc, 250)
    finally:
        if proc.poll() is None:
            proc.kill()
    summary = summary_of(tmp_path)
    assert rc == 0 and summary["state"] == "succeeded", (out, err)
    assert "plant killed by SIGKILL; restarting" in err
    assert [r["service"] for r in summary["restarts"]] == ["plant"]
    plant_log = (tmp_path / "logs" / "plant.log").read_text()
    assert "resuming from the mission's last poses" in plant_log
    assert summary["speedup_asked"] == 2.0 and summary["speedup_achieved"] is not None
    assert summary["mission_time_s"] > moved_at.elapsed_s  # simulated time went on from there
