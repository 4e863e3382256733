"""The simulated swarm as a plant backend: RK4 car-like physics, stepped by the plant driver.

A backend like any other (:mod:`services.plant.api`), with two capabilities: it steps
(``advance_to``: its vehicles move only when the driver advances the clock, which is what makes
simulated time, speed-up and lockstep possible) and it restores (``restore``: a restarted
plant carries on from the mission's last poses). ``lbcs plant`` (``--backend swarm``, the
default) runs it; :mod:`services.plant.run` is the driver.
"""

from __future__ import annotations

import numpy as np

from sim_plant.from_scenario import make_plant

from services.plant.api import BackendOptions, CommandSet, PoseSample


class SwarmBackend:
    """The scenario's vehicles ``ids`` as simulated physics at the velocities last applied."""

    pose_form = "batch"  # one PoseBatch per instant on plant/poses

    def __init__(self, scenario, ids: tuple[str, ...], steering_limit: bool = False) -> None:
        self.ids = tuple(ids)
        self.plant = make_plant(scenario, steering_limit, rows=[scenario.vehicle_ids.index(v) for v in self.ids])
        self._t_ns: int | None = None

    def apply(self, commands: CommandSet) -> None:
        self.plant.set(commands.v_m_s, commands.w_rad_s)

    def advance_to(self, t_ns: int) -> None:
        if self._t_ns is not None and t_ns > self._t_ns:
            self.plant.step((t_ns - self._t_ns) * 1e-9)
        self._t_ns = t_ns

    def sample(self, timeout_s: float) -> PoseSample | None:
        if self._t_ns is None:
            return None
        p = self.plant
        return PoseSample.of_all(self._t_ns, p.state.copy(), p.applied_v.copy(), p.applied_w.copy())

    def restore(self, poses: PoseSample) -> None:
        self.plant.state[poses.index] = np.column_stack([poses.x_m, poses.y_m, poses.theta_rad])

    def close(self) -> None:
        pass


def make_backend(scenario, ids: tuple[str, ...], options: BackendOptions) -> SwarmBackend:
    """``lbcs plant --backend swarm``: ``--steering-limit`` gives front-steered limits."""
    return SwarmBackend(scenario, ids, options.steering_limit)
