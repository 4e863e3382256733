"""Benchmark-like sweep: the safety layer against actuators, the link and the operator (issue 19).

    nice -n 10 .venv/bin/python benchmarks/safety_sweep.py [--out DIR] [--workers N] [--quick]
                                                           [--no-docs]

Runs ``lbcs sweep``'s sampled offline simulator (the live timing: controller 20 Hz, poses 50 Hz,
physics 100 Hz, :mod:`sim_plant.sampled`) on the paper's examples, ``short_mission`` and
``mavlink_short``, each cell without and with the safety layer, over one axis at a time (a star
around a rover-like baseline: 1 m/s/s, 120 deg/s/s, 0.1 s lag, 0.5 s command timeout) and a few
combinations: acceleration limit, actuation lag, command latency, pose delay, pose noise and the
law's noise, radio cuts (the vehicles drive on their last command up to the command timeout,
then brake), the command timeout itself (the blind time: a rover's GUID_TIMEOUT of 3 s) and a
run-time parameter change at t = 15 s (``controller.beta = 0`` switches the law's own pair
avoidance off). The layer is told the vehicles' true limits (``sampled.declare``).

Writes, in ``--out`` (default ``out/safety_sweep``): one sweep spec per scenario (``specs/``:
re-run any with ``lbcs sweep``) and ``runs.jsonl``; and, unless ``--no-docs``:
``docs/figures/safety_sweep.json`` (the table: one row per run),
``docs/figures/safety_sweep.png`` (min separation against each axis, layer on and off, the
2 r_V line), the tables between the markers in ``docs/safety.md`` and the row of
``benchmarks/RESULTS.md``. Prints the claim checked: layer on, no run closer than 2 r_V; the runs
the layer stopped short, named.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import tomli_w

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.sweep.build import load_spec, make_tasks  # noqa: E402
from services.sweep.engines import Engine  # noqa: E402
from services.sweep.plots import write_axis_panels  # noqa: E402
from services.sweep.runs import run_offline  # noqa: E402
from sim_plant.analysis.summary import json_safe  # noqa: E402

# The star of the missions: the baseline first in every list.
MISSION_GRID = {
    "sampled.accel_m_s2": [1.0, 0.25, 0.5],
    "sampled.lag_s": [0.1, 0.0, 0.5],
    "sampled.command_latency_ms": [0, 250],
    "impairment.delay_ms": [0, 150, 400],
    "impairment.pos_sigma_m": [0.0, 0.03],
    "noise.xi": [0.0, 1.0],
    "sampled.cut_s": [0.0, 1.0, 5.0],
    "live.command_timeout_s": [0.5, 3.0],
    "sampled.param_set": ["none", "controller.beta=0", "controller.beta=2", "controller.gamma=1"],
}
STACKED = {"sampled.accel_m_s2": 0.5, "sampled.lag_s": 0.25, "sampled.command_latency_ms": 100,
           "impairment.delay_ms": 150}
BETA0 = {"sampled.param_set": "controller.beta=0"}
CUT_BLIND = {"sampled.cut_s": 5.0, "live.command_timeout_s": 3.0}
# The same star with the law's own pair avoidance off from t = 15 s (beta = 0): only the layer
# keeps the vehicles apart, so every axis tests the layer (with beta > 0 the law alone does).
MISSION_CELLS = [{**BETA0, k: v} for k, vals in MISSION_GRID.items() if k != "sampled.param_set"
                 for v in vals[1:]] + [
    STACKED,
    {**STACKED, **BETA0},
    {**BETA0, **CUT_BLIND},
    {**BETA0, "sampled.cut_s": 5.0, "sampled.cut_vehicles": ["ugv1"]},
    {**BETA0, "impairment.pos_sigma_m": 0.03, "noise.xi": 1.0},
]
# The paper's examples: 10 vehicles over about 400 s each, so a few cells: the baseline, the law's
# avoidance off, every lag stacked (with and without it), a long cut with a long blind time.
PAPER_GRID = {"sampled.param_set": ["none", "controller.beta=0"]}
PAPER_CELLS = [STACKED, {**STACKED, **BETA0}, CUT_BLIND]
SMALL_CELLS = [{**STACKED, **BETA0}]

SCENARIOS = {  # name: (grid, extra cells)
    "short_mission": (MISSION_GRID, MISSION_CELLS),
    "mavlink_short": (MISSION_GRID, MISSION_CELLS),
    "ex8_1_obstacle_free": (PAPER_GRID, PAPER_CELLS),
    "ex8_3_obstacles": (PAPER_GRID, PAPER_CELLS),
    "ex8_2_linear_formation": (PAPER_GRID, SMALL_CELLS),
    "ex9_1_noise": (PAPER_GRID, SMALL_CELLS),
}
QUICK = {"mavlink_short": ({"sampled.param_set": ["none", "controller.beta=0"], "sampled.cut_s": [0.0, 5.0]},
                           [{**BETA0, **CUT_BLIND}])}

LABELS = {
    "sampled.accel_m_s2": "acceleration = deceleration limit [m/s/s]",
    "sampled.lag_s": "actuation lag [s]",
    "sampled.command_latency_ms": "command latency [ms]",
    "impairment.delay_ms": "pose delay [ms]",
    "impairment.pos_sigma_m": "pose noise sigma [m]",
    "noise.xi": "law noise xi (31)",
    "sampled.cut_s": "radio cut at t = 15 s [s]",
    "live.command_timeout_s": "command timeout = blind time [s]",
    "sampled.param_set": "run-time change at t = 15 s",
    "combined": "combinations",
    "sampled.cut_vehicles": "cut of",
}


def write_specs(out: Path, scenarios: dict) -> list[Path]:
    """One star spec per scenario (re-run any of them with ``lbcs sweep``)."""
    specs = out / "specs"
    specs.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, (grid, cells) in scenarios.items():
        spec = {
            "sweep": {"name": f"safety_{name}", "scenario": str(ROOT / "scenarios" / f"{name}.toml"),
                      "mode": "offline", "plant": "sampled", "grid_rule": "star", "safety_filter": "both",
                      "seeds": 1,
                      "description": f"{name}: the safety layer on and off, one axis at a time"},
            "grid": grid, "cell": cells,
        }
        path = specs / f"{name}.toml"
        path.write_text(tomli_w.dumps(spec), encoding="utf-8")
        paths.append(path)
    return paths


def run_all(spec_paths: list[Path], workers: int, out: Path) -> tuple[list[dict], float]:
    tasks = []
    for path in spec_paths:
        for t in make_tasks(load_spec(path)):
            t.run_id = f"{path.stem}-{t.run_id}"
            tasks.append(t)
    tasks.sort(key=lambda t: -len(t.scenario["vehicles"]["poses"]))  # the long runs first
    wall0 = time.perf_counter()
    records = []
    with (out / "runs.jsonl").open("w", encoding="utf-8") as fh:
        for k, rec in enumerate(Engine("local", workers, None).map(run_offline, tasks), 1):
            rec = json_safe(rec)
            records.append(rec)
            fh.write(json.dumps(rec, allow_nan=False) + "\n")
            fh.flush()
            print(f"\r{k}/{len(tasks)} runs, {time.perf_counter() - wall0:.0f} s", end="", file=sys.stderr)
    print(file=sys.stderr)
    return records, time.perf_counter() - wall0


def figure(records: list[dict], path: Path, r_v: float) -> Path:
    """Min separation against each axis of the missions' stars, with the law's avoidance (beta
    as in the scenario) and without it (beta = 0 from 15 s), layer on (solid) and off (dashed);
    a last panel with the paper's examples per cell. A cross: the run collided (it stops there)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = {k: v[0] for k, v in MISSION_GRID.items()}
    axes = [k for k in MISSION_GRID if k != "sampled.param_set"]
    missions = [s for s in SCENARIOS if SCENARIOS[s][0] is MISSION_GRID]
    fig, axs = plt.subplots(4, 3, figsize=(13.5, 13.0), squeeze=False)
    flat = [a for row in axs for a in row]

    def off(r):  # the keys of the cell away from the baseline, param_set apart
        return [k for k, v in r["cell"].items() if k not in ("safety_filter", "sampled.param_set")
                and (k not in base or v != base[k])]

    def draw(ax, pts, color, layer, label):
        pts = sorted(pts)
        if not pts:
            return
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "-" if layer else "--", marker="o" if layer else "v",
                ms=4, color=color, lw=1.3, label=label)
        bad = [p for p in pts if p[2]]
        ax.plot([p[0] for p in bad], [p[1] for p in bad], "x", color=color, ms=9, mew=2)

    for k, axis in enumerate(axes):
        ax = flat[k]
        for si, scn in enumerate(missions):
            for law, beta0 in (("beta as set", False), ("beta = 0", True)):
                for layer in (False, True):
                    pts = [(float(r["cell"].get(axis, base[axis])), r["min_separation_m"], r["collided"])
                           for r in records if r["scenario"] == scn and bool(r["safety_filter"]) == layer
                           and (r["cell"].get("sampled.param_set", "none") == "controller.beta=0") == beta0
                           and r["cell"].get("sampled.param_set", "none") in ("none", "controller.beta=0")
                           and set(off(r)) <= {axis}]
                    draw(ax, pts, f"C{2 * si + beta0}", layer,
                         f"{scn}, {law}, layer {'on' if layer else 'off'}" if k == 0 else None)
        ax.set_xlabel(LABELS.get(axis, axis), fontsize=9)
    # the run-time changes and the combinations of the missions, the paper's examples
    for k, (title, pick) in enumerate((
            ("run-time change at t = 15 s (missions)",
             lambda r: r["scenario"] in missions and not off(r)),
            ("combinations (missions)", lambda r: r["scenario"] in missions and len(off(r)) > 1
             or r["scenario"] in missions and "sampled.cut_vehicles" in r["cell"]),
            ("the paper's examples", lambda r: r["scenario"] not in missions))):
        ax = flat[len(axes) + k]
        rs = [r for r in records if pick(r)]
        names = list(dict.fromkeys(_short_label(r) for r in rs))
        for si, scn in enumerate(dict.fromkeys(r["scenario"] for r in rs)):
            for layer in (False, True):
                pts = [(names.index(_short_label(r)), r["min_separation_m"], r["collided"]) for r in rs
                       if r["scenario"] == scn and bool(r["safety_filter"]) == layer]
                draw(ax, pts, f"C{si + 4}" if k == 2 else f"C{2 * list(missions).index(scn)}", layer,
                     f"{scn}, layer {'on' if layer else 'off'}" if k == 2 else None)
        ax.set_xticks(range(len(names)), names, fontsize=6.5, rotation=35, ha="right")
        ax.set_xlabel(title, fontsize=9)
        if k == 2:
            ax.legend(fontsize=6.5, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    for ax in flat[len(axes) + 3:]:
        ax.axis("off")
    for ax in flat[:len(axes) + 3]:
        ax.axhline(2 * r_v, color="red", lw=1, ls=":")
        ax.set_ylim(0.0, 5.6)
        ax.set_ylabel("min separation [m]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    handles, names = flat[0].get_legend_handles_labels()
    handles.append(plt.Line2D([], [], color="red", ls=":"))
    names.append(f"2 r_V = {2 * r_v:.3f} m")
    fig.legend(handles, names, loc="lower center", ncol=3, fontsize=8)
    fig.suptitle("Minimum separation, layer on (solid) and off (dashed); x: collided (the run stops there)",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 0.98))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _short_label(r: dict) -> str:
    base = {k: v[0] for k, v in MISSION_GRID.items()}
    cell = {k: v for k, v in r["cell"].items() if k != "safety_filter"}
    text = _cell_label(cell, base)
    for long, short in (("param_set = controller.", ""), ("accel_m_s2", "a"), ("command_latency_ms", "lat"),
                        ("delay_ms", "delay"), ("command_timeout_s", "timeout"), ("pos_sigma_m", "sigma"),
                        ("cut_vehicles", "cut of")):
        text = text.replace(long, short)
    return text


def table_rows(records: list[dict]) -> list[dict]:
    """The JSON table: one row per run."""
    rows = []
    for r in sorted(records, key=lambda r: r["run_id"]):
        axes = {k: v for k, v in r["cell"].items() if k != "safety_filter"}
        rows.append({
            "run_id": r["run_id"], "scenario": r.get("scenario"), "axes": axes,
            "layer": bool(r.get("safety_filter")), "min_separation_m": r.get("min_separation_m"),
            "min_obstacle_clearance_m": r.get("min_obstacle_clearance_m"), "collided": r.get("collided"),
            "stopped_short": r.get("stopped_short"), "interventions": r.get("safety_interventions"),
            "interventions_per_vehicle": r.get("interventions_per_vehicle"),
            "braking": r.get("safety_braking"), "outcome": r.get("reason"),
            "time_to_target_s": r.get("time_to_target_s"), "t_end_s": r.get("t_end_s"),
            "param_change": r.get("param_change"), "error": r.get("error"), "wall_s": r.get("wall_s"),
        })
    return rows


def _cell_label(axes: dict, baseline: dict) -> str:
    off = {k: v for k, v in axes.items() if k not in baseline or baseline[k] != v}
    if not off:
        return "baseline"
    return ", ".join(f"{k.split('.', 1)[1]} = {v}" for k, v in off.items())


def _sep(rows: list[dict]) -> str:
    if not rows:
        return ""
    r = min(rows, key=lambda r: r["min_separation_m"] if r["min_separation_m"] is not None else math.inf)
    if r["min_separation_m"] is None:
        return "error"
    mark = " **X**" if r["collided"] else ""
    short = f" ({len(r['stopped_short'])} short)" if r["stopped_short"] else ""
    return f"{r['min_separation_m']:.2f}{mark}{short}"


def markdown(rows: list[dict], r_v: float, wall_s: float, workers: int, load: str) -> str:
    """The tables for docs/safety.md."""
    scen = list(SCENARIOS)
    short_names = {"short_mission": "short", "mavlink_short": "mavlink", "ex8_1_obstacle_free": "8.1",
                   "ex8_2_linear_formation": "8.2", "ex8_3_obstacles": "8.3", "ex9_1_noise": "9.1"}
    on = [r for r in rows if r["layer"]]
    off = [r for r in rows if not r["layer"]]
    lines = [f"{len(rows)} runs ({len(on)} with the layer), {wall_s:.0f} s wall on {workers} workers "
             f"(load average {load}). 2 r_V = {2 * r_v:.3f} m, the layer's bound 2 r_V + margin = "
             f"{2 * r_v + 0.1:.3f} m.", ""]
    lines += ["| scenario | runs per layer | min sep. off [m] | collided off | min sep. on [m] | collided on "
              "| below 2 r_V on | stopped short on | interventions on |", "|---|---|---|---|---|---|---|---|---|"]
    for s in scen:
        a = [r for r in off if r["scenario"] == s]
        b = [r for r in on if r["scenario"] == s]
        if not b:
            continue
        below = sum(1 for r in b if r["min_separation_m"] is not None and r["min_separation_m"] < 2 * r_v)
        short = sum(1 for r in b if r["stopped_short"])
        lines.append(f"| {s} | {len(b)} | {min(r['min_separation_m'] for r in a):.3f} | "
                     f"{sum(1 for r in a if r['collided'])} | {min(r['min_separation_m'] for r in b):.3f} | "
                     f"{sum(1 for r in b if r['collided'])} | {below} | {short} | "
                     f"{sum(r['interventions'] or 0 for r in b)} |")
    lines += ["", "Min separation per cell, layer off / on, in metres (**X**: collided; (k short): k "
              "vehicles did not reach the target):", ""]
    present = [s for s in scen if any(r["scenario"] == s for r in rows)]
    lines += ["| cell | " + " | ".join(short_names.get(s, s) for s in present) + " |",
              "|---|" + "---|" * len(present)]
    grids = {s: {k: v[0] for k, v in SCENARIOS[s][0].items()} for s in present}
    labels: dict[str, dict[str, list[dict]]] = {}
    for r in rows:
        base = {**{k: v[0] for k, v in MISSION_GRID.items()}, **grids[r["scenario"]]}
        labels.setdefault(_cell_label(r["axes"], base), {}).setdefault(r["scenario"], []).append(r)
    for label, by in labels.items():
        cells = []
        for s in present:
            rs = by.get(s, [])
            cells.append(f"{_sep([r for r in rs if not r['layer']])} / {_sep([r for r in rs if r['layer']])}"
                         if rs else "")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    stopped = [r for r in on if r["stopped_short"]]
    lines += ["", f"Runs the layer stopped short ({len(stopped)} of {len(on)}):" if stopped
              else f"No run with the layer stopped short ({len(on)} runs).", ""]
    for r in stopped:
        base = {**{k: v[0] for k, v in MISSION_GRID.items()}, **grids[r["scenario"]]}
        lines.append(f"- {r['scenario']}, {_cell_label(r['axes'], base)}: {', '.join(r['stopped_short'])} "
                     f"({r['outcome']}, t = {r['t_end_s']:.0f} s, {r['interventions']} interventions)")
    return "\n".join(lines) + "\n"


def replace_between(path: Path, begin: str, end: str, text: str, append_heading: str) -> None:
    doc = path.read_text(encoding="utf-8")
    block = f"{begin}\n{text}{end}"
    if begin in doc and end in doc:
        doc = re.sub(re.escape(begin) + r".*?" + re.escape(end), lambda _: block, doc, flags=re.S)
    else:
        doc = doc.rstrip("\n") + f"\n\n{append_heading}\n\n{block}\n"
    path.write_text(doc, encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "safety_sweep")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--quick", action="store_true", help="a few runs of mavlink_short only (a smoke test)")
    ap.add_argument("--no-docs", action="store_true", help="write only in --out")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    scenarios = QUICK if args.quick else SCENARIOS
    records, wall_s = run_all(write_specs(args.out, scenarios), args.workers, args.out)
    load = "{:.1f}-{:.1f}".format(*sorted(os.getloadavg()[:2]))
    rows = table_rows(records)
    r_v = next(r["protective_radius_m"] for r in records if r.get("protective_radius_m"))
    on = [r for r in rows if r["layer"]]
    errors = [r for r in rows if r["error"]]
    below = [r for r in on if r["min_separation_m"] is None or r["min_separation_m"] < 2 * r_v]
    stopped = [r for r in on if r["stopped_short"]]
    print(f"{len(rows)} runs in {wall_s:.0f} s ({args.workers} workers, load {load}); errors: {len(errors)}")
    print(f"layer on: {len(on)} runs, {len(below)} closer than 2 r_V = {2 * r_v:.3f} m"
          + (": " + ", ".join(r["run_id"] for r in below) if below else ""))
    print(f"layer on: min separation {min(r['min_separation_m'] for r in on):.3f} m; "
          f"{len(stopped)} stopped short" + (": " + "; ".join(f"{r['run_id']} ({', '.join(r['stopped_short'])})"
                                                          for r in stopped) if stopped else ""))
    off = [r for r in rows if not r["layer"]]
    print(f"layer off: {sum(1 for r in off if r['collided'])} of {len(off)} runs collided")
    for r in errors:
        print(f"error in {r['run_id']}: {r['error']}")
    fig_dir = args.out if args.no_docs else ROOT / "docs" / "figures"
    if args.quick:
        axes = list(dict.fromkeys(k for grid, _ in scenarios.values() for k in grid))
        baseline = {k: v[0] for grid, _ in scenarios.values() for k, v in grid.items()}
        fig = write_axis_panels(records, axes, baseline, fig_dir / "safety_sweep.png",
                                "Min separation: layer on (solid) and off (dashed); x: collided", r_v, LABELS)
    else:
        fig = figure(records, fig_dir / "safety_sweep.png", r_v)
    (fig_dir / "safety_sweep.json").write_text(json.dumps(rows, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    print(f"wrote {fig}, {fig_dir / 'safety_sweep.json'}")
    if args.no_docs or args.quick:
        return 1 if below or errors else 0
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=ROOT).stdout.strip()
    replace_between(ROOT / "docs" / "safety.md", "<!-- safety_sweep:begin -->", "<!-- safety_sweep:end -->",
                    markdown(rows, r_v, wall_s, args.workers, load), "## Shown by a sweep")
    res = ROOT / "benchmarks" / "RESULTS.md"
    row = (f"| `benchmarks/safety_sweep.py` | the safety layer on and off over actuators, link and operator "
           f"(sampled live timing, 6 scenarios, {len(rows)} runs; {time.strftime('%Y-%m-%d')}, `{commit}`) | "
           f"layer on: {len(below)} of {len(on)} runs closer than 2 r_V (min "
           f"{min(r['min_separation_m'] for r in on):.3f} m), {len(stopped)} stopped short; layer off: "
           f"{sum(1 for r in off if r['collided'])} of {len(off)} collided (min "
           f"{min(r['min_separation_m'] for r in off):.3f} m); {wall_s:.0f} s on {args.workers} workers at load "
           f"{load} |")
    text = res.read_text(encoding="utf-8")
    lines = text.split("\n")
    idx = [i for i, ln in enumerate(lines) if ln.startswith("| `benchmarks/safety_sweep.py`")]
    if idx:
        lines[idx[0]] = row
    else:
        last = max(i for i, ln in enumerate(lines[:60]) if ln.startswith("| `benchmarks/"))
        lines.insert(last + 1, row)
    res.write_text("\n".join(lines), encoding="utf-8")
    print("updated docs/safety.md, benchmarks/RESULTS.md")
    return 1 if below or errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
