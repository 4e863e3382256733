"""Benchmark: one controller evaluation (5 obstacles), each shipped example per engine, a sweep.

    .venv/bin/python benchmarks/bench_control.py [--reps N] [--no-examples] [--no-python] [--sweep]

Prints Markdown tables. Goals on a 2-core machine: ``evaluate`` at n = 10 under 5 us and at
n = 1000 under 5 ms; example 8.3 under 1 s (compiled loop); ``lbcs sweep
sweeps/xi_obstacles.toml`` (100 runs) under 1 minute (``--sweep``, output in a temporary
directory).

Columns: ``evaluate`` is the public API (validation, allocation, both kernels in one compiled
call, L_p for every p); ``two calls`` is what it did before (the field and steering kernels
called one after the other from Python, outputs wrapped in the dataclass); ``kernels`` is the
two kernels alone, no wrapper. Examples: wall time of ``simulate`` with the Python reference
loop and with the compiled loop, and the largest position difference between the two logs.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from interfaces.scenario import load_scenario
from lbcs_control import ControlOutput, ControlParams, Noise, evaluate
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


def median_times(fns: dict, reps: int, warmup: int = 20) -> dict[str, float]:
    """Median time per call of each function, timed in interleaved batches so that a busy
    machine slows every variant alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    samples: dict[str, list[float]] = {name: [] for name in fns}
    batch = max(1, reps // 50)
    for _ in range(max(reps // batch, 5)):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(batch):
                fn()
            samples[name].append((time.perf_counter() - t0) / batch)
    return {name: statistics.median(s) for name, s in samples.items()}


def bench_controller(n: int, reps: int) -> dict[str, float]:
    xy, theta, params = setup(n)
    noise = Noise.none(n, params.obstacles.shape[0])
    fg, v, w, k = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n)
    lyap = np.empty(params.n_subsystems)

    def kernels():
        field_kernel(xy, 0, params.waypoints, params.obstacles, params.alpha, params.delta,
                     params.gamma, params.beta, params.lam, params.zeta, params.r_v, True,
                     noise.xi, noise.varpi, noise.rho, fg, lyap)
        steering_kernel(fg, theta, params.eta, params.v_max, params.chi, v, w, k)

    def two_calls():  # the wrapper as it was before the fused call
        pos = np.ascontiguousarray(xy, dtype=np.float64)
        th = np.ascontiguousarray(theta, dtype=np.float64)
        if pos.shape != (params.n, 2) or not 1 <= 1 <= params.n_subsystems:
            raise ValueError("shape")
        f_g, ly = np.empty((n, 2)), np.empty(params.n_subsystems)
        field_kernel(pos, 0, params.waypoints, params.obstacles, params.alpha, params.delta,
                     params.gamma, params.beta, params.lam, params.zeta, params.r_v, True, 0.0,
                     noise.varpi, noise.rho, f_g, ly)
        vv, ww, kk = np.empty(n), np.empty(n), np.empty(n)
        steering_kernel(f_g, th, params.eta, params.v_max, params.chi, vv, ww, kk)
        return ControlOutput(f_g[:, 0], f_g[:, 1], vv, ww, kk, ly)

    return median_times({"evaluate": lambda: evaluate(xy, theta, 1, params),
                         "two calls": two_calls, "kernels": kernels}, reps)


def fmt_time(s: float) -> str:
    if s < 1e-3:
        return f"{s * 1e6:.1f} us"
    if s < 1.0:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def bench_examples(with_python: bool) -> None:
    print("\n## Shipped examples, wall time of `simulate` (exact form, dt = 0.01, RK4)\n")
    print("| scenario | steps | python loop | compiled loop | speed-up | max position diff | goal |")
    print("|---|---:|---:|---:|---:|---:|---|")
    for path in sorted((ROOT / "scenarios").glob("*.toml")):
        scenario = load_scenario(path)
        short = scenario.with_overrides(simulation=dict(vars(scenario.simulation), t_end=1.0))
        simulate(short, engine="compiled")  # load the compiled code before timing
        runs, walls = {}, {}
        for engine in ("compiled", "python") if with_python else ("compiled",):
            t0 = time.perf_counter()
            runs[engine] = simulate(scenario, engine=engine)
            walls[engine] = time.perf_counter() - t0
        s = runs["compiled"].summary
        goal = ""
        if path.stem == "ex8_3_obstacles":
            goal = "< 1 s: " + ("met" if walls["compiled"] < 1.0 else "MISSED")
        if with_python:
            a, b = runs["compiled"].log.poses, runs["python"].log.poses
            diff = (f"{np.max(np.abs(a[..., :2] - b[..., :2])):.1e} m" if a.shape == b.shape
                    else "different lengths")
            py, gain = fmt_time(walls["python"]), f"{walls['python'] / walls['compiled']:.1f}x"
        else:
            diff = py = gain = "-"
        print(f"| {path.stem} | {s['steps']} | {py} | {fmt_time(walls['compiled'])} | {gain} | "
              f"{diff} | {goal} |")


def bench_sweep() -> None:
    spec = ROOT / "sweeps" / "xi_obstacles.toml"
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as out:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "services.cli", "sweep", str(spec), "--out",
                               out, "--quiet"], cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    print("\n## `lbcs sweep sweeps/xi_obstacles.toml` (100 offline runs of example 8.3)\n")
    print("| wall | exit | goal |")
    print("|---:|---:|---|")
    print(f"| {fmt_time(wall)} | {proc.returncode} | < 60 s: {'met' if wall < 60.0 else 'MISSED'} |")
    if proc.returncode != 0:
        print(proc.stderr.strip()[-2000:], file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5000, help="repetitions at n = 10 (fewer for larger n)")
    ap.add_argument("--no-examples", action="store_true")
    ap.add_argument("--no-python", action="store_true", help="examples: compiled loop only")
    ap.add_argument("--sweep", action="store_true", help="also time the xi_obstacles sweep")
    args = ap.parse_args()
    goals = {10: 5e-6, 1000: 5e-3}
    print("## Controller, one evaluation for all vehicles, 5 obstacles (median)\n")
    print("| n | evaluate | two calls (before) | kernels | goal (evaluate) |")
    print("|---:|---:|---:|---:|---|")
    for n in (10, 100, 1000):
        reps = max(50, args.reps * 10 // n) if n > 10 else args.reps
        r = bench_controller(n, reps)
        goal = goals.get(n)
        mark = "" if goal is None else (f"< {fmt_time(goal)}: " + ("met" if r["evaluate"] < goal else "MISSED"))
        print(f"| {n} | {fmt_time(r['evaluate'])} | {fmt_time(r['two calls'])} | "
              f"{fmt_time(r['kernels'])} | {mark} |")
    if not args.no_examples:
        bench_examples(not args.no_python)
    if args.sweep:
        bench_sweep()


if __name__ == "__main__":
    main()
