"""Car-like kinematics (3) and fixed-step RK4, for one vehicle or a whole swarm.

State (n, 3): x_m, y_m, theta_rad, for the centre of the vehicle (midway between the axles).
Inputs: v (n,) m/s, w (n,) rad/s.

    x' = v cos(th) - (eta / 2) w sin(th)
    y' = v sin(th) + (eta / 2) w cos(th)
    th' = w
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from lbcs_control.kernels import field_kernel, steering_kernel


def car_derivative(state: np.ndarray, v: np.ndarray, w: np.ndarray, eta: float) -> np.ndarray:
    """(3) for every vehicle: (n, 3) state, (n,) v and w -> (n, 3) time derivative."""
    th = state[:, 2]
    c, s = np.cos(th), np.sin(th)
    half = 0.5 * eta * w
    return np.column_stack([v * c - half * s, v * s + half * c, w])


def rk4_hold(state: np.ndarray, v: np.ndarray, w: np.ndarray, eta: float, dt: float) -> np.ndarray:
    """One RK4 step of (3) with (v, w) held constant over the step (a zero-order hold)."""
    k1 = car_derivative(state, v, w, eta)
    k2 = car_derivative(state + 0.5 * dt * k1, v, w, eta)
    k3 = car_derivative(state + 0.5 * dt * k2, v, w, eta)
    k4 = car_derivative(state + dt * k3, v, w, eta)
    return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def limit_steering(v: np.ndarray, w: np.ndarray, eta: float, phi_max: float,
                   v_turn_min: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """What a front-steered car can follow: |w| <= |v| tan(phi_max) / eta (no turning in place).

    ``v_turn_min`` > 0 lets a car that is asked for a turn it cannot follow at the commanded
    speed (|w| above the cap at |v|) creep at ``v_turn_min`` (in the commanded direction, forward
    when v = 0) so it can still turn. A turn it can follow never raises the speed: near rest the
    law asks for tiny (v, w), and creeping then would keep the car moving at v_turn_min forever.
    """
    v = np.asarray(v, dtype=float)
    w = np.asarray(w, dtype=float)
    ratio = math.tan(phi_max) / eta
    if v_turn_min > 0.0:
        creep = (np.abs(v) < v_turn_min) & (np.abs(w) > np.abs(v) * ratio)
        v = np.where(creep, np.where(v < 0.0, -v_turn_min, v_turn_min), v)
    w_cap = np.abs(v) * ratio
    return v, np.clip(w, -w_cap, w_cap)


def vehicle_step(state: np.ndarray, v: np.ndarray, w: np.ndarray, eta: float, dt: float,
                 phi_max: float | None = None, v_turn_min: float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vehicles' physics for one step, shared by every simulated plant (the RK4 swarm and
    ``lbcs mavsim``): front-steered limits when ``phi_max`` is set, then (3) with (v, w) held
    for ``dt``, headings wrapped to (-pi, pi]. Returns (new state, applied v, applied w)."""
    if phi_max is not None:
        v, w = limit_steering(v, w, eta, phi_max, v_turn_min)
    new = rk4_hold(state, v, w, eta, dt)
    new[:, 2] = np.arctan2(np.sin(new[:, 2]), np.cos(new[:, 2]))
    return new, np.asarray(v, dtype=float), np.asarray(w, dtype=float)


@njit(cache=True, nogil=True)
def _derivative_into(state, v, w, eta, out):
    for i in range(state.shape[0]):
        c = math.cos(state[i, 2])
        s = math.sin(state[i, 2])
        half = 0.5 * eta * w[i]
        out[i, 0] = v[i] * c - half * s
        out[i, 1] = v[i] * s + half * c
        out[i, 2] = w[i]


@njit(cache=True, nogil=True)
def closed_loop_rk4(state, dt, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta,
                    r_v, exact, xi, varpi, rho, eta, v_max, chi, fg0, v0, w0, kappa0, lyap0):
    """One RK4 step of the closed loop (3) + (24): the controller is evaluated at every stage.

    Noise (varpi, rho) is held over the step. The first stage's f, g, v, w, kappa are left in
    fg0, v0, w0, kappa0 and every L_p in lyap0 (at the start of the step); returns the new
    state and the field sums of that stage.
    """
    n = state.shape[0]
    ks = np.empty((4, n, 3))
    stage = state.copy()
    fg = np.empty((n, 2))
    v = np.empty(n)
    w = np.empty(n)
    kap = np.empty(n)
    lyap = np.empty(waypoints.shape[0])
    sums = (0.0, 0.0, 0.0, 0.0)
    weights = (0.5, 0.5, 1.0)
    for s in range(4):
        if s > 0:
            for i in range(n):
                for d in range(3):
                    stage[i, d] = state[i, d] + weights[s - 1] * dt * ks[s - 1, i, d]
        xy = np.ascontiguousarray(stage[:, :2])
        if s == 0:
            sums = field_kernel(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam,
                                zeta, r_v, exact, xi, varpi, rho, fg0, lyap0)
            steering_kernel(fg0, stage[:, 2].copy(), eta, v_max, chi, v0, w0, kappa0)
            _derivative_into(stage, v0, w0, eta, ks[0])
        else:
            field_kernel(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta,
                         r_v, exact, xi, varpi, rho, fg, lyap)
            steering_kernel(fg, stage[:, 2].copy(), eta, v_max, chi, v, w, kap)
            _derivative_into(stage, v, w, eta, ks[s])
    new = np.empty_like(state)
    for i in range(n):
        for d in range(3):
            new[i, d] = state[i, d] + (dt / 6.0) * (ks[0, i, d] + 2.0 * ks[1, i, d]
                                                   + 2.0 * ks[2, i, d] + ks[3, i, d])
    return new, sums


@njit(cache=True, nogil=True)
def closed_loop_rk4_held(state, dt, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam,
                         zeta, r_v, exact, xi, varpi, rho, eta, v_max, chi, held, v_held, w_held,
                         fg0, v0, w0, kappa0, lyap0):
    """:func:`closed_loop_rk4` with the vehicles where ``held`` is set driven by (v_held, w_held)
    over the whole step (a command the safety layer changed) while the others follow the law at
    every stage. v0, w0 are what each vehicle applies at the start of the step."""
    n = state.shape[0]
    ks = np.empty((4, n, 3))
    stage = state.copy()
    fg = np.empty((n, 2))
    v = np.empty(n)
    w = np.empty(n)
    kap = np.empty(n)
    lyap = np.empty(waypoints.shape[0])
    weights = (0.5, 0.5, 1.0)
    for s in range(4):
        if s > 0:
            for i in range(n):
                for d in range(3):
                    stage[i, d] = state[i, d] + weights[s - 1] * dt * ks[s - 1, i, d]
        xy = np.ascontiguousarray(stage[:, :2])
        if s == 0:
            field_kernel(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta,
                         r_v, exact, xi, varpi, rho, fg0, lyap0)
            steering_kernel(fg0, stage[:, 2].copy(), eta, v_max, chi, v0, w0, kappa0)
            for i in range(n):
                if held[i]:
                    v0[i] = v_held[i]
                    w0[i] = w_held[i]
            _derivative_into(stage, v0, w0, eta, ks[0])
        else:
            field_kernel(xy, p_idx, waypoints, obstacles, alpha, delta, gamma, beta, lam, zeta,
                         r_v, exact, xi, varpi, rho, fg, lyap)
            steering_kernel(fg, stage[:, 2].copy(), eta, v_max, chi, v, w, kap)
            for i in range(n):
                if held[i]:
                    v[i] = v_held[i]
                    w[i] = w_held[i]
            _derivative_into(stage, v, w, eta, ks[s])
    new = np.empty_like(state)
    for i in range(n):
        for d in range(3):
            new[i, d] = state[i, d] + (dt / 6.0) * (ks[0, i, d] + 2.0 * ks[1, i, d]
                                                   + 2.0 * ks[2, i, d] + ks[3, i, d])
    return new
