"""The simulated swarm's physics: RK4 car-like kinematics under the velocities it is given.

Pure logic, time passed in. It drives at whatever it was last told (:meth:`SwarmPlant.set`):
the command rules (newer-than, the clamp to the limits, the timeout) belong to whoever feeds it,
:class:`sim_plant.command_hold.CommandHold`, once for the live plant port and the offline
sampled simulator alike.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .kinematics import _derivative_into, vehicle_step


class SwarmPlant:
    def __init__(self, poses: np.ndarray, eta: float, phi_max: float | None = None,
                 v_turn_min: float = 0.05, compiled: bool = True) -> None:
        """``poses`` (n, 3) as x, y, theta; ``phi_max`` set: a front-steered car's limits apply
        (no turning in place). ``compiled`` (the default, the live plant's and the sampled
        simulator's): without ``phi_max``, step with the compiled RK4, equal to numpy's
        :func:`vehicle_step` to rounding and about 20x faster at n = 6 (benchmarks/RESULTS.md);
        ``compiled=False`` is the numpy reference."""
        self.compiled = compiled and phi_max is None
        self.state = np.asarray(poses, dtype=np.float64).copy()
        n = self.state.shape[0]
        self.eta = float(eta)
        self.phi_max = phi_max
        self.v_turn_min = v_turn_min
        self._v = np.zeros(n)
        self._w = np.zeros(n)
        self.applied_v = np.zeros(n)  # what the last step drove at (after the steering limit)
        self.applied_w = np.zeros(n)

    @property
    def n(self) -> int:
        return int(self.state.shape[0])

    def set(self, v_m_s: np.ndarray, w_rad_s: np.ndarray) -> None:
        """Drive every vehicle at these velocities from the next step on (zero-order hold)."""
        self._v = np.array(v_m_s, dtype=np.float64)  # copies: applied_v of the last step stays as it was
        self._w = np.array(w_rad_s, dtype=np.float64)

    def step(self, dt_s: float) -> np.ndarray:
        """Advance by ``dt_s`` at the velocities set; the new state."""
        if self.compiled:
            self.state = rk4_hold_wrapped(self.state, self._v, self._w, self.eta, float(dt_s))
            self.applied_v, self.applied_w = self._v, self._w
            return self.state
        self.state, self.applied_v, self.applied_w = vehicle_step(
            self.state, self._v, self._w, self.eta, dt_s, self.phi_max, self.v_turn_min)
        return self.state


@njit(cache=True, nogil=True)
def rk4_hold_wrapped(state, v, w, eta, dt):
    """:func:`sim_plant.kinematics.rk4_hold` and the heading wrap of ``vehicle_step`` (no
    steering limit) in one compiled call: the same formula, equal to rounding (the offline
    sampled simulator's plant on actuators, where a step's numpy calls cost more than the step)."""
    n = state.shape[0]
    ks = np.empty((4, n, 3))
    stage = state.copy()
    weights = (0.5, 0.5, 1.0)
    for s in range(4):
        if s > 0:
            for i in range(n):
                for d in range(3):
                    stage[i, d] = state[i, d] + weights[s - 1] * dt * ks[s - 1, i, d]
        _derivative_into(stage, v, w, eta, ks[s])
    new = np.empty_like(state)
    for i in range(n):
        for d in range(3):
            new[i, d] = state[i, d] + (dt / 6.0) * (ks[0, i, d] + 2.0 * ks[1, i, d]
                                                   + 2.0 * ks[2, i, d] + ks[3, i, d])
        new[i, 2] = math.atan2(math.sin(new[i, 2]), math.cos(new[i, 2]))
    return new
