"""The simulated swarm as a plant: latest command held (zero-order hold), RK4 physics.

Pure logic, time passed in (seconds): the plant service paces it in real or sped-up time, the
offline sampled simulator runs it flat out. A vehicle whose command is older than
``command_timeout_s`` is stopped, as a real rover's failsafe would. Commands beyond the
vehicle's limits (``v_max``, ``w_max``) are clamped to them, as a motor controller would, and
counted: a plant never obeys a command it cannot physically follow.
"""

from __future__ import annotations

import math

import numpy as np

from .kinematics import vehicle_step


class SwarmPlant:
    def __init__(self, poses: np.ndarray, eta: float, command_timeout_s: float = 0.5,
                 phi_max: float | None = None, v_turn_min: float = 0.05,
                 v_max: float = math.inf, w_max: float = math.inf) -> None:
        """``phi_max`` set: a front-steered car's limits apply (no turning in place).
        ``v_max`` (m/s) and ``w_max`` (rad/s) bound what a command can ask for."""
        self.state = np.asarray(poses, dtype=np.float64).copy()
        n = self.state.shape[0]
        self.eta = float(eta)
        self.v_max, self.w_max = float(v_max), float(w_max)
        self.clamped = 0  # commands that asked for more than the limits
        self.command_timeout_s = float(command_timeout_s)
        self.phi_max = phi_max
        self.v_turn_min = v_turn_min
        self._v_cmd = np.zeros(n)
        self._w_cmd = np.zeros(n)
        self._cmd_t = np.full(n, -math.inf)
        self.applied_v = np.zeros(n)
        self.applied_w = np.zeros(n)

    @property
    def n(self) -> int:
        return int(self.state.shape[0])

    def set_command(self, i: int, v_m_s: float, w_rad_s: float, stamp_s: float) -> bool:
        """Take a command if it is newer than the one held (late duplicates are ignored), clamped
        to the limits; True if it had to be clamped."""
        if stamp_s < self._cmd_t[i]:
            return False
        v = min(max(v_m_s, -self.v_max), self.v_max)
        w = min(max(w_rad_s, -self.w_max), self.w_max)
        self._v_cmd[i], self._w_cmd[i], self._cmd_t[i] = v, w, stamp_s
        clamped = v != v_m_s or w != w_rad_s
        self.clamped += clamped
        return clamped

    def set_commands(self, idx: np.ndarray, v_m_s: np.ndarray, w_rad_s: np.ndarray, stamp_s: float) -> int:
        """:meth:`set_command` for the vehicles ``idx`` (distinct) at once; how many were clamped."""
        newer = stamp_s >= self._cmd_t[idx]
        idx, v_m_s, w_rad_s = idx[newer], v_m_s[newer], w_rad_s[newer]
        v = np.clip(v_m_s, -self.v_max, self.v_max)
        w = np.clip(w_rad_s, -self.w_max, self.w_max)
        self._v_cmd[idx], self._w_cmd[idx], self._cmd_t[idx] = v, w, stamp_s
        clamped = int(np.count_nonzero((v != v_m_s) | (w != w_rad_s)))
        self.clamped += clamped
        return clamped

    def command_age_s(self, t_s: float) -> np.ndarray:
        return t_s - self._cmd_t

    def step(self, t_s: float, dt: float) -> np.ndarray:
        """Advance from t_s by dt with the commands held; stale commands become a stop."""
        fresh = self.command_age_s(t_s) <= self.command_timeout_s
        v = np.where(fresh, self._v_cmd, 0.0)
        w = np.where(fresh, self._w_cmd, 0.0)
        self.state, self.applied_v, self.applied_w = vehicle_step(
            self.state, v, w, self.eta, dt, self.phi_max, self.v_turn_min)
        return self.state
