"""``lbcs sweep SPEC``: parameter sweeps over scenarios, offline (process pool) or live (``lbcs up``).

    lbcs sweep SPEC [--out DIR] [--workers N] [--engine local|dask|ray] [--scheduler ADDR] [--scheduler-timeout S]
                    [--seeds N] [--quiet]

SPEC is a TOML file (format in ``docs/sweeps.md``)::

    [sweep]
    name = "xi_obstacles"
    scenario = "../scenarios/ex8_3_obstacles.toml"   # relative to the spec file
    mode = "offline"                                  # or "live"
    seeds = 20                                        # a count (0..N-1) or a list of seeds

    [grid]                 # cartesian product of every key; dotted scenario paths
    noise.xi = [0.0, 0.25, 0.5, 0.75, 1.0]

    [set]                  # fixed overrides applied to every run
    simulation.stop_on_convergence = true

    [placement]            # how seeds and vehicles.n change the initial poses
    jitter_m = 0.5                     # explicit poses: seeded uniform jitter +- jitter_m
    jitter_heading_rad = 0.3           # ... and +- this on the heading
    spread_per_sqrt_n_m = 7.6          # vehicles.n: random placement, spread = k sqrt(n)

    [live]                 # mode = "live" only
    speedup = 10.0
    parallel = 1           # missions at a time (1-2: they need the CPU)

Seeds. Seed s (an integer >= 0) of a run sets ``noise.seed = base + s``, ``impairment.seed =
base + s`` and the initial placement: with random placement ``vehicles.random.seed = base + s``
(so seed 0 is exactly the scenario file); with explicit poses, seed 0 keeps them and seed
s > 0 adds a seeded uniform perturbation (``placement.jitter_m``, ``placement.jitter_heading_rad``;
re-drawn until the start is feasible). ``placement.rule = "fixed"`` keeps the poses for every
seed (only the noise seeds change).

Outputs in ``--out`` (default ``out/sweeps/<name>``): ``runs.jsonl`` (one JSON object per run,
written as runs finish), ``cells.csv`` and ``cells.md`` (one row per parameter combination),
``limits.md`` (where the controller fails) and one PNG per metric against the swept parameter.

Exit codes: 0 the sweep ran (whatever the missions did: failures are results), 1 some runs
could not be executed (errors, recorded in runs.jsonl), 2 bad spec or option
(``error: sweep spec ...`` on stderr, never a traceback).

Live runs keep, per run, the generated scenario file, the output of ``lbcs up`` and the service
logs in ``--runs-dir`` (default ``OUT/live_runs``); the run's ``detail`` field quotes the
mission's own reason.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

from .build import RunTask, load_spec, make_tasks
from .engines import DASK_CONNECT_TIMEOUT_S, ENGINES, Engine, EngineError, check_engine
from .plots import write_axis_panels, write_plots
from .report import aggregate, limits_text, write_tables
from .runs import run_live, run_offline
from .spec import SpecError, SweepSpec

from services.core.args import positive_duration_s, positive_int
from services.core.exit_codes import EXIT_FAILED as EXIT_RUN_ERRORS, EXIT_OK, EXIT_USAGE as EXIT_BAD_INPUT


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC", help="sweep spec TOML (docs/sweeps.md)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output directory (default out/sweeps/<name>)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="offline worker processes (default: CPU cores); live: missions at a time")
    parser.add_argument("--engine", choices=ENGINES, default="local",
                        help="offline executor: local process pool, dask.distributed or ray")
    parser.add_argument("--scheduler", default=None, metavar="ADDR",
                        help="dask scheduler (tcp://host:8786) or ray address; default a local cluster")
    parser.add_argument("--scheduler-timeout", type=positive_duration_s, default=DASK_CONNECT_TIMEOUT_S,
                        metavar="S", help="how long to try to reach the dask scheduler before failing, s "
                                          f"(default {DASK_CONNECT_TIMEOUT_S:g})")
    parser.add_argument("--seeds", type=positive_int, default=None, metavar="N",
                        help="override the spec's seeds with 0..N-1 (quick look)")
    parser.add_argument("--runs-dir", type=Path, default=None, metavar="DIR",
                        help="live: per-run scenario file, lbcs up output and service logs "
                             "(default OUT/live_runs)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no summary")


def run(args: argparse.Namespace) -> int:
    try:
        if args.workers is not None and args.workers < 1:
            raise SpecError("--workers", f"{args.workers} must be >= 1")
        if args.seeds is not None and args.seeds < 1:
            raise SpecError("--seeds", f"{args.seeds} must be >= 1")
        spec = load_spec(args.spec, seeds_override=args.seeds)
        if spec.mode == "offline":
            check_engine(args.engine)
        elif args.engine != "local":
            raise SpecError("--engine", f"{args.engine}: live runs start `lbcs up` on this machine; use local")
        tasks = make_tasks(spec)
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = args.out or Path("out") / "sweeps" / spec.name
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(spec.path, out / "spec.toml")
    try:
        records = execute(spec, tasks, out, workers=args.workers, engine=args.engine, scheduler=args.scheduler,
                          quiet=args.quiet, runs_dir=args.runs_dir, scheduler_timeout_s=args.scheduler_timeout)
    except EngineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    rows = aggregate(spec, records)
    write_tables(spec, rows, out)
    r_v = next((r["protective_radius_m"] for r in records if r.get("protective_radius_m")), None)
    limits = limits_text(spec, rows, r_v)
    (out / "limits.md").write_text(limits, encoding="utf-8")
    plots = write_plots(spec, records, rows, out)
    if spec.grid_rule == "star" and spec.grid:
        plots.append(write_axis_panels(records, [k for k, _ in spec.grid], spec.baseline,
                                       out / "min_separation_by_axis.png",
                                       f"{spec.name}: min separation, one axis at a time", r_v))
    if not args.quiet:
        print((out / "cells.md").read_text(encoding="utf-8"))
        print(limits)
        print(f"sweep {spec.name}: {len(records)} runs in {out} (runs.jsonl, cells.csv, cells.md, limits.md, "
              f"{len(plots)} PNGs)")
    return EXIT_RUN_ERRORS if any(r.get("reason") == "error" for r in records) else EXIT_OK


def execute(spec: SweepSpec, tasks: list[RunTask], out: Path, *, workers: int | None = None,
            engine: str = "local", scheduler: str | None = None, quiet: bool = True,
            runs_dir: Path | None = None, scheduler_timeout_s: float = DASK_CONNECT_TIMEOUT_S) -> list[dict]:
    """Run every task, appending each record to ``out/runs.jsonl`` as it finishes."""
    from tqdm import tqdm

    from sim_plant.analysis.summary import json_safe

    jsonl = out / "runs.jsonl"
    records: list[dict] = []
    bar = tqdm(total=len(tasks), desc=f"sweep {spec.name}", unit="run", file=sys.stderr, disable=quiet,
               dynamic_ncols=True)
    with jsonl.open("w", encoding="utf-8") as fh:
        def emit(rec: dict) -> None:
            rec = json_safe(rec)
            records.append(rec)
            fh.write(json.dumps(rec, allow_nan=False) + "\n")
            fh.flush()
            bar.update(1)
            fails = sum(1 for r in records if not r.get("success"))
            bar.set_postfix_str(f"fail {fails}", refresh=False)

        if spec.mode == "offline":
            n_workers = workers or os.cpu_count() or 1
            for rec in Engine(engine, n_workers, scheduler, scheduler_timeout_s).map(run_offline, tasks):
                emit(rec)
        else:
            stem = f"sweep{os.getpid()}-{int(time.time()) % 100000}"
            runs_dir = runs_dir or out / "live_runs"
            n_par = workers or spec.live.parallel
            if n_par <= 1:
                for t in tasks:
                    emit(run_live(t, spec, runs_dir, stem))
            else:
                from concurrent.futures import ThreadPoolExecutor, as_completed

                with ThreadPoolExecutor(max_workers=n_par) as pool:
                    futures = [pool.submit(run_live, t, spec, runs_dir, stem) for t in tasks]
                    for f in as_completed(futures):
                        emit(f.result())
    bar.close()
    records.sort(key=lambda r: (r["cell_index"], r["seed"]))
    return records
