"""Parameters of the switched controller, as dense arrays ready for the kernels.

Shape convention (the one used across ``lbcs_control``): n vehicles, m landmarks, q obstacles.
Positions are (n, 2) in metres (x east, y north), headings (n,) in radians counter-clockwise
from the x axis. Subsystem p is 1-based as in the paper: p = 1..m steers to landmark p and
p = m + 1 to the target, so ``waypoints`` has m + 1 rows and the last one is the target.

Per-vehicle and per-pair parameters accept a scalar or an array; scalars are broadcast to
read-only zero-stride views, so a scalar beta costs no n x n memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kernels import mirror_upper

FORMS = ("paper", "exact")


def _broadcast(value: float | np.ndarray, shape: tuple[int, ...], name: str, view: bool = False) -> np.ndarray:
    """``value`` (a scalar or an array of ``shape``) as a read-only C-contiguous float64 array,
    or, with ``view``, a scalar as a broadcast view (strides 0: how the large-n kernels know a
    scalar beta, and no n x n copy).

    One memory layout whatever the scenario gives: numba compiles a kernel once per layout, and
    a scalar's broadcast view (layout 'A') beside an array (layout 'C'), or an empty (n, 0)
    view beside an (n, q) one, cost a compilation each (~14 s of CPU for the offline loop with
    obstacles) in every fresh checkout, and mid-run when a parameter change altered one."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        if view:
            return np.broadcast_to(arr, shape)
        out = np.full(shape, float(arr))
    elif arr.shape != shape:
        raise ValueError(f"{name} must be a scalar or have shape {shape}, got {arr.shape}")
    else:
        out = np.array(arr, dtype=np.float64, order="C")  # a copy: the caller's array may change
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class ControlParams:
    """Everything the control law needs besides the state. Build with :meth:`create`."""

    alpha: float
    delta: np.ndarray  # (m + 1,) landmark convergence delta_p
    gamma: np.ndarray  # (n,) cohesion gamma_i
    beta: np.ndarray  # (n, n) coupling beta_ij (symmetric)
    lam: np.ndarray  # (n, q) obstacle avoidance lambda_ik
    zeta: float
    waypoints: np.ndarray  # (m + 1, 2): landmark centres, then the target centre
    obstacles: np.ndarray  # (q, 3): x, y, r
    r_v: float  # protective radius of every vehicle
    eta: float  # axle distance
    v_max: float
    chi: float
    phi_max: float = math.atan(2.0)
    form: str = "exact"

    @property
    def n(self) -> int:
        return int(self.gamma.shape[0])

    @property
    def n_subsystems(self) -> int:
        return int(self.waypoints.shape[0])

    @property
    def target(self) -> np.ndarray:
        return self.waypoints[-1]

    @classmethod
    def create(
        cls,
        *,
        n: int,
        waypoints: np.ndarray,
        obstacles: np.ndarray | None = None,
        alpha: float = 1e-6,
        delta: float | np.ndarray = 0.2,
        gamma: float | np.ndarray = 0.1,
        beta: float | np.ndarray = 10.0,
        lam: float | np.ndarray = 10.0,
        zeta: float = 1.0,
        r_v: float = 1.2530,
        eta: float = 2.0,
        v_max: float = 1.0,
        chi: float = 1.0,
        phi_max: float = math.atan(2.0),
        form: str = "exact",
    ) -> "ControlParams":
        if form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}, got {form!r}")
        wp = np.ascontiguousarray(np.asarray(waypoints, dtype=np.float64)[:, :2])
        obs = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, dtype=np.float64)
        obs = np.ascontiguousarray(obs.reshape(-1, 3))
        m1, q = wp.shape[0], obs.shape[0]
        if m1 < 1:
            raise ValueError("waypoints needs at least the target")
        return cls(
            alpha=float(alpha),
            delta=_broadcast(delta, (m1,), "delta"),
            gamma=_broadcast(gamma, (n,), "gamma"),
            beta=_broadcast(beta, (n, n), "beta", view=True),
            lam=_broadcast(lam, (n, q), "lambda"),
            zeta=float(zeta),
            waypoints=wp,
            obstacles=obs,
            r_v=float(r_v),
            eta=float(eta),
            v_max=float(v_max),
            chi=float(chi),
            phi_max=float(phi_max),
            form=form,
        )


@dataclass(frozen=True)
class Noise:
    """The paper's noise (31): Q_ij -> Q_ij + xi varpi_ij, W_ik -> W_ik + xi rho_ik.

    ``varpi`` (n, n) is symmetric, ``rho`` (n, q); both in [-1, 1], redrawn by the caller at
    each control step (they are time-varying). No noise (``noise=None``) leaves the law as (17)-(21).
    Construction checks all of this: Q_ij and Q_ji are one pair, and the kernel reads varpi_ij
    for i < j only while the numpy reference reads both, so an asymmetric varpi would make them
    disagree silently.
    """

    xi: float
    varpi: np.ndarray
    rho: np.ndarray

    def __post_init__(self) -> None:
        if (isinstance(self.xi, bool) or not isinstance(self.xi, (int, float, np.number))
                or not 0.0 <= self.xi <= 1.0):
            raise ValueError(f"Noise.xi must be a number in [0, 1], got {self.xi!r}")
        # The kernels want contiguous float64; store what is checked.
        varpi = np.ascontiguousarray(self.varpi, dtype=np.float64)
        rho = np.ascontiguousarray(self.rho, dtype=np.float64)
        object.__setattr__(self, "xi", float(self.xi))
        object.__setattr__(self, "varpi", varpi)
        object.__setattr__(self, "rho", rho)
        if varpi.ndim != 2 or varpi.shape[0] != varpi.shape[1]:
            raise ValueError(f"Noise.varpi must be a square (n, n) array, got shape {varpi.shape}")
        if rho.ndim != 2 or rho.shape[0] != varpi.shape[0]:
            raise ValueError(f"Noise.rho must have shape ({varpi.shape[0]}, q), got {rho.shape}")
        for name, arr in (("varpi", varpi), ("rho", rho)):
            if not np.all(np.abs(arr) <= 1.0):  # also rejects NaN
                bad = arr[~(np.abs(arr) <= 1.0)][0]
                raise ValueError(f"Noise.{name} must lie in [-1, 1], got an entry {float(bad)!r}")
        if not np.array_equal(varpi, varpi.T):
            i, j = np.argwhere(varpi != varpi.T)[0]
            raise ValueError(f"Noise.varpi must be symmetric (varpi_ij = varpi_ji), got "
                             f"varpi[{i}, {j}] = {float(varpi[i, j])!r} and "
                             f"varpi[{j}, {i}] = {float(varpi[j, i])!r}")

    @staticmethod
    def draw(rng: np.random.Generator, xi: float, n: int, q: int,
             out: np.ndarray | None = None) -> "Noise":
        """Noise at level ``xi``: ``rng.uniform(-1, 1, (n, n))`` whose upper triangle, mirrored,
        is varpi, then ``rng.uniform(-1, 1, (n, q))`` as rho.

        With ``out``, an (n, n) C-contiguous float64 buffer, varpi is written into it and no
        n x n temporary is made: the same numbers, and ``rng`` ends in the same state. If the
        bit generator can skip ahead (PCG64, the default, and Philox: ``advance``), the lower
        triangle is skipped instead of drawn, half the numbers. At n = 10,000 that is ~0.2 s
        and no allocation, against ~2.3 s and 1.7 GB at peak without ``out``.
        """
        if not 0.0 <= xi <= 1.0:
            raise ValueError(f"Noise.xi must be a number in [0, 1], got {xi!r}")
        if out is None:
            upper = np.triu(rng.uniform(-1.0, 1.0, size=(n, n)), 1)
            return _trusted(float(xi), upper + upper.T, rng.uniform(-1.0, 1.0, size=(n, q)))
        if (out.shape != (n, n) or out.dtype != np.float64 or not out.flags.c_contiguous
                or not out.flags.writeable):
            raise ValueError(f"Noise.draw: out must be a writeable C-contiguous float64 ({n}, {n}) "
                             f"array, got {out.dtype} {out.shape}")
        _draw_upper_uniforms(rng, out)
        mirror_upper(out)
        return _trusted(float(xi), out, rng.uniform(-1.0, 1.0, size=(n, q)))

    @staticmethod
    def none(n: int, q: int) -> "Noise":
        zero = np.zeros(1)
        # rho not a view: the type of a drawn rho, whatever q (see _broadcast); n x q is small
        return _trusted(0.0, np.broadcast_to(zero[0], (n, n)), np.zeros((n, q)))


def _draw_upper_uniforms(rng: np.random.Generator, out: np.ndarray) -> None:
    """Above the diagonal of ``out``, row by row, what ``rng.uniform(-1, 1, out.shape)`` would
    draw there; below it, nothing meaningful. ``rng.random`` takes the same doubles from the
    stream, and 2 u - 1 is numpy's -1 + (1 - (-1)) u to the bit (2 u is exact)."""
    n = out.shape[0]
    advance = getattr(rng.bit_generator, "advance", None)
    for i in range(n):
        row = out[i, i + 1:]
        if advance is not None:
            advance(i + 1)  # row i up to the diagonal: never read
            rng.random(out=row)
        else:  # no skipping: draw the row in full, keep its upper part
            rng.random(out=out[i])
        row *= 2.0  # in place while the row is in cache
        row -= 1.0


def _trusted(xi: float, varpi: np.ndarray, rho: np.ndarray) -> Noise:
    """A Noise built here, valid by construction: skip the O(n^2) checks (drawn every step)."""
    noise = object.__new__(Noise)
    object.__setattr__(noise, "xi", xi)
    object.__setattr__(noise, "varpi", varpi)
    object.__setattr__(noise, "rho", rho)
    return noise
