"""Offline sampled-data simulation: the live system's timing without the network.

The controller ticks at ``controller_rate_hz`` from the poses last published at
``pose_rate_hz``; the plant integrates at ``physics_rate_hz`` with each command held. This is
the same code the controller and plant services run, on the same integer-nanosecond grid, so a
lockstep live run reproduces it to rounding, and a free-running one within the stated tolerance.

Options: ``safety_filter`` runs the safety layer after the law at every tick, as the live
controller does (the scenario's ``[safety]`` limits and ``live.command_timeout_s``, or the
``safety`` limits given); ``actuators`` puts a real vehicle's actuators (lag, rate limits,
command timeout: :mod:`sim_plant.actuators`) between the commands and the kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from interfaces.scenario import Scenario
from lbcs_control.safety import SafetyFilter, SafetyLimits

from .actuators import ActuatorLimits, Actuators
from .from_scenario import (  # noqa: F401 (used, and re-exported)
    make_command_hold, make_controller, make_plant, safety_limits,
)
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
                     steering_limit: bool = False, stop_on_convergence: bool = True,
                     safety_filter: bool = False, safety: SafetyLimits | None = None,
                     actuators: ActuatorLimits | None = None) -> SimLog:
    """Run plant and controller on the live grid; one log row per controller tick (the commands
    sent, and with the safety layer its status per vehicle in ``safety_status``)."""
    live = scenario.live
    timing = timing or Timing(live.controller_rate_hz, live.plant_rate_hz, live.physics_rate_hz)
    t_end_ns = round(1e9 * (t_end_s if t_end_s is not None else scenario.simulation.t_end))
    ctrl, plant = make_controller(scenario), make_plant(scenario, steering_limit)
    n = plant.n
    hold, every = make_command_hold(scenario), np.arange(n)
    no_hold = np.zeros(n, dtype=bool)
    filt = SafetyFilter(safety or safety_limits(scenario), n) if safety_filter else None
    act = Actuators(n, actuators) if actuators is not None else None
    pose_timeout = live.pose_timeout_s
    published = plant.state.copy()
    pub_v, pub_w = np.zeros(n), np.zeros(n)
    pose_t = 0.0
    rows: list[tuple] = []
    statuses: list[np.ndarray] = []
    next_tick, t_ns = 0, 0
    while t_ns <= t_end_ns:
        t = t_ns * 1e-9
        if t_ns % timing.pose_ns == 0:
            published, pose_t = plant.state.copy(), t
            pub_v, pub_w = plant.applied_v.copy(), plant.applied_w.copy()
        if t_ns >= next_tick:
            t_tick = next_tick * 1e-9
            fresh = np.full(n, t - pose_t <= pose_timeout)
            res = ctrl.tick(t_tick, published[:, :2], published[:, 2], fresh)
            v, w = res.v, res.w
            if filt is not None:
                out = filt.apply(t_tick, published[:, :2], published[:, 2], v, w, res.hold,
                                 pub_v, pub_w, np.full(n, t_tick - pose_t))
                v, w = out.v, out.w
                statuses.append(out.status)
            if act is not None:  # the vehicles' own actuators: lag, rate limits, their timeout
                act.send(t_tick, every, v, w)
            else:
                hold.take(every, v, w, no_hold, next_tick, next_tick)  # received as computed
            rows.append((t_tick, published.copy(), v, w, res.lyapunov, res.p, res.centroid))
            next_tick += timing.tick_ns
            if stop_on_convergence and res.converged:
                break
        if act is not None:
            v, w = act.step(t, timing.physics_ns * 1e-9)
        else:
            v, w, _ = hold.in_force(t_ns)
        plant.set(v, w)
        plant.step(timing.physics_ns * 1e-9)
        t_ns += timing.physics_ns
    return SimLog(
        t=np.array([r[0] for r in rows]), poses=np.array([r[1] for r in rows]),
        v=np.array([r[2] for r in rows]), w=np.array([r[3] for r in rows]),
        lyapunov=np.array([r[4] for r in rows]), p=np.array([r[5] for r in rows]),
        centroid=np.array([r[6] for r in rows]),
        safety_status=np.array(statuses) if filt is not None else None,
    )
