"""Benchmark: how the control law and the offline simulator scale with the number of vehicles.

    .venv/bin/python benchmarks/bench_scale.py [--sizes 10,50,...] [--budget-s 0.3]

For n = 10, 50, 100, 200, 500, 1000 vehicles (random placement at constant density, spread
7.6 m * sqrt(n), 3 obstacles, 2 waypoints) it measures, median over repetitions:

- ``evaluate``: one control evaluation through the public API (:func:`lbcs_control.evaluate`:
  validation, f/g, steering laws, every L_p), what a controller tick costs;
- ``kernel+steer``: the fused numba kernels alone (field + steering), the floor of a tick;
- ``RK4 step``: one closed-loop RK4 step of the simulator (four controller evaluations);
- ``noise draw``: drawing the n x n noise matrix of (31) for one step (xi > 0 only);
- memory: peak Python/numpy allocation of one ``evaluate`` and of one noisy RK4 step
  (tracemalloc), and the process's max RSS (``resource.getrusage``) at the end of each size;
- the share of the tick budget one ``evaluate`` uses at 50 Hz (20 ms) and 10 Hz (100 ms).

Prints a Markdown table, then fits t(n) = a + b n + c n^2 to ``evaluate`` and states the
largest n whose all-pairs term fits the 50 Hz and 10 Hz tick on this machine (single core;
the controller must also leave time for the bus, so "fits" means within 50% of the budget).
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from lbcs_control import ControlParams, Noise, evaluate  # noqa: E402
from lbcs_control.kernels import field_kernel, steering_kernel  # noqa: E402
from sim_plant.kinematics import closed_loop_rk4  # noqa: E402

SIZES = (10, 50, 100, 200, 500, 1000)
RATES_HZ = (50.0, 10.0)
HEADROOM = 0.5  # a tick may spend at most this share of its period on the control law


def setup(n: int, seed: int = 0):
    """n vehicles >= 3 m apart in a square of side 7.6 sqrt(n) m (constant density), 3 obstacles."""
    rng = np.random.default_rng(seed)
    side = 7.6 * math.sqrt(n)
    grid = int(math.ceil(math.sqrt(n)))
    cell = side / grid
    ij = np.array([(i, j) for i in range(grid) for j in range(grid)][:n], dtype=float)
    xy = ij * cell + rng.uniform(-0.2, 0.2, (n, 2)) * min(cell - 2.6, 1.0) - side / 2
    obstacles = np.array([[side, 0.0, 4.0], [side + 20.0, 10.0, 6.0], [side + 20.0, -10.0, 6.0]])
    params = ControlParams.create(n=n, waypoints=np.array([[2000.0, 0.0], [2500.0, 0.0]]),
                                  obstacles=obstacles)
    theta = rng.uniform(-math.pi, math.pi, n)
    return xy, theta, params


def median_time(fn, budget_s: float, min_reps: int = 5) -> float:
    fn()  # warm up (numba compile, caches)
    t0 = time.perf_counter()
    fn()
    one = max(time.perf_counter() - t0, 1e-7)
    batch = max(1, int(0.01 / one))
    samples = []
    deadline = time.perf_counter() + budget_s
    while len(samples) < min_reps or time.perf_counter() < deadline:
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        samples.append((time.perf_counter() - t0) / batch)
        if len(samples) >= 200:
            break
    return statistics.median(samples)


def peak_bytes(fn) -> int:
    tracemalloc.start()
    tracemalloc.reset_peak()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def bench(n: int, budget_s: float) -> dict[str, float]:
    xy, theta, p = setup(n)
    q = p.obstacles.shape[0]
    quiet = Noise.none(n, q)
    rng = np.random.default_rng(1)
    noisy = Noise.draw(rng, 0.5, n, q)
    fg, v, w, k = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n)
    lyap = np.empty(p.n_subsystems)
    state = np.column_stack([xy, theta])

    def kernel_steer():
        field_kernel(xy, 0, p.waypoints, p.obstacles, p.alpha, p.delta, p.gamma, p.beta, p.lam, p.zeta,
                     p.r_v, True, quiet.xi, quiet.varpi, quiet.rho, fg, lyap)
        steering_kernel(fg, theta, p.eta, p.v_max, p.chi, v, w, k)

    def rk4(noise=quiet):
        closed_loop_rk4(state, 0.01, 0, p.waypoints, p.obstacles, p.alpha, p.delta, p.gamma, p.beta, p.lam,
                        p.zeta, p.r_v, True, noise.xi, noise.varpi, noise.rho, p.eta, p.v_max, p.chi,
                        fg, v, w, k, lyap)

    def rk4_noisy():
        rk4(Noise.draw(rng, 0.5, n, q))

    out = {
        "evaluate": median_time(lambda: evaluate(xy, theta, 1, p), budget_s),
        "kernel+steer": median_time(kernel_steer, budget_s),
        "rk4": median_time(rk4, budget_s),
        "rk4_noisy": median_time(lambda: rk4(noisy), budget_s),
        "noise_draw": median_time(lambda: Noise.draw(rng, 0.5, n, q), budget_s),
        "mem_evaluate": peak_bytes(lambda: evaluate(xy, theta, 1, p)),
        "mem_rk4_noisy": peak_bytes(rk4_noisy),
    }
    out["max_rss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0  # Linux: KiB
    return out


def fmt_time(s: float) -> str:
    if s < 1e-3:
        return f"{s * 1e6:.1f} us"
    if s < 1.0:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def fmt_bytes(b: float) -> str:
    return f"{b / 1e6:.2f} MB" if b >= 1e5 else f"{b / 1e3:.1f} kB"


def max_n(sizes, times, budget: float) -> tuple[int, int | None]:
    """(largest measured n under budget, n where the quadratic fit crosses the budget)."""
    measured = max((n for n, t in zip(sizes, times) if t <= budget), default=0)
    if len(sizes) < 3:
        return measured, None
    a, b, c = np.polynomial.polynomial.polyfit(np.array(sizes, float), np.array(times), 2)
    if c <= 0:
        return measured, None
    roots = np.roots([c, b, a - budget])
    real = [r.real for r in roots if abs(r.imag) < 1e-9 and r.real > 0]
    return measured, (int(max(real)) if real else None)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)), help="comma-separated n")
    ap.add_argument("--budget-s", type=float, default=0.3, help="timing budget per measurement, s")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    rows = {}
    for n in sizes:
        rows[n] = bench(n, args.budget_s)
    print("## Scale: control law and simulator against n (median, one core)\n")
    print("| n | evaluate | kernel+steer | RK4 step | RK4 step, xi>0 | noise draw | "
          "mem evaluate | mem RK4 xi>0 | max RSS | tick 50 Hz | tick 10 Hz |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, r in rows.items():
        shares = [f"{100 * r['evaluate'] * hz:.1f}%" for hz in RATES_HZ]
        print(f"| {n} | {fmt_time(r['evaluate'])} | {fmt_time(r['kernel+steer'])} | {fmt_time(r['rk4'])} | "
              f"{fmt_time(r['rk4_noisy'] + r['noise_draw'])} | {fmt_time(r['noise_draw'])} | "
              f"{fmt_bytes(r['mem_evaluate'])} | {fmt_bytes(r['mem_rk4_noisy'])} | {fmt_bytes(r['max_rss'])} | "
              f"{shares[0]} | {shares[1]} |")
    print("\n'tick' is the share of the controller period one `evaluate` takes (20 ms at 50 Hz, "
          "100 ms at 10 Hz). RK4 step, xi>0 includes the noise draw.\n")
    times = [rows[n]["evaluate"] for n in sizes]
    for hz in RATES_HZ:
        budget = HEADROOM / hz
        measured, fitted = max_n(sizes, times, budget)
        fit_text = f"; the fit t(n) = a + b n + c n^2 reaches it at n ~ {fitted}" if fitted else ""
        print(f"- {hz:g} Hz ({1e3 / hz:.0f} ms tick, {100 * HEADROOM:.0f}% = {1e3 * budget:.0f} ms for the "
              f"control law): all-pairs term fits up to n = {measured} of the sizes measured{fit_text}.")
    sim_budget = [(n, rows[n]["rk4"]) for n in sizes]
    print("- offline: simulating 1 s at dt = 0.01 s (100 RK4 steps) takes "
          + ", ".join(f"{fmt_time(100 * t)} at n = {n}" for n, t in sim_budget) + ".")
    return 0


if __name__ == "__main__":
    sys.exit(main())
