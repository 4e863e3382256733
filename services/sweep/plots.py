"""One PNG per sweep metric against the first swept parameter, and the outcomes per cell."""

from __future__ import annotations

import math
from pathlib import Path

from .report import FAILURE_REASONS, METRICS, cell_text, finite_values
from .spec import SweepSpec


def write_plots(spec: SweepSpec, records: list[dict], rows: list[dict], out: Path) -> list[Path]:
    """One PNG per metric against the first swept parameter; median with p10-p90 band, min/max marks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    if not spec.keys:
        return []
    x_key, others = spec.keys[0], spec.keys[1:]
    cells = spec.cells()
    numeric = all(isinstance(c[x_key], (int, float)) and not isinstance(c[x_key], bool) for c in cells)
    xs_all = list(dict.fromkeys(c[x_key] for c in cells))
    pos = {v: (float(v) if numeric else i) for i, v in enumerate(xs_all)}
    groups: dict[tuple, list[int]] = {}
    for ci, c in enumerate(cells):
        groups.setdefault(tuple(c[k] for k in others), []).append(ci)
    by_cell: dict[int, list[dict]] = {}
    for r in records:
        by_cell.setdefault(r["cell_index"], []).append(r)
    r_v = next((r["protective_radius_m"] for r in records if r.get("protective_radius_m")), None)
    paths = []
    use_log = numeric and x_key == "vehicles.n"
    for key, label, unit in METRICS:
        if key != "success" and not any(r.get(key) is not None for r in records):
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for gi, (g, cis) in enumerate(groups.items()):
            lab = cell_text(dict(zip(others, g))) if others else None
            xs, med, lo, hi, mn = [], [], [], [], []
            for ci in cis:
                rs = by_cell.get(ci, [])
                if key == "success":
                    if not rs:
                        continue
                    k = sum(1 for r in rs if r.get("success"))
                    p = k / len(rs)
                    half = 1.96 * math.sqrt(max(p * (1 - p), 0.25 / len(rs)) / len(rs))  # Wald, floored
                    xs.append(pos[cells[ci][x_key]]); med.append(100 * p)
                    lo.append(100 * max(p - half, 0)); hi.append(100 * min(p + half, 1)); mn.append(math.nan)
                    continue
                v = finite_values(rs if key != "time_to_target_s" else [r for r in rs if r.get("success")], key)
                if not v:
                    continue
                xs.append(pos[cells[ci][x_key]]); med.append(float(np.median(v)))
                lo.append(float(np.percentile(v, 10))); hi.append(float(np.percentile(v, 90)))
                mn.append(min(v) if key != "time_to_target_s" else max(v))
            if not xs:
                continue
            color = f"C{gi}"
            ax.plot(xs, med, "o-", color=color, label=(lab + " " if lab else "") + ("median" if key != "success" else ""))
            if key == "success":
                ax.fill_between(xs, lo, hi, color=color, alpha=0.2, label="95% interval" if gi == 0 else None)
            else:
                ax.fill_between(xs, lo, hi, color=color, alpha=0.2, label="p10-p90" if gi == 0 else None)
                ax.plot(xs, mn, "v" if key != "time_to_target_s" else "^", color=color, ls="none", ms=5,
                        label=("min" if key != "time_to_target_s" else "max") if gi == 0 else None)
        if key == "min_separation_m" and r_v:
            ax.axhline(2 * r_v, color="red", ls="--", lw=1, label=f"2 r_V = {2 * r_v:.2f} m")
        if key == "min_obstacle_clearance_m" and r_v:
            ax.axhline(r_v, color="red", ls="--", lw=1, label=f"r_V = {r_v:.2f} m")
        if key == "success":
            ax.set_ylim(-5, 105)
        if use_log:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks(range(len(xs_all)), [str(v) for v in xs_all])
        ax.set_xlabel(x_key)
        ax.set_ylabel(f"{label}" + (f" [{unit}]" if unit else " [%]" if key == "success" else ""))
        ax.set_title(f"{spec.name}: {label}", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"{key.removesuffix('_m').removesuffix('_s')}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    # failure reasons, stacked
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    labels = [cell_text(c) for c in cells]
    bottom = np.zeros(len(cells))
    for k, reason in enumerate(FAILURE_REASONS):
        counts = np.array([r["fail_" + reason.replace(" ", "_")] for r in rows], dtype=float)
        if counts.any():
            ax.bar(range(len(cells)), counts, bottom=bottom, label=reason, color=f"C{k + 3}")
            bottom += counts
    ax.bar(range(len(cells)), [r["successes"] for r in rows], bottom=bottom, color="C2", alpha=0.35,
           label="success")
    ax.set_xticks(range(len(cells)), labels, rotation=30 if len(cells) > 4 else 0, ha="right", fontsize=7)
    ax.set_ylabel("runs")
    ax.set_title(f"{spec.name}: outcomes per cell", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "outcomes.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    return paths
