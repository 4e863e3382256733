"""``lbcs sim --safety-filter``: the summary says whether the layer ran and what it did; the pure
law runs by default. Without the law's pair avoidance (beta = 0) the pure law collides and the
layer keeps 2 r_V + margin."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import tomli_w

from interfaces.scenario import load_scenario, scenario_to_dict

ROOT = Path(__file__).resolve().parents[3]
SHORT = ROOT / "scenarios" / "short_mission.toml"


def lbcs(*args):
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_the_summary_says_whether_the_layer_ran(tmp_path):
    on = lbcs("sim", SHORT, "--safety-filter", "--json", tmp_path / "on.json")
    off = lbcs("sim", SHORT, "--t-end", "5", "--json", tmp_path / "off.json")
    assert on.returncode == 0 and "safety layer              on, 0 interventions" in on.stdout, on.stdout
    assert "safety layer              off (the pure law)" in off.stdout, off.stdout
    data_on = json.loads((tmp_path / "on.json").read_text())
    data_off = json.loads((tmp_path / "off.json").read_text())
    ids = load_scenario(SHORT).vehicle_ids
    assert data_on["safety_filter"] is True
    assert data_on["safety_interventions"] == {v: 0 for v in ids}
    assert data_on["safety_braking"] == {v: 0 for v in ids}
    assert data_off["safety_filter"] is False and data_off["safety_interventions"] is None


def test_without_pair_avoidance_the_pure_law_collides_and_the_layer_does_not(tmp_path):
    data = scenario_to_dict(load_scenario(SHORT))
    data["controller"]["beta"] = 0.0
    data["simulation"]["t_end"] = 60.0
    path = tmp_path / "no_beta.toml"
    path.write_text(tomli_w.dumps(data))
    pure = lbcs("sim", path, "--json", tmp_path / "pure.json", "--quiet")
    safe = lbcs("sim", path, "--safety-filter", "--json", tmp_path / "safe.json")
    p = json.loads((tmp_path / "pure.json").read_text())
    s = json.loads((tmp_path / "safe.json").read_text())
    r_v = p["protective_radius"]
    assert p["min_separation"] < 2 * r_v and not p["collision_free"]
    assert s["min_separation"] >= 2 * r_v + 0.1 - 1e-6 and s["collision_free"]
    assert sum(s["safety_interventions"].values()) > 0
    assert "interventions (" in safe.stdout and "Traceback" not in pure.stderr + safe.stderr
