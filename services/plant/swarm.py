"""``lbcs plant``: the simulated vehicles as a service, in real time or sped up, or in lockstep.

Physics at ``live.physics_rate_hz`` with the latest command held (zero-order hold), poses
published at ``live.plant_rate_hz``: by default one swarm-wide ``PoseBatch`` on ``plant/poses``
(``--pose-form vehicle`` for one ``Pose`` per vehicle on ``plant/<id>/pose``, ``both`` for
both; an entry and its per-vehicle Pose carry the same seq and stamp). Commands are taken in
either form, ``CommandBatch`` on ``vehicle/cmds`` or ``Command`` on ``vehicle/<id>/cmd``. A vehicle whose command is older
than the command timeout is stopped; a command beyond the vehicle's limits is clamped to them
and counted. With ``--sim-time`` the plant is the clock: it publishes ``Clock`` every physics
step, stamps everything in simulated ns from 0, and runs at most ``--speedup`` times faster
than the wall (like ArduPilot SITL's ``--speedup``). Simulated time never runs ahead of the
control loop: at each controller tick the plant waits (bounded by ``--tick-wait``) for that
tick's commands while a controller is sending, so a busy machine slows the run down instead
of letting the vehicles drive blind; it never catches up by running faster than asked.
``--lockstep`` waits longer (``--lockstep-timeout``) and with ``--speedup 0`` runs as fast as
the loop allows, as PX4's SITL lockstep does: runs become reproducible.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time

import numpy as np

from interfaces.messages import Clock, Pose
from interfaces.scenario import ScenarioError, load_scenario
from sim_plant.sampled import make_plant

from services.core.mission_client import fetch_last_poses, fetch_mission
from services.plant.port import (
    NO_COMMAND, POSE_FORMS, CommandSet, LatencyLog, PlantPort, PoseSample, run_backend, served_indices,
)
from services.core.service import EXIT_FAILED, EXIT_OK, EXIT_USAGE, Service, add_common_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    parser.add_argument("--scenario", default=None, metavar="FILE",
                        help="initial poses from this scenario (default: ask the mission service)")
    parser.add_argument("--speedup", type=float, default=1.0,
                        help="simulated seconds per wall second (with --sim-time; 0 = as fast as possible)")
    parser.add_argument("--lockstep", action="store_true",
                        help="advance past a controller tick only once its commands arrived")
    parser.add_argument("--lockstep-timeout", type=float, default=5.0, metavar="S",
                        help="lockstep: wall seconds to wait for a tick's commands before advancing anyway")
    parser.add_argument("--tick-wait", type=float, default=1.0, metavar="S",
                        help="simulated time: wall seconds to wait for a tick's commands while the "
                             "controller is sending (default 1.0; 0 = free-running, never wait)")
    parser.add_argument("--command-timeout", type=float, default=None, metavar="S")
    parser.add_argument("--start-paused", action="store_true",
                        help="hold simulated time at 0 until every vehicle has a command "
                             "(default with --lockstep): the run starts when the controller does")
    parser.add_argument("--steering-limit", action="store_true",
                        help="front-steered car limits: |w| <= |v| tan(phi_max) / eta")
    parser.add_argument("--mission-timeout", type=float, default=60.0, metavar="S")
    parser.add_argument("--no-resume", action="store_true",
                        help="start from the scenario's initial poses even if the mission knows later ones")
    parser.add_argument("--silence", action="append", default=[], metavar="VID@T",
                        help="fault injection: stop publishing vehicle VID's pose from time T s on")
    parser.add_argument("--vehicles", default=None, metavar="ID,ID,...",
                        help="serve only these mission vehicles (a mixed swarm: the others are driven "
                             "by another plant or a bridge; default: all)")
    parser.add_argument("--backend", default=None, metavar="MODULE:FACTORY",
                        help="drive your own vehicles: FACTORY(scenario, ids) returns a plant backend "
                             "(docs/plant_backends.md); wall time only")
    parser.add_argument("--pose-form", choices=POSE_FORMS, default="batch",
                        help="batch (default): one PoseBatch per instant on plant/poses; vehicle: one "
                             "Pose per vehicle on plant/<id>/pose (the hardware-style interface); both")
    parser.add_argument("--latency-out", default=None, metavar="FILE",
                        help="on exit, write pose-to-command latencies (wall time only) as JSON")


def run(args: argparse.Namespace) -> int:
    for name in ("speedup", "tick_wait", "lockstep_timeout"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            print(f"error: --{name.replace('_', '-')} = {value}: must be a finite number >= 0", file=sys.stderr)
            return EXIT_USAGE
    if args.command_timeout is not None and not (math.isfinite(args.command_timeout) and args.command_timeout > 0):
        print(f"error: --command-timeout = {args.command_timeout}: must be a finite number > 0", file=sys.stderr)
        return EXIT_USAGE
    if args.lockstep:
        args.sim_time = True
    factory = None
    if args.backend is not None:
        if args.sim_time:
            print("error: --backend runs on wall time (its vehicles keep their own); drop --sim-time "
                  "and --lockstep", file=sys.stderr)
            return EXIT_USAGE
        try:
            factory = load_backend_factory(args.backend)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    scenario = None
    if args.scenario:
        try:
            scenario = load_scenario(args.scenario)
        except ScenarioError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    # The plant is the clock source: it must not follow a clock itself.
    follow, args.sim_time = args.sim_time, False
    with Service("plant", args) as svc:
        if scenario is None:
            got = fetch_mission(svc.session, svc.keys, svc.stop, args.mission_timeout,
                                hint=", or give --scenario FILE")
            if got is None:
                return EXIT_OK if svc.stop.is_set() else EXIT_FAILED
            scenario = got[1]
        try:
            ids = served_ids(scenario.vehicle_ids, args.vehicles)
        except ValueError as exc:
            svc.log.error("--vehicles: %s", exc)
            return EXIT_USAGE
        if factory is not None:
            return run_user_backend(svc, scenario, ids, factory, args)
        return PlantNode(svc, scenario, args, sim_time=follow, ids=ids).run()
    return EXIT_FAILED


def served_ids(mission_ids: tuple[str, ...], text: str | None) -> tuple[str, ...]:
    """The vehicles ``--vehicles`` names (all the mission's when None), each in the mission."""
    if text is None:
        return tuple(mission_ids)
    ids = tuple(v.strip() for v in text.split(",") if v.strip())
    if not ids:
        raise ValueError(f"{text!r} names no vehicle")
    served_indices(mission_ids, ids)  # each a mission vehicle, none twice
    return ids


def load_backend_factory(spec: str):
    """``MODULE:NAME`` -> the callable ``NAME`` of module ``MODULE`` (ValueError saying why not)."""
    import importlib

    module_name, sep, name = spec.partition(":")
    if not sep or not module_name or not name:
        raise ValueError(f"--backend {spec!r}: expected MODULE:FACTORY, e.g. my_rovers:make_backend")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"--backend {spec!r}: cannot import {module_name!r}: {exc}") from None
    factory = getattr(module, name, None)
    if not callable(factory):
        raise ValueError(f"--backend {spec!r}: module {module_name!r} has no callable {name!r}")
    return factory


def run_user_backend(svc: Service, scenario, ids: tuple[str, ...], factory, args: argparse.Namespace) -> int:
    """A backend of the user's behind the same port, in its own real time."""
    try:
        backend = factory(scenario, ids)
        served = tuple(backend.ids)
    except Exception as exc:  # the user's code: say what failed, without a traceback
        svc.log.error("--backend %s: could not start: %s: %s", args.backend, type(exc).__name__, exc)
        return EXIT_FAILED
    if served != ids:
        svc.log.error("--backend: the backend serves %s, not the vehicles asked for (%s)",
                      ", ".join(backend.ids), ", ".join(ids))
        backend.close()
        return EXIT_FAILED
    g = scenario.geometry
    timeout = args.command_timeout if args.command_timeout is not None else scenario.live.command_timeout_s
    latency = LatencyLog(args.latency_out) if args.latency_out else None
    port = PlantPort(svc, scenario.vehicle_ids, ids, now_ns=time.time_ns, command_timeout_s=timeout,
                     v_max_m_s=g.v_max, w_max_rad_s=g.w_max, pose_form=args.pose_form, latency=latency,
                     stamp_tolerance_s=args.stamp_tolerance)

    def stop_vehicles() -> None:  # zero velocity first, then the backend goes
        backend.apply(CommandSet(np.zeros(len(ids)), np.zeros(len(ids)), np.full(len(ids), NO_COMMAND, dtype=np.int8)))
        backend.close()
        if latency is not None:
            latency.write()

    svc.on_stop(stop_vehicles)
    svc.running()
    svc.log.info("%d vehicles on backend %s", len(ids), args.backend)
    run_backend(svc, port, backend)
    return EXIT_OK


def parse_silence(items: list[str], index: dict[str, int]) -> dict[int, float]:
    out = {}
    for item in items:
        vid, _, t = item.partition("@")
        if vid not in index:
            raise SystemExit(f"error: --silence {item!r}: vehicle {vid!r} is not in the mission")
        try:
            out[index[vid]] = float(t or 0.0)
        except ValueError:
            raise SystemExit(f"error: --silence {item!r}: time {t!r} is not a number") from None
    return out


# A controller counts as sending while its last command is this recent (wall s): the plant waits
# for a tick's commands only then, so a dead or hung controller never freezes simulated time.
CONTROLLER_ACTIVE_S = 2.0
# Simulated time: a pacing debt beyond this (wall s) is forgiven, not caught up.
MAX_PACE_DEBT_S = 0.05


class _OwnSimTime:
    """The plant's own simulated time as its service clock (it publishes it; it follows none)."""

    def __init__(self, node: "PlantNode") -> None:
        self.node = node

    def now_ns(self) -> int:
        return self.node._sim_ns_now

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        while self.node._sim_ns_now < t_ns:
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


class SwarmBackend:
    """The simulated swarm as a plant backend: RK4 physics that the plant's driver steps."""

    def __init__(self, scenario, ids: tuple[str, ...], steering_limit: bool) -> None:
        self.ids = ids
        rows = [scenario.vehicle_ids.index(v) for v in ids]
        # The port times commands out; the swarm holds whatever it is given.
        self.plant = make_plant(scenario, steering_limit, rows=rows, command_timeout_s=math.inf)
        self._all = np.arange(len(ids))
        self._t_s = 0.0
        self._stamp_ns = 0

    def apply(self, commands: CommandSet) -> None:
        self.plant.set_commands(self._all, commands.v_m_s, commands.w_rad_s, self._t_s)

    def step(self, t_s: float, dt_s: float) -> None:
        self._t_s = t_s
        self.plant.step(t_s, dt_s)

    def sample_at(self, stamp_ns: int) -> PoseSample:
        p = self.plant
        return PoseSample.of_all(stamp_ns, p.state.copy(), p.applied_v.copy(), p.applied_w.copy())

    def sample(self, timeout_s: float) -> PoseSample | None:  # the driver samples on its grid instead
        return None

    def close(self) -> None:
        pass


class PlantNode:
    """The simulated plant's driver: it owns the clock (wall or simulated), steps the swarm at
    the physics rate and publishes through the port on the pose grid."""

    def __init__(self, svc: Service, scenario, args: argparse.Namespace, sim_time: bool,
                 ids: tuple[str, ...]) -> None:
        self.svc, self.scenario = svc, scenario
        live = scenario.live
        self.sim_time = sim_time
        self.speedup = args.speedup if sim_time else 1.0
        self.lockstep = args.lockstep
        self.start_paused = sim_time and (args.start_paused or args.lockstep)
        self.tick_wait_s = args.lockstep_timeout if args.lockstep else args.tick_wait
        self.backend = SwarmBackend(scenario, ids, args.steering_limit)
        self.ids = ids
        self.index = {v: i for i, v in enumerate(ids)}
        self.dt_ns = round(1e9 / live.physics_rate_hz)
        self.pose_ns = round(1e9 / live.plant_rate_hz)
        self.tick_ns = round(1e9 / live.controller_rate_hz)
        self._clock_pub = svc.publisher(svc.keys.clock, Clock) if sim_time else None
        # Wall time: steps and poses fall on the wall-clock grid of the pose period, so that a
        # controller ticking on the same grid (plus a small offset) samples fresh poses.
        self._t0_wall = -(-time.time_ns() // self.pose_ns) * self.pose_ns
        self.tick_waits = self.tick_wait_timeouts = 0
        self.achieved = 0.0
        self.silence = parse_silence(args.silence, self.index)
        self.start_ns = 0
        if not args.no_resume:
            self._resume(fetch_last_poses(svc.session, svc.keys))
        self._sim_ns_now = self.start_ns
        if sim_time:  # its health is stamped in the simulated time it publishes, as everyone's
            svc.clock = _OwnSimTime(self)
        latency = LatencyLog(args.latency_out) if args.latency_out and not sim_time else None
        if latency is not None:
            svc.on_stop(latency.write)
        g = scenario.geometry
        timeout = args.command_timeout if args.command_timeout is not None else live.command_timeout_s
        self.port = PlantPort(svc, scenario.vehicle_ids, ids, now_ns=self._now_ns, command_timeout_s=timeout,
                              v_max_m_s=g.v_max, w_max_rad_s=g.w_max, pose_form=args.pose_form, latency=latency,
                              clock_rate=lambda: self.speedup if self.speedup > 0 else 20.0,
                              stamp_tolerance_s=args.stamp_tolerance)

    def _resume(self, poses: list[Pose]) -> None:
        """Carry on from where the vehicles are (a restart must not teleport them back)."""
        latest = {p.vehicle_id: p for p in poses if p.vehicle_id in self.index}
        if len(latest) != len(self.ids):
            return
        for vid, p in latest.items():
            self.backend.plant.state[self.index[vid]] = (p.x_m, p.y_m, p.theta_rad)
        if self.sim_time:
            last = max(p.stamp_ns for p in latest.values())
            self.start_ns = -(-last // self.pose_ns) * self.pose_ns
            self.start_paused = False
        self.svc.log.info("resuming from the mission's last poses (t = %.2f s)", self.start_ns * 1e-9)

    def stamp(self, sim_ns: int) -> int:
        return sim_ns if self.sim_time else self._t0_wall + sim_ns

    def _now_ns(self) -> int:
        """The plant's clock: the simulated time it publishes, or wall time."""
        return self._sim_ns_now if self.sim_time else time.time_ns()

    def _wait_commands(self, tick_ns: int) -> None:
        """Every vehicle's command for the tick at ``tick_ns``: a bounded wait, and only while a
        controller is sending (a dead one must not freeze simulated time)."""
        port = self.port
        if self.tick_wait_s <= 0.0 or port.cmd_stamp_ns.min(initial=tick_ns) >= tick_ns:
            return
        if not self.lockstep and time.monotonic() - port.last_rx_monotonic > CONTROLLER_ACTIVE_S:
            return
        self.tick_waits += 1
        if not self._wait_beating(tick_ns, self.tick_wait_s) and not self.svc.stop.is_set():
            self.tick_wait_timeouts += 1
            if self.lockstep:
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

    def run(self) -> int:
        svc = self.svc
        svc.running()
        svc.log.info("%d vehicles, physics %.0f Hz, poses %.0f Hz, %s", len(self.ids),
                     1e9 / self.dt_ns, 1e9 / self.pose_ns,
                     "lockstep" if self.lockstep else (f"sim time x{self.speedup:g} (at most), "
                                                       f"waiting up to {self.tick_wait_s:g} s per tick"
                                                       if self.sim_time else "wall time"))
        if self.start_paused and not self._wait_first_commands():
            return EXIT_OK
        sim_ns, steps = self.start_ns, 0
        self._sim_ns_now = sim_ns
        if self.sim_time:
            wall0 = time.time_ns() - round(sim_ns / self.speedup) if self.speedup > 0 else 0
        else:
            wall0 = self._t0_wall
        meter, last_report = SpeedMeter(), time.monotonic()
        backend = self.backend
        while not svc.stop.is_set():
            stamp = self.stamp(sim_ns)
            if sim_ns % self.pose_ns == 0:
                self._publish_poses(stamp, sim_ns)
            if self._clock_pub is not None:
                self._clock_pub.publish(stamp_ns=sim_ns, speedup=max(self.speedup, 1e-9), paused=False,
                                        instance=svc.instance)
            if self.sim_time and sim_ns % self.tick_ns < self.dt_ns:
                self._wait_commands(stamp - stamp % self.tick_ns)
            backend.apply(self.port.commands(self._now_ns()))
            backend.step(sim_ns * 1e-9, self.dt_ns * 1e-9)
            sim_ns += self.dt_ns
            self._sim_ns_now = sim_ns
            steps += 1
            svc.beat()
            wall0 = self._pace(wall0, sim_ns)
            now = time.monotonic()
            if now - last_report >= 1.0:
                self._report(meter.add(now, sim_ns), steps, now - last_report, sim_ns)
                last_report, steps = now, 0
        return EXIT_OK

    def _report(self, achieved: float, steps: int, dt_s: float, sim_ns: int) -> None:
        self.achieved = achieved
        self.svc.rate_hz = steps / dt_s
        self.svc.detail = (f"sim_t={sim_ns * 1e-9:.2f}s speedup achieved {achieved:.2f}x "
                           f"(asked {self.speedup:g}x) tick_waits={self.tick_waits} "
                           f"tick_wait_timeouts={self.tick_wait_timeouts} clamped={self.port.clamped}"
                           if self.sim_time else f"clamped={self.port.clamped}")

    def _wait_first_commands(self) -> bool:
        """Publish the initial poses and a paused clock at t = 0 until the controller answers."""
        self.svc.detail = "paused: waiting for the first command of every vehicle"
        while not self.svc.stop.is_set():
            self._publish_poses(0, 0)
            if self._clock_pub is not None:
                self._clock_pub.publish(stamp_ns=0, speedup=max(self.speedup, 1e-9), paused=True,
                                        instance=self.svc.instance)
            if self.port.wait_commands(0, 0.1, self.svc.stop):
                return True
            self.svc.beat()
        return False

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

    def _publish_poses(self, stamp_ns: int, sim_ns: int) -> None:
        sample = self.backend.sample_at(stamp_ns)
        t_s = sim_ns * 1e-9
        silent = [i for i, t in self.silence.items() if t_s >= t]
        self.port.publish(sample.without(np.array(silent, dtype=np.int64)) if silent else sample)
