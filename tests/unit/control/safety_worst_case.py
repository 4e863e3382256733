"""The worst case the safety layer claims to cover, simulated: vehicles whose actuators follow
their commands with a lag and rate limits (sim_plant.actuators, the model), hold a command for
at most the blind time, then brake; the car-like kinematics (3) integrated in small steps.

Used by the safety tests as the independent check of the layer's closed-form bound: whatever
the layer lets through must stay clear of every other vehicle and obstacle in every one of
these futures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_plant.actuators import rate_limit


@dataclass(frozen=True)
class Schedule:
    """Targets of one vehicle's actuator: (time from the pose, v, w) in time order, each the
    target from its time on; after ``stop_s`` the target is zero."""

    times: tuple[float, ...]
    v: tuple[float, ...]
    w: tuple[float, ...]
    stop_s: float


def simulate(pose: np.ndarray, v0: float, w0: float, schedules: list[Schedule], *, eta: float,
             accel: float, decel: float, turn_accel: float, dt: float = 2e-3,
             horizon_s: float = 4.0) -> np.ndarray:
    """Positions (steps, variants, 2) of one vehicle from ``pose`` (x, y, theta) with actuator
    state (v0, w0), one variant per schedule, until every variant has stopped (or the horizon)."""
    k = len(schedules)
    x = np.tile(np.asarray(pose[:2], float), (k, 1))
    th = np.full(k, float(pose[2]))
    v = np.full(k, float(v0))
    w = np.full(k, float(w0))
    out = [x.copy()]
    steps = int(math.ceil(horizon_s / dt))
    for s in range(steps):
        t = s * dt
        tv = np.zeros(k)
        tw = np.zeros(k)
        for j, sc in enumerate(schedules):
            if t < sc.stop_s:
                for tt, vv, ww in zip(sc.times, sc.v, sc.w):
                    if tt <= t + 1e-12:
                        tv[j], tw[j] = vv, ww
        v = rate_limit(v, tv, dt, accel, decel)
        w = rate_limit(w, tw, dt, turn_accel, turn_accel)
        mid = th + 0.5 * w * dt
        half = 0.5 * eta * w
        x = x + dt * np.column_stack([v * np.cos(mid) - half * np.sin(mid),
                                      v * np.sin(mid) + half * np.cos(mid)])
        th = th + w * dt
        out.append(x.copy())
        if t > max(sc.stop_s for sc in schedules) and not (np.any(v) or np.any(w)):
            break
    return np.array(out)


def min_pair_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance at equal times between any variant of a and any of b (steps, k, 2)."""
    steps = min(a.shape[0], b.shape[0])
    a_, b_ = a[:steps], b[:steps]
    # after the shorter run ends its vehicle stands still
    if a.shape[0] > steps:
        b_ = np.concatenate([b_, np.repeat(b[-1:], a.shape[0] - steps, axis=0)])
        a_ = a
    elif b.shape[0] > steps:
        a_ = np.concatenate([a_, np.repeat(a[-1:], b.shape[0] - steps, axis=0)])
        b_ = b
    d = a_[:, :, None, :] - b_[:, None, :, :]
    return float(np.sqrt((d ** 2).sum(-1)).min())


def min_obstacle_gap(a: np.ndarray, obstacle: np.ndarray) -> float:
    """Smallest distance from any variant's path to the obstacle's edge."""
    return float((np.hypot(a[..., 0] - obstacle[0], a[..., 1] - obstacle[1]) - obstacle[2]).min())
