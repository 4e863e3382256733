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

import numba
import numpy as np
from numba import njit

from .kernels import field_kernel, field_kernel_large, steering_kernel
from .params import ControlParams, Noise

# From LARGE_MIN_N vehicles on, evaluate takes the large-n kernel (field_kernel_large); below it,
# the kernel it always had, bit for bit. From PARALLEL_MIN_N on, that kernel also runs on all of
# numba's threads: only where one thread would take most of a 2 Hz tick, since the live
# controller shares its cores with the plant. Figures: benchmarks/RESULTS.md.
LARGE_MIN_N = 100
PARALLEL_MIN_N = 20_000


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
             noise: Noise | None = None, form: str | None = None, *,
             large_min_n: int = LARGE_MIN_N, parallel_min_n: int = PARALLEL_MIN_N
             ) -> ControlOutput:
    """f, g (20)-(21) or the exact gradient, kappa (27), v, w (24), and every L_p (17)/(31).

    From ``large_min_n`` vehicles on, the large-n kernel (equal to the small-n one to
    rounding); from ``parallel_min_n`` on, on all of numba's threads (``NUMBA_NUM_THREADS``
    caps them).
    """
    xy = np.ascontiguousarray(positions, dtype=np.float64)
    theta = np.ascontiguousarray(headings, dtype=np.float64)
    n = params.gamma.shape[0]
    if xy.shape != (n, 2) or theta.shape != (n,):
        raise ValueError(f"positions must be ({n}, 2) and headings ({n},), "
                         f"got {xy.shape} and {theta.shape}")
    m1 = params.waypoints.shape[0]
    if not 1 <= p <= m1:
        raise ValueError(f"subsystem p must be in 1..{m1}, got {p}")
    out = np.empty((5, n))
    lyap = np.empty(m1)
    exact = (form or params.form) == "exact"
    large = n >= large_min_n
    if (noise is None or noise.xi == 0.0) and not large:  # the common case: fewer arguments
        _evaluate_quiet_kernel(xy, theta, p - 1, params.waypoints, params.obstacles, params.alpha,
                               params.delta, params.gamma, params.beta, params.lam, params.zeta,
                               params.r_v, exact, params.eta, params.v_max, params.chi, out, lyap)
    elif not large:
        xi, varpi, rho = _noise_arrays(noise, n, params.obstacles.shape[0])
        _evaluate_kernel(xy, theta, p - 1, params.waypoints, params.obstacles, params.alpha,
                         params.delta, params.gamma, params.beta, params.lam, params.zeta,
                         params.r_v, exact, xi, varpi, rho, params.eta, params.v_max,
                         params.chi, out, lyap)
    else:
        xi, varpi, rho = _noise_arrays(noise, n, params.obstacles.shape[0])
        fg = np.empty((n, 2))
        field_kernel_large(xy, p - 1, params.waypoints, params.obstacles, params.alpha,
                           params.delta, params.gamma, params.beta, params.lam, params.zeta,
                           params.r_v, exact, xi, varpi, rho, fg, lyap,
                           numba.get_num_threads() if n >= parallel_min_n else 1)
        _steer_into(fg, theta, params.eta, params.v_max, params.chi, out)
    # Filled directly: the frozen dataclass __init__ (one object.__setattr__ per field) costs
    # ~1.3 us of a ~5 us call at n = 10. Same object, same fields.
    result = object.__new__(ControlOutput)
    fields = result.__dict__
    fields["f"], fields["g"], fields["v"], fields["w"] = out[0], out[1], out[2], out[3]
    fields["kappa"], fields["lyapunov"] = out[4], lyap
    return result


def _noise_arrays(noise: Noise | None, n: int, q: int) -> tuple[float, np.ndarray, np.ndarray]:
    """xi, varpi, rho for the kernel; without noise, 1 x 1 stand-ins it never reads."""
    if noise is None or noise.xi == 0.0:
        unused = np.zeros((1, 1))
        return 0.0, unused, unused
    if noise.varpi.shape != (n, n) or noise.rho.shape != (n, q):  # the kernel does not bounds-check
        raise ValueError(f"noise.varpi must be ({n}, {n}) and noise.rho ({n}, {q}), "
                         f"got {noise.varpi.shape} and {noise.rho.shape}")
    return noise.xi, noise.varpi, noise.rho


@njit(cache=True, nogil=True)
def _evaluate_kernel(xy: np.ndarray, theta: np.ndarray, p_idx: int, waypoints: np.ndarray,
                     obstacles: np.ndarray, alpha: float, delta: np.ndarray, gamma: np.ndarray,
                     beta: np.ndarray, lam: np.ndarray, zeta: float, r_v: float, exact: bool,
                     xi: float, varpi: np.ndarray, rho: np.ndarray, eta: float, v_max: float,
                     chi: float, out: np.ndarray, lyap: np.ndarray) -> None:
    """Both kernels in one call (one dispatch from Python): f, g, v, w, kappa into rows of
    ``out`` (5, n), every L_p into ``lyap``."""
    n = xy.shape[0]
    fg = np.empty((n, 2))
    field_kernel(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta, r_v,
                 exact, xi, varpi, rho, fg, lyap)
    for i in range(n):
        out[0, i] = fg[i, 0]
        out[1, i] = fg[i, 1]
    steering_kernel(fg, theta, eta, v_max, chi, out[2], out[3], out[4])


@njit(cache=True, nogil=True)
def _evaluate_quiet_kernel(xy: np.ndarray, theta: np.ndarray, p_idx: int, waypoints: np.ndarray,
                           obstacles: np.ndarray, alpha: float, delta: np.ndarray,
                           gamma: np.ndarray, beta: np.ndarray, lam: np.ndarray, zeta: float,
                           r_v: float, exact: bool, eta: float, v_max: float, chi: float,
                           out: np.ndarray, lyap: np.ndarray) -> None:
    """:func:`_evaluate_kernel` without noise (xi = 0: the noise arrays are never read)."""
    unused = np.zeros((1, 1))
    _evaluate_kernel(xy, theta, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta,
                     r_v, exact, 0.0, unused, unused, eta, v_max, chi, out, lyap)


@njit(cache=True, nogil=True)
def _steer_into(fg: np.ndarray, theta: np.ndarray, eta: float, v_max: float, chi: float,
                out: np.ndarray) -> None:
    """f, g from ``fg`` and the steering laws into the rows of ``out`` (5, n)."""
    for i in range(fg.shape[0]):
        out[0, i] = fg[i, 0]
        out[1, i] = fg[i, 1]
    steering_kernel(fg, theta, eta, v_max, chi, out[2], out[3], out[4])
