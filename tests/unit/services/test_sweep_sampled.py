"""``lbcs sweep`` on the sampled simulator (services.sweep.sampled): the spec's new axes (star
grids, [[cell]] combinations, the layer on and off, sampled.* conditions), their errors, and a
small grid run end to end through the sweep's own run function."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from interfaces.scenario import load_scenario
from services.sweep.build import load_spec, make_tasks
from services.sweep.plots import axis_values
from services.sweep.runs import run_offline
from services.sweep.sampled import Conditions, conditions_from, layer_limits
from services.sweep.spec import SpecError

ROOT = Path(__file__).resolve().parents[3]
PAIR = """
[meta]
name = "pair"
[vehicles]
poses = [[0.0, -4.0, 0.5], [0.0, 4.0, -0.5]]
ids = ["a", "b"]
[controller]
switching = "arrival"
form = "exact"
gamma = 2.0
[target]
x = 30.0
y = 0.0
r = 2.0
[simulation]
t_end = 8.0
"""


def write(tmp_path: Path, body: str) -> Path:
    (tmp_path / "pair.toml").write_text(PAIR, encoding="utf-8")
    path = tmp_path / "spec.toml"
    path.write_text('[sweep]\nname = "t"\nscenario = "pair.toml"\nplant = "sampled"\n' + body, encoding="utf-8")
    return path


def test_a_star_grid_varies_one_key_at_a_time_then_the_cells_each_without_and_with_the_layer(tmp_path):
    spec = load_spec(write(tmp_path, 'grid_rule = "star"\nsafety_filter = "both"\n[grid]\n'
                                     'sampled.lag_s = [0.1, 0.3]\nimpairment.delay_ms = [0, 100, 200]\n'
                                     '[[cell]]\nsampled.lag_s = 0.3\nimpairment.delay_ms = 200\n'
                                     'sampled.cut_vehicles = ["b"]\n'))
    cells = spec.cells()
    plain = [{k: v for k, v in c.items() if k != "safety_filter"} for c in cells[::2]]
    assert plain == [{"sampled.lag_s": 0.1, "impairment.delay_ms": 0},
                     {"sampled.lag_s": 0.3, "impairment.delay_ms": 0},
                     {"sampled.lag_s": 0.1, "impairment.delay_ms": 100},
                     {"sampled.lag_s": 0.1, "impairment.delay_ms": 200},
                     {"sampled.lag_s": 0.3, "impairment.delay_ms": 200, "sampled.cut_vehicles": ["b"]}]
    tasks = make_tasks(spec)
    assert [t.safety_filter for t in tasks] == [False, True] * 5
    assert tasks[2].conditions == {"lag_s": 0.3} and tasks[2].plant == "sampled"
    assert tasks[6].scenario["impairment"]["delay_ms"] == 200  # a scenario key goes into the scenario
    assert "sampled" not in tasks[2].scenario
    by_axis = axis_values([{"cell": c} for c in cells], spec.keys[:2], spec.baseline)
    assert len(by_axis["sampled.lag_s"]) == 4 and len(by_axis["impairment.delay_ms"]) == 6
    assert len(by_axis["combined"]) == 2


@pytest.mark.parametrize("body, key, text", [
    ("[grid]\nsampled.lag = [0.1]\n", "grid.sampled.lag", "unknown key"),
    ("[grid]\nsampled.lag_s = [-0.1]\n", "grid.sampled.lag_s", "must be a number >= 0"),
    ("[grid]\nsampled.cut_vehicles = [[\"zz\"]]\n", "grid.sampled.cut_vehicles", "known: a, b"),
    ("[grid]\nsampled.param_set = [\"safety.margin_m=0\"]\n", "grid.sampled.param_set", "fixed at start"),
    ("[grid]\nsampled.param_set = [\"beta\"]\n", "grid.sampled.param_set", "NAME=VALUE"),
    ("grid_rule = \"diagonal\"\n", "sweep.grid_rule", "must be one of"),
    ("[[cell]]\nnoise.xii = 1\n", "cell[0].noise.xii", "unknown scenario key"),
])
def test_a_wrong_sampled_value_names_its_key(tmp_path, body, key, text):
    with pytest.raises(SpecError, match=rf"'{re.escape(key)}'.*{text}"):
        load_spec(write(tmp_path, body))


def test_sampled_keys_need_the_sampled_plant(tmp_path):
    path = write(tmp_path, "[grid]\nsampled.lag_s = [0.1]\n")
    path.write_text(path.read_text().replace('plant = "sampled"\n', ""))
    with pytest.raises(SpecError, match="need \\[sweep\\] plant"):
        load_spec(path)


def test_the_layer_is_told_the_vehicles_truth_unless_declare_is_false():
    scenario = load_scenario(ROOT / "scenarios" / "short_mission.toml")
    c = conditions_from({"accel_m_s2": 0.25, "lag_s": 0.2, "command_latency_ms": 100.0}, scenario)
    assert (c.accel_m_s2, c.decel_m_s2, c.command_latency_s) == (0.25, 0.25, 0.1)
    told = layer_limits(c, scenario)
    assert (told.accel_m_s2, told.decel_m_s2, told.lag_s) == (0.25, 0.25, pytest.approx(0.3))
    assert told.blind_s == scenario.live.command_timeout_s
    kept = layer_limits(Conditions(**{**c.__dict__, "declare": False}), scenario)
    assert (kept.decel_m_s2, kept.lag_s) == (scenario.safety.decel_m_s2, scenario.safety.lag_s)
    ideal = layer_limits(conditions_from({"accel_m_s2": math.inf}, scenario), scenario)
    assert math.isfinite(ideal.decel_m_s2) and ideal.decel_m_s2 >= 1e6


def test_beta_0_at_run_time_collides_without_the_layer_and_costs_progress_with_it(tmp_path):
    """The sweep's own run function on a two-vehicle grid: beta = 0 from t = 2 s; a change the
    law cannot use (gamma = 1e308) is refused with the reason, as `lbcs param set` refuses it."""
    spec = load_spec(write(tmp_path, 'grid_rule = "star"\nsafety_filter = "both"\n[grid]\nsampled.param_set = '
                                     '["controller.beta=0", "controller.gamma=1e308"]\n'
                                     '[set]\nsampled.param_at_s = 2.0\nsampled.accel_m_s2 = 0.5\n'))
    off, on, bad_off, _ = (run_offline(t) for t in make_tasks(spec))
    r_v = off["protective_radius_m"]
    assert off["param_change"]["applied"] and off["collided"] and off["reason"] == "collision"
    assert off["min_separation_m"] < 2 * r_v and off["safety_interventions"] == 0
    assert on["param_change"]["applied"] and not on["collided"]
    assert on["min_separation_m"] >= 2 * r_v + 0.1 - 1e-6
    assert on["safety_interventions"] > 0 and set(on["interventions_per_vehicle"]) == {"a", "b"}
    assert on["stopped_short"] == ["a", "b"]  # 8 s is not enough to arrive: both named
    assert not bad_off["param_change"]["applied"] and "non-finite" in bad_off["param_change"]["reason"]
    assert {on["scenario"], on["plant"]} == {"pair", "sampled"}
