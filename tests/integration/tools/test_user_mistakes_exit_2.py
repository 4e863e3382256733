"""No traceback for any user mistake: every command given each class of mistake prints one line
on stderr naming what and where, and exits 2 (services/core/exit_codes.py EXIT_USAGE).

The whole matrix (every command that opens a session x every class of mistake) runs through the
console script's entry point, ``services.cli.main``, in this process: an exception escaping it
is exactly what the interpreter would print as a traceback. One case of every class also runs as
the real ``lbcs`` process, to see what a user sees (a process costs about a second of CPU: the
full matrix as processes would take minutes of the suite's budget).
"""

from __future__ import annotations

import contextlib
import io
import signal
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from interfaces.codec import encode
from interfaces.keys import Keys
from interfaces.messages import Mission
from interfaces.recording import McapRecorder
from interfaces.scenario import load_scenario, scenario_to_dict
from livebus import ROOT

SHORT = ROOT / "scenarios" / "short_mission.toml"
IMPAIRMENT = ('{xi: 0, xi_seed: 0, pos_sigma_m: 0, heading_sigma_rad: 0, delay_ms: 0, jitter_ms: 0, '
              'drop_prob: 0, seed: 0}')


def session_verbs(recording: Path, tmp: Path) -> dict[str, list[str]]:
    """Every command that opens a Zenoh session, with arguments that are right but for the mistake."""
    return {
        "topic list": ["topic", "list", "--window", "1"],
        "topic echo": ["topic", "echo", "plant/v0/pose", "--timeout", "1"],
        "topic hz": ["topic", "hz", "plant/v0/pose", "--timeout", "1"],
        "topic info": ["topic", "info", "plant/v0/pose", "--window", "1"],
        "topic pub": ["topic", "pub", "mission/impairment/set", IMPAIRMENT, "--timeout", "1"],
        "node list": ["node", "list", "--window", "1"],
        "param get": ["param", "get", "--timeout", "1"],
        "param set": ["param", "set", "controller.beta", "12", "--timeout", "1"],
        "impair": ["impair", "--xi", "0.1", "--timeout", "1"],
        "record": ["record", "--out", str(tmp / "rec.mcap")],
        "replay": ["replay", str(recording)],
        "controller": ["controller"],
        "plant": ["plant"],
        "mission": ["mission", str(SHORT)],
        "bridge": ["bridge", "--vehicle", "ugv0=udpout:127.0.0.1:14550"],
        "router": ["router"],
        "foxglove": ["foxglove", "--bind", "127.0.0.1:0"],
        "ros2": ["ros2"],
    }


def session_mistakes(tmp: Path, busy_port: int) -> dict[str, tuple[list[str], str]]:
    """(extra arguments, what the one line must name) per class of mistake."""
    (tmp / "broken.json5").write_text("{mode: 'peer', connect: {endpoints: [")
    (tmp / "wrong.json5").write_text('{mode: "satellite"}')
    return {
        "config missing": (["--zenoh-config", str(tmp / "nowhere.json5")], "nowhere.json5"),
        "config a directory": (["--zenoh-config", str(tmp)], "is a directory"),
        "config not json5": (["--zenoh-config", str(tmp / "broken.json5")], "broken.json5"),
        "config rejected by Zenoh": (["--zenoh-config", str(tmp / "wrong.json5")], "satellite"),
        "endpoint malformed": (["--connect", "localhost:7447"], "localhost:7447"),
        "listen endpoint in use": (["--listen", f"tcp/127.0.0.1:{busy_port}"], str(busy_port)),
        "prefix malformed": (["--prefix", "lbcs/*"], "lbcs/*"),
        "option unknown": (["--no-such-option"], "--no-such-option"),
    }


def other_mistakes(tmp: Path) -> dict[str, tuple[list[str], str]]:
    """Paths that cannot be written or read, and values out of range, of the other commands."""
    blocker = tmp / "a-file"
    blocker.write_text("")
    return {
        "up --json unwritable": (["up", "--json", f"{blocker}/s.json"], "--json"),
        "up --record unwritable": (["up", "--record", f"{blocker}/r.mcap"], "--record"),
        "up --log-dir unwritable": (["up", "--log-dir", f"{blocker}/logs"], "--log-dir"),
        "up --listen malformed": (["up", "--listen", "127.0.0.1:7447"], "127.0.0.1:7447"),
        "up scenario missing": (["up", str(tmp / "none.toml")], "none.toml"),
        "record --out unwritable": (["record", "--out", f"{blocker}/r.mcap"], "--out"),
        "sim --json unwritable": (["sim", str(SHORT), "--json", f"{blocker}/s.json"], "--json"),
        "plot of no file": (["plot", str(tmp / "none.mcap"), "--out", str(tmp / "fig")], "none.mcap"),
        "replay of no file": (["replay", str(tmp / "none.mcap")], "none.mcap"),
        "check of no file": (["check", str(tmp / "none.toml")], "none.toml"),
        "topic echo bad count": (["topic", "echo", "plant/v0/pose", "--count", "0"], "--count"),
    }


def run(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=120)


def tiny_recording(path: Path) -> Path:
    scn = scenario_to_dict(load_scenario(SHORT))
    with McapRecorder(path, scenario=scn) as rec:
        rec.write(Keys().mission, encode(Mission(seq=0, stamp_ns=1, mission_id="m", scenario=scn)), 1)
    return path


def run_in_process(argv: list[str]) -> subprocess.CompletedProcess:
    """``lbcs ARGV`` through its entry point here: (exit code, stderr); an exception escapes."""
    from services.cli import main

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = main(list(argv))
            except SystemExit as exc:  # argparse's usage errors end the process so
                code = exc.code if isinstance(exc.code, int) else 1
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    return subprocess.CompletedProcess(argv, code, "", err.getvalue())


def check_all(cases: dict[str, tuple[list[str], str]], *, processes: bool) -> list[str]:
    """The cases that did not give one line naming the mistake and exit 2."""
    if processes:
        with ThreadPoolExecutor(max_workers=2) as pool:
            results = dict(zip(cases, pool.map(run, (argv for argv, _ in cases.values()))))
    else:
        results = {name: run_in_process(argv) for name, (argv, _) in cases.items()}
    problems = []
    for name, (argv, named) in cases.items():
        r = results[name]
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        if r.returncode != 2 or "Traceback" in r.stderr or len(lines) != 1 or named not in lines[0]:
            problems.append(f"{name} (lbcs {' '.join(argv)}): exit {r.returncode}, stderr:\n{r.stderr}")
    return problems


def matrix(tmp: Path, busy_port: int) -> dict[str, tuple[list[str], str]]:
    verbs = session_verbs(tiny_recording(tmp / "tiny.mcap"), tmp)
    cases = {}
    for verb, argv in verbs.items():
        for mistake, (extra, named) in session_mistakes(tmp, busy_port).items():
            if verb == "router" and mistake == "prefix malformed":
                continue  # a router carries every prefix: it has no --prefix
            cases[f"{verb}: {mistake}"] = ([*argv, *extra], named)
    return cases


@pytest.mark.integration
def test_every_session_command_with_each_mistake_says_one_line_and_exits_2(tmp_path, monkeypatch):
    monkeypatch.setenv("LBCS_RUNTIME_DIR", str(tmp_path / "runtime"))  # no system of this machine's found
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        cases = matrix(tmp_path, busy.getsockname()[1])
        problems = check_all(cases, processes=False)
    assert len(cases) == 18 * 8 - 1
    assert not problems, f"{len(problems)} of {len(cases)} cases:\n" + "\n".join(problems)


@pytest.mark.integration
def test_each_class_of_mistake_as_the_user_sees_it(tmp_path, monkeypatch):
    """One command per class, as real processes (the commands rotate over the classes)."""
    monkeypatch.setenv("LBCS_RUNTIME_DIR", str(tmp_path / "runtime"))
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        cases = matrix(tmp_path, busy.getsockname()[1])
        verbs = list(session_verbs(tmp_path / "tiny.mcap", tmp_path))
        classes = list(session_mistakes(tmp_path, busy.getsockname()[1]))
        picked = {}
        for i, mistake in enumerate(classes):
            verb = verbs[(3 * i) % len(verbs)]
            picked[f"{verb}: {mistake}"] = cases[f"{verb}: {mistake}"]
        problems = check_all(picked, processes=True)
    assert not problems, "\n".join(problems)


@pytest.mark.integration
def test_unwritable_paths_missing_files_and_bad_values_say_one_line_and_exit_2(tmp_path):
    problems = check_all(other_mistakes(tmp_path), processes=True)
    assert not problems, "\n".join(problems)
