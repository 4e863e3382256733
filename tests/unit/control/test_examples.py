"""Every shipped example: converges (exact form), safe, bounded, L_p monotone; the paper's effects.

Each scenario is simulated once per test session (module-scoped fixtures, ~15 s in all).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from interfaces.scenario import load_scenario, scenario_to_dict, scenario_from_dict
from sim_plant.simulate import simulate

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"
SHIPPED = sorted(p.stem for p in SCENARIOS.glob("*.toml"))
PAPER_EXAMPLES = ["ex8_1_obstacle_free", "ex8_2_linear_formation", "ex8_3_obstacles", "ex9_1_noise"]

_cache: dict[str, object] = {}


def run(name: str, **changes):
    key = name + repr(sorted(changes.items()))
    if key not in _cache:
        scenario = load_scenario(SCENARIOS / f"{name}.toml")
        if changes:
            data = scenario_to_dict(scenario)
            for section, values in changes.items():
                data[section] = dict(data[section], **values)
            scenario = scenario_from_dict(data)
        _cache[key] = simulate(scenario, form="exact")
    return _cache[key]


@pytest.fixture(scope="module", params=SHIPPED)
def result(request):
    return run(request.param)


def test_all_paper_examples_are_shipped():
    assert set(PAPER_EXAMPLES) | {"short_mission", "bends_back"} <= set(SHIPPED)


def test_converges_visiting_every_landmark(result):
    s = result.summary
    m = result.scenario.landmarks.shape[0]
    assert s["converged"], s
    assert not s["stalled"]
    assert s["final_subsystem"] == m + 1
    assert len(s["switch_times"]) == m
    assert s["final_centroid_error"] <= result.scenario.target[2]


def test_collision_free(result):
    s = result.summary
    r_v = result.scenario.geometry.r_v
    assert s["collision_free"]
    assert s["min_separation"] >= 2 * r_v
    if result.scenario.obstacles.shape[0]:
        assert s["min_obstacle_clearance"] >= r_v


def test_speed_and_turn_rate_bounds(result):
    s = result.summary
    geo = result.scenario.geometry
    assert s["max_speed"] <= geo.v_max
    assert s["max_turn_rate"] <= 2 * geo.v_max / geo.eta
    assert np.all(np.abs(result.log.v) <= geo.v_max)


def test_lyapunov_decreases_on_each_active_interval(result):
    """Without noise L_p is non-increasing at every step while active; with the time-varying
    noise of (31) it need not be step by step, but it still decreases over each interval."""
    if result.summary["xi"] == 0:
        assert result.summary["lyapunov_monotone"], result.summary["lyapunov_max_rel_increase"]
    log = result.log
    edges = np.flatnonzero(np.diff(log.p)) + 1
    for start, end in zip(np.r_[0, edges], np.r_[edges, len(log.p)] - 1):
        p = log.p[start]
        assert log.lyapunov[end, p - 1] <= log.lyapunov[start, p - 1], f"L_{p} grew over its interval"


def test_velocities_go_to_zero(result):
    log = result.log
    assert np.max(np.abs(log.v[-1])) < 1e-3


def test_zeta_60_lines_the_swarm_up_horizontally():
    final = run("ex8_2_linear_formation").log.poses[-1, :, :2]
    x_spread, y_spread = np.ptp(final[:, 0]), np.ptp(final[:, 1])
    assert y_spread < 0.1 * x_spread, (x_spread, y_spread)
    # and zeta = 1 does not
    round_ = run("ex8_1_obstacle_free").log.poses[-1, :, :2]
    assert np.ptp(round_[:, 1]) > 0.5 * np.ptp(round_[:, 0])


def test_noise_xi_half_converges():
    s = run("ex9_1_noise").summary
    assert s["xi"] == 0.5
    assert s["converged"] and s["collision_free"]


# ----------------------------------------------------------------------------------------------
# 8.3: split-and-rejoin around O1, tunnelling between O2 and O3


def _sides_passing(log, obstacle):
    """+1 / -1: side of the obstacle each vehicle passes (relative to the centroid's heading)."""
    c = log.centroid
    j = int(np.argmin(np.hypot(*(c - obstacle[:2]).T)))
    u = c[min(j + 50, len(c) - 1)] - c[max(j - 50, 0)]
    u = u / np.linalg.norm(u)
    rel = log.poses[:, :, :2] - obstacle[:2]
    along = rel @ u
    across = u[0] * rel[..., 1] - u[1] * rel[..., 0]
    sides = []
    for i in range(rel.shape[1]):
        k = np.nonzero((along[:-1, i] < 0) & (along[1:, i] >= 0))[0]
        assert k.size, f"vehicle {i} never passes the obstacle"
        sides.append(int(np.sign(across[k[0], i])))
    return np.array(sides)


def _through_gap(log, o_a, o_b):
    """Which vehicles cross the free part of the segment between two obstacle discs."""
    a, d = o_a[:2], o_b[:2] - o_a[:2]
    length = np.linalg.norm(d)
    lo, hi = o_a[2] / length, 1 - o_b[2] / length
    p0, p1 = log.poses[:-1, :, :2], log.poses[1:, :, :2]
    e = p1 - p0
    den = e[..., 0] * d[1] - e[..., 1] * d[0]
    w = a - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (w[..., 0] * d[1] - w[..., 1] * d[0]) / den
        s = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / den
    hit = (den != 0) & (u >= 0) & (u <= 1) & (s >= lo) & (s <= hi)
    return hit.any(axis=0)


def test_ex8_3_split_and_rejoin_around_first_obstacle():
    res = run("ex8_3_obstacles")
    o1 = res.scenario.obstacles[0]
    sides = _sides_passing(res.log, o1)
    assert (sides > 0).sum() >= 2 and (sides < 0).sum() >= 2, sides  # split
    # the obstacle is in the swarm's path: the centroid passes within the obstacle's radius + r_V
    c = res.log.centroid
    assert np.min(np.hypot(*(c - o1[:2]).T)) < o1[2] + res.scenario.geometry.r_v
    # rejoin: when the centroid is closest to landmark 1 the swarm is one group again
    k = int(np.argmin(np.hypot(*(c - res.scenario.landmarks[0, :2]).T)))
    radius = np.max(np.hypot(*(res.log.poses[k, :, :2] - c[k]).T))
    assert radius < 12.0, radius


def test_ex8_3_tunnelling_between_two_obstacles():
    res = run("ex8_3_obstacles")
    o2, o3 = res.scenario.obstacles[1], res.scenario.obstacles[2]
    free_gap = np.linalg.norm(o2[:2] - o3[:2]) - o2[2] - o3[2]
    assert free_gap < 4 * 2 * res.scenario.geometry.r_v  # narrow: a few protective discs wide
    through = _through_gap(res.log, o2, o3)
    assert through.sum() >= 0.7 * res.scenario.n, through


# ----------------------------------------------------------------------------------------------
# NOTES point 6: the route that bends back


def test_bends_back_stalls_without_rest_capture():
    res = run("bends_back", controller={"rest_capture": False})
    s = res.summary
    assert s["stalled"] and s["stop_reason"] == "stalled"
    assert not s["converged"]
    assert s["final_subsystem"] == 1 and not s["switch_times"]
    # the rest point lies outside the landmark disc: arrival never happens
    lm = res.scenario.landmarks[0]
    assert s["landmark_closest_approach"][0] > lm[2]
    assert s["t_end"] < res.scenario.simulation.t_end  # reported, not waited on


def test_bends_back_completes_with_rest_capture():
    s = run("bends_back").summary
    assert s["converged"] and not s["stalled"]
    assert s["switch_reasons"] == ["rest"]


def test_bends_back_target_lies_behind_the_direction_of_travel():
    sc = load_scenario(SCENARIOS / "bends_back.toml")
    c0 = sc.poses[:, :2].mean(axis=0)
    travel = sc.landmarks[0, :2] - c0
    onward = sc.target[:2] - sc.landmarks[0, :2]
    assert travel @ onward < 0
