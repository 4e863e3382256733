"""``lbcs sim`` end to end: exit codes, the JSON summary with every key, the three figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from interfaces.scenario import load_scenario
from sim_plant.simulate import simulate

ROOT = Path(__file__).resolve().parents[3]
SHORT = ROOT / "scenarios" / "short_mission.toml"


def lbcs(*args):
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    proc = lbcs("sim", SHORT, "--json", out / "summary.json", "--plot", out / "fig")
    return proc, out


def test_sim_exit_0_and_summary_text(sim_run):
    proc, _ = sim_run
    assert proc.returncode == 0, proc.stderr
    for text in ("CONVERGED at t =", "min separation", "2 r_V = 2.506", "switch times",
                 "L_p monotone", "max speed", "max turn rate", "steering angle", "wall time"):
        assert text in proc.stdout, text
    assert "Traceback" not in proc.stderr


def test_sim_json_has_every_summary_key(sim_run):
    _, out = sim_run
    data = json.loads((out / "summary.json").read_text())
    expected = simulate(load_scenario(SHORT)).summary
    assert set(data) == set(expected)
    assert data["converged"] is True and data["scenario"] == "short_mission"
    assert data["min_obstacle_clearance"] is None  # no obstacles: inf -> null
    assert data["t_converged"] == pytest.approx(expected["t_converged"])


def test_sim_writes_three_pngs(sim_run):
    _, out = sim_run
    for name in ("trajectory.png", "lyapunov.png", "speeds.png"):
        path = out / "fig" / name
        assert path.is_file(), name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 10_000


def test_cli_overrides_win_over_the_file(tmp_path):
    proc = lbcs("sim", SHORT, "--form", "paper", "--xi", "0.2", "--seed", "5", "--t-end", "20",
                "--json", tmp_path / "s.json", "--quiet")
    assert proc.returncode == 1  # not converged in 20 s
    assert proc.stdout == ""
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["form"] == "paper" and data["xi"] == 0.2
    assert data["t_end"] == pytest.approx(20.0) and not data["converged"]


def test_sim_stall_exits_1_and_says_so(tmp_path):
    text = (ROOT / "scenarios" / "bends_back.toml").read_text()
    path = tmp_path / "bb.toml"
    path.write_text(text.replace("rest_capture = true", "rest_capture = false"))
    proc = lbcs("sim", path)
    assert proc.returncode == 1
    assert "STALLED" in proc.stdout


def test_json_safe_nan_inf_as_null():
    from sim_plant.analysis.summary import json_safe
    import numpy as np

    assert json_safe({"a": float("nan"), "b": [float("inf"), np.float64(2.0)], "c": np.int64(3)}) \
        == {"a": None, "b": [None, 2.0], "c": 3}


def test_cli_engine_option(tmp_path):
    out = {}
    for engine in ("compiled", "python"):
        path = tmp_path / f"{engine}.json"
        proc = subprocess.run([sys.executable, "-m", "services.cli", "sim",
                               str(ROOT / "scenarios" / "short_mission.toml"), "--t-end", "40",
                               "--engine", engine, "--json", str(path)],
                              cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 1, proc.stderr  # not converged by 40 s
        assert f"[{engine} loop]" in proc.stdout
        out[engine] = json.loads(path.read_text())
    for key in ("switch_times", "min_separation", "final_centroid_error", "steps", "max_speed"):
        assert out["compiled"][key] == pytest.approx(out["python"][key], rel=1e-9), key
