"""Sweep specifications, pure: seeds move the placement, the scenario TOML writer round trips."""

from __future__ import annotations

from pathlib import Path
import numpy as np
from interfaces.scenario import load_scenario, scenario_to_dict
from services.sweep.build import build_scenario, load_spec
from services.sweep.runs import to_toml


ROOT = Path(__file__).resolve().parents[3]


SHORT = ROOT / "scenarios" / "short_mission.toml"


def write_spec(tmp_path: Path, body: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(f'[sweep]\nname = "tiny"\nscenario = "{SHORT}"\n' + body, encoding="utf-8")
    return path


def test_seeds_move_the_placement_and_seed_zero_is_the_file(tmp_path):
    spec = load_spec(write_spec(tmp_path, 'seeds = 3\n[grid]\nnoise.xi = [0.0]\n'))
    s0, s1, s2 = (build_scenario(spec, {"noise.xi": 0.0}, s) for s in spec.seeds)
    base = load_scenario(SHORT)
    assert (s0.poses == base.poses).all()
    assert abs(s1.poses - base.poses).max() <= 0.5 + 0.3 and (s1.poses != s2.poses).any()
    assert s1.noise.seed == base.noise.seed + 1
    # vehicles.n: random placement, spread growing with sqrt(n)
    spec = load_spec(write_spec(tmp_path, '[grid]\nvehicles.n = [4, 16]\n[placement]\nspread_per_sqrt_n_m = 8.0\n'))
    a, b = (build_scenario(spec, {"vehicles.n": n}, 0) for n in (4, 16))
    assert (a.n, b.n) == (4, 16)
    assert np.ptp(b.poses[:, :2], axis=0).max() > np.ptp(a.poses[:, :2], axis=0).max()


def test_scenario_toml_writer_round_trips():
    import tomllib

    from interfaces.scenario import scenario_from_dict

    base = load_scenario(ROOT / "scenarios" / "ex8_3_obstacles.toml")
    back = scenario_from_dict(tomllib.loads(to_toml(scenario_to_dict(base))))
    assert scenario_to_dict(back) == scenario_to_dict(base)
