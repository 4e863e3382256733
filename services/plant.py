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

from interfaces.messages import Clock, Command, CommandBatch, Pose, PoseBatch
from interfaces.scenario import ScenarioError, load_scenario
from sim_plant.sampled import make_plant

from .mission_client import fetch_last_poses, fetch_mission
from .runtime import EXIT_FAILED, EXIT_OK, EXIT_USAGE, Service, add_common_args
from .vehicle_input import VehicleInput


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
    parser.add_argument("--pose-form", choices=["batch", "vehicle", "both"], default="batch",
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
    if args.lockstep:
        args.sim_time = True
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
            got = fetch_mission(svc.session, svc.keys, svc.stop, args.mission_timeout)
            if got is None:
                return EXIT_OK if svc.stop.is_set() else EXIT_FAILED
            scenario = got[1]
        node = PlantNode(svc, scenario, args, sim_time=follow)
        return node.run()
    return EXIT_FAILED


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


class LatencyLog:
    """Pose-to-command latency at the plant: command receipt minus the stamp of the pose it was
    computed from, and minus the controller tick it belongs to (both wall ns); per-vehicle
    Commands and CommandBatches (one figure per batch, from its oldest pose) kept apart."""

    def __init__(self, path: str, capacity: int = 2_000_000) -> None:
        self.path = path
        self.lists: dict[str, list[int]] = {k: [] for k in (
            "pose_to_command_ns", "tick_to_plant_ns", "batch_pose_to_command_ns", "batch_tick_to_plant_ns")}
        self.capacity = capacity

    def add(self, total_ns: int, from_tick_ns: int, batch: bool = False) -> None:
        head = "batch_" if batch else ""
        if len(self.lists[head + "pose_to_command_ns"]) < self.capacity:
            self.lists[head + "pose_to_command_ns"].append(total_ns)
            self.lists[head + "tick_to_plant_ns"].append(from_tick_ns)

    def write(self) -> None:
        import json

        with open(self.path, "w", encoding="utf-8") as f:
            json.dump(self.lists, f)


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


class PlantNode:
    def __init__(self, svc: Service, scenario, args: argparse.Namespace, sim_time: bool) -> None:
        self.svc, self.scenario = svc, scenario
        live = scenario.live
        self.sim_time = sim_time
        self.speedup = args.speedup if sim_time else 1.0
        self.lockstep = args.lockstep
        self.start_paused = sim_time and (args.start_paused or args.lockstep)
        self.lockstep_timeout_s = args.lockstep_timeout
        self.tick_wait_s = args.lockstep_timeout if args.lockstep else args.tick_wait
        self.plant = make_plant(scenario, steering_limit=args.steering_limit)
        if args.command_timeout is not None:
            self.plant.command_timeout_s = args.command_timeout
        self.ids = scenario.vehicle_ids
        self.index = {v: i for i, v in enumerate(self.ids)}
        self.dt_ns = round(1e9 / live.physics_rate_hz)
        self.pose_ns = round(1e9 / live.plant_rate_hz)
        self.tick_ns = round(1e9 / live.controller_rate_hz)
        self._cmd_stamp = np.full(len(self.ids), -1, dtype=np.int64)
        self._last_cmd_rx = -math.inf  # monotonic s
        self._cond = threading.Condition()
        form = getattr(args, "pose_form", "batch")
        self._pose_pubs = ([svc.publisher(svc.keys.plant_pose(v), Pose) for v in self.ids]
                           if form in ("vehicle", "both") else [])
        self._batch_pub = svc.publisher(svc.keys.plant_poses, PoseBatch) if form in ("batch", "both") else None
        self._pose_seq = np.zeros(len(self.ids), dtype=np.int64)  # per vehicle, either form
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
        self.latency = LatencyLog(args.latency_out) if args.latency_out and not sim_time else None
        if self.latency is not None:
            svc.on_stop(self.latency.write)
        # The clock the commands are checked against is this plant's own (it is the clock source).
        self._sim_ns_now = self.start_ns
        if sim_time:  # its health is stamped in the simulated time it publishes, as everyone's
            svc.clock = _OwnSimTime(self)
        self.inputs = VehicleInput(self.ids, svc.keys, svc.rejects, self._now_for_checks,
                                   args.stamp_tolerance, lambda: self.speedup if self.speedup > 0 else 20.0)
        svc.subscribe(svc.keys.command_all, Command, self._on_command)
        svc.subscribe(svc.keys.commands, CommandBatch, self._on_command_batch)

    def _resume(self, poses: list[Pose]) -> None:
        """Carry on from where the vehicles are (a restart must not teleport them back)."""
        latest = {p.vehicle_id: p for p in poses if p.vehicle_id in self.index}
        if len(latest) != len(self.ids):
            return
        for vid, p in latest.items():
            self.plant.state[self.index[vid]] = (p.x_m, p.y_m, p.theta_rad)
        if self.sim_time:
            last = max(p.stamp_ns for p in latest.values())
            self.start_ns = -(-last // self.pose_ns) * self.pose_ns
            self.start_paused = False
        self.svc.log.info("resuming from the mission's last poses (t = %.2f s)", self.start_ns * 1e-9)

    def now_ns(self, sim_ns: int) -> int:
        return sim_ns if self.sim_time else self._t0_wall + sim_ns

    def _now_for_checks(self) -> int:
        return self._sim_ns_now if self.sim_time else time.time_ns()

    def _on_command(self, cmd: Command, key: str, rx_ns: int) -> None:
        i = self.inputs.accept(cmd, key)
        if i is None:
            return
        with self._cond:
            stamp_s = (cmd.stamp_ns if self.sim_time else cmd.stamp_ns - self._t0_wall) * 1e-9
            if self.plant.set_command(i, cmd.v_m_s, cmd.w_rad_s, stamp_s):
                self.svc.rejects.add("Command: clamped to the vehicle's limits",
                                     f"{key}: v_m_s = {cmd.v_m_s!r}, w_rad_s = {cmd.w_rad_s!r} beyond "
                                     f"|v| <= {self.plant.v_max:g} m/s, |w| <= {self.plant.w_max:g} rad/s")
            self._cmd_stamp[i] = max(self._cmd_stamp[i], cmd.stamp_ns)
            self._last_cmd_rx = time.monotonic()
            self._cond.notify_all()
        if self.latency is not None and cmd.pose_stamp_ns >= 0:
            self.latency.add(rx_ns - cmd.pose_stamp_ns, rx_ns - cmd.stamp_ns)

    def _on_command_batch(self, batch: CommandBatch, key: str, rx_ns: int) -> None:
        entries, idx = self.inputs.accept_batch(batch, key, batch.stamp_ns)
        if idx.size == 0:
            return
        with self._cond:
            stamp_s = (batch.stamp_ns if self.sim_time else batch.stamp_ns - self._t0_wall) * 1e-9
            v, w = batch.v_m_s[entries], batch.w_rad_s[entries]
            clamped = self.plant.set_commands(idx, v, w, stamp_s)
            if clamped:
                self.svc.rejects.add("CommandBatch: clamped to the vehicle's limits",
                                     f"{key}: {clamped} command(s) beyond |v| <= {self.plant.v_max:g} m/s, "
                                     f"|w| <= {self.plant.w_max:g} rad/s")
            self._cmd_stamp[idx] = np.maximum(self._cmd_stamp[idx], batch.stamp_ns)
            self._last_cmd_rx = time.monotonic()
            self._cond.notify_all()
        if self.latency is not None:
            used = batch.pose_stamp_ns[entries]
            used = used[used >= 0]
            if used.size:  # the oldest pose of the tick: one figure per batch
                self.latency.add(rx_ns - int(used.min()), rx_ns - batch.stamp_ns, batch=True)

    def _wait_commands(self, tick_ns: int) -> None:
        """Every vehicle's command for the tick at ``tick_ns``: a bounded wait, and only while a
        controller is sending (a dead one must not freeze simulated time)."""
        if self.tick_wait_s <= 0.0:
            return
        deadline = time.monotonic() + self.tick_wait_s
        with self._cond:
            if self._cmd_stamp.min() >= tick_ns:
                return
            if not self.lockstep and time.monotonic() - self._last_cmd_rx > CONTROLLER_ACTIVE_S:
                return
            self.tick_waits += 1
            while self._cmd_stamp.min() < tick_ns and not self.svc.stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    self.tick_wait_timeouts += 1
                    if self.lockstep:
                        self.svc.log.warning("lockstep: no commands for the tick at %.3f s within %.1f s; "
                                             "advancing (%d so far)", tick_ns * 1e-9, self.tick_wait_s,
                                             self.tick_wait_timeouts)
                    return
                self._cond.wait(min(left, 0.05))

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
        while not svc.stop.is_set():
            stamp = self.now_ns(sim_ns)
            if sim_ns % self.pose_ns == 0:
                self._publish_poses(stamp)
            if self._clock_pub is not None:
                self._clock_pub.publish(stamp_ns=sim_ns, speedup=max(self.speedup, 1e-9), paused=False)
            if self.sim_time and sim_ns % self.tick_ns < self.dt_ns:
                self._wait_commands(stamp - stamp % self.tick_ns)
            with self._cond:
                self.plant.step(sim_ns * 1e-9, self.dt_ns * 1e-9)
            sim_ns += self.dt_ns
            self._sim_ns_now = sim_ns
            steps += 1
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
                           f"tick_wait_timeouts={self.tick_wait_timeouts} clamped={self.plant.clamped}"
                           if self.sim_time else f"clamped={self.plant.clamped}")

    def _wait_first_commands(self) -> bool:
        """Publish the initial poses and a paused clock at t = 0 until the controller answers."""
        self.svc.detail = "paused: waiting for the first command of every vehicle"
        while not self.svc.stop.is_set():
            self._publish_poses(0)
            if self._clock_pub is not None:
                self._clock_pub.publish(stamp_ns=0, speedup=max(self.speedup, 1e-9), paused=True)
            with self._cond:
                if self._cmd_stamp.min() >= 0 or self._cond.wait(0.1) and self._cmd_stamp.min() >= 0:
                    return True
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

    def _publish_poses(self, stamp_ns: int) -> None:
        with self._cond:
            state = self.plant.state.copy()
            v, w = self.plant.applied_v.copy(), self.plant.applied_w.copy()
        t_s = (stamp_ns if self.sim_time else stamp_ns - self._t0_wall) * 1e-9
        silent = [i for i, t in self.silence.items() if t_s >= t]
        seqs = self._pose_seq.copy()
        if self._batch_pub is not None:
            self._publish_batch(stamp_ns, state, v, w, seqs, silent)
        for i, pub in enumerate(self._pose_pubs):
            if i in silent:
                continue
            pub.put(Pose(vehicle_id=self.ids[i], seq=int(seqs[i]), stamp_ns=stamp_ns,
                         x_m=float(state[i, 0]), y_m=float(state[i, 1]), theta_rad=float(state[i, 2]),
                         v_m_s=float(v[i]), w_rad_s=float(w[i])))
        self._pose_seq += 1
        self._pose_seq[silent] -= 1

    def _publish_batch(self, stamp_ns: int, state: np.ndarray, v: np.ndarray, w: np.ndarray,
                       seqs: np.ndarray, silent: list[int]) -> None:
        if silent:  # fault injection: the silenced vehicles are left out
            keep = np.ones(len(self.ids), dtype=bool)
            keep[silent] = False
            ids = tuple(vid for vid, k in zip(self.ids, keep) if k)
            state, v, w, seqs = state[keep], v[keep], w[keep], seqs[keep]
        else:
            ids = self.ids
        pub = self._batch_pub
        if pub is None:
            return
        pub.publish(stamp_ns=stamp_ns, vehicle_ids=ids, pose_seq=seqs,
                    pose_stamp_ns=np.full(len(ids), stamp_ns, dtype=np.int64), x_m=state[:, 0],
                    y_m=state[:, 1], theta_rad=state[:, 2], v_m_s=v, w_rad_s=w)
