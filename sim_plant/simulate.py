"""Offline closed-loop simulation: the switched controller and the car-like plant, no network.

The closed loop (3) + (24) is integrated with fixed-step RK4, the controller evaluated at every
stage (the paper simulates (25) this way). Noise (31) is redrawn every step and held within it.
The switching is advanced before each step, from the law's commanded centroid velocity over it
(the same rule as :class:`lbcs_control.loop.SwitchedController`); if p changed, the step is
taken with the new L_p.
Everything the paper plots is logged every ``log_every`` steps; safety figures are taken at
every step.

With ``safety_filter=True`` the safety layer (:mod:`lbcs_control.safety`) filters the law's
command of every vehicle at the start of each step, assuming the plant this loop integrates:
ideal actuation re-commanded every step (no lag, instantaneous speed changes, exact poses) and
the scenario's ``safety.margin_m``. A vehicle whose command it changes holds the changed
(v, w) over the step; the others follow the law at every RK4 stage as without the layer, so a
run in which it never intervenes is the pure law's, to the bit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from interfaces.scenario import Scenario
from lbcs_control import Noise, SwitchEvent

from .kinematics import closed_loop_rk4, closed_loop_rk4_held
from sim_plant.analysis.metrics import RunningMetrics
from .from_scenario import control_params, safety_limits, switching_state
from sim_plant.analysis.summary import RunOutcome, RunSummary, summarize_run

ProgressFn = Callable[[float, float, int], None]  # (t_s, t_end_s, active p)


@dataclass
class SimLog:
    """Samples every ``log_every`` steps. Shapes: K samples, n vehicles, m + 1 subsystems."""

    t: np.ndarray  # (K,)
    poses: np.ndarray  # (K, n, 3)
    v: np.ndarray  # (K, n)
    w: np.ndarray  # (K, n)
    lyapunov: np.ndarray  # (K, m + 1)
    p: np.ndarray  # (K,) active subsystem, 1-based
    centroid: np.ndarray  # (K, 2)
    safety_status: np.ndarray | None = None  # (K, n) int8 per tick (sampled runs with the layer)


@dataclass
class SafetyCounts:
    """What the safety layer did over a run, per vehicle in mission order."""

    interventions: np.ndarray  # (n,) steps (ticks) at which it changed the vehicle's command
    braking: np.ndarray  # (n,) of which: no safe command, braking

    @classmethod
    def zeros(cls, n: int) -> "SafetyCounts":
        return cls(np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64))


@dataclass
class SimResult:
    scenario: Scenario
    log: SimLog
    summary: RunSummary
    events: list[SwitchEvent] = field(default_factory=list)
    engine: str = "python"  # the loop that ran: "python" (the reference) or "compiled"
    safety: SafetyCounts | None = None  # None: the pure law ran (no safety layer)


class _Recorder:
    def __init__(self, capacity: int, n: int, m1: int) -> None:
        self.k = 0
        self.t = np.empty(capacity)
        self.poses = np.empty((capacity, n, 3))
        self.v = np.empty((capacity, n))
        self.w = np.empty((capacity, n))
        self.lyap = np.empty((capacity, m1))
        self.p = np.empty(capacity, dtype=np.int64)
        self.c = np.empty((capacity, 2))

    def add(self, t, state, v, w, lyap, p, c) -> None:
        k = self.k
        self.t[k], self.poses[k], self.v[k], self.w[k] = t, state, v, w
        self.lyap[k], self.p[k], self.c[k] = lyap, p, c
        self.k += 1

    def log(self) -> SimLog:
        k = self.k
        return SimLog(self.t[:k].copy(), self.poses[:k].copy(), self.v[:k].copy(),
                      self.w[:k].copy(), self.lyap[:k].copy(), self.p[:k].copy(), self.c[:k].copy())


ENGINES = ("auto", "compiled", "python")


class EngineUnsupported(ValueError):
    """``engine="compiled"`` was asked for options only the Python reference runs."""


def simulate(scenario: Scenario, *, form: str | None = None, switching: str | None = None,
             xi: float | None = None, seed: int | None = None,
             progress: ProgressFn | None = None, engine: str = "auto",
             safety_filter: bool = False) -> SimResult:
    """Run the offline closed loop of ``scenario``; CLI-style overrides win over the file.

    ``engine``: ``python`` is the readable reference loop below; ``compiled``
    (:mod:`sim_plant.compiled_loop`) runs the same steps in one numba kernel, the same
    trajectory to rounding; ``auto`` (the default) is compiled unless the options need the
    reference (:func:`sim_plant.compiled_loop.unsupported` says why). ``SimResult.engine``
    names the one that ran. ``safety_filter``: run the safety layer on every step's commands
    (default: the pure law, as the paper's results and the robustness studies measure it).
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    wall0 = time.perf_counter()
    params = control_params(scenario, form)
    sim = scenario.simulation
    xi = scenario.noise.xi if xi is None else float(xi)
    rng = np.random.default_rng(scenario.noise.seed if seed is None else seed)
    n, m1 = scenario.n, params.n_subsystems
    switcher = switching_state(scenario, scenario.poses.astype(np.float64)[:, :2].mean(axis=0),
                               switching)
    metrics = RunningMetrics(n_landmarks=m1 - 1)
    steps = int(round(sim.t_end / sim.dt))
    rec = _Recorder(steps // sim.log_every + 2, n, m1)
    ran = _choose_engine(engine, scenario, params, switcher.config.rule)
    counts = SafetyCounts.zeros(n) if safety_filter else None
    if ran == "compiled":
        from .compiled_loop import run_compiled

        k, t, stop_reason, converged_since = run_compiled(scenario, params, switcher, metrics,
                                                          rec, xi, rng, progress, counts)
    else:
        k, t, stop_reason, converged_since = _python_loop(scenario, params, switcher, metrics,
                                                          rec, xi, rng, progress, counts)
    log = rec.log()
    summary = _summary(scenario, params.form, switcher, metrics, log, converged_since, t,
                       k, stop_reason, time.perf_counter() - wall0, xi, counts)
    return SimResult(scenario, log, summary, list(switcher.events), engine=ran, safety=counts)


def _choose_engine(engine: str, scenario: Scenario, params, rule: str) -> str:
    if engine == "python":
        return "python"
    from .compiled_loop import unsupported

    reason = unsupported(scenario, params, rule)
    if reason is None:
        return "compiled"
    if engine == "compiled":
        raise EngineUnsupported(f"engine 'compiled' does not support {reason}; "
                                "use engine 'python' or 'auto'")
    return "python"


def _python_loop(scenario: Scenario, params, switcher, metrics: RunningMetrics, rec: _Recorder,
                 xi: float, rng: np.random.Generator, progress: ProgressFn | None,
                 counts: SafetyCounts | None = None):
    """The reference closed loop; returns (last step, its time, stop reason, converged since).
    With ``counts``, the safety layer runs and counts what it does there."""
    sim, geo = scenario.simulation, scenario.geometry
    n, q, m1 = scenario.n, scenario.obstacles.shape[0], params.n_subsystems
    state = scenario.poses.astype(np.float64).copy()
    steps = int(round(sim.t_end / sim.dt))
    fg, v, w, kap = np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n)
    lyap = np.empty(m1)
    quiet = Noise.none(n, q)
    exact = params.form == "exact"
    speed_eps = 1e-3 * geo.v_max
    converged_since: float | None = None
    prev_lyap, prev_p = math.nan, 0
    stop_reason, k, t = "t_end", 0, 0.0
    c_next: np.ndarray | None = None  # centroid of new_state, the next step's c
    filt = None
    if counts is not None:
        from lbcs_control.safety import SafetyFilter

        filt = SafetyFilter(safety_limits(scenario, ideal_step_s=sim.dt), n)
        no_hold, zero_age = np.zeros(n, dtype=bool), np.zeros(n)
        applied_v, applied_w = np.zeros(n), np.zeros(n)
    for k in range(steps + 1):
        t = k * sim.dt
        noise = Noise.draw(rng, xi, n, q) if xi > 0.0 else quiet
        step_args = (params.waypoints, params.obstacles, params.alpha, params.delta, params.gamma,
                     params.beta, params.lam, params.zeta, params.r_v, exact, noise.xi,
                     noise.varpi, noise.rho, params.eta, params.v_max, params.chi, fg, v, w, kap,
                     lyap)
        new_state, sums = closed_loop_rk4(state, sim.dt, switcher.p - 1, *step_args)
        xy = state[:, :2]
        c = c_next if c_next is not None else xy.mean(axis=0)
        c_next = new_state[:, :2].mean(axis=0)
        # Switch on the law's own commanded centroid velocity over this step, the RK4 average
        # of its stages (the first stage alone can sit still at a fixed point of the stepping
        # while the law chatters), then step with the new L_p if p changed, as the live loop
        # does: a switch acts from its own step.
        vel_c = (c_next - c) / sim.dt
        if switcher.update(t, c, vel_c) is not None:
            new_state, sums = closed_loop_rk4(state, sim.dt, switcher.p - 1, *step_args)
            c_next = new_state[:, :2].mean(axis=0)
        if filt is not None and counts is not None:  # the layer on the law's command at the step's start
            res = filt.apply(t, xy, state[:, 2], v, w, no_hold, applied_v, applied_w, zero_age)
            changed = res.intervened
            if changed.any():
                new_state = closed_loop_rk4_held(state, sim.dt, switcher.p - 1, *step_args[:16],
                                                 changed, res.v, res.w, *step_args[16:])
                c_next = new_state[:, :2].mean(axis=0)
                counts.interventions += changed
                counts.braking += res.braking
            applied_v, applied_w = v.copy(), w.copy()
        if switcher.p == prev_p:
            metrics.add_lyapunov_step(prev_lyap, lyap[switcher.p - 1])
        prev_lyap, prev_p = lyap[switcher.p - 1], switcher.p
        metrics.add_state(xy, params.obstacles, c, scenario.waypoints)
        metrics.add_commands(v, w, geo.eta, speed_eps, geo.phi_max)
        if k % sim.log_every == 0:
            rec.add(t, state, v, w, lyap, switcher.p, c)
        done = switcher.at_target(c) and float(np.max(np.hypot(v, 0.5 * geo.eta * w))) < speed_eps
        converged_since = (converged_since if converged_since is not None else t) if done else None
        if progress is not None and k % 1000 == 0:
            progress(t, sim.t_end, switcher.p)
        if sim.stop_on_convergence and converged_since is not None:
            stop_reason = "converged"
            break
        if switcher.stalled:
            stop_reason = "stalled"
            break
        if k == steps:
            break
        state = new_state
    if k % sim.log_every != 0:
        rec.add(t, state, v, w, lyap, switcher.p, c)
    return k, t, stop_reason, converged_since


def _summary(scenario, form, switcher, metrics, log, converged_since, t_last, steps,
             stop_reason, wall_s, xi, counts: SafetyCounts | None = None) -> RunSummary:
    outcome = RunOutcome(
        form=form, switching=switcher.config.rule, xi=xi, t_converged=converged_since,
        stop_reason=stop_reason, stalled=switcher.stalled, final_subsystem=switcher.p,
        switch_times=switcher.switch_times, switch_reasons=[e.reason for e in switcher.events],
        t_end=t_last, steps=steps, wall_time_s=wall_s, safety_filter=counts is not None,
        interventions=None if counts is None else counts.interventions.tolist(),
        braking=None if counts is None else counts.braking.tolist())
    return summarize_run(scenario, metrics, log.poses[-1], log.centroid[-1], outcome)
