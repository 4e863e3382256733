"""Actuators of a real vehicle for the offline sampled simulation: command lag, rate limits,
a command timeout followed by braking. Pure: time is passed in.

Each vehicle's actuator state (v, w) follows a target: the latest command that has arrived
(``lag_s`` after it was sent), or zero once that command is older than ``timeout_s`` (a rover's
GUID_TIMEOUT, the plant's command timeout). The speed moves toward the target at most
``accel_m_s2`` when its magnitude grows and exactly ``decel_m_s2`` when it shrinks (crossing
zero means braking first), the turn rate at ``turn_accel_rad_s2`` either way: ArduPilot
Rover's limiters (ATC_ACCEL_MAX, ATC_DECEL_MAX, ATC_STR_ACC_MAX). This is the vehicle model the
safety layer's worst case describes (lbcs_control.safety).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class ActuatorLimits:
    accel_m_s2: float = math.inf
    decel_m_s2: float = math.inf
    turn_accel_rad_s2: float = math.inf
    lag_s: float = 0.0
    timeout_s: float = math.inf

    def __post_init__(self) -> None:
        for name in ("accel_m_s2", "decel_m_s2", "turn_accel_rad_s2", "timeout_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"ActuatorLimits.{name} must be > 0, got {getattr(self, name)!r}")
        if not (math.isfinite(self.lag_s) and self.lag_s >= 0.0):
            raise ValueError(f"ActuatorLimits.lag_s must be a finite number >= 0, got {self.lag_s!r}")


def rate_limit(x: np.ndarray, target: np.ndarray, dt: float, up: float, down: float) -> np.ndarray:
    """One step of a magnitude-aware rate limiter: toward ``target``, |x| grows at most ``up``
    and shrinks at ``down``; a sign change brakes to zero first."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    target = np.ascontiguousarray(target, dtype=np.float64)
    out = np.empty_like(x)
    _rate_limit_into(x.reshape(-1), target.reshape(-1), float(dt), float(up), float(down), out.reshape(-1))
    return out


@njit(cache=True, nogil=True)
def _rate_limit_into(x, target, dt, up, down, out):
    step_dn = down * dt
    step_up = up * dt
    for i in range(x.shape[0]):
        xi, ti = x[i], target[i]
        flip = (ti > 0.0 and xi < 0.0) or (ti < 0.0 and xi > 0.0)
        if flip or abs(ti) < abs(xi):  # shrinking: toward the target, or to zero first on a flip
            floor = 0.0 if flip else ti
            out[i] = max(xi - step_dn, floor) if xi > 0.0 else min(xi + step_dn, floor)
        elif ti > xi:
            out[i] = min(xi + step_up, ti)
        else:
            out[i] = max(xi - step_up, ti)


class Actuators:
    """The actuators of ``n`` vehicles."""

    def __init__(self, n: int, limits: ActuatorLimits) -> None:
        self.limits = limits
        self.v = np.zeros(n)
        self.w = np.zeros(n)
        self._target_v = np.zeros(n)
        self._target_w = np.zeros(n)
        self._received_s = np.full(n, -math.inf)
        self._in_flight: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()

    def send(self, t_s: float, idx: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        """Commands for vehicles ``idx`` sent at ``t_s``; they act from ``t_s + lag_s``."""
        self._in_flight.append((t_s + self.limits.lag_s, np.asarray(idx), np.asarray(v, float).copy(),
                                np.asarray(w, float).copy()))

    def step(self, t_s: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance over [t_s, t_s + dt]: take what has arrived by t_s, ramp; returns (v, w)
        applied over the step."""
        lim = self.limits
        while self._in_flight and self._in_flight[0][0] <= t_s + 1e-12:
            t_arr, idx, v, w = self._in_flight.popleft()
            self._target_v[idx], self._target_w[idx], self._received_s[idx] = v, w, t_arr
        live = t_s - self._received_s <= lim.timeout_s
        tv = np.where(live, self._target_v, 0.0)
        tw = np.where(live, self._target_w, 0.0)
        self.v = rate_limit(self.v, tv, dt, lim.accel_m_s2, lim.decel_m_s2)
        self.w = rate_limit(self.w, tw, dt, lim.turn_accel_rad_s2, lim.turn_accel_rad_s2)
        return self.v, self.w
