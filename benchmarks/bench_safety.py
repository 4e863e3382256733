"""Benchmark: the safety layer per tick, against the control law it filters.

    .venv/bin/python benchmarks/bench_safety.py [--reps N] [--sizes 10,100,1000] [--against REF]

Prints a Markdown table, wall time and (in brackets) this thread's CPU time. Goals (issue 19): the layer within 50 us per tick at n = 10 and 3 ms
at n = 1000 (neighbours only, no n x n). Columns: ``law`` is one ``evaluate`` (the law for every
vehicle, 5 obstacles), ``layer`` one ``SafetyFilter.check`` (the public API: ranges from the
memory, every neighbour pair, the projections), ``kernel`` the compiled filter alone; medians
of interleaved batches, so a busy machine slows each alike. States, each with live limits
(1 m/s/s, 120 deg/s/s, 0.1 s lag, 0.5 s blind, poses 10 ms old):

- ``spread``: the law's commands on a grid 6 sqrt(n) + 20 m wide (neighbours 6 m apart): the
  layer passes everything;
- ``dense``: the same law 3.5 m apart (1 m beyond 2 r_V): every vehicle has neighbours in reach;
- ``pushed``: every vehicle driven at full speed toward the centroid, 3.5 m apart: the layer
  changes most commands (its worst case).

``--against REF`` (a git revision) times the compiled filter of REF beside this tree's, in the
same process, in interleaved batches (this thread's CPU time), after checking that both give the
same commands, statuses and exposures to the bit: a before/after that a busy machine slows alike.
"""

from __future__ import annotations

import argparse
import importlib
import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lbcs_control import ControlParams, evaluate
from lbcs_control.safety import SafetyFilter, SafetyLimits
from lbcs_control.safety_kernels import filter_commands

R_V = 1.253


def state(n: int, spacing: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    grid = int(math.ceil(math.sqrt(n)))
    ij = np.array([(i, j) for i in range(grid) for j in range(grid)][:n], dtype=float)
    xy = ij * spacing + rng.uniform(-0.2, 0.2, (n, 2))
    obstacles = np.array([[-30.0 - 10 * k, -20.0, 3.0] for k in range(5)])
    params = ControlParams.create(n=n, waypoints=np.array([[200.0, 50.0], [400.0, 0.0]]),
                                  obstacles=obstacles)
    theta = rng.uniform(-math.pi, math.pi, n)
    return xy, theta, params


def pushed(xy: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    goal = xy.mean(axis=0)
    err = np.arctan2(goal[1] - xy[:, 1], goal[0] - xy[:, 0]) - theta
    err = np.arctan2(np.sin(err), np.cos(err))
    return np.cos(err), np.clip(2.0 * err, -1.0, 1.0)


def median_times(fns: dict, reps: int, warmup: int = 5) -> dict[str, float]:
    """Median per call of each function, wall and this thread's CPU time (``NAME_cpu``), in
    interleaved batches: on a busy machine the wall time includes waiting for a core."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    samples: dict[str, list[float]] = {name: [] for name in fns}
    samples.update({f"{name}_cpu": [] for name in fns})
    batch = max(1, reps // 40)
    for _ in range(max(reps // batch, 5)):
        for name, fn in fns.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            for _ in range(batch):
                fn()
            samples[name].append((time.perf_counter() - t0) / batch)
            samples[f"{name}_cpu"].append((time.thread_time() - c0) / batch)
    return {name: statistics.median(s) for name, s in samples.items()}


def bench(n: int, kind: str, reps: int) -> dict:
    spacing = 6.0 * math.sqrt(n) / math.ceil(math.sqrt(n)) + 20.0 / math.ceil(math.sqrt(n)) \
        if kind == "spread" else 2 * R_V + 1.0
    xy, theta, params = state(n, spacing)
    out = evaluate(xy, theta, 1, params)
    v, w = (out.v, out.w) if kind != "pushed" else pushed(xy, theta)
    lim = SafetyLimits(r_v=params.r_v, eta=params.eta, v_max=params.v_max,
                       w_max=2.0 * params.v_max / params.eta, obstacles=params.obstacles)
    filt = SafetyFilter(lim, n)
    hold, age = np.zeros(n, dtype=bool), np.full(n, 0.01)
    filt.apply(0.0, xy, theta, v, w, hold, v, w, age)  # a tick's memory, as live
    res = filt.check(0.05, xy, theta, v, w, hold, v, w, age)
    vo, wo = np.empty(n), np.empty(n)
    st, ex = np.empty(n, dtype=np.int8), np.empty(n, dtype=np.int64)
    lo, hi = np.minimum(v, v), np.maximum(v, v)
    wl, wh = np.minimum(w, w), np.maximum(w, w)
    tau1, cap = age + lim.lag_s, age + lim.lag_s + lim.blind_s - 0.05

    def kernel():
        filter_commands(xy, theta, np.ones(n, dtype=bool), v, w, hold, lo, hi, wl, wh, tau1, cap,
                        lim.obstacles, lim.separation_m, lim.obstacle_clearance_m, lim.blind_s,
                        lim.eta, lim.v_max, lim.w_max, lim.accel_m_s2, lim.decel_m_s2,
                        lim.turn_accel_rad_s2, vo, wo, st, ex)

    t = median_times({
        "law": lambda: evaluate(xy, theta, 1, params),
        "layer": lambda: filt.check(0.05, xy, theta, v, w, hold, v, w, age),
        "kernel": kernel,
    }, reps if n <= 100 else max(reps // 20, 20))
    return dict(n=n, kind=kind, changed=int(res.intervened.sum()), braking=int(res.braking.sum()), **t)


def load_revision(rev: str, into: Path):
    """The safety kernels of git revision ``rev`` as a package of their own (lbcs_ref)."""
    root = Path(__file__).resolve().parent.parent
    pkg = into / "lbcs_ref"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name in ("safety_bound.py", "safety_kernels.py"):
        text = subprocess.run(["git", "show", f"{rev}:lbcs_control/{name}"], cwd=root, check=True,
                              capture_output=True, text=True).stdout
        (pkg / name).write_text(text)
    sys.path.insert(0, str(into))
    return importlib.import_module("lbcs_ref.safety_kernels")


def kernel_call(mod, n: int, kind: str):
    """``mod.filter_commands`` on bench()'s state, and its output arrays."""
    spacing = 6.0 * math.sqrt(n) / math.ceil(math.sqrt(n)) + 20.0 / math.ceil(math.sqrt(n)) \
        if kind == "spread" else 2 * R_V + 1.0
    xy, theta, params = state(n, spacing)
    out = evaluate(xy, theta, 1, params)
    v, w = (out.v, out.w) if kind != "pushed" else pushed(xy, theta)
    lim = SafetyLimits(r_v=params.r_v, eta=params.eta, v_max=params.v_max,
                       w_max=2.0 * params.v_max / params.eta, obstacles=params.obstacles)
    hold, age, valid = np.zeros(n, dtype=bool), np.full(n, 0.01), np.ones(n, dtype=bool)
    res = (np.empty(n), np.empty(n), np.empty(n, dtype=np.int8), np.empty(n, dtype=np.int64))
    tau1, cap = age + lim.lag_s, age + lim.lag_s + lim.blind_s - 0.05

    def call():
        mod.filter_commands(xy, theta, valid, v, w, hold, v, v, w, w, tau1, cap, lim.obstacles,
                            lim.separation_m, lim.obstacle_clearance_m, lim.blind_s, lim.eta,
                            lim.v_max, lim.w_max, lim.accel_m_s2, lim.decel_m_s2,
                            lim.turn_accel_rad_s2, *res)
    return call, res


def against(rev: str, sizes: list[int], reps: int) -> None:
    from lbcs_control import safety_kernels
    with tempfile.TemporaryDirectory() as tmp:
        ref = load_revision(rev, Path(tmp))
        print(f"| n | state | changed | kernel at {rev} (CPU) | kernel here (CPU) | speed-up | same to the bit |")
        print("|---:|---|---:|---:|---:|---:|---|")
        for n in sizes:
            for kind in ("spread", "dense", "pushed"):
                (old, r_old), (new, r_new) = kernel_call(ref, n, kind), kernel_call(safety_kernels, n, kind)
                old()
                new()
                same = all(a.tobytes() == b.tobytes() for a, b in zip(r_old, r_new))
                t = median_times({"old": old, "new": new}, reps if n <= 100 else max(reps // 20, 20))
                fmt = (lambda s: f"{s * 1e6:.1f} us") if n <= 100 else (lambda s: f"{s * 1e3:.2f} ms")
                changed = int(((r_new[2] == 1) | (r_new[2] == 2)).sum())
                print(f"| {n} | {kind} | {changed} of {n} | {fmt(t['old_cpu'])} | {fmt(t['new_cpu'])} | "
                      f"{t['old_cpu'] / t['new_cpu']:.2f}x | {'yes' if same else 'NO'} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=2000)
    ap.add_argument("--sizes", default="10,100,1000")
    ap.add_argument("--against", metavar="REV", help="time the compiled filter of git revision REV "
                    "beside this tree's (interleaved, same process) and check they agree")
    args = ap.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    if args.against:
        against(args.against, sizes, args.reps)
        import os
        print(f"\nload average {os.getloadavg()[0]:.1f}")
        return
    print("| n | state | changed | law | layer (CPU) | kernel (CPU) | layer / law | goal |")
    print("|---:|---|---:|---:|---:|---:|---:|---|")
    for n in sizes:
        goal = {10: "50 us", 1000: "3 ms"}.get(n, "")
        for kind in ("spread", "dense", "pushed"):
            r = bench(n, kind, args.reps)
            fmt = (lambda s: f"{s * 1e6:.1f} us") if n <= 100 else (lambda s: f"{s * 1e3:.2f} ms")
            print(f"| {n} | {kind} | {r['changed']} of {n} | {fmt(r['law'])} | {fmt(r['layer'])} "
                  f"({fmt(r['layer_cpu'])}) | {fmt(r['kernel'])} ({fmt(r['kernel_cpu'])}) | "
                  f"{r['layer'] / r['law']:.1f}x | {goal} |", flush=True)
    import os
    print(f"\nload average {os.getloadavg()[0]:.1f} (2 cores: above 2, the wall times include waiting)")


if __name__ == "__main__":
    main()
