"""The plant driver: one loop for every backend, behind one :class:`PlantPort`.

Each pass applies the commands in force and publishes what the backend measured. How time
passes depends on what the backend can do (:mod:`services.plant.api`):

* a backend in its own real time (your rovers, MAVLink) is asked for its poses, waiting at most
  5 ms, so a command reaches it within about that;
* a backend that steps (:class:`~services.plant.api.Steppable`, as the simulated swarm) is
  advanced by the driver on the mission's physics grid (``live.physics_rate_hz``) and sampled on
  its pose grid (``live.plant_rate_hz``). On wall time the steps fall on the wall-clock grid of
  the pose period. With ``--sim-time`` the driver *is* the clock: it publishes ``Clock`` every
  step, stamps everything in simulated ns from 0 and runs at most ``--speedup`` times faster than
  the wall (as ArduPilot SITL's ``--speedup``). Simulated time never runs ahead of the control
  loop: at each controller tick the driver waits (``--tick-wait``) for that tick's commands
  while a controller is sending, so a busy machine slows the run down instead of letting the
  vehicles drive blind; it never catches up by running faster than asked. ``--lockstep`` waits
  longer (``--lockstep-timeout``) and with ``--speedup 0`` runs as fast as the loop allows, as
  PX4's SITL lockstep does: runs become reproducible.

A backend's fault is logged and counted, and the loop keeps its rate.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from interfaces.messages import Clock, Pose

from services.core.service import Service
from services.plant.api import PlantBackend, PoseSample, Restorable, Steppable
from services.plant.latency import LatencyLog
from services.plant.port import PlantPort

# A controller counts as sending while its last command is this recent (wall s): the driver waits
# for a tick's commands only then, so a dead or hung controller never freezes simulated time.
CONTROLLER_ACTIVE_S = 2.0
# Simulated time: a pacing debt beyond this (wall s) is forgiven, not caught up.
MAX_PACE_DEBT_S = 0.05
# A backend in its own time: the longest wait for its poses before the commands are applied again.
REAL_TIME_WAIT_S = 0.005
# A restarted plant's simulated clock resumes this long after the mission's last pose: the mission
# may have been a few poses behind the plant that died, and no receiver's time may go back.
RESUME_AHEAD_S = 0.25


@dataclass(frozen=True)
class DriverOptions:
    """How the driver runs time (``lbcs plant``'s options, checked by argparse)."""

    sim_time: bool = False        # the driver publishes the clock (a stepping backend only)
    speedup: float = 1.0          # sim time: at most this many simulated s per wall s; 0 = flat out
    lockstep: bool = False        # advance past a controller tick only once its commands arrived
    lockstep_timeout_s: float = 5.0
    tick_wait_s: float = 1.0      # sim time: the bounded wait for a tick's commands (0: never)
    start_paused: bool = False    # sim time: hold t = 0 until every vehicle has a command
    silence: tuple[tuple[int, float], ...] = ()  # (index into ids, from time s): poses withheld
    follow_clock: bool = False    # a backend in its own time under simulated time another plant
    #                               owns (the MAVLink bridge with --sim-time): the port's clock is it
    stamp_tolerance_s: float | None = None  # --stamp-tolerance (None: the port's default)
    clock_offset_s: float = 0.0   # --clock-offset-max: the commands' clock to this one's, across machines


class _OwnSimTime:
    """The driver's simulated time as its service's clock (it publishes it; it follows none)."""

    def __init__(self, driver: "Driver") -> None:
        self.driver = driver

    def now_ns(self) -> int:
        return self.driver.sim_ns

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        while self.driver.sim_ns < t_ns:
            if stop.wait(0.01):
                return False
        return True


class SpeedMeter:
    """Simulated seconds per wall second over the last few seconds (the speed-up achieved)."""

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = window_s
        self._marks: list[tuple[float, int]] = []

    def add(self, wall_s: float, sim_ns: int) -> float:
        self._marks.append((wall_s, sim_ns))
        while len(self._marks) > 2 and wall_s - self._marks[1][0] >= self.window_s:
            self._marks.pop(0)
        (w0, s0), (w1, s1) = self._marks[0], self._marks[-1]
        return (s1 - s0) * 1e-9 / (w1 - w0) if w1 > w0 else 0.0


class Driver:
    """Runs one backend behind one port on ``svc``: the plant's loop and, if it steps, its clock.

    The port is built here, on the driver's clock, from the mission (``pose_form``,
    ``command_timeout_s``: None for the mission's, ``latency``: a pose-to-command log)."""

    def __init__(self, svc: Service, scenario, backend: PlantBackend, options: DriverOptions, *,
                 pose_form: str = "batch", command_timeout_s: float | None = None,
                 latency: LatencyLog | None = None) -> None:
        self.stepper: Steppable | None = backend if isinstance(backend, Steppable) else None
        if options.sim_time and self.stepper is None:
            raise ValueError("simulated time and lockstep need a backend that steps (advance_to); "
                             "this one runs in its own real time")
        self.svc, self.scenario, self.backend, self.opt = svc, scenario, backend, options
        self.stepped = self.stepper is not None
        live = scenario.live
        self.sim_time = options.sim_time
        self.speedup = options.speedup if self.sim_time else 1.0
        self.start_paused = self.sim_time and (options.start_paused or options.lockstep)
        self.tick_wait_s = options.lockstep_timeout_s if options.lockstep else options.tick_wait_s
        self.dt_ns = round(1e9 / live.physics_rate_hz)
        self.pose_ns = round(1e9 / live.plant_rate_hz)
        self.tick_ns = round(1e9 / live.controller_rate_hz)
        # Wall time: steps and poses fall on the wall-clock grid of the pose period, so that a
        # controller ticking on the same grid (plus a small offset) samples fresh poses.
        self.t0_wall = -(-time.time_ns() // self.pose_ns) * self.pose_ns
        self.start_ns = 0
        self.sim_ns = 0  # time since the start of the stepped clock (simulated or wall-grid)
        self.tick_waits = self.tick_wait_timeouts = self.failures = 0
        self.achieved = 0.0
        self._silence_idx = np.array([i for i, _ in options.silence], dtype=np.int64)
        self._silence_t = np.array([t for _, t in options.silence], dtype=np.float64)
        self._clock_pub = svc.publisher(svc.keys.clock, Clock) if self.sim_time else None
        if self.sim_time:  # its health is stamped in the simulated time it publishes, as everyone's
            svc.clock = _OwnSimTime(self)
        self.port = PlantPort.for_mission(svc, scenario, tuple(backend.ids), now_ns=self.now_ns,
                                          pose_form=pose_form, command_timeout_s=command_timeout_s,
                                          latency=latency, clock_rate=self.clock_rate,
                                          stamp_tolerance_s=options.stamp_tolerance_s,
                                          own_clock=self.sim_time and not options.follow_clock,
                                          clock_offset_s=options.clock_offset_s)

    # -- set-up --------------------------------------------------------------------------------
    def resume(self, poses: list[Pose]) -> None:
        """Carry on from where the vehicles are (a restart must not teleport them back): a
        backend that restores takes these poses; under simulated time the clock resumes too."""
        index = {v: i for i, v in enumerate(self.backend.ids)}
        latest = {p.vehicle_id: p for p in poses if p.vehicle_id in index}
        if len(latest) != len(index) or not isinstance(self.backend, Restorable):
            return
        rows = sorted(latest.values(), key=lambda p: index[p.vehicle_id])
        self.backend.restore(PoseSample(
            np.arange(len(rows), dtype=np.int64), np.array([p.stamp_ns for p in rows], dtype=np.int64),
            *(np.array([getattr(p, f) for p in rows]) for f in ("x_m", "y_m", "theta_rad", "v_m_s", "w_rad_s"))))
        if self.sim_time:
            last = max(p.stamp_ns for p in rows) + round(RESUME_AHEAD_S * 1e9)
            self.start_ns = self.sim_ns = -(-last // self.pose_ns) * self.pose_ns
            self.start_paused = False
        self.svc.log.info("resuming from the mission's last poses (t = %.2f s)", self.start_ns * 1e-9)

    def now_ns(self) -> int:
        """The plant's clock: the simulated time it publishes (or follows), or wall time."""
        if self.sim_time:
            return self.sim_ns
        return self.svc.clock.now_ns() if self.opt.follow_clock else time.time_ns()

    def clock_rate(self) -> float:
        """Simulated s per wall s, for the future-stamp check (a run flat out: allow 20x)."""
        speedup = getattr(self.svc.clock, "speedup", 1.0) if self.opt.follow_clock else self.speedup
        return speedup if speedup > 1e-6 else 20.0

    def stamp(self, sim_ns: int) -> int:
        return sim_ns if self.sim_time else self.t0_wall + sim_ns

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> None:
        """Until ``svc.stop``: apply, advance or wait, publish."""
        port, stepper = self.port, self.stepper
        if stepper is not None:
            stepper.advance_to(self.stamp(self.start_ns))
            if self.start_paused and not self._wait_first_commands():
                return
            self._publish(self._sample_or_none(), self.sim_ns)
            self._publish_clock(paused=False)
        wall0 = self._wall_of_start()
        meter, last_report, count = SpeedMeter(), time.monotonic(), 0
        t_start = time.monotonic()
        while not self.svc.stop.is_set():
            self.svc.beat()  # the watchdog's proof of work
            try:
                if stepper is not None:
                    sample = self._step(stepper)
                    wall0 = self._pace(wall0, self.sim_ns)
                    if self._on_a_grid(self.sim_ns):
                        self._publish_clock(paused=False)
                else:
                    self.backend.apply(port.commands())
                    sample = self.backend.sample(REAL_TIME_WAIT_S)
            except Exception:
                self._failed()
                continue
            self._publish(sample, self.sim_ns if self.stepped else round((time.monotonic() - t_start) * 1e9))
            count += 1
            now = time.monotonic()
            if self.stepped and now - last_report >= 1.0:
                self._report(meter.add(now, self.sim_ns), count, now - last_report)
                last_report, count = now, 0

    def _step(self, stepper: Steppable) -> PoseSample | None:
        """One physics step: the tick's commands (simulated time), apply, advance; the poses if
        the new time is on the pose grid."""
        sim_ns = self.sim_ns
        if self.sim_time and self._tick_due(sim_ns):
            self._wait_commands(self.stamp(sim_ns) - self.stamp(sim_ns) % self.tick_ns)
        self.backend.apply(self.port.commands(self.now_ns(), fresh=False))
        stepper.advance_to(self.stamp(sim_ns + self.dt_ns))
        self.sim_ns = sim_ns + self.dt_ns
        return self._sample_or_none() if self._pose_due(self.sim_ns) else None

    def _pose_due(self, sim_ns: int) -> bool:
        return sim_ns % self.pose_ns == 0

    def _tick_due(self, sim_ns: int) -> bool:
        """A controller tick falls within the physics step starting at ``sim_ns``."""
        return sim_ns % self.tick_ns < self.dt_ns

    def _on_a_grid(self, sim_ns: int) -> bool:
        """A pose or a controller tick is due at ``sim_ns``: a Clock then (not at every step)."""
        return self._pose_due(sim_ns) or self._tick_due(sim_ns)

    def _sample_or_none(self) -> PoseSample | None:
        return self.backend.sample(0.0)

    def _publish(self, sample: PoseSample | None, t_ns: int) -> None:
        if sample is None:
            return
        if self._silence_idx.size:
            silent = self._silence_idx[t_ns * 1e-9 >= self._silence_t]
            if silent.size:
                sample = sample.without(silent)
        self.port.publish(sample)

    def _publish_clock(self, paused: bool) -> None:
        if self._clock_pub is not None:
            self._clock_pub.publish(stamp_ns=self.sim_ns, speedup=max(self.speedup, 1e-9), paused=paused,
                                    instance=self.svc.instance)  # receivers follow one plant's clock

    def _failed(self) -> None:
        """A backend's fault: logged (the first and every 1000th) and counted; the loop goes on."""
        self.failures += 1
        if self.failures == 1 or self.failures % 1000 == 0:
            self.svc.log.exception("backend failed (%d times so far)", self.failures)
        self.svc.detail = f"backend failures={self.failures}"
        self.svc.stop.wait(REAL_TIME_WAIT_S)

    def _wait_first_commands(self) -> bool:
        """Publish the initial poses and a paused clock at t = 0 until the controller answers."""
        self.svc.detail = "paused: waiting for the first command of every vehicle"
        while not self.svc.stop.is_set():
            self._publish(self._sample_or_none(), 0)
            self._publish_clock(paused=True)
            if self.port.wait_commands(0, 0.1, self.svc.stop):
                return True
            self.svc.beat()
        return False

    def _wait_commands(self, tick_ns: int) -> None:
        """Every vehicle's command for the tick at ``tick_ns``: a bounded wait, and only while a
        controller is sending (a dead one must not freeze simulated time)."""
        port = self.port
        if self.tick_wait_s <= 0.0 or port.cmd_stamp_ns.min(initial=tick_ns) >= tick_ns:
            return
        if not self.opt.lockstep and time.monotonic() - port.last_rx_monotonic > CONTROLLER_ACTIVE_S:
            return
        self.tick_waits += 1
        if not self._wait_beating(tick_ns, self.tick_wait_s) and not self.svc.stop.is_set():
            self.tick_wait_timeouts += 1
            if self.opt.lockstep:
                self.svc.log.warning("lockstep: no commands for the tick at %.3f s within %.1f s; "
                                     "advancing (%d so far)", tick_ns * 1e-9, self.tick_wait_s,
                                     self.tick_wait_timeouts)

    def _wait_beating(self, tick_ns: int, timeout_s: float) -> bool:
        """port.wait_commands in slices, each a beat: a long lockstep wait is not a hung loop."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if self.port.wait_commands(tick_ns, min(max(left, 0.0), 0.5), self.svc.stop):
                return True
            self.svc.beat()
            if left <= 0.5 or self.svc.stop.is_set():
                return False

    def _wall_of_start(self) -> int:
        """The wall time (ns) at which the stepped clock's 0 is due."""
        if not self.sim_time:
            return self.t0_wall
        return time.time_ns() - round(self.sim_ns / self.speedup) if self.speedup > 0 else 0

    def _pace(self, wall0: int, sim_ns: int) -> int:
        """Sleep until ``sim_ns`` is due; the (possibly re-anchored) wall time of sim 0.

        Wall time: the vehicles are real-time, so a late step is made up at once. Simulated
        time: a debt beyond ``MAX_PACE_DEBT_S`` is forgiven (re-anchored) instead of caught up,
        so the clock never runs faster than ``--speedup`` after a stall.
        """
        if self.speedup <= 0:  # as fast as possible
            return wall0
        due = wall0 + sim_ns / self.speedup
        wait_s = (due - time.time_ns()) * 1e-9
        if wait_s > 0:
            self.svc.stop.wait(wait_s) if wait_s > 0.002 else time.sleep(wait_s)
        elif self.sim_time and -wait_s > MAX_PACE_DEBT_S:
            return time.time_ns() - round(sim_ns / self.speedup)
        return wall0

    def _report(self, achieved: float, steps_done: int, dt_s: float) -> None:
        self.achieved = achieved
        self.svc.rate_hz = steps_done / dt_s
        clamped = self.port.clamped
        self.svc.detail = (f"sim_t={self.sim_ns * 1e-9:.2f}s speedup achieved {achieved:.2f}x "
                           f"(asked {self.speedup:g}x) tick_waits={self.tick_waits} "
                           f"tick_wait_timeouts={self.tick_wait_timeouts} clamped={clamped}"
                           if self.sim_time else f"clamped={clamped}")

    def describe(self) -> str:
        """How time runs, for the start-up log line."""
        if not self.stepped:
            return "in the backend's own real time"
        rates = f"physics {1e9 / self.dt_ns:.0f} Hz, poses {1e9 / self.pose_ns:.0f} Hz"
        if self.opt.lockstep:
            return f"{rates}, lockstep"
        if self.sim_time:
            return f"{rates}, sim time x{self.speedup:g} (at most), waiting up to {self.tick_wait_s:g} s per tick"
        return f"{rates}, wall time"
