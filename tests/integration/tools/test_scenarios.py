"""Bad scenarios are rejected with the documented errors naming the field (docs/scenarios.md)."""

from __future__ import annotations

import copy
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from interfaces.scenario import ScenarioError, load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parents[3]
BASE = tomllib.loads((ROOT / "scenarios" / "short_mission.toml").read_text())


# (id, mutation, field named, text in the reason, TOML snippet appended or None)
def _set(path: str, value):
    def mutate(d):
        keys = path.split(".")
        node = d
        for k in keys[:-1]:
            node = node.setdefault(k, {}) if not k.isdigit() else node[int(k)]
        node[keys[-1] if not keys[-1].isdigit() else int(keys[-1])] = value
    return mutate


def _many(*mutations):
    def mutate(d):
        for m in mutations:
            m(d)
    return mutate


CASES = [
    ("overlapping_vehicles", _set("vehicles.poses", [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0],
                                                     [5.0, 0.0, 0.0], [5.0, 5.0, 0.0]]),
     "vehicles.poses[1]", "initial Q_ij must be > 0"),
    ("vehicle_inside_obstacle_margin", _set("obstacles", [{"x": 1.0, "y": 1.0, "r": 1.0}]),
     "obstacles[0]", "initial W_ik must be > 0"),
    ("ordering_11_distance_rule", _many(_set("controller.switching", "distance"),
                                        _set("target.x", 5.0), _set("target.y", 5.0)),
     "target", "violates ordering (11)"),
    ("ordering_11_landmark", _many(_set("controller.switching", "distance"),
                                   _set("landmarks", [{"x": 60.0, "y": 0.0, "r": 2.0},
                                                      {"x": 20.0, "y": 0.0, "r": 2.0}])),
     "landmarks[1]", "violates ordering (11)"),
    ("nan", _set("target.x", math.nan), "target.x", "must be finite"),
    ("inf", _set("controller.zeta", math.inf), "controller.zeta", "must be finite"),
    ("negative_landmark_radius", _set("landmarks", [{"x": 30.0, "y": 15.0, "r": -1.0}]),
     "landmarks[0].r", "must be > 0"),
    ("negative_obstacle_radius", _set("obstacles", [{"x": 80.0, "y": 80.0, "r": -2.0}]),
     "obstacles[0].r", "must be > 0"),
    ("zero_target_radius", _set("target.r", 0.0), "target.r", "must be > 0"),
    ("unknown_key", _set("controller.gama", 0.1), "controller.gama", "unknown key"),
    ("unknown_section", _set("bogus", {"a": 1}), "bogus", "unknown section"),
    ("unknown_disc_key", _set("target.z", 1.0), "target.z", "unknown key"),
    ("wrong_type_string", _set("simulation.dt", "0.01"), "simulation.dt", "must be a number"),
    ("wrong_type_bool", _set("controller.alpha", True), "controller.alpha", "must be a number"),
    ("wrong_type_int", _set("simulation.log_every", 2.5), "simulation.log_every", "must be an integer"),
    ("wrong_choice", _set("controller.form", "approx"), "controller.form", "must be one of"),
    ("xi_out_of_range", _set("noise.xi", 1.5), "noise.xi", "must be <= 1.0"),
    ("rest_time_zero", _set("controller.rest_time_s", 0.0), "controller.rest_time_s", "must be > 0"),
    ("switching_unknown", _set("controller.switching", "distance_plus"), "controller.switching",
     "must be one of"),
    ("gamma_wrong_length", _set("controller.gamma", [0.1, 0.2]), "controller.gamma", "list of 4"),
    ("asymmetric_beta", _set("controller.beta", [[0, 1, 1, 1], [2, 0, 1, 1], [1, 1, 0, 1], [1, 1, 1, 0]]),
     "controller.beta", "symmetric"),
    ("dt_above_t_end", _set("simulation.dt", 500.0), "simulation.dt", "must not exceed"),
    ("n_mismatch", _set("vehicles.n", 5), "vehicles.n", "does not match"),
    ("missing_disc_key", _set("target", {"x": 1.0, "y": 2.0}), "target.r", "missing"),
    ("landmark_inside_obstacle", _set("obstacles", [{"x": 31.0, "y": 16.0, "r": 3.0}]),
     "landmarks[0]", "centre lies inside obstacles[0]"),
    ("target_inside_obstacle", _set("obstacles", [{"x": 80.0, "y": 80.0, "r": 5.0},
                                                  {"x": 55.0, "y": 6.0, "r": 2.0}]),
     "target", "centre lies inside obstacles[1]"),
    ("target_equal_to_last_landmark", _set("target", {"x": 30.0, "y": 15.0, "r": 3.0}),
     "target", "same centre as landmarks[0]"),
    ("landmark_repeated", _set("landmarks", [{"x": 30.0, "y": 15.0, "r": 4.0}, {"x": 30.0, "y": 15.0, "r": 2.0}]),
     "landmarks[1]", "same centre as landmarks[0]"),
    ("random_beyond_packing_bound", _set("vehicles", {"n": 1000, "random": {"seed": 0, "spread_m": 20.0}}),
     "vehicles.random.spread_m", "at most 65 fit even packed perfectly (Oler's packing bound)"),
    ("random_beyond_jamming", _set("vehicles", {"n": 200, "random": {"seed": 0, "spread_m": 45.6}}),
     "vehicles.random.spread_m", "random placement jams near 55 %"),
    ("random_draws_run_out", _set("vehicles", {"n": 50, "random": {"seed": 0, "spread_m": 20.4}}),
     "vehicles.random.spread_m", "random draws"),
]


def _toml_value(v) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return repr(v)


def dump_toml(data: dict) -> str:
    lines = []
    for section, body in data.items():
        if isinstance(body, list):
            for item in body:
                lines.append(f"[[{section}]]")
                lines += [f"{k} = {_toml_value(v)}" for k, v in item.items()]
        else:
            lines.append(f"[{section}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
        lines.append("")
    return "\n".join(lines)


def lbcs(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


CLI_CASES = [c for c in CASES if c[0] in {
    "overlapping_vehicles", "vehicle_inside_obstacle_margin", "ordering_11_distance_rule", "nan",
    "negative_landmark_radius", "unknown_key", "wrong_type_string", "landmark_inside_obstacle",
    "target_equal_to_last_landmark", "random_beyond_packing_bound"}]


@pytest.mark.parametrize("command", ["sim", "check"])
@pytest.mark.parametrize("mutation,field,reason", [c[1:] for c in CLI_CASES],
                         ids=[c[0] for c in CLI_CASES])
def test_cli_exits_2_with_message_no_traceback(tmp_path, command, mutation, field, reason):
    data = copy.deepcopy(BASE)
    mutation(data)
    path = tmp_path / "bad.toml"
    path.write_text(dump_toml(data))
    proc = lbcs(command, path, "--quiet") if command == "sim" else lbcs(command, path)
    assert proc.returncode == 2, proc.stderr
    assert f"error: scenario field '{field}' = " in proc.stderr
    assert reason in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout


def test_cli_rejects_missing_file_and_bad_toml(tmp_path):
    proc = lbcs("sim", tmp_path / "nope.toml", "--quiet")
    assert proc.returncode == 2 and "error: scenario field '<file>'" in proc.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicles\nn = ")
    proc = lbcs("check", bad)
    assert proc.returncode == 2 and "not valid TOML" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_override_is_validated(tmp_path):
    """--xi outside [0, 1] and --switching distance on a misordered route are rejected too."""
    proc = lbcs("sim", ROOT / "scenarios" / "short_mission.toml", "--xi", "2", "--quiet")
    assert proc.returncode == 2 and "lbcs sim: error: --xi: must be >= 0 and <= 1, got 2" in proc.stderr
    data = copy.deepcopy(BASE)  # arrival rule, target nearer than the landmark: fine ...
    data["target"] = {"x": 10.0, "y": 0.0, "r": 3.0}
    path = tmp_path / "misordered.toml"
    path.write_text(dump_toml(data))
    assert lbcs("check", path).returncode == 0
    proc = lbcs("sim", path, "--switching", "distance", "--quiet")  # ... but not with (18)
    assert proc.returncode == 2 and "violates ordering (11)" in proc.stderr
    proc = lbcs("sim", ROOT / "scenarios" / "short_mission.toml", "--t-end", "-1", "--quiet")
    assert proc.returncode == 2 and "--t-end: must be > 0, got -1" in proc.stderr


def test_check_prints_what_the_scenario_defines():
    proc = lbcs("check", ROOT / "scenarios" / "ex8_3_obstacles.toml")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    for text in ("n = 10", "r_V = 1.2530", "landmark 1", "landmark 3", "target", "obstacle 3",
                 "d_LM1", "d_LM4", "(ordering (11)): yes"):
        assert text in out, text


@pytest.mark.parametrize("text", ["", "\n\n  \n", "# only a comment\n# and another\n"])
def test_empty_file_says_empty_file(tmp_path, text):
    path = tmp_path / "empty.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.field == "<file>" and "empty file" in str(info.value)
    proc = lbcs("check", path)
    assert proc.returncode == 2 and "empty file" in proc.stderr and "missing section" not in proc.stderr
    assert "Traceback" not in proc.stderr
    with pytest.raises(ScenarioError, match="empty scenario") as info:
        scenario_from_dict({})
    assert info.value.field == "<root>"


def _random_scenario(tmp_path: Path, n: int, spread_m: float, seed: int = 1) -> Path:
    path = tmp_path / f"random_{n}.toml"
    path.write_text(f"[vehicles]\nn = {n}\nrandom = {{ seed = {seed}, spread_m = {spread_m} }}\n"
                    "[target]\nx = 5000.0\ny = 5000.0\nr = 50.0\n")
    return path


def test_check_of_100000_vehicles_in_a_small_area_fails_at_once_saying_why(tmp_path):
    """It used to hang (n = 5000 took 85 s): the packing bound is checked before any draw."""
    proc = lbcs("check", _random_scenario(tmp_path, 100_000, 50.0))
    assert proc.returncode == 2, proc.stderr
    assert "error: scenario field 'vehicles.random.spread_m' = 50.0: cannot place 100000 vehicles" in proc.stderr
    assert "Oler's packing bound" in proc.stderr and "enlarge" not in proc.stderr.split("bound")[0]
    assert "Traceback" not in proc.stderr


def test_version_flag_prints_the_package_version():
    from importlib.metadata import version

    proc = lbcs("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"lbcs-swarm {version('lbcs-swarm')}"


@pytest.mark.parametrize("vid, problem", [("vé", "ASCII"), ("a*b", "wildcards"), ("a/b", "'/'"), ("", "non-empty")])
def test_vehicle_id_is_a_key_chunk(tmp_path, vid, problem):
    """One definition of an id (interfaces/ids.py) for the scenario and the keys: an id the
    scenario accepts is one the services can build keys from, and one they reject fails here."""
    from interfaces.keys import Keys

    path = tmp_path / "ids.toml"
    path.write_text(f'[vehicles]\nposes = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]\nids = ["{vid}", "ok.1"]\n'
                    '[target]\nx = 10.0\ny = 0.0\nr = 2.0\n', encoding="utf-8")
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert err.value.field == "vehicles.ids[0]" and problem in str(err.value)
    path.write_text(path.read_text(encoding="utf-8").replace(f'"{vid}"', '"ugv-0_a"'), encoding="utf-8")
    scenario = load_scenario(path)
    assert [Keys("lbcs/t").plant_pose(v) for v in scenario.vehicle_ids]  # keys build for both ids
