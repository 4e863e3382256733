"""The link of the offline sampled simulation (:mod:`sim_plant.sampled`), both ways. Pure: time
is passed in, the draws are seeded.

* Poses, plant -> controller, impaired as the live relay (``lbcs impair``, the scenario's
  ``[impairment]``) impairs them: each vehicle's pose dropped with ``drop_prob``, its position
  and heading given Gaussian noise, delivered ``delay_s`` + |N(0, jitter_s)| late. A pose keeps
  the plant's stamp (its true age is known, as over Zenoh or MAVLink with TIMESYNC) and the
  controller keeps the newest one received (a late, older copy is not taken).
* Commands, controller -> vehicles: every command arrives ``command_latency_s`` after it was
  sent.
* Radio cuts (:class:`Cut`): while a vehicle's link is cut nothing reaches it or comes from it,
  neither commands nor poses. Its actuators drive on the last command they have until their
  command timeout (a rover's GUID_TIMEOUT), then brake (:mod:`sim_plant.actuators`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Cut:
    """A radio cut from ``start_s`` for ``length_s`` of the vehicles at ``vehicles`` (mission
    order; None: every vehicle)."""

    start_s: float
    length_s: float
    vehicles: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and math.isfinite(self.length_s) and self.length_s >= 0.0):
            raise ValueError(f"Cut: start_s = {self.start_s!r}, length_s = {self.length_s!r}: "
                             "finite, length >= 0")

    def mask(self, t_s: float, n: int) -> np.ndarray:
        """(n,) bool: the vehicles this cut silences at ``t_s``."""
        on = self.start_s <= t_s < self.start_s + self.length_s
        out = np.zeros(n, dtype=bool)
        if on:
            if self.vehicles is None:
                out[:] = True
            else:
                out[list(self.vehicles)] = True
        return out


@dataclass(frozen=True)
class LinkModel:
    delay_s: float = 0.0
    jitter_s: float = 0.0
    pos_sigma_m: float = 0.0
    heading_sigma_rad: float = 0.0
    drop_prob: float = 0.0
    command_latency_s: float = 0.0
    cuts: tuple[Cut, ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s", "pos_sigma_m", "heading_sigma_rad", "command_latency_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"LinkModel.{name} must be a finite number >= 0, got {value!r}")
        if not 0.0 <= self.drop_prob < 1.0:
            raise ValueError(f"LinkModel.drop_prob must be in [0, 1), got {self.drop_prob!r}")

    @classmethod
    def from_impairment(cls, imp, *, command_latency_s: float = 0.0,
                        cuts: tuple[Cut, ...] = ()) -> "LinkModel":
        """The pose path of a scenario's ``[impairment]`` (ms in the file), plus the command path."""
        return cls(delay_s=imp.delay_ms * 1e-3, jitter_s=imp.jitter_ms * 1e-3, pos_sigma_m=imp.pos_sigma_m,
                   heading_sigma_rad=imp.heading_sigma_rad, drop_prob=imp.drop_prob,
                   command_latency_s=command_latency_s, cuts=tuple(cuts), seed=imp.seed)

    @property
    def ideal(self) -> bool:
        return self == LinkModel(seed=self.seed)

    def cut(self, t_s: float, n: int) -> np.ndarray:
        """(n,) bool: the vehicles whose link is cut at ``t_s``."""
        out = np.zeros(n, dtype=bool)
        for c in self.cuts:
            out |= c.mask(t_s, n)
        return out


class PosePath:
    """What the controller has received of ``n`` vehicles' poses: per vehicle the newest pose
    (x, y, theta), the (v, w) it says is applied and its stamp (s, plant time; -inf: none)."""

    def __init__(self, n: int, link: LinkModel) -> None:
        self.link = link
        self.n = n
        self.pose = np.full((n, 3), np.nan)
        self.v = np.zeros(n)
        self.w = np.zeros(n)
        self.stamp_s = np.full(n, -math.inf)
        self.dropped = 0
        self._rng = np.random.default_rng([link.seed, 0x11CC])
        self._air: list[tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray]] = []

    def publish(self, t_s: float, state: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        """The plant publishes every vehicle's pose at ``t_s``."""
        link, rng, n = self.link, self._rng, self.n
        pose = state.copy()
        if link.pos_sigma_m > 0.0:
            pose[:, :2] += rng.normal(0.0, link.pos_sigma_m, (n, 2))
        if link.heading_sigma_rad > 0.0:
            pose[:, 2] += rng.normal(0.0, link.heading_sigma_rad, n)
        due = np.full(n, t_s + link.delay_s)
        if link.jitter_s > 0.0:
            due += np.abs(rng.normal(0.0, link.jitter_s, n))
        if link.drop_prob > 0.0:
            lost = rng.random(n) < link.drop_prob
            self.dropped += int(lost.sum())
            due[lost] = math.inf
        self._air.append((due, t_s, pose, v.copy(), w.copy()))

    def deliver(self, t_s: float) -> None:
        """Take every pose that has arrived by ``t_s`` (lost if its vehicle's link is cut then)."""
        if not self._air:
            return
        cut = self.link.cut(t_s, self.n) if self.link.cuts else None
        keep = []
        for entry in self._air:
            due, stamp, pose, v, w = entry
            here = (due <= t_s + 1e-12) & (stamp > self.stamp_s)
            if cut is not None:
                here &= ~cut
            self.pose[here], self.v[here], self.w[here], self.stamp_s[here] = pose[here], v[here], w[here], stamp
            due[due <= t_s + 1e-12] = math.inf  # arrived (taken, or lost to the cut / a newer pose)
            if np.isfinite(due).any():
                keep.append(entry)
        self._air = keep
