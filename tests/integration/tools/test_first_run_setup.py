"""The first-run setup (scripts/ensure-venv.sh, behind ./run.sh and ./test.sh) under Ctrl-C.

The real script runs on a copy of the checkout's scripts with a fake ``python3`` first on PATH:
its ``-m venv`` makes a venv whose ``python -m pip`` is a slow fake pip (one Python process that
ignores SIGINT when started in the background, as the real one does), so the test needs no
network and takes seconds. Ctrl-C is what a terminal sends: SIGINT to the whole foreground
process group.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from livebus import ROOT, wait_for

FAKE = textwrap.dedent('''
    """Stands in for python3 (as the fake on PATH) and for the venv's python (FAKE_ROLE=venv)."""
    import os, sys, time
    log = os.environ["FAKE_LOG"]
    def note(text):
        with open(log, "a") as f:
            f.write(text + "\\n")
    args = sys.argv[1:]
    if args[:2] == ["-m", "venv"]:
        target = args[-1]
        os.makedirs(os.path.join(target, "bin"), exist_ok=True)
        py = os.path.join(target, "bin", "python")
        with open(py, "w") as f:
            f.write(f"#!/bin/sh\\nFAKE_ROLE=venv exec {sys.executable} {os.path.abspath(__file__)} \\"$@\\"\\n")
        os.chmod(py, 0o755)
        note(f"venv {target}")
    elif args[:2] == ["-m", "pip"]:
        note(f"pip {os.getpid()} {' '.join(args[2:])}")
        time.sleep(float(os.environ.get("FAKE_PIP_S", "0")))
        note(f"pip {os.getpid()} done")
    sys.exit(0)
''')


def setup_checkout(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A checkout with the real scripts and a fake python3 first on PATH."""
    root = tmp_path / "checkout"
    (root / "scripts").mkdir(parents=True)
    for name in ("run.sh", "test.sh"):
        shutil.copy(ROOT / name, root / name)
    shutil.copy(ROOT / "scripts" / "ensure-venv.sh", root / "scripts" / "ensure-venv.sh")
    (root / "pyproject.toml").write_text('[project]\nname = "x"\nversion = "0"\n')
    fake = tmp_path / "fake_python.py"
    fake.write_text(FAKE)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").write_text(f"#!/bin/sh\nexec {sys.executable} {fake} \"$@\"\n")
    (bin_dir / "python3").chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "FAKE_LOG": str(tmp_path / "fake.log")}
    (tmp_path / "fake.log").write_text("")
    return root, env


def pips(tmp_path: Path) -> dict[int, bool]:
    """pid -> finished, of every fake pip started so far."""
    seen: dict[int, bool] = {}
    for line in (tmp_path / "fake.log").read_text().splitlines():
        if line.startswith("pip "):
            pid = int(line.split()[1])
            seen[pid] = seen.get(pid, False) or line.endswith(" done")
    return seen


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"


def start(root: Path, env: dict[str, str], script: str, pip_s: float) -> subprocess.Popen:
    return subprocess.Popen(["sh", str(root / script)], cwd=root, env={**env, "FAKE_PIP_S": str(pip_s)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


@pytest.mark.integration
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads process states from /proc")
def test_ctrl_c_stops_pip_and_the_next_run_builds_a_sound_venv(tmp_path):
    root, env = setup_checkout(tmp_path)
    venv = root / ".venv"
    proc = start(root, env, "run.sh", pip_s=120)
    wait_for(lambda: pips(tmp_path), 30, "the setup to start pip")
    (pip_pid,) = pips(tmp_path)
    assert alive(pip_pid)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal does
    out, err = proc.communicate(timeout=30)
    assert proc.returncode != 0, err
    wait_for(lambda: not alive(pip_pid), 10, "pip to stop with the setup")
    assert "interrupted: pip stopped" in err, err
    assert not (venv / ".installed").exists() and (venv / ".installing").exists()
    assert not (root / ".venv.lock").exists()

    again = start(root, env, "scripts/ensure-venv.sh", pip_s=0)
    out, err = again.communicate(timeout=60)
    assert again.returncode == 0, err
    assert "did not finish: building it afresh" in err, err
    assert (venv / ".installed").exists() and not (venv / ".installing").exists()
    assert all(pips(tmp_path)[pid] for pid in pips(tmp_path) if pid != pip_pid)  # every later pip ran to its end
    log = (tmp_path / "fake.log").read_text()
    assert log.count("venv ") == 2, log  # built afresh, not reused

    # ready: a third run installs nothing
    before = len(pips(tmp_path))
    third = start(root, env, "scripts/ensure-venv.sh", pip_s=0)
    assert third.wait(30) == 0 and len(pips(tmp_path)) == before


@pytest.mark.integration
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads process states from /proc")
def test_a_second_setup_waits_for_the_first_instead_of_a_second_pip(tmp_path):
    root, env = setup_checkout(tmp_path)
    first = start(root, env, "scripts/ensure-venv.sh", pip_s=1.5)
    wait_for(lambda: pips(tmp_path), 30, "the first setup to start pip")
    second = start(root, env, "scripts/ensure-venv.sh", pip_s=0)
    deadline = time.monotonic() + 60
    while first.poll() is None and time.monotonic() < deadline:
        assert len(pips(tmp_path)) <= 2, "two pips at once"  # the first's two steps, one after the other
        running = [p for p, done in pips(tmp_path).items() if not done]
        assert len(running) <= 1, running
        time.sleep(0.05)
    assert first.wait(30) == 0
    out, err = second.communicate(timeout=60)
    assert second.returncode == 0 and "another setup" in err, err
    assert len(pips(tmp_path)) == 2, "the second setup installed again"  # it found the venv ready
