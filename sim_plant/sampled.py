"""Offline sampled-data simulation: the live system's timing without the network.

The controller ticks at ``controller_rate_hz`` from the poses last published at
``pose_rate_hz``; the plant integrates at ``physics_rate_hz`` with each command held. This is
the same code the controller and plant services run, on the same integer-nanosecond grid, so a
lockstep live run reproduces it to rounding, and a free-running one within the stated tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from interfaces.scenario import Scenario
from lbcs_control.loop import SwitchedController

from .from_scenario import make_command_hold, make_controller, make_plant  # noqa: F401 (used, and re-exported)
from .simulate import SimLog


@dataclass(frozen=True)
class Timing:
    controller_rate_hz: float = 20.0
    pose_rate_hz: float = 50.0
    physics_rate_hz: float = 100.0

    @property
    def tick_ns(self) -> int:
        return round(1e9 / self.controller_rate_hz)

    @property
    def pose_ns(self) -> int:
        return round(1e9 / self.pose_rate_hz)

    @property
    def physics_ns(self) -> int:
        return round(1e9 / self.physics_rate_hz)


def simulate_sampled(scenario: Scenario, timing: Timing | None = None, t_end_s: float | None = None,
                     steering_limit: bool = False, stop_on_convergence: bool = True) -> SimLog:
    """Run plant and controller on the live grid; one log row per controller tick."""
    live = scenario.live
    timing = timing or Timing(live.controller_rate_hz, live.plant_rate_hz, live.physics_rate_hz)
    t_end_ns = round(1e9 * (t_end_s if t_end_s is not None else scenario.simulation.t_end))
    ctrl, plant = make_controller(scenario), make_plant(scenario, steering_limit)
    hold, every = make_command_hold(scenario), np.arange(scenario.n)
    no_hold = np.zeros(scenario.n, dtype=bool)
    pose_timeout = live.pose_timeout_s
    published = plant.state.copy()
    pose_t = 0.0
    rows: list[tuple] = []
    next_tick, t_ns = 0, 0
    while t_ns <= t_end_ns:
        t = t_ns * 1e-9
        if t_ns % timing.pose_ns == 0:
            published, pose_t = plant.state.copy(), t
        if t_ns >= next_tick:
            fresh = np.full(plant.n, t - pose_t <= pose_timeout)
            res = ctrl.tick(next_tick * 1e-9, published[:, :2], published[:, 2], fresh)
            hold.take(every, res.v, res.w, no_hold, next_tick, next_tick)  # received as computed
            rows.append((next_tick * 1e-9, published.copy(), res.v, res.w, res.lyapunov, res.p,
                         res.centroid))
            next_tick += timing.tick_ns
            if stop_on_convergence and res.converged:
                break
        v, w, _ = hold.in_force(t_ns)
        plant.set(v, w)
        plant.step(timing.physics_ns * 1e-9)
        t_ns += timing.physics_ns
    return SimLog(
        t=np.array([r[0] for r in rows]), poses=np.array([r[1] for r in rows]),
        v=np.array([r[2] for r in rows]), w=np.array([r[3] for r in rows]),
        lyapunov=np.array([r[4] for r in rows]), p=np.array([r[5] for r in rows]),
        centroid=np.array([r[6] for r in rows]),
    )

