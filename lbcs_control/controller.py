"""The documented entry point: evaluate the switched controller for all vehicles at once.

Shapes: ``positions`` (n, 2) metres, ``headings`` (n,) radians; ``p`` is the 1-based active
subsystem (1..m for the landmarks, m + 1 for the target). Pure function: no I/O, no clock.

>>> import numpy as np
>>> from lbcs_control import ControlParams, evaluate
>>> params = ControlParams.create(n=2, waypoints=np.array([[5.0, 0.0], [10.0, 0.0]]))
>>> out = evaluate(np.array([[0.0, 0.0], [0.0, 4.0]]), np.zeros(2), 1, params)
>>> bool(np.all(np.abs(out.v) <= params.v_max))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kernels import field_kernel, steering_kernel
from .params import ControlParams, Noise

_UNUSED = np.zeros((1, 1))
_UNUSED.setflags(write=False)


@dataclass(frozen=True)
class ControlOutput:
    f: np.ndarray  # (n,) f_ip
    g: np.ndarray  # (n,) g_ip
    v: np.ndarray  # (n,) translational speed command, m/s
    w: np.ndarray  # (n,) turn-rate command, rad/s
    kappa: np.ndarray  # (n,)
    lyapunov: np.ndarray  # (m + 1,) every L_p at this state

    @property
    def velocity(self) -> np.ndarray:
        """(25): world-frame velocity of each vehicle centre, (n, 2) = -kappa (f, g)."""
        return -self.kappa[:, None] * np.column_stack([self.f, self.g])


def evaluate(positions: np.ndarray, headings: np.ndarray, p: int, params: ControlParams,
             noise: Noise | None = None, form: str | None = None) -> ControlOutput:
    """f, g (20)-(21) or the exact gradient, kappa (27), v, w (24), and every L_p (17)/(31)."""
    xy = np.ascontiguousarray(positions, dtype=np.float64)
    theta = np.ascontiguousarray(headings, dtype=np.float64)
    n = xy.shape[0]
    if xy.shape != (n, 2) or theta.shape != (n,) or n != params.n:
        raise ValueError(f"positions must be ({params.n}, 2) and headings ({params.n},), "
                         f"got {xy.shape} and {theta.shape}")
    if not 1 <= p <= params.n_subsystems:
        raise ValueError(f"subsystem p must be in 1..{params.n_subsystems}, got {p}")
    if noise is None or noise.xi == 0.0:
        xi, varpi, rho = 0.0, _UNUSED, _UNUSED  # never read by the kernel when xi == 0
    else:
        xi, varpi, rho = noise.xi, noise.varpi, noise.rho
        q = params.obstacles.shape[0]
        if varpi.shape != (n, n) or rho.shape != (n, q):  # the kernel does not bounds-check
            raise ValueError(f"noise.varpi must be ({n}, {n}) and noise.rho ({n}, {q}), "
                             f"got {varpi.shape} and {rho.shape}")
    exact = (form or params.form) == "exact"
    fg = np.empty((n, 2))
    lyap = np.empty(params.n_subsystems)
    field_kernel(xy, p - 1, params.waypoints, params.obstacles, params.alpha, params.delta,
                 params.gamma, params.beta, params.lam, params.zeta, params.r_v, exact, xi, varpi,
                 rho, fg, lyap)
    v, w, k = np.empty(n), np.empty(n), np.empty(n)
    steering_kernel(fg, theta, params.eta, params.v_max, params.chi, v, w, k)
    return ControlOutput(fg[:, 0], fg[:, 1], v, w, k, lyap)
