"""Offline sampled-data simulation: the live system's timing without the network.

The controller ticks at ``controller_rate_hz`` from the poses last published at
``pose_rate_hz``; the plant integrates at ``physics_rate_hz`` with each command held. This is
the same code the controller and plant services run, on the same integer-nanosecond grid, so a
lockstep live run reproduces it to rounding, and a free-running one within the stated tolerance.

Options: ``safety_filter`` runs the safety layer after the law at every tick, as the live
controller does (the scenario's ``[safety]`` limits and ``live.command_timeout_s``, or the
``safety`` limits given); ``actuators`` puts a real vehicle's actuators (lag, rate limits,
command timeout: :mod:`sim_plant.actuators`) between the commands and the kinematics; ``link``
impairs the poses (delay, jitter, noise, drops), delays the commands and cuts the radio
(:mod:`sim_plant.link`); ``on_tick`` is called before the law at every tick (run-time parameter
changes). :func:`run_sampled` also returns the run's summary, its figures taken from the true
state at every physics step (not from the poses the controller saw).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from interfaces.scenario import Scenario
from lbcs_control.loop import SwitchedController
from lbcs_control.safety import BRAKING, MODIFIED, SafetyFilter, SafetyLimits
from sim_plant.analysis.metrics import RunningMetrics, min_obstacle_clearance, min_pair_distance
from sim_plant.analysis.summary import RunOutcome, RunSummary, summarize_run

from .actuators import ActuatorLimits, Actuators
from .from_scenario import (  # noqa: F401 (used, and re-exported)
    make_command_hold, make_controller, make_plant, safety_limits,
)
from .link import LinkModel, PosePath
from .simulate import SimLog

# (tick time s, the controller, the (n, 2) positions and (n,) headings it is about to use)
TickHook = Callable[[float, SwitchedController, np.ndarray, np.ndarray], None]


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


@dataclass
class SampledRun:
    log: SimLog
    summary: RunSummary
    interventions: np.ndarray | None  # (n,) ticks the layer changed each vehicle's command
    braking: np.ndarray | None  # (n,) of which: no safe command, braking
    poses_dropped: int = 0


def simulate_sampled(scenario: Scenario, timing: Timing | None = None, t_end_s: float | None = None,
                     steering_limit: bool = False, stop_on_convergence: bool = True,
                     safety_filter: bool = False, safety: SafetyLimits | None = None,
                     actuators: ActuatorLimits | None = None, link: LinkModel | None = None,
                     on_tick: TickHook | None = None) -> SimLog:
    """Run plant and controller on the live grid; one log row per controller tick (the poses
    the controller used, the commands sent, and with the safety layer its status per vehicle in
    ``safety_status``)."""
    return run_sampled(scenario, timing, t_end_s, steering_limit, stop_on_convergence, safety_filter,
                       safety, actuators, link, on_tick).log


def run_sampled(scenario: Scenario, timing: Timing | None = None, t_end_s: float | None = None,
                steering_limit: bool = False, stop_on_convergence: bool = True,
                safety_filter: bool = False, safety: SafetyLimits | None = None,
                actuators: ActuatorLimits | None = None, link: LinkModel | None = None,
                on_tick: TickHook | None = None, stop_on_collision: bool = False) -> SampledRun:
    """:func:`simulate_sampled` with the run's summary. A link that is not ideal needs
    actuators (the command path ends there): ideal ones with the scenario's command timeout
    unless given. Stops at convergence or a stall with ``stop_on_convergence``, at the first
    step closer than 2 r_V (or r_V to an obstacle) with ``stop_on_collision`` (stop reason
    "collision": the run's verdict is in; the figures are those up to that step)."""
    wall0 = time.perf_counter()
    live = scenario.live
    timing = timing or Timing(live.controller_rate_hz, live.plant_rate_hz, live.physics_rate_hz)
    t_end_ns = round(1e9 * (t_end_s if t_end_s is not None else scenario.simulation.t_end))
    link = link or LinkModel()
    if actuators is None and not link.ideal:
        actuators = ActuatorLimits(timeout_s=live.command_timeout_s)
    # the live plant's own step (a lockstep live run equals this one to the bit)
    ctrl, plant = make_controller(scenario), make_plant(scenario, steering_limit)
    n = plant.n
    hold, every = make_command_hold(scenario), np.arange(n)
    no_hold = np.zeros(n, dtype=bool)
    filt = SafetyFilter(safety or safety_limits(scenario), n) if safety_filter else None
    act = Actuators(n, actuators) if actuators is not None else None
    poses = PosePath(n, link)
    metrics = RunningMetrics(n_landmarks=scenario.waypoints.shape[0] - 1)
    geo, obstacles, waypoints = scenario.geometry, scenario.obstacles, scenario.waypoints
    pose_timeout = live.pose_timeout_s
    rows: list[tuple] = []
    statuses: list[np.ndarray] = []
    next_tick, t_ns, t_conv, stop_reason = 0, 0, None, "t_end"
    prev_lyap, prev_p = math.nan, 0
    while t_ns <= t_end_ns:
        t = t_ns * 1e-9
        xy_true = plant.state[:, :2]
        _add_safety(metrics, xy_true, obstacles)  # the truth at every physics step
        if stop_on_collision and (metrics.min_separation < 2.0 * geo.r_v
                                  or metrics.min_obstacle_clearance < geo.r_v):
            stop_reason = "collision"
            break
        if t_ns % timing.pose_ns == 0:
            poses.publish(t, plant.state, plant.applied_v, plant.applied_w)
        poses.deliver(t)
        if t_ns >= next_tick:
            t_tick = next_tick * 1e-9
            seen = poses.pose
            if on_tick is not None:
                on_tick(t_tick, ctrl, seen[:, :2], seen[:, 2])
            fresh = t - poses.stamp_s <= pose_timeout
            res = ctrl.tick(t_tick, seen[:, :2], seen[:, 2], fresh)
            v, w = res.v, res.w
            if filt is not None:
                out = filt.apply(t_tick, seen[:, :2], seen[:, 2], v, w, res.hold,
                                 poses.v, poses.w, t_tick - poses.stamp_s)
                v, w = out.v, out.w
                statuses.append(out.status)
            if act is not None:  # the vehicles' own actuators: lag, rate limits, their timeout
                t_rx = t_tick + link.command_latency_s
                got = ~link.cut(t_rx, n) if link.cuts else np.ones(n, dtype=bool)
                act.send(t_rx, every[got], v[got], w[got])
            else:
                hold.take(every, v, w, no_hold, next_tick, next_tick)  # received as computed
            rows.append((t_tick, seen.copy(), v, w, res.lyapunov, res.p, res.centroid))
            lyap = float(res.lyapunov[res.p - 1]) if res.lyapunov.size else math.nan
            if res.p == prev_p and math.isfinite(lyap) and math.isfinite(prev_lyap):
                metrics.add_lyapunov_step(prev_lyap, lyap)
            prev_lyap, prev_p = lyap, res.p
            metrics.add_commands(v, w, geo.eta, 1e-3 * geo.v_max, geo.phi_max)
            metrics.add_state(xy_true, obstacles, xy_true.mean(axis=0), waypoints)
            next_tick += timing.tick_ns
            if res.converged and t_conv is None:
                t_conv = t_tick
            elif not res.converged:
                t_conv = None
            if stop_on_convergence and res.converged:
                stop_reason = "converged"
                break
            if stop_on_convergence and res.stalled:
                stop_reason = "stalled"
                break
        if act is not None:
            v, w = act.step(t, timing.physics_ns * 1e-9)
        else:
            v, w, _ = hold.in_force(t_ns)
        plant.set(v, w)
        plant.step(timing.physics_ns * 1e-9)
        t_ns += timing.physics_ns
    log = SimLog(
        t=np.array([r[0] for r in rows]), poses=np.array([r[1] for r in rows]),
        v=np.array([r[2] for r in rows]), w=np.array([r[3] for r in rows]),
        lyapunov=np.array([r[4] for r in rows]), p=np.array([r[5] for r in rows]),
        centroid=np.array([r[6] for r in rows]),
        safety_status=np.array(statuses) if filt is not None else None,
    )
    counts = braking = None
    if filt is not None:
        st = np.array(statuses, dtype=np.int8).reshape(-1, n)
        counts = ((st == MODIFIED) | (st == BRAKING)).sum(axis=0).astype(np.int64)
        braking = (st == BRAKING).sum(axis=0).astype(np.int64)
    sw = ctrl.switching
    outcome = RunOutcome(
        form=ctrl.params.form, switching=sw.config.rule, xi=ctrl.xi, t_converged=t_conv,
        stop_reason=stop_reason, stalled=sw.stalled, final_subsystem=sw.p,
        switch_times=sw.switch_times, switch_reasons=[e.reason for e in sw.events],
        t_end=min(t_ns, t_end_ns) * 1e-9, steps=len(rows), wall_time_s=time.perf_counter() - wall0,
        safety_filter=filt is not None, interventions=None if counts is None else counts.tolist(),
        braking=None if braking is None else braking.tolist())
    final = plant.state.copy()
    summary = summarize_run(scenario, metrics, final, final[:, :2].mean(axis=0), outcome)
    return SampledRun(log, summary, counts, braking, poses.dropped)


def _add_safety(metrics: RunningMetrics, xy: np.ndarray, obstacles: np.ndarray) -> None:
    """Separation and obstacle clearance only (the landmark figures are taken per tick)."""
    metrics.min_separation = min(metrics.min_separation, min_pair_distance(xy))
    if obstacles.shape[0]:
        metrics.min_obstacle_clearance = min(metrics.min_obstacle_clearance,
                                             min_obstacle_clearance(xy, obstacles))
