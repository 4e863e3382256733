"""The sampled-data controller: what a live controller does at each tick, as pure logic.

At every tick the caller hands in the latest known poses and which of them are fresh; the
controller evaluates the law for all vehicles, holds (zero command) every stale vehicle, and
advances the latched switching state. Time is passed in as seconds; no clock, no I/O. The
controller service and the offline sampled simulator both run exactly this code, so a lockstep
live run and the offline run agree to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .controller import evaluate
from .params import ControlParams, Noise
from .switching import SwitchEvent, SwitchingState


@dataclass(frozen=True)
class TickResult:
    v: np.ndarray  # (n,) m/s, zero where held
    w: np.ndarray  # (n,) rad/s, zero where held
    velocity: np.ndarray  # (n, 2) world-frame centre velocity, zero where held
    hold: np.ndarray  # (n,) bool: held because its pose is stale or some pose is missing
    lyapunov: np.ndarray  # (m + 1,), NaN before every vehicle has been seen
    p: int
    centroid: np.ndarray  # (2,)
    distance_to_target_m: float
    switched: SwitchEvent | None
    stalled: bool
    converged: bool


class SwitchedController:
    """Latched switching + the control law + the paper's noise, one call per tick."""

    def __init__(self, params: ControlParams, switching: SwitchingState, *, xi: float = 0.0,
                 seed: int = 0, settle_speed_m_s: float | None = None) -> None:
        self.params = params
        self.switching = switching
        self.settle_speed_m_s = 1e-3 * params.v_max if settle_speed_m_s is None else settle_speed_m_s
        self._quiet = Noise.none(params.n, params.obstacles.shape[0])
        self._xi = 0.0
        self._rng = np.random.default_rng(seed)
        self.set_noise(xi, seed)
        self._last: tuple[float, np.ndarray] | None = None

    @property
    def xi(self) -> float:
        return self._xi

    def set_noise(self, xi: float, seed: int | None = None) -> None:
        if not 0.0 <= xi <= 1.0:
            raise ValueError(f"xi must be in [0, 1], got {xi}")
        self._xi = float(xi)
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def tick(self, t_s: float, xy: np.ndarray, theta: np.ndarray, fresh: np.ndarray) -> TickResult:
        """Commands for every vehicle from the latest poses; NaN rows mean never seen."""
        n = self.params.n
        known = bool(np.all(np.isfinite(xy)) and np.all(np.isfinite(theta)))
        target = self.params.target
        if not known:
            c = np.nanmean(xy, axis=0) if np.any(np.isfinite(xy)) else np.full(2, math.nan)
            zero = np.zeros(n)
            return TickResult(zero, zero.copy(), np.zeros((n, 2)), np.ones(n, bool),
                              np.full(self.params.n_subsystems, math.nan), self.switching.p, c,
                              float(np.hypot(*(c - target))), None, False, False)
        noise = (Noise.draw(self._rng, self._xi, n, self.params.obstacles.shape[0])
                 if self._xi > 0.0 else self._quiet)
        out = evaluate(xy, theta, self.switching.p, self.params, noise)
        hold = ~np.asarray(fresh, dtype=bool)
        v = np.where(hold, 0.0, out.v)
        w = np.where(hold, 0.0, out.w)
        vel = np.where(hold[:, None], 0.0, out.velocity)
        c = xy.mean(axis=0)
        speed_c = math.inf
        if self._last is not None and t_s > self._last[0]:
            speed_c = float(np.hypot(*(c - self._last[1]))) / (t_s - self._last[0])
        self._last = (t_s, c)
        event = self.switching.update(t_s, c, speed_c)
        centre_speed = np.hypot(out.v, 0.5 * self.params.eta * out.w)
        converged = self.switching.at_target(c) and float(centre_speed.max()) < self.settle_speed_m_s
        return TickResult(v, w, vel, hold, out.lyapunov, self.switching.p, c,
                          float(np.hypot(*(c - target))), event, self.switching.stalled, converged)
