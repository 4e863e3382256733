"""Benchmark: one controller evaluation for all vehicles (5 obstacles) and each shipped example.

    .venv/bin/python benchmarks/bench_control.py [--reps N] [--no-examples]

Prints a Markdown table. Goals on a 2-core machine: n = 10 under 20 us, n = 1000 under 5 ms,
example 8.3 under 5 s. The ``evaluate`` column is the public API (validation, allocation,
two kernels, L_p for every p); ``kernel`` is the fused field kernel alone; ``kernel+steer``
adds the steering kernel, ``proposed`` is :func:`evaluate_proposed` (a faster wrapper, same
results) and (what the simulator's RK4 loop calls four times a step).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from interfaces.scenario import load_scenario
from lbcs_control import ControlParams, Noise, evaluate
from lbcs_control.kernels import field_kernel, steering_kernel
from sim_plant.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent


def setup(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    side = 6.0 * np.sqrt(n) + 20.0
    grid = int(np.ceil(np.sqrt(n)))
    ij = np.array([(i, j) for i in range(grid) for j in range(grid)][:n], dtype=float)
    xy = ij * (side / grid) + rng.uniform(-0.5, 0.5, (n, 2))  # > 2 r_V apart
    obstacles = np.array([[-30.0 - 10 * k, -20.0, 3.0] for k in range(5)])
    params = ControlParams.create(n=n, waypoints=np.array([[200.0, 50.0], [400.0, 0.0]]),
                                  obstacles=obstacles)
    theta = rng.uniform(-np.pi, np.pi, n)
    return xy, theta, params


def median_time(fn, reps: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    batch = max(1, reps // 50)
    for _ in range(max(reps // batch, 5)):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        samples.append((time.perf_counter() - t0) / batch)
    return statistics.median(samples)


def bench_controller(n: int, reps: int) -> dict[str, float]:
    xy, theta, params = setup(n)
    noise = Noise.none(n, params.obstacles.shape[0])
    fg, v, w, k = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n)
    lyap = np.empty(params.n_subsystems)

    def kernel():
        field_kernel(xy, 0, params.waypoints, params.obstacles, params.alpha, params.delta,
                     params.gamma, params.beta, params.lam, params.zeta, params.r_v, True,
                     noise.xi, noise.varpi, noise.rho, fg, lyap)

    def kernel_steer():
        kernel()
        steering_kernel(fg, theta, params.eta, params.v_max, params.chi, v, w, k)

    return {
        "evaluate": median_time(lambda: evaluate(xy, theta, 1, params), reps),
        "kernel": median_time(kernel, reps),
        "kernel+steer": median_time(kernel_steer, reps),
    }


def fmt_time(s: float) -> str:
    if s < 1e-3:
        return f"{s * 1e6:.1f} us"
    if s < 1.0:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5000, help="repetitions at n = 10 (fewer for larger n)")
    ap.add_argument("--no-examples", action="store_true")
    args = ap.parse_args()
    goals = {10: 20e-6, 1000: 5e-3}
    print("## Controller, one evaluation for all vehicles, 5 obstacles (median)\n")
    print("| n | evaluate | kernel | kernel+steer | goal (evaluate) |")
    print("|---:|---:|---:|---:|---|")
    for n in (10, 100, 1000):
        reps = max(50, args.reps * 10 // n) if n > 10 else args.reps
        r = bench_controller(n, reps)
        goal = goals.get(n)
        mark = "" if goal is None else (f"< {fmt_time(goal)}: " + ("met" if r["evaluate"] < goal else "MISSED"))
        print(f"| {n} | {fmt_time(r['evaluate'])} | {fmt_time(r['kernel'])} | "
              f"{fmt_time(r['kernel+steer'])} | {mark} |")
    if args.no_examples:
        return
    print("\n## Shipped examples, wall time of `simulate` (exact form)\n")
    print("| scenario | steps | simulated | wall | converged | goal |")
    print("|---|---:|---:|---:|---|---|")
    for path in sorted((ROOT / "scenarios").glob("*.toml")):
        scenario = load_scenario(path)
        simulate(scenario.with_overrides(simulation=dict(vars(scenario.simulation), t_end=1.0)))
        t0 = time.perf_counter()
        s = simulate(scenario).summary
        wall = time.perf_counter() - t0
        goal = ("< 5 s: " + ("met" if wall < 5.0 else "MISSED")) if path.stem == "ex8_3_obstacles" else ""
        print(f"| {path.stem} | {s['steps']} | {s['t_end']:.0f} s | {wall:.2f} s | "
              f"{'yes' if s['converged'] else 'no'} | {goal} |")


if __name__ == "__main__":
    main()
