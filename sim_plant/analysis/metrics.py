"""Safety and performance figures of a trajectory, per step (compiled) and per run (summary)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def min_pair_distance(xy):
    """Smallest centre distance between two vehicles (inf for one vehicle)."""
    best = np.inf
    n = xy.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            d = (xy[i, 0] - xy[j, 0]) ** 2 + (xy[i, 1] - xy[j, 1]) ** 2
            if d < best:
                best = d
    return math.sqrt(best)


@njit(cache=True, nogil=True)
def min_obstacle_clearance(xy, obstacles):
    """Smallest distance from a vehicle centre to an obstacle's edge (inf without obstacles)."""
    best = np.inf
    for i in range(xy.shape[0]):
        for k in range(obstacles.shape[0]):
            d = math.hypot(xy[i, 0] - obstacles[k, 0], xy[i, 1] - obstacles[k, 1]) - obstacles[k, 2]
            if d < best:
                best = d
    return best


@njit(cache=True, nogil=True)
def steering_stats(v, w, eta, moving_speed, phi_max):
    """(max |v|, max |w|, max needed steering angle, moving samples, samples above phi_max).

    A sample is moving when the centre's speed sqrt(v^2 + (eta w / 2)^2) exceeds moving_speed;
    the needed angle is atan(eta |w| / |v|) (pi / 2 when turning in place).
    """
    vmax = 0.0
    wmax = 0.0
    amax = 0.0
    moving = 0
    above = 0
    for i in range(v.shape[0]):
        av = abs(v[i])
        aw = abs(w[i])
        vmax = max(vmax, av)
        wmax = max(wmax, aw)
        if math.sqrt(av * av + 0.25 * eta * eta * aw * aw) > moving_speed:
            moving += 1
            a = math.atan2(eta * aw, av)
            amax = max(amax, a)
            if a > phi_max:
                above += 1
    return vmax, wmax, amax, moving, above


@dataclass
class RunningMetrics:
    """Accumulates the summary figures step by step; cheap enough for every step."""

    n_landmarks: int
    min_separation: float = math.inf
    min_obstacle_clearance: float = math.inf
    max_speed: float = 0.0
    max_turn_rate: float = 0.0
    max_steering_angle: float = 0.0
    moving_samples: int = 0
    steering_exceeded: int = 0
    lyapunov_violations: int = 0
    lyapunov_max_rel_increase: float = 0.0
    landmark_closest: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.landmark_closest = [math.inf] * (self.n_landmarks + 1)

    def add_state(self, xy: np.ndarray, obstacles: np.ndarray, centroid: np.ndarray,
                  waypoints: np.ndarray) -> None:
        self.min_separation = min(self.min_separation, min_pair_distance(xy))
        if obstacles.shape[0]:
            self.min_obstacle_clearance = min(self.min_obstacle_clearance,
                                              min_obstacle_clearance(xy, obstacles))
        gaps = np.hypot(waypoints[:, 0] - centroid[0], waypoints[:, 1] - centroid[1])
        self.landmark_closest = np.minimum(self.landmark_closest, gaps).tolist()

    def add_commands(self, v: np.ndarray, w: np.ndarray, eta: float, moving_speed: float,
                     phi_max: float) -> None:
        vm, wm, am, moving, above = steering_stats(v, w, eta, moving_speed, phi_max)
        self.max_speed = max(self.max_speed, vm)
        self.max_turn_rate = max(self.max_turn_rate, wm)
        self.max_steering_angle = max(self.max_steering_angle, am)
        self.moving_samples += moving
        self.steering_exceeded += above

    def add_lyapunov_step(self, before: float, after: float, rel_tol: float = 1e-9) -> None:
        """L_p of the active p at consecutive steps with no switch in between."""
        increase = (after - before) / max(abs(before), 1e-300)
        if increase > rel_tol:
            self.lyapunov_violations += 1
            self.lyapunov_max_rel_increase = max(self.lyapunov_max_rel_increase, increase)

    @property
    def steering_exceeded_fraction(self) -> float:
        return self.steering_exceeded / self.moving_samples if self.moving_samples else 0.0


def one_sided_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance from a point of path ``a`` to the nearest point of path ``b`` ((k, 2) each)."""
    d = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    return float(d.min(axis=1).max())


def path_deviation(paths: dict[str, np.ndarray], ref_poses: np.ndarray,
                   ids: tuple[str, ...]) -> tuple[float, float]:
    """How far live paths are from reference ones, in metres: (the largest Hausdorff distance
    between a vehicle's path and its reference path, the largest final-position difference).

    ``paths[vid]`` is (k, 2) in time order; ``ref_poses`` is a SimLog's (K, n, 3). Paths, not
    time-aligned positions: a run that lags in time but goes the same way scores near zero.
    """
    worst = final = 0.0
    for i, vid in enumerate(ids):
        a, b = paths[vid][::2], ref_poses[:, i, :2]
        worst = max(worst, one_sided_distance(a, b), one_sided_distance(b, a))
        final = max(final, float(np.hypot(*(paths[vid][-1] - b[-1]))))
    return worst, final


def paths_from_poses(poses, ids: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Each vehicle's path (k, 2) in stamp order, from Pose messages (vehicle_id, stamp_ns, x_m, y_m)."""
    out = {}
    for vid in ids:
        rows = sorted((p.stamp_ns, p.x_m, p.y_m) for p in poses if p.vehicle_id == vid)
        out[vid] = np.array([(x, y) for _, x, y in rows]).reshape(-1, 2)
    return out


def min_separation_from_poses(poses, ids: tuple[str, ...]) -> float:
    """Smallest centre distance over a stream of Pose messages, each vehicle at its latest pose."""
    index = {v: i for i, v in enumerate(ids)}
    xy = np.full((len(ids), 2), np.nan)
    best = math.inf
    for p in sorted(poses, key=lambda p: p.stamp_ns):
        xy[index[p.vehicle_id]] = (p.x_m, p.y_m)
        if np.all(np.isfinite(xy)):
            best = min(best, min_pair_distance(xy))
    return best
