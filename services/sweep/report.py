"""Per-cell rows of a sweep, the CSV and Markdown tables and the limits found."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Mapping

from .spec import SweepSpec

FAILURE_REASONS = ("stalled", "collision", "not converged", "not arrived", "time limit", "error")


METRICS = (  # (record key, label, unit)
    ("success", "success rate", ""),
    ("time_to_target_s", "time to target (successful runs)", "s"),
    ("min_separation_m", "min separation", "m"),
    ("min_obstacle_clearance_m", "min obstacle clearance", "m"),
    ("landmark_closest_max_m", "landmark closest approach (max over landmarks)", "m"),
    ("wall_ms_per_step", "wall time per RK4 step", "ms"),
)


def finite_values(records: list[dict], key: str) -> list[float]:
    return [float(r[key]) for r in records if r.get(key) is not None and math.isfinite(float(r[key]))]


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    import numpy as np

    return float(np.percentile(values, q))


def aggregate(spec: SweepSpec, records: list[dict]) -> list[dict]:
    """One row per cell, in grid order."""
    rows = []
    by_cell: dict[int, list[dict]] = {}
    for r in records:
        by_cell.setdefault(r["cell_index"], []).append(r)
    for ci, cell in enumerate(spec.cells()):
        rs = by_cell.get(ci, [])
        ok = [r for r in rs if r.get("success")]
        tt = finite_values(ok, "time_to_target_s")
        sep = finite_values(rs, "min_separation_m")
        clr = finite_values(rs, "min_obstacle_clearance_m")
        lca = finite_values(rs, "landmark_closest_max_m")
        wps = finite_values(rs, "wall_ms_per_step")
        row: dict[str, Any] = dict(cell)
        row.update({
            "runs": len(rs), "successes": len(ok),
            "success_rate": len(ok) / len(rs) if rs else None,
        })
        for reason in FAILURE_REASONS:
            row[f"fail_{reason.replace(' ', '_')}"] = sum(1 for r in rs if r.get("reason") == reason)
        row.update({
            "t_target_mean_s": sum(tt) / len(tt) if tt else None,
            "t_target_p50_s": _pct(tt, 50), "t_target_p90_s": _pct(tt, 90),
            "min_sep_min_m": min(sep) if sep else None, "min_sep_mean_m": sum(sep) / len(sep) if sep else None,
            "min_sep_p10_m": _pct(sep, 10),
            "obstacle_clear_min_m": min(clr) if clr else None,
            "obstacle_clear_mean_m": sum(clr) / len(clr) if clr else None,
            "landmark_approach_mean_m": sum(lca) / len(lca) if lca else None,
            "landmark_approach_p90_m": _pct(lca, 90),
            "wall_ms_per_step_mean": sum(wps) / len(wps) if wps else None,
            "wall_s_mean": sum(r.get("wall_s", 0.0) for r in rs) / len(rs) if rs else None,
            "stopped_short_runs": sum(1 for r in rs if r.get("stopped_short")),
            "interventions": sum(r.get("safety_interventions") or 0 for r in rs),
        })
        rows.append(row)
    return rows


def cell_text(cell: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} = {v}" for k, v in cell.items()) or "(base scenario)"


def limits_text(spec: SweepSpec, rows: list[dict], r_v: float | None) -> str:
    """Where the controller fails, in words."""
    lines = [f"# Limits found by sweep `{spec.name}`", ""]
    failing = [r for r in rows if r["success_rate"] is not None and r["success_rate"] < 1.0]
    keys = spec.keys
    if not failing:
        lines.append(f"No failures: every run of every cell succeeded ({sum(r['runs'] for r in rows)} runs).")
    else:
        lines.append(f"{len(failing)} of {len(rows)} cells have failing runs:")
        lines.append("")
        for r in failing:
            cell = {k: r[k] for k in keys}
            reasons = ", ".join(f"{reason} {r['fail_' + reason.replace(' ', '_')]}" for reason in FAILURE_REASONS
                                if r["fail_" + reason.replace(' ', '_')])
            lines.append(f"- FAILS at {cell_text(cell)}: {r['runs'] - r['successes']}/{r['runs']} runs "
                         f"fail ({reasons})")
    if len(keys) >= 1:
        lines.append("")
        first = keys[0]
        others = keys[1:]
        groups: dict[tuple, list[dict]] = {}
        for r in rows:
            groups.setdefault(tuple(r[k] for k in others), []).append(r)
        for g, rs in groups.items():
            label = f" (with {cell_text(dict(zip(others, g)))})" if others else ""
            ok_vals = [r[first] for r in rs if r["success_rate"] == 1.0]
            bad = [r for r in rs if r["success_rate"] is not None and r["success_rate"] < 1.0]
            if not bad:
                lines.append(f"- along {first}{label}: succeeds everywhere tested "
                             f"({', '.join(map(str, [r[first] for r in rs]))}).")
            else:
                b = bad[0]
                lines.append(f"- along {first}{label}: first failure at {first} = {b[first]} "
                             f"(success {100 * b['success_rate']:.0f}%)"
                             + (f"; all runs succeed at {', '.join(map(str, ok_vals))}" if ok_vals else "")
                             + ".")
    if r_v is not None:
        near = [r for r in rows if r["min_sep_min_m"] is not None and r["min_sep_min_m"] < 2 * r_v]
        for r in near:
            lines.append(f"- separation below 2 r_V = {2 * r_v:.3f} m at {cell_text({k: r[k] for k in keys})}: "
                         f"min {r['min_sep_min_m']:.3f} m")
    return "\n".join(lines) + "\n"


_COLUMNS = [  # (key, header, format)
    ("runs", "runs", "d"), ("success_rate", "success", ".0%"),
    ("fail_stalled", "stalled", "d"), ("fail_collision", "collision", "d"),
    ("fail_not_converged", "not conv.", "d"), ("fail_not_arrived", "not arrived", "d"),
    ("fail_time_limit", "time limit", "d"), ("fail_error", "error", "d"),
    ("t_target_mean_s", "t mean s", ".1f"), ("t_target_p50_s", "t p50 s", ".1f"), ("t_target_p90_s", "t p90 s", ".1f"),
    ("min_sep_min_m", "sep min m", ".3f"), ("min_sep_mean_m", "sep mean m", ".3f"),
    ("obstacle_clear_min_m", "obst. clear min m", ".3f"),
    ("landmark_approach_mean_m", "LM approach m", ".2f"),
    ("wall_ms_per_step_mean", "ms/step", ".3f"),
    ("stopped_short_runs", "stopped short", "d"), ("interventions", "interventions", "d"),
]


def _fmt(value: Any, spec: str) -> str:
    if value is None:
        return "-"
    if spec == "d":
        return str(int(value))
    return format(value, spec)


def write_tables(spec: SweepSpec, rows: list[dict], out: Path) -> tuple[Path, Path]:
    csv_path, md_path = out / "cells.csv", out / "cells.md"
    fields = spec.keys + [k for k in rows[0] if k not in spec.keys] if rows else spec.keys
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r[k]) for k in fields})
    cols = [c for c in _COLUMNS if spec.mode == "offline" or c[0] not in
            ("obstacle_clear_min_m", "landmark_approach_mean_m", "wall_ms_per_step_mean")]
    head = spec.keys + [h for _, h, _ in cols]
    lines = [f"| {' | '.join(head)} |", "|" + "---|" * len(head)]
    for r in rows:
        vals = [str(r[k]) for k in spec.keys] + [_fmt(r.get(k), f) for k, _, f in cols]
        lines.append(f"| {' | '.join(vals)} |")
    title = f"# Sweep `{spec.name}` ({spec.mode}, base `{spec.scenario_path.name}`, {len(spec.seeds)} seeds per cell)"
    md_path.write_text(title + "\n\n" + "\n".join(lines) + "\n", encoding="utf-8")
    return csv_path, md_path
