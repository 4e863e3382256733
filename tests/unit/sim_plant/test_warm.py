"""The setup's compile-ahead step (sim_plant/warm.py): it runs every path it names, and a bad
scenario is one line and exit 2."""

from __future__ import annotations

import json
import subprocess
import sys

from interfaces.scenario import load_scenario
from livebus import ROOT
from sim_plant.warm import warm

SHORT = ROOT / "scenarios" / "short_mission.toml"


def test_warm_runs_each_path_once():
    took = warm(load_scenario(SHORT), t_end_s=0.1)
    assert {"offline paper", "offline exact + safety", "compiled plant step"} <= set(took)
    assert any(name.startswith("sampled, ") for name in took)  # the large-swarm kernels
    assert all(s >= 0.0 for s in took.values())


def test_warm_cli_says_what_ran_and_refuses_a_bad_scenario(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicles\n", encoding="utf-8")
    out = subprocess.run([sys.executable, "-m", "sim_plant.warm", str(bad)], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.startswith("sim_plant.warm: error:"), out.stderr
    assert "Traceback" not in out.stderr
    ok = subprocess.run([sys.executable, "-m", "sim_plant.warm", str(SHORT)], cwd=ROOT, capture_output=True,
                        text=True, timeout=600)
    assert ok.returncode == 0, ok.stderr
    summary = json.loads(ok.stdout)
    assert summary["seconds"] >= 0 and "offline paper" in summary["paths"]
