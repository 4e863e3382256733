"""Speed scaling (27), steering laws (24) and the bounds (26)-(29), vectorised numpy."""

from __future__ import annotations

import numpy as np


def kappa(f: np.ndarray, g: np.ndarray, v_max: float, chi: float) -> np.ndarray:
    """(27): kappa_i = v_max / (chi + |f_ip| + |g_ip|), so that |v_i| < v_max."""
    return v_max / (chi + np.abs(f) + np.abs(g))


def steering_laws(f: np.ndarray, g: np.ndarray, theta: np.ndarray, k: np.ndarray,
                  eta: float) -> tuple[np.ndarray, np.ndarray]:
    """(24): v_i = -kappa (f cos th + g sin th), w_i = (2 kappa / eta)(f sin th - g cos th).

    With the kinematics (3) they give (25): x_i' = -kappa f_ip, y_i' = -kappa g_ip.
    """
    c, s = np.cos(theta), np.sin(theta)
    return -k * (f * c + g * s), (2.0 * k / eta) * (f * s - g * c)


def turn_rate_bound(v_max: float, eta: float) -> float:
    """What (26)-(27) guarantee: |w_i| <= 2 v_max / eta (the paper's v_max / rho, rho = eta / 2)."""
    return 2.0 * v_max / eta


def phi_max_paper(eta: float, rho: float | None = None) -> float:
    """(28)-(29): tan(phi_max) = eta / rho; with rho = eta / 2 this is atan 2."""
    rho = eta / 2.0 if rho is None else rho
    return float(np.arctan(eta / rho))


def steering_angle_needed(v: np.ndarray, w: np.ndarray, eta: float) -> np.ndarray:
    """atan(eta |w| / |v|): the front-wheel angle a car needs for (v, w); pi/2 when v = 0 and w != 0."""
    return np.arctan2(eta * np.abs(w), np.abs(v))
