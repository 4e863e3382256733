"""The compiled closed loop (sim_plant.compiled_loop) against the Python reference loop.

Both engines run the same scenario; the logs (positions, headings, commands, every L_p, p,
centroid), the switch events and every summary figure must agree to rounding, on the shipped
examples and on variants that exercise each switching rule and capture, both forms, obstacles,
noise (the same seeded draws), a stall, a stop on convergence and noise drawn in small chunks.
Options the compiled loop does not support fall back to the reference.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from interfaces.scenario import load_scenario
from lbcs_control import Noise
from services.tools.sim import apply_overrides
from sim_plant import compiled_loop
from sim_plant.simulate import EngineUnsupported, simulate

ROOT = Path(__file__).resolve().parents[3]
SCENARIOS = ROOT / "scenarios"
POS_TOL_M = 1e-9  # "to rounding": both engines run the same compiled RK4 step
LOG_FIELDS = ("t", "poses", "v", "w", "lyapunov", "p", "centroid")

# (scenario file, overrides, what the case exercises)
CASES = {
    "short_arrival_converges": ("short_mission", dict(), "arrival rule, no obstacles"),
    "ex8_3_distance_obstacles": ("ex8_3_obstacles", dict(t_end=350.0), "(18) + obstacles"),
    "ex9_1_noise": ("ex9_1_noise", dict(t_end=350.0), "xi = 0.5, seeded noise"),
    "ex8_3_noise_paper_form": ("ex8_3_obstacles", dict(form="paper", xi=1.0, seed=7, t_end=250.0),
                               "printed form (20)-(21), xi = 1, floors active"),
    "ex8_1_arrival_passed": ("ex8_1_obstacle_free", dict(switching="arrival", t_end=300.0),
                             "arrival and pass capture"),
    "bends_back_rest": ("bends_back", dict(), "rest capture"),
    "bends_back_paper_stalls": ("bends_back", dict(switching="paper"), "(18) as printed: a stall"),
    "ex8_2_zeta60": ("ex8_2_linear_formation", dict(t_end=200.0), "zeta = 60"),
}


def _scenario(name: str, overrides: dict, stop_on_convergence: bool | None = None):
    scenario = apply_overrides(load_scenario(SCENARIOS / f"{name}.toml"), **overrides)
    if stop_on_convergence is not None:
        sim = dict(vars(scenario.simulation), stop_on_convergence=stop_on_convergence)
        scenario = scenario.with_overrides(simulation=sim)
    return scenario


def assert_same_run(a, b) -> None:
    """Compiled run ``a`` and reference run ``b`` agree to rounding."""
    for name in LOG_FIELDS:
        x, y = getattr(a.log, name), getattr(b.log, name)
        assert x.shape == y.shape, (name, x.shape, y.shape)
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=POS_TOL_M, err_msg=name)
    dt = a.scenario.simulation.dt
    steps_a = [(round(e.t_s / dt), e.p_from, e.p_to, e.reason) for e in a.events]
    steps_b = [(round(e.t_s / dt), e.p_from, e.p_to, e.reason) for e in b.events]
    assert steps_a == steps_b
    sa, sb = a.summary, b.summary
    assert set(sa) == set(sb)
    for key in sa:
        if key == "wall_time_s":
            continue
        va, vb = sa[key], sb[key]
        if isinstance(vb, float) and math.isfinite(vb):
            assert va == pytest.approx(vb, rel=1e-9, abs=1e-12), key
        elif isinstance(vb, list) and vb and isinstance(vb[0], float):
            assert va == pytest.approx(vb, rel=1e-9, abs=1e-12), key
        elif isinstance(vb, dict):
            assert va.keys() == vb.keys(), key
            assert list(va.values()) == pytest.approx(list(vb.values())), key
        else:
            assert va == vb, key


@pytest.mark.parametrize("case", sorted(CASES))
def test_compiled_matches_the_python_reference(case):
    name, overrides, _ = CASES[case]
    scenario = _scenario(name, overrides)
    compiled = simulate(scenario, engine="compiled")
    reference = simulate(scenario, engine="python")
    assert (compiled.engine, reference.engine) == ("compiled", "python")
    assert_same_run(compiled, reference)


def test_cases_cover_every_switch_reason_and_stop():
    """What the parametrised comparison claims to exercise, it does (on the compiled runs)."""
    reasons, stops = set(), set()
    for name, overrides, _ in CASES.values():
        s = simulate(_scenario(name, overrides, stop_on_convergence=False)).summary
        reasons.update(s["switch_reasons"])
        stops.add(s["stop_reason"])
    assert reasons == {"distance", "arrival", "passed", "rest"}
    assert stops == {"t_end", "stalled"}


def test_stop_on_convergence_and_progress_calls_match():
    scenario = _scenario("short_mission", {}, stop_on_convergence=True)
    calls = {"compiled": [], "python": []}
    runs = {eng: simulate(scenario, engine=eng, progress=lambda *a, e=eng: calls[e].append(a))
            for eng in calls}
    assert runs["compiled"].summary["stop_reason"] == "converged"
    assert_same_run(runs["compiled"], runs["python"])
    assert calls["compiled"] == calls["python"] and len(calls["python"]) >= 5


def test_noise_drawn_in_small_chunks_matches(monkeypatch):
    """Large swarms get few steps of noise per kernel call: the draws must line up across calls."""
    scenario = _scenario("ex9_1_noise", dict(t_end=60.0))
    per_step = scenario.n * scenario.n + scenario.n * scenario.obstacles.shape[0]
    monkeypatch.setattr(compiled_loop, "NOISE_CHUNK_BYTES", 8 * per_step * 7)  # 5 steps a call
    assert compiled_loop._chunk_steps(per_step, True, False, 6001) == 5
    calls = []
    compiled = simulate(scenario, engine="compiled", progress=lambda *a: calls.append(a))
    assert_same_run(compiled, simulate(scenario, engine="python"))
    assert [c[0] for c in calls] == pytest.approx([10.0 * k for k in range(7)])


def test_up_front_draws_are_the_reference_draws():
    """One block of uniforms = Noise.draw step after step, upper triangle of varpi and rho."""
    n, q, steps = 6, 2, 40
    varpi_u, rho_u = compiled_loop._draw(np.random.default_rng(3), steps, n, q)
    rng = np.random.default_rng(3)
    iu = np.triu_indices(n, 1)
    for k in range(steps):
        noise = Noise.draw(rng, 0.5, n, q)
        assert np.array_equal(noise.varpi[iu], varpi_u[k][iu])
        assert np.array_equal(noise.rho, rho_u[k])


def test_unsupported_options_fall_back_to_the_reference(monkeypatch):
    scenario = _scenario("short_mission", dict(t_end=40.0))
    assert compiled_loop.unsupported(scenario, _params(scenario), "arrival") is None
    assert simulate(scenario).engine == "compiled"
    # A rule the compiled loop does not know (as a rule added to lbcs_control later would be).
    monkeypatch.setattr(compiled_loop, "SUPPORTED_RULES", ("paper", "distance"))
    reason = compiled_loop.unsupported(scenario, _params(scenario), "arrival")
    assert reason is not None and "'arrival'" in reason
    fallback = simulate(scenario)
    assert fallback.engine == "python" and fallback.summary["switch_reasons"] == ["arrival"]
    with pytest.raises(EngineUnsupported, match="switching rule 'arrival'"):
        simulate(scenario, engine="compiled")
    assert simulate(scenario, engine="python").engine == "python"


def test_unknown_engine_is_rejected_naming_it():
    with pytest.raises(ValueError, match="engine must be one of .* got 'fast'"):
        simulate(_scenario("short_mission", {}), engine="fast")


def _params(scenario):
    from sim_plant.from_scenario import control_params

    return control_params(scenario)


@pytest.mark.parametrize("form", ["exact", "paper"])
@pytest.mark.parametrize("xi", [0.0, 0.7])
def test_evaluate_one_call_is_the_two_kernels_bit_for_bit(form, xi):
    from lbcs_control import ControlParams, evaluate
    from lbcs_control.kernels import field_kernel, steering_kernel

    rng = np.random.default_rng(5)
    n, q = 7, 2
    xy = np.column_stack([np.arange(n) * 4.0, rng.uniform(-1, 1, n)])
    theta = rng.uniform(-np.pi, np.pi, n)
    params = ControlParams.create(n=n, waypoints=np.array([[50.0, 9.0], [90.0, 0.0]]),
                                  obstacles=np.array([[10.0, 8.0, 2.0], [20.0, -9.0, 3.0]]))
    noise = Noise.draw(rng, xi, n, q) if xi else Noise.none(n, q)
    out = evaluate(xy, theta, 2, params, noise if xi else None, form=form)
    fg, lyap = np.empty((n, 2)), np.empty(2)
    v, w, k = np.empty(n), np.empty(n), np.empty(n)
    field_kernel(xy, 1, params.waypoints, params.obstacles, params.alpha, params.delta,
                 params.gamma, params.beta, params.lam, params.zeta, params.r_v, form == "exact",
                 noise.xi, noise.varpi, noise.rho, fg, lyap)
    steering_kernel(fg, theta, params.eta, params.v_max, params.chi, v, w, k)
    for got, want in ((out.f, fg[:, 0]), (out.g, fg[:, 1]), (out.v, v), (out.w, w),
                      (out.kappa, k), (out.lyapunov, lyap)):
        assert got.shape == want.shape and np.array_equal(got, want)
