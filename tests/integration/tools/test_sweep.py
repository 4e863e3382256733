"""``lbcs sweep``: a tiny offline sweep end to end, bad specs, and a one-run live sweep."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from interfaces.scenario import load_scenario, scenario_to_dict
from interfaces.session import LOCAL_UP_ENDPOINT
from services.sweep.build import load_spec
from services.sweep.spec import SpecError
from sim_plant.simulate import simulate

ROOT = Path(__file__).resolve().parents[3]
SHORT = ROOT / "scenarios" / "short_mission.toml"


def lbcs(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


def write_spec(tmp_path: Path, body: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(f'[sweep]\nname = "tiny"\nscenario = "{SHORT}"\n' + body, encoding="utf-8")
    return path


TINY = """
mode = "offline"
seeds = 2

[grid]
simulation.t_end = [30.0, 100.0]

[set]
noise.xi = 0.3
simulation.stop_on_convergence = true

[placement]
rule = "fixed"
"""


def test_tiny_offline_sweep_writes_tables_and_plots_that_match_simulate(tmp_path):
    spec_path = write_spec(tmp_path, TINY)
    out = tmp_path / "out"
    r = lbcs("sweep", str(spec_path), "--out", str(out), "--workers", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    runs = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert len(runs) == 4
    with (out / "cells.csv").open() as fh:
        cells = list(csv.DictReader(fh))
    assert [float(c["simulation.t_end"]) for c in cells] == [30.0, 100.0]
    assert [int(c["runs"]) for c in cells] == [2, 2]
    # 30 s is too short for the ~72 s mission; 100 s is enough
    assert [float(c["success_rate"]) for c in cells] == [0.0, 1.0]
    assert int(cells[0]["fail_not_converged"]) == 2
    md = (out / "cells.md").read_text()
    assert md.count("\n| 30.0 |") == 1 and md.count("\n| 100.0 |") == 1
    for png in ("success.png", "time_to_target.png", "min_separation.png", "outcomes.png"):
        assert (out / png).stat().st_size > 1000, png
    assert "FAILS at simulation.t_end = 30.0" in (out / "limits.md").read_text()
    # every run agrees with a direct `simulate` of the same cell and seed
    base = load_scenario(SHORT)
    for run in runs:
        data = scenario_to_dict(base)
        scn = base.with_overrides(
            simulation=dict(data["simulation"], t_end=run["cell"]["simulation.t_end"], stop_on_convergence=True),
            noise=dict(data["noise"], xi=0.3, seed=base.noise.seed + run["seed"]))
        s = simulate(scn).summary
        assert run["success"] == (s["converged"] and s["collision_free"])
        assert run["min_separation_m"] == pytest.approx(s["min_separation"], rel=1e-12)
        if run["success"]:
            assert run["time_to_target_s"] == pytest.approx(s["t_converged"])


@pytest.mark.parametrize("body, key", [
    ("[grid]\nnoise.xii = [0.1]\n", "grid.noise.xii"),
    ("[grid]\nnoise.xi = [0.1, 2.0]\n", "grid.noise.xi"),
    ("[grid]\nimpairment.drop_prob = 0.1\n", "grid.impairment.drop_prob"),
    ("[set]\ncontroller.form = \"bogus\"\n", "set.controller.form"),
    ("mode = \"online\"\n", "sweep.mode"),
    ("seeds = 0\n", "sweep.seeds"),
])
def test_bad_spec_names_the_key_exit_2_no_traceback(tmp_path, body, key):
    spec_path = write_spec(tmp_path, body)
    with pytest.raises(SpecError) as exc:
        load_spec(spec_path)
    assert exc.value.key == key
    r = lbcs("sweep", str(spec_path), "--out", str(tmp_path / "out"), "--quiet")
    assert r.returncode == 2
    assert f"'{key}'" in r.stderr and "Traceback" not in r.stderr


def lbcs_without(modules: tuple[str, ...], *args: str) -> subprocess.CompletedProcess:
    """``lbcs ARGS`` in a Python where importing ``modules`` fails, as it does where they are not
    installed (whether or not this machine has them)."""
    code = ("import sys\n"
            f"for name in {modules!r}: sys.modules[name] = None\n"
            "from services.cli import main\n"
            f"sys.exit(main({list(args)!r}))\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)


@pytest.mark.parametrize("engine, modules, text", [
    ("dask", ("dask", "dask.distributed", "distributed"), "dask is not installed: pip install 'lbcs-swarm[sweep]'"),
    ("ray", ("ray",), "ray is not installed: pip install 'ray'"),
])
def test_missing_engine_is_a_clear_error(tmp_path, engine, modules, text):
    """Ray stays optional (not in any extra): without it, --engine ray says so in one line."""
    spec = str(write_spec(tmp_path, "[grid]\nnoise.xi = [0.0]\n"))
    r = lbcs_without(modules, "sweep", spec, "--engine", engine, "--out", str(tmp_path / "out"), "--quiet")
    assert r.returncode == 2, r.stderr
    assert f"error: sweep spec key '--engine': {text}" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()


DASK_SPEC = """
mode = "offline"
seeds = 3

[grid]
noise.xi = [0.0, 0.5]

[set]
simulation.t_end = 100.0
simulation.stop_on_convergence = true

[placement]
jitter_m = 0.5
"""
# everything a run measures, except how long the machine took
OUTCOME_FIELDS = ("run_id", "cell_index", "cell", "seed", "success", "reason", "time_to_target_s",
                  "min_separation_m", "min_obstacle_clearance_m", "landmark_closest_approach_m",
                  "final_centroid_error_m", "final_subsystem", "stop_reason", "t_end_s", "steps",
                  "max_steering_angle_rad", "lyapunov_violations", "n", "xi", "noise_seed")


def read_runs(out: Path) -> dict[str, dict]:
    runs = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    return {r["run_id"]: {k: r.get(k) for k in OUTCOME_FIELDS} for r in runs}


def test_dask_engine_on_a_local_cluster_gives_the_local_engine_results(tmp_path):
    """The same seeds give the same outcomes on dask workers (a scheduler given with --scheduler,
    as on other machines, and the engine's own local cluster) as in the local process pool."""
    from dask.distributed import LocalCluster

    spec = str(write_spec(tmp_path, DASK_SPEC))
    r = lbcs("sweep", spec, "--out", str(tmp_path / "local"), "--workers", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    local = read_runs(tmp_path / "local")
    assert len(local) == 6 and {r["seed"] for r in local.values()} == {0, 1, 2}
    assert any(r["success"] for r in local.values())

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        r = lbcs("sweep", spec, "--out", str(tmp_path / "dask"), "--engine", "dask",
                 "--scheduler", cluster.scheduler_address, "--quiet", timeout=240)
        assert r.returncode == 0, r.stderr
        ran = cluster.scheduler.task_prefixes["run_offline"].state_counts["memory"]
    assert ran >= 6  # the runs went through this scheduler to its workers
    assert read_runs(tmp_path / "dask") == local

    r = lbcs("sweep", spec, "--out", str(tmp_path / "dask_own"), "--engine", "dask", "--workers", "2",
             "--quiet", timeout=240)
    assert r.returncode == 0, r.stderr
    assert "INFO" not in r.stderr  # dask's chatter stays quiet
    assert read_runs(tmp_path / "dask_own") == local
    cells_local = (tmp_path / "local" / "cells.csv").read_text()
    assert (tmp_path / "dask" / "cells.csv").read_text().splitlines()[0] == cells_local.splitlines()[0]


def test_unreachable_dask_scheduler_is_one_line(tmp_path):
    from livebus import free_port

    spec = str(write_spec(tmp_path, "[grid]\nnoise.xi = [0.0]\n"))
    address = f"tcp://127.0.0.1:{free_port()}"
    started = time.monotonic()
    r = lbcs("sweep", spec, "--engine", "dask", "--scheduler", address, "--scheduler-timeout", "2",
             "--out", str(tmp_path / "out"), "--quiet", timeout=120)
    assert r.returncode == 2, r.stderr
    assert f"error: --scheduler {address}: cannot reach the dask scheduler" in r.stderr
    assert "Traceback" not in r.stderr
    assert time.monotonic() - started < 20.0, "--scheduler-timeout 2 was not what bounded the wait"
    r = lbcs("sweep", spec, "--engine", "dask", "--scheduler", address, "--scheduler-timeout", "0", timeout=60)
    assert r.returncode == 2 and "--scheduler-timeout: must be > 0, got 0" in r.stderr, r.stderr


@pytest.mark.integration
def test_tiny_live_sweep_runs_lbcs_up_and_records_success(tmp_path):
    spec_path = write_spec(tmp_path, """
mode = "live"
seeds = 1

[grid]
impairment.delay_ms = [10.0]

[live]
speedup = 20.0
timeout_s = 90.0
""")
    out = tmp_path / "out"
    r = lbcs("sweep", str(spec_path), "--out", str(out), "--quiet", timeout=200)
    assert r.returncode == 0, r.stderr
    (run,) = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert run["success"] is True, run
    assert run["reason"] == "converged" and run["time_to_target_s"] > 30
    assert "--delay-ms" in run["command"] and "--prefix" in run["command"]
    listen = run["command"][run["command"].index("--listen") + 1]
    assert listen != LOCAL_UP_ENDPOINT, "a sweep's run took the port a user's own lbcs up listens on"
    with (out / "cells.csv").open() as fh:
        (cell,) = list(csv.DictReader(fh))
    assert float(cell["success_rate"]) == 1.0
