"""One PNG per sweep metric against the first swept parameter, and the outcomes per cell."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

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


def axis_values(records: list[dict], axes: list[str], baseline: dict) -> dict[str, list[dict]]:
    """For a star design: per axis, the records of the cells that vary only that axis (the
    baseline's in every axis); the rest (``[[cell]]`` combinations) under "combined"."""
    out: dict[str, list[dict]] = {a: [] for a in axes}
    out["combined"] = []
    for r in records:
        cell = r.get("cell", {})
        off = [k for k in axes if cell.get(k, baseline[k]) != baseline[k]]
        off += [k for k in cell if k not in baseline and k not in axes and k != "safety_filter"]
        if not off:
            for a in axes:
                out[a].append(r)
        elif len(off) == 1:
            out[off[0]].append(r)
        else:
            out["combined"].append(r)
    return out


def write_axis_panels(records: list[dict], axes: list[str], baseline: dict, path: Path, title: str,
                      r_v: float | None, labels: dict[str, str] | None = None) -> Path:
    """Min separation against each axis of a star design (one panel per axis, the combined cells
    last), a line per scenario with the layer (solid) and without it (dashed), the 2 r_V line;
    a cross marks a run that collided."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = axis_values(records, axes, baseline)
    panels = [a for a in axes if groups[a]] + (["combined"] if groups["combined"] else [])
    scenarios = list(dict.fromkeys(r.get("scenario", "?") for r in records))
    cols = 3
    rows = math.ceil(len(panels) / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(4.3 * cols, 3.2 * rows), squeeze=False)
    for k, panel in enumerate(panels):
        ax = axs[k // cols][k % cols]
        rs = groups[panel]
        if panel == "combined":
            names = list(dict.fromkeys(_combo(r, baseline) for r in rs))
            pos = {nm: float(i) for i, nm in enumerate(names)}
            xval: Callable[[dict], float] = lambda r: pos[_combo(r, baseline)]  # noqa: E731
            ax.set_xticks(range(len(names)), [nm.replace(", ", "\n") for nm in names], fontsize=6)
        else:
            vals = list(dict.fromkeys(r["cell"].get(panel, baseline[panel]) for r in rs))
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                          for v in vals)
            order = sorted(vals) if numeric else vals
            where: dict[Any, float] = {v: (float(v) if numeric else float(i)) for i, v in enumerate(order)}
            xval = lambda r: where[r["cell"].get(panel, baseline[panel])]  # noqa: E731
            if not numeric:
                ax.set_xticks(range(len(order)), [str(v) for v in order], fontsize=7, rotation=15)
        for si, scn in enumerate(scenarios):
            for layer, style in ((False, "--"), (True, "-")):
                pts = sorted((xval(r), r["min_separation_m"], bool(r.get("collided")))
                             for r in rs if r.get("scenario", "?") == scn and bool(r.get("safety_filter")) == layer
                             and r.get("min_separation_m") is not None)
                if not pts:
                    continue
                xs = sorted({p[0] for p in pts})
                ys = [min(p[1] for p in pts if p[0] == x) for x in xs]
                ax.plot(xs, ys, style, marker="o" if layer else "v", ms=3.5, color=f"C{si}", lw=1.2,
                        label=f"{scn} {'layer on' if layer else 'layer off'}" if k == 0 else None)
                bad = [p for p in pts if p[2]]
                if bad:
                    ax.plot([p[0] for p in bad], [p[1] for p in bad], "x", color=f"C{si}", ms=7)
        if r_v:
            ax.axhline(2 * r_v, color="red", lw=1, ls=":")
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel((labels or {}).get(panel, panel), fontsize=8)
        ax.set_ylabel("min separation [m]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3, which="both")
    for k in range(len(panels), rows * cols):
        axs[k // cols][k % cols].axis("off")
    handles, names = axs[0][0].get_legend_handles_labels()
    if r_v:
        handles.append(plt.Line2D([], [], color="red", ls=":"))
        names.append(f"2 r_V = {2 * r_v:.3f} m")
    fig.legend(handles, names, loc="lower center", ncol=min(4, len(names)), fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.04 + 0.02 * math.ceil(len(names) / 4), 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _combo(record: dict, baseline: dict) -> str:
    cell = record.get("cell", {})
    return ", ".join(f"{k.split('.')[-1]}={cell[k]}" for k in cell
                     if k != "safety_filter" and (k not in baseline or cell[k] != baseline[k]))
