"""The sampled-data controller: what a live controller does at each tick, as pure logic.

At every tick the caller hands in the latest known poses and which of them are fresh; the
controller evaluates the law for all vehicles, advances the latched switching state from the
law's own commanded motion, and, if p changed, evaluates the law again so that the new L_p acts
from this tick on. Every stale vehicle is held (zero command); while any is, the swarm is
*held*: nothing switches, nothing is a stall, nothing has converged. Time is passed in as
seconds; no clock, no I/O. The controller service and the offline sampled simulator both run
exactly this code, so a lockstep live run and the offline run agree to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .controller import evaluate
from .params import ControlParams, Noise
from .switching import SwitchEvent, SwitchingState, commanded_centroid_velocity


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
    held: bool = False  # any vehicle held: switching, stall and convergence are suspended


# From this many vehicles on, the noise is drawn into one varpi buffer kept across ticks
# (Noise.draw(out=...): the same numbers, no n x n temporaries; at n = 10,000 ~2.3 s and
# 1.7 GB at peak a tick without). Below it, row by row costs more than the temporaries.
NOISE_BUFFER_MIN_N = 500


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
        self._varpi: np.ndarray | None = None  # the buffer, while xi > 0 at large n
        self.set_noise(xi, seed)

    @property
    def xi(self) -> float:
        return self._xi

    def set_noise(self, xi: float, seed: int | None = None) -> None:
        if not 0.0 <= xi <= 1.0:
            raise ValueError(f"xi must be in [0, 1], got {xi}")
        self._xi = float(xi)
        if xi == 0.0:
            self._varpi = None  # 800 MB at n = 10,000: not kept while unused
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def _draw_noise(self) -> Noise:
        """This tick's noise; at large n into the kept buffer (the previous tick's is done)."""
        n, q = self.params.n, self.params.obstacles.shape[0]
        if n < NOISE_BUFFER_MIN_N:
            return Noise.draw(self._rng, self._xi, n, q)
        if self._varpi is None or self._varpi.shape != (n, n):
            self._varpi = np.empty((n, n))
        return Noise.draw(self._rng, self._xi, n, q, out=self._varpi)

    def tick(self, t_s: float, xy: np.ndarray, theta: np.ndarray, fresh: np.ndarray) -> TickResult:
        """Commands for every vehicle from the latest poses; NaN rows mean never seen."""
        n = self.params.n
        known = bool(np.all(np.isfinite(xy)) and np.all(np.isfinite(theta)))
        target = self.params.target
        if not known:
            self.switching.update(t_s, np.full(2, math.nan), np.zeros(2), held=True)
            c = np.nanmean(xy, axis=0) if np.any(np.isfinite(xy)) else np.full(2, math.nan)
            zero = np.zeros(n)
            return TickResult(zero, zero.copy(), np.zeros((n, 2)), np.ones(n, bool),
                              np.full(self.params.n_subsystems, math.nan), self.switching.p, c,
                              float(np.hypot(*(c - target))), None, False, False, True)
        noise = self._draw_noise() if self._xi > 0.0 else self._quiet
        hold = ~np.asarray(fresh, dtype=bool)
        if hold.shape != (n,):
            raise ValueError(f"fresh must have shape ({n},), got {hold.shape}")
        held = bool(hold.any())
        c = xy.mean(axis=0)
        out = evaluate(xy, theta, self.switching.p, self.params, noise)
        event = self.switching.update(t_s, c, commanded_centroid_velocity(out.velocity), held)
        if event is not None:  # the new L_p acts from this tick, same state and noise
            out = evaluate(xy, theta, self.switching.p, self.params, noise)
        v = np.where(hold, 0.0, out.v)
        w = np.where(hold, 0.0, out.w)
        vel = np.where(hold[:, None], 0.0, out.velocity)
        centre_speed = np.hypot(out.v, 0.5 * self.params.eta * out.w)
        converged = (not held and self.switching.at_target(c)
                     and float(centre_speed.max()) < self.settle_speed_m_s)
        return TickResult(v, w, vel, hold, out.lyapunov, self.switching.p, c,
                          float(np.hypot(*(c - target))), event, self.switching.stalled, converged,
                          held)
