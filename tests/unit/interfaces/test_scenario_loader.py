"""Scenario loading: every rejection names its field; TOML round trips; random placement, packing and the closest pair."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
import numpy as np
import pytest
from interfaces.scenario import ScenarioError, load_scenario, scenario_from_dict


ROOT = Path(__file__).resolve().parents[3]


BASE = tomllib.loads((ROOT / "scenarios" / "short_mission.toml").read_text())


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


# (id, mutation, field named, text in the reason, TOML snippet appended or None)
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


def _random_scenario(tmp_path: Path, n: int, spread_m: float, seed: int = 1) -> Path:
    path = tmp_path / f"random_{n}.toml"
    path.write_text(f"[vehicles]\nn = {n}\nrandom = {{ seed = {seed}, spread_m = {spread_m} }}\n"
                    "[target]\nx = 5000.0\ny = 5000.0\nr = 50.0\n")
    return path


def _old_random_placement(n: int, spread: float, min_dist: float, seed: int,
                          obstacles: np.ndarray, r_v: float, gap: float) -> np.ndarray | None:
    """The pairwise placement the scenario loader used before its grid (the reference)."""
    rng = np.random.default_rng(seed)
    placed: list[np.ndarray] = []
    for _ in range(200 * n + 1000):
        if len(placed) == n:
            break
        cand = np.array([0.0, 0.0]) + rng.uniform(-spread / 2, spread / 2, size=2)
        if placed and np.min(np.linalg.norm(np.array(placed) - cand, axis=1)) < min_dist:
            continue
        if obstacles.size and np.any(np.linalg.norm(obstacles[:, :2] - cand, axis=1) < obstacles[:, 2] + r_v + gap):
            continue
        placed.append(cand)
    if len(placed) < n:
        return None
    return np.column_stack([np.array(placed), rng.uniform(-math.pi, math.pi, size=n)])


@pytest.mark.parametrize("mutation,field,reason", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_loader_rejects_with_field(mutation, field, reason):
    data = copy.deepcopy(BASE)
    mutation(data)
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    assert info.value.field == field
    assert reason in str(info.value)
    assert str(info.value).startswith(f"scenario field '{field}' = ")


def test_dump_toml_round_trips_the_base():
    assert tomllib.loads(dump_toml(BASE)) == BASE


@pytest.mark.parametrize("mutation,field,reason", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_file_loader_rejects_with_field(tmp_path, mutation, field, reason):
    data = copy.deepcopy(BASE)
    mutation(data)
    path = tmp_path / "bad.toml"
    path.write_text(dump_toml(data))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.field == field and reason in str(info.value)


@pytest.mark.parametrize("n, spread_m, seed", [(4, 20.0, 0), (30, 40.0, 3), (60, 45.0, 7), (400, 120.0, 11)])
def test_random_placement_is_where_it_always_was(n, spread_m, seed):
    """The grid decides as the pairwise check did, draw for draw: the same seed, the same poses."""
    obstacles = [{"x": 3.0, "y": 2.0, "r": 4.0}, {"x": -10.0, "y": 5.0, "r": 2.5}]
    data = {"vehicles": {"n": n, "random": {"seed": seed, "spread_m": spread_m, "min_gap_m": 0.5}},
            "target": {"x": 500.0, "y": 500.0, "r": 5.0}, "obstacles": obstacles}
    scenario = scenario_from_dict(data)
    r_v = scenario.geometry.r_v
    ref = _old_random_placement(n, spread_m, 2 * r_v + 0.5, seed, scenario.obstacles, r_v, 0.5)
    assert ref is not None
    assert np.array_equal(scenario.poses, ref)


def test_many_random_vehicles_are_placed_apart(tmp_path):
    scenario = load_scenario(_random_scenario(tmp_path, 3000, 350.0))
    xy = scenario.poses[:, :2]
    d_min = min(float(np.sqrt(((xy[i + 1:] - xy[i]) ** 2).sum(-1)).min()) for i in range(len(xy) - 1))
    assert scenario.n == 3000 and d_min >= 2 * scenario.geometry.r_v + 0.5
    assert np.abs(xy).max() <= 175.0


def test_closest_pair_by_grid_equals_the_distance_matrix():
    from interfaces import scenario as sc

    rng = np.random.default_rng(5)
    for trial in range(6):
        xy = rng.uniform(0.0, 150.0, size=(sc._PAIRWISE_MAX_N + 50, 2))
        if trial % 2:
            xy[700], xy[9] = xy[40], xy[3]  # exact duplicates: ties at distance 0
        if trial == 4:
            xy = np.round(xy)  # many equal distances
        diff = xy[:, None, :] - xy[None, :, :]
        dist = np.sqrt((diff ** 2).sum(-1)) + np.eye(len(xy)) * 1e9
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        for limit in (0.3, 2.5):
            expect = (int(i), int(j), float(dist[i, j])) if dist[i, j] <= limit else None
            assert sc._closest_pair_within(xy, limit) == expect


def test_overlap_among_many_vehicles_names_the_pair():
    rng = np.random.default_rng(2)
    poses = [[float(x), float(y), 0.0] for x, y in rng.permutation(np.mgrid[0:60, 0:50].reshape(2, -1).T * 4.0)]
    poses[2999] = [poses[1234][0] + 0.5, poses[1234][1], 0.0]
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict({"vehicles": {"poses": poses}, "target": {"x": 900.0, "y": 900.0, "r": 5.0}})
    assert info.value.field == "vehicles.poses[2999]" and "overlaps vehicle 1234" in str(info.value)
