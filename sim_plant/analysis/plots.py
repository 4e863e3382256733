"""The paper's figures from a simulation log: trajectory snapshots, every L_p, speeds.

Separate from the dynamics: matplotlib is imported (with the Agg backend) inside the
functions only, so importing this module has no side effects and costs nothing.

- :func:`plot_trajectory` positions and headings as arrows at 7 times, the centroid's path
  dashed, landmarks, target and obstacles as discs, start positions marked;
- :func:`plot_lyapunov` every L_p against time, solid while active, dashed while inactive (log y);
- :func:`plot_speeds` |v_i| against time (from a recording: the applied speeds solid, the
  commanded ones dashed);
- :func:`plot_separation` the smallest distance between two vehicles against time, with the
  collision bound 2 r_V, beside the trajectory: how close the swarm came, and when.

Run-time changes (a recording's ``lbcs param set`` and ``lbcs impair`` changes, as
:class:`Marker`) are drawn on every time axis as labelled vertical lines.

:func:`write_figures` writes all four as ``trajectory.png``, ``separation.png``,
``lyapunov.png``, ``speeds.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from interfaces.scenario import Scenario

    from sim_plant.simulate import SimLog

N_SNAPSHOTS = 7
DPI = 130
MAX_SEPARATION_POINTS = 4000  # time samples of the separation figure (each costs n^2 / 2 distances)


@dataclass(frozen=True)
class Marker:
    """A run-time change to mark on the time axes: ``kind`` "param" or "impairment"."""

    t_s: float
    kind: str
    text: str


_MARKER_STYLE = {"param": ("#7b2cbf", "-.", "parameter change"),
                 "impairment": ("#e85d04", "--", "impairment change")}


def _mark_changes(ax: Any, markers: Sequence[Marker]) -> None:
    """Vertical lines at the run-time changes, each labelled with what changed."""
    kinds = set()
    for m in markers:
        colour, ls, _ = _MARKER_STYLE.get(m.kind, ("0.3", ":", m.kind))
        ax.axvline(m.t_s, color=colour, lw=1.1, ls=ls, alpha=0.85, zorder=1)
        ax.annotate(m.text if len(m.text) <= 40 else m.text[:37] + "...", (m.t_s, 1.0),
                    xycoords=("data", "axes fraction"), textcoords="offset points", xytext=(3, -4),
                    rotation=90, va="top", ha="left", fontsize=7, color=colour)
        kinds.add(m.kind)
    for kind in sorted(kinds):
        colour, ls, label = _MARKER_STYLE.get(kind, ("0.3", ":", kind))
        ax.plot([], [], color=colour, ls=ls, lw=1.1, label=label)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def snapshot_indices(log: "SimLog", k: int = N_SNAPSHOTS, rest_speed: float = 1e-3) -> np.ndarray:
    """k log indices from the start to the moment the swarm comes to rest (or the end)."""
    speed = np.abs(log.v).max(axis=1) if log.v.size else np.zeros(len(log.t))
    moving = np.nonzero(speed > rest_speed)[0]
    last = int(moving[-1]) + 1 if moving.size else len(log.t) - 1
    last = min(max(last, 0), len(log.t) - 1)
    return np.unique(np.round(np.linspace(0, last, k)).astype(int))


def _include_obstacle_passes(idx: np.ndarray, log: "SimLog", obstacles: np.ndarray) -> np.ndarray:
    """Move inner snapshots to the moments the centroid passes closest to each obstacle.

    So the figure shows the swarm while it splits around an obstacle or squeezes through a gap.
    Obstacles closer together than one snapshot spacing share one snapshot.
    """
    idx_list = [int(i) for i in idx]
    if len(idx_list) < 3 or obstacles.shape[0] == 0:
        return np.asarray(idx_list)
    gaps = np.hypot(log.centroid[:, None, 0] - obstacles[None, :, 0],
                    log.centroid[:, None, 1] - obstacles[None, :, 1])
    passes = sorted({int(k) for k in np.argmin(gaps, axis=0) if idx_list[0] < k < idx_list[-1]})
    spacing = (idx_list[-1] - idx_list[0]) / (len(idx_list) - 1)
    free = list(range(1, len(idx_list) - 1))
    placed: list[int] = []
    for k in passes:
        if not free:
            break
        if any(abs(k - q) < 0.5 * spacing for q in placed):
            continue
        j = min(free, key=lambda f: abs(idx_list[f] - k))
        idx_list[j] = k
        free.remove(j)
        placed.append(k)
    return np.unique(idx_list)


def _switch_times(log: "SimLog") -> list[tuple[float, int]]:
    jumps = np.nonzero(np.diff(log.p) != 0)[0] + 1
    return [(float(log.t[j]), int(log.p[j])) for j in jumps]


def plot_trajectory(log: "SimLog", scenario: "Scenario", ax: Any = None) -> Any:
    """Positions and headings at 7 times, centroid path, landmarks, target and obstacles."""
    plt = _pyplot()
    from matplotlib.patches import Circle

    if ax is None:
        fig, ax = plt.subplots(figsize=(11, 7), dpi=DPI)
    else:
        fig = ax.figure
    r_v = scenario.geometry.r_v
    for k, (x, y, r) in enumerate(scenario.landmarks):
        ax.add_patch(Circle((x, y), r, facecolor="#b7e4c7", edgecolor="#2d6a4f", lw=1.2, zorder=1))
        ax.annotate(f"LM{k + 1}", (x, y + r), textcoords="offset points", xytext=(0, 4),
                    ha="center", va="bottom", fontsize=9, color="#2d6a4f")
    tx, ty, tr = scenario.target
    ax.add_patch(Circle((tx, ty), tr, facecolor="#ffd6a5", edgecolor="#c1121f", lw=1.5, zorder=1))
    ax.annotate("target", (tx, ty + tr), textcoords="offset points", xytext=(0, 4), ha="center",
                va="bottom", fontsize=9, color="#c1121f")
    for k, (x, y, r) in enumerate(scenario.obstacles):
        ax.add_patch(Circle((x, y), r, facecolor="#6c757d", edgecolor="#212529", lw=1.0,
                            alpha=0.85, zorder=2))
        ax.annotate(f"O{k + 1}", (x, y), ha="center", va="center", fontsize=8, color="white",
                    zorder=3)

    ax.plot(log.poses[:, :, 0], log.poses[:, :, 1], color="#4361ee", lw=0.5, alpha=0.25, zorder=2)
    ax.plot([], [], color="#4361ee", lw=0.5, alpha=0.5, label="vehicle paths")
    ax.plot(log.centroid[:, 0], log.centroid[:, 1], ls="--", color="0.25", lw=1.1,
            label="centroid path", zorder=3)
    start = log.poses[0]
    ax.plot(start[:, 0], start[:, 1], ls="none", marker="o", mfc="none", mec="k", ms=5,
            label="start positions", zorder=4)

    idx = snapshot_indices(log)
    idx = _include_obstacle_passes(idx, log, scenario.obstacles)
    cmap = plt.get_cmap("viridis")
    arrow_len = 2.2 * r_v
    for j, k in enumerate(idx):
        colour = cmap(j / max(len(idx) - 1, 1))
        pose = log.poses[k]
        ax.quiver(pose[:, 0], pose[:, 1], np.cos(pose[:, 2]) * arrow_len,
                  np.sin(pose[:, 2]) * arrow_len, angles="xy", scale_units="xy", scale=1.0,
                  width=0.0028, headwidth=4, headlength=5, color=colour, zorder=5,
                  label=f"t = {log.t[k]:.0f} s")
        ax.plot(log.centroid[k, 0], log.centroid[k, 1], marker="+", color=colour, ms=8, zorder=6)

    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{scenario.name}: positions and headings at {len(idx)} times "
                 f"(arrows), centroid path dashed")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, framealpha=0.85, ncol=2)
    fig.tight_layout()
    return fig


def _active_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal [start, stop) runs where ``mask`` is true."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]))


def separation_series(log: "SimLog", max_points: int = MAX_SEPARATION_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(t, smallest centre distance between two vehicles at t), at most ``max_points`` samples
    (evenly spread, the last one included)."""
    from sim_plant.analysis.metrics import min_pair_distance

    k = len(log.t)
    idx = np.unique(np.round(np.linspace(0, k - 1, min(k, max_points))).astype(int)) if k else np.zeros(0, int)
    xy = np.ascontiguousarray(log.poses[:, :, :2], dtype=float)
    return log.t[idx], np.array([min_pair_distance(xy[j]) for j in idx])


def plot_separation(log: "SimLog", scenario: "Scenario", ax: Any = None,
                    markers: Sequence[Marker] = ()) -> Any:
    """The smallest distance between two vehicles against time, with 2 r_V (a collision below it)."""
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(figsize=(10, 4.5), dpi=DPI)
    else:
        fig = ax.figure
    t, d = separation_series(log)
    bound = 2.0 * scenario.geometry.r_v
    ax.plot(t, d, color="#1d3557", lw=1.4, label="min distance between two vehicles")
    ax.axhline(bound, color="#c1121f", lw=1.2, ls="--", label=f"2 r_V = {bound:.3f} m (collision below)")
    if len(d) and np.isfinite(d).any():
        j = int(np.nanargmin(d))
        ax.plot(t[j], d[j], marker="v", color="#c1121f" if d[j] < bound else "#1d3557", ms=7, zorder=5)
        ax.annotate(f"min {d[j]:.2f} m at t = {t[j]:.0f} s", (t[j], d[j]), textcoords="offset points",
                    xytext=(6, -12), fontsize=8)
        below = d < bound
        if below.any():
            ax.fill_between(t, d, bound, where=below, color="#c1121f", alpha=0.3, label="collision")
    for t_s, p in _switch_times(log):
        ax.axvline(t_s, color="0.5", lw=0.8, ls=":")
    _mark_changes(ax, markers)
    top = float(np.nanmax(d[np.isfinite(d)])) if np.isfinite(d).any() else bound * 2
    ax.set_ylim(0.0, max(top, bound) * 1.1)
    ax.set_xlim(log.t[0], log.t[-1] if len(log.t) > 1 else 1.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("min_ij |p_i - p_j| (m)")
    ax.set_title(f"{scenario.name}: smallest inter-vehicle distance (dotted: switch times)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    return fig


def plot_lyapunov(log: "SimLog", scenario: "Scenario", ax: Any = None, markers: Sequence[Marker] = ()) -> Any:
    """Every L_p against time (log scale): solid while p is active, dashed while inactive."""
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(figsize=(10, 5.5), dpi=DPI)
    else:
        fig = ax.figure
    m1 = log.lyapunov.shape[1]
    values = log.lyapunov
    positive = values[values > 0]
    top = float(positive.max()) if positive.size else 1.0
    floor = max(float(positive.min()) if positive.size else 1e-12, top * 1e-14)
    shown = np.clip(values, floor, None)
    colours = plt.get_cmap("tab10")
    for p in range(1, m1 + 1):
        colour = colours((p - 1) % 10)
        name = f"L{p} (LM{p})" if p < m1 else f"L{p} (target)"
        y = shown[:, p - 1]
        ax.plot(log.t, y, ls="--", lw=1.0, color=colour, alpha=0.7)
        for j, (a, b) in enumerate(_active_runs(log.p == p)):
            b = min(b + 1, len(log.t))  # join the solid run to the next sample
            ax.plot(log.t[a:b], y[a:b], ls="-", lw=2.2, color=colour,
                    label=f"{name}, active" if j == 0 else None)
    for t_s, p in _switch_times(log):
        ax.axvline(t_s, color="0.5", lw=0.8, ls=":")
        ax.annotate(f"p={p}", (t_s, 1.0), xycoords=("data", "axes fraction"),
                    textcoords="offset points", xytext=(2, -10), fontsize=8, color="0.35")
    ax.plot([], [], ls="--", lw=1.0, color="0.4", label="inactive")
    _mark_changes(ax, markers)
    ax.set_yscale("log")
    ax.set_ylim(floor * 0.5, top * 3)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("L_p")
    ax.set_title(f"{scenario.name}: Lyapunov functions L_p (solid: active, dashed: inactive)")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return fig


def plot_speeds(log: "SimLog", scenario: "Scenario", ax: Any = None, applied: Any = None,
                markers: Sequence[Marker] = ()) -> Any:
    """|v_i| against time for every vehicle, with v_max and the switch times.

    ``applied``: the speeds the plant applied, (K, n) (a recording's Pose.v_m_s), drawn solid
    with the commanded ``log.v`` dashed in the same colour; None: ``log.v`` only (offline sim).
    """
    plt = _pyplot()
    if ax is None:
        fig, ax = plt.subplots(figsize=(10, 5), dpi=DPI)
    else:
        fig = ax.figure
    speeds = np.abs(log.v)
    colours = plt.get_cmap("tab20")
    ids = scenario.vehicle_ids or tuple(f"v{i}" for i in range(speeds.shape[1]))
    few = speeds.shape[1] <= 12
    if applied is None:
        for i in range(speeds.shape[1]):
            ax.plot(log.t, speeds[:, i], lw=0.9, color=colours(i % 20), label=ids[i] if few else None)
    else:
        got = np.abs(np.asarray(applied))
        for i in range(speeds.shape[1]):
            ax.plot(log.t, got[:, i], lw=1.1, color=colours(i % 20),
                    label=f"{ids[i]} applied" if few else None)
            ax.plot(log.t, speeds[:, i], lw=0.8, ls="--", color=colours(i % 20),
                    label=f"{ids[i]} commanded" if few else None)
    ax.axhline(scenario.geometry.v_max, color="k", lw=1.0, ls="--", label="v_max")
    for t_s, p in _switch_times(log):
        ax.axvline(t_s, color="0.5", lw=0.8, ls=":")
    _mark_changes(ax, markers)
    ax.set_xlim(log.t[0], log.t[-1] if len(log.t) > 1 else 1.0)
    ax.set_ylim(0.0, 1.08 * scenario.geometry.v_max)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|v_i| (m/s)")
    ax.set_title(f"{scenario.name}: speeds of the {speeds.shape[1]} vehicles "
                 + ("(solid: applied by the plant, dashed: commanded; " if applied is not None else "(")
                 + "dotted: switch times)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="center right", fontsize=7, ncol=2, framealpha=0.85)
    fig.tight_layout()
    return fig


def write_figures(log: "SimLog", scenario: "Scenario", out_dir: str | Path, applied: Any = None,
                  markers: Sequence[Marker] = ()) -> list[Path]:
    """Write ``trajectory.png``, ``separation.png``, ``lyapunov.png``, ``speeds.png`` into
    ``out_dir``; return the paths.

    ``applied``: (v, w) the plant applied, from a recording (see :func:`plot_speeds`);
    ``markers``: the run-time changes to mark on the time axes."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = (("trajectory", lambda: plot_trajectory(log, scenario)),
               ("separation", lambda: plot_separation(log, scenario, markers=markers)),
               ("lyapunov", lambda: plot_lyapunov(log, scenario, markers=markers)),
               ("speeds", lambda: plot_speeds(log, scenario, applied=None if applied is None else applied[0],
                                              markers=markers)))
    paths = []
    for name, make in figures:
        fig = make()
        path = out / f"{name}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths
