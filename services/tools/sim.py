"""``lbcs sim`` and ``lbcs check``: offline closed-loop simulation of a scenario file, no network.

    lbcs sim SCENARIO [--form paper|exact] [--switching paper|distance|arrival] [--xi X] [--seed N]
                      [--t-end S] [--engine auto|compiled|python] [--safety-filter] [--json FILE]
                      [--plot DIR] [--out FILE.mcap] [--quiet]

The pure law runs by default (the paper's results measure it); ``--safety-filter`` adds the
safety layer (lbcs_control.safety) as this loop's plant needs it: ideal actuation re-commanded
every step, the scenario's ``safety.margin_m``. The summary says which ran and how often the
layer changed each vehicle's command.
    lbcs check SCENARIO

Precedence of settings: command line > scenario file > defaults. Command-line overrides are
applied to the scenario and validated again, so ``--switching distance`` on a route that
violates ordering (11) is rejected like the file would be.

Exit codes: 0 converged and arrived (every vehicle within the arrival radius of the target, as
a live mission judges it: sim_plant.analysis.arrival), 1 not (stalled, still moving at t_end, or a vehicle
outside), 2 bad scenario
or bad option (``error: scenario field 'x.y' = value: reason`` on stderr, never a traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Mapping

ADD_ARGUMENTS_TAKES_NAME = True

from services.core.args import positive_duration_s, probability, seed
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE


def add_arguments(parser: argparse.ArgumentParser, name: str = "sim") -> None:
    from interfaces.scenario import SWITCHING_RULES

    parser.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file (docs/scenarios.md)")
    if name == "check":
        parser.epilog = "example:  lbcs check scenarios/ex8_3_obstacles.toml"
        return
    parser.epilog = ("examples:  lbcs sim scenarios/ex8_3_obstacles.toml --plot figs   |   "
                     "lbcs sim scenarios/ex9_1_noise.toml --xi 0.5 --seed 3 --json summary.json")
    parser.add_argument("--form", choices=["paper", "exact"], default=None,
                        help="controller form: (20)-(21) as printed, or the exact gradient of L_p "
                             "(default: the scenario's)")
    parser.add_argument("--switching", choices=SWITCHING_RULES, default=None,
                        help="switching rule: paper = (18) as printed, nothing added; distance = (18) "
                             "plus rest capture; arrival = on entering the landmark's disc, plus rest "
                             "and pass capture (default: the scenario's)")
    parser.add_argument("--xi", type=probability, default=None, help="noise level xi in [0, 1] of (31) (default: the scenario's)")
    parser.add_argument("--seed", type=seed, default=None, help="seed of the noise generator (default: the scenario's)")
    parser.add_argument("--t-end", type=positive_duration_s, default=None, dest="t_end",
                        help="simulated time to run, s (default: the scenario's simulation.t_end)")
    parser.add_argument("--engine", choices=["auto", "compiled", "python"], default="auto",
                        help="closed loop: compiled (one numba kernel), python (the readable "
                             "reference, same trajectory to rounding), auto: compiled when it "
                             "supports the options (default)")
    parser.add_argument("--safety-filter", action="store_true",
                        help="run the safety layer on every step's commands (default: the pure law); "
                             "the summary counts its interventions per vehicle")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE",
                        help="write the JSON summary to this file (NaN/inf as null; default: none)")
    parser.add_argument("--plot", type=Path, default=None, metavar="DIR",
                        help="write trajectory.png, separation.png, lyapunov.png and speeds.png into this directory "
                             "(default: none)")
    parser.add_argument("--out", type=Path, default=None, metavar="FILE.mcap",
                        help="also write the run to this MCAP file (same layout as a live recording; "
                             "default: none)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no summary text")


def run(args: argparse.Namespace) -> int:
    from interfaces.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
        if getattr(args, "command", "sim") == "check":
            print(describe(scenario))
            return EXIT_OK
        scenario = apply_overrides(scenario, form=args.form, switching=args.switching, xi=args.xi,
                                   seed=args.seed, t_end=args.t_end)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    from services.core.out_paths import check_outputs

    if not check_outputs("sim", (args.json, "--json", False), (args.plot, "--plot", True),
                         (args.out, "--out", False)):
        return EXIT_USAGE  # before the run, not a traceback after it
    return _simulate_and_report(scenario, args)


def apply_overrides(scenario, *, form=None, switching=None, xi=None, seed=None, t_end=None):
    """The scenario with command-line values replacing the file's; validated again."""
    from interfaces.scenario import scenario_to_dict

    data = scenario_to_dict(scenario)
    changes: dict[str, Any] = {}
    if form is not None or switching is not None:
        ctl = dict(data["controller"])
        if form is not None:
            ctl["form"] = form
        if switching is not None:
            ctl["switching"] = switching
        changes["controller"] = ctl
    if xi is not None or seed is not None:
        noise = dict(data["noise"])
        if xi is not None:
            noise["xi"] = xi
        if seed is not None:
            noise["seed"] = seed
        changes["noise"] = noise
    if t_end is not None:
        changes["simulation"] = dict(data["simulation"], t_end=t_end)
    return scenario.with_overrides(**changes) if changes else scenario


def _simulate_and_report(scenario, args: argparse.Namespace) -> int:
    from sim_plant.simulate import EngineUnsupported, simulate

    bar, progress = _progress_bar(scenario.simulation.t_end, disable=args.quiet)
    try:
        result = simulate(scenario, progress=progress, engine=getattr(args, "engine", "auto"),
                          safety_filter=getattr(args, "safety_filter", False))
    except EngineUnsupported as exc:
        print(f"error: --engine: {exc}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        if bar is not None:
            bar.close()
    summary = result.summary
    if not args.quiet:
        print(format_summary(summary, scenario.geometry.v_max) + f" [{result.engine} loop]")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary.to_json(), indent=2, allow_nan=False) + "\n",
                             encoding="utf-8")
        if not args.quiet:
            print(f"summary written to {args.json}")
    if args.plot is not None:
        from sim_plant.analysis.plots import write_figures

        paths = write_figures(result.log, scenario, args.plot)
        if not args.quiet:
            print("figures written: " + ", ".join(str(p) for p in paths))
    if getattr(args, "out", None) is not None:
        from services.tools.sim_export import write_sim_mcap

        samples = len(result.log.t)
        if not args.quiet:
            print(f"writing the recording {args.out} ({samples} samples x {scenario.n} vehicles)...",
                  file=sys.stderr, flush=True)
        bar, step = _count_bar(samples, "writing the recording", "sample", disable=args.quiet)
        try:
            write_sim_mcap(result, args.out, progress=step)
        finally:
            if bar is not None:
                bar.close()
        if not args.quiet:
            size = Path(args.out).stat().st_size / 1e6
            print(f"recording written to {args.out} ({size:.1f} MB)")
    return EXIT_OK if summary.converged and summary.arrived else EXIT_FAILED


def _progress_bar(t_end: float, disable: bool):
    """A tqdm bar on stderr in simulated seconds; none when quiet or stderr is not a terminal.
    Until the first step is reported it says that the loop may be compiling (the first run
    after an install: numba, about 20 s), and its clock keeps running meanwhile."""
    if disable or not sys.stderr.isatty():
        return None, None
    import threading

    from tqdm import tqdm

    bar = tqdm(total=round(t_end), unit="s", desc="starting (the first run compiles the loop, ~20 s)",
               file=sys.stderr, leave=False,
               bar_format="{desc} {bar} {n_fmt}/{total_fmt} s sim [{elapsed}<{remaining}] {postfix}")
    started = threading.Event()

    def tick() -> None:  # the elapsed time moves while nothing is reported
        while not started.wait(1.0) and not bar.disable:
            bar.refresh()

    threading.Thread(target=tick, name="sim-bar", daemon=True).start()

    def progress(t_s: float, t_end_s: float, p: int) -> None:
        if not started.is_set():
            started.set()
            bar.set_description_str("simulating", refresh=False)
        bar.update(round(t_s) - bar.n)
        bar.set_postfix_str(f"p={p}", refresh=False)

    return bar, progress


def _count_bar(total: int, desc: str, unit: str, disable: bool):
    """A tqdm bar on stderr counting to ``total``; none when quiet or stderr is not a terminal."""
    if disable or not sys.stderr.isatty():
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, leave=False)

    def step(done: int, total_: int) -> None:
        bar.update(done - bar.n)

    return bar, step


def _fmt(x: Any, spec: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec)


def format_summary(s: Mapping[str, Any], v_max: float | None = None) -> str:
    """A short human summary of a run."""
    r_v = s["protective_radius"]
    vmax_text = "" if v_max is None else f" vs v_max = {v_max:.3f} m/s"
    if s["converged"]:
        verdict = f"CONVERGED at t = {_fmt(s['t_converged'], '.2f')} s"
    elif s["stalled"]:
        verdict = (f"NOT CONVERGED: STALLED at t = {_fmt(s['t_end'], '.2f')} s in subsystem "
                   f"p = {s['final_subsystem']} (centroid at rest away from its landmark)")
    else:
        verdict = (f"NOT CONVERGED by t = {_fmt(s['t_end'], '.2f')} s "
                   f"(subsystem p = {s['final_subsystem']}, still moving)")
    sep_ok = "ok" if s["min_separation"] >= 2 * r_v else "COLLISION"
    clear = s["min_obstacle_clearance"]
    if clear is None:
        clear_line = "no obstacles"
    else:
        clear_line = f"{_fmt(clear)} m vs r_V = {r_v:.3f} m ({'ok' if clear >= r_v else 'COLLISION'})"
    switches = ", ".join(f"{t:.2f} s ({why})" for t, why in zip(s["switch_times"], s["switch_reasons"]))
    mono = "yes" if s["lyapunov_monotone"] else (
        f"NO ({s['lyapunov_violations']} increases, max relative {s['lyapunov_max_rel_increase']:.2e})")
    lines = [
        f"scenario {s['scenario']}: n = {s['n']}, form = {s['form']}, switching = {s['switching']}, "
        f"xi = {s['xi']:g}",
        f"  {verdict}",
        f"  final centroid error      {_fmt(s['final_centroid_error'], '.3g')} m",
        f"  arrived (every vehicle)   {'yes' if s['arrived'] else 'NO'}: {s['arrival_reason']}",
        f"  min separation            {_fmt(s['min_separation'])} m vs 2 r_V = {2 * r_v:.3f} m ({sep_ok})",
        f"  min obstacle clearance    {clear_line}",
        f"  switch times              {switches or 'none'}",
        f"  L_p monotone (active p)   {mono}",
        f"  max speed                 {_fmt(s['max_speed'])} m/s{vmax_text}",
        f"  max turn rate             {_fmt(s['max_turn_rate'])} rad/s vs 2 v_max/eta = "
        f"{_fmt(s['turn_rate_bound'])} rad/s",
        f"  max steering angle needed {math.degrees(s['max_steering_angle']):.1f} deg vs phi_max = "
        f"{math.degrees(s['phi_max']):.1f} deg, exceeded in "
        f"{100 * s['steering_limit_exceeded_fraction']:.2f}% of moving samples",
        f"  safety layer              {_safety_line(s)}",
        f"  wall time                 {s['wall_time_s']:.2f} s ({s['steps']} steps to t = {s['t_end']:.2f} s, "
        f"stop: {s['stop_reason']})",
    ]
    return "\n".join(lines)


def _safety_line(s: Mapping[str, Any]) -> str:
    """Whether the safety layer ran, and what it did."""
    if s.get("safety_filter") is None:
        return "unknown (not recorded)"
    if not s["safety_filter"]:
        return "off (the pure law)"
    counts = s.get("safety_interventions") or {}
    braking = s.get("safety_braking") or {}
    total = sum(counts.values())
    if not total:
        return "on, 0 interventions"
    top = ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])[:4] if v)
    stops = sum(braking.values())
    return f"on, {total} interventions ({top}){f'; {stops} with no safe command, braking' if stops else ''}"


def describe(scenario) -> str:
    """What ``lbcs check`` prints: the scenario's geometry and the distances d_LMp of (10)."""
    import numpy as np

    from lbcs_control import landmark_distances

    c0 = scenario.poses[:, :2].mean(axis=0)
    d_lm = landmark_distances(c0, scenario.waypoints)
    ctl = scenario.controller
    lines = [
        f"scenario {scenario.name}: OK",
        f"  description  {scenario.description or '-'}",
        f"  vehicles     n = {scenario.n}, r_V = {scenario.geometry.r_v:.4f} m, "
        f"initial centroid ({c0[0]:.2f}, {c0[1]:.2f})",
        f"  controller   form = {ctl.form}, switching = {ctl.switching}, rest_capture = "
        f"{str(ctl.rest_capture).lower()}, zeta = {ctl.zeta:g}, xi = {scenario.noise.xi:g}",
        f"  simulation   dt = {scenario.simulation.dt:g} s, t_end = {scenario.simulation.t_end:g} s",
    ]
    for k, (x, y, r) in enumerate(scenario.landmarks):
        lines.append(f"  landmark {k + 1:<3} ({x:.2f}, {y:.2f}) r = {r:g} m   d_LM{k + 1} = {d_lm[k]:.2f} m")
    from sim_plant.analysis.arrival import scenario_arrival_radius_m

    tx, ty, tr = scenario.target
    lines.append(f"  target       ({tx:.2f}, {ty:.2f}) r = {tr:g} m   d_LM{len(d_lm)} = {d_lm[-1]:.2f} m   "
                 f"arrival radius (every vehicle) {scenario_arrival_radius_m(scenario):.2f} m")
    if scenario.obstacles.shape[0] == 0:
        lines.append("  obstacles    none")
    for k, (x, y, r) in enumerate(scenario.obstacles):
        lines.append(f"  obstacle {k + 1:<3} ({x:.2f}, {y:.2f}) r = {r:g} m")
    ordered = bool(np.all(np.diff(d_lm) > 0))
    lines.append(f"  d_LM increasing (ordering (11)): {'yes' if ordered else 'no'}")
    return "\n".join(lines)
