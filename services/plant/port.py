"""The plant side of the bus, one interface over whatever moves the vehicles.

A *backend* moves vehicles: the simulated RK4 swarm (:mod:`services.plant.swarm`), MAVLink rovers
(:mod:`services.mavlink.bridge`), or anything a user writes (docs/plant_backends.md). It supplies

* ``ids``: the vehicles it serves (a subset of the mission's, in any order);
* ``sample(timeout_s) -> PoseSample | None``: the poses measured since the last call (it may
  wait up to ``timeout_s`` for the first one);
* ``apply(commands: CommandSet)``: the velocity each vehicle should drive at now;
* ``close()``.

:class:`PlantPort` does everything else, once for every backend:

* pose publication, swarm-wide (``PoseBatch`` on ``plant/poses``), per vehicle (``Pose`` on
  ``plant/<id>/pose``) or both, with one seq per vehicle across both forms;
* command intake in either form (``CommandBatch`` on ``vehicle/cmds``, ``Command`` on
  ``vehicle/<id>/cmd``), with the checks every consumer makes (:class:`VehicleInput`: unknown
  vehicle, key/payload mismatch, stamp from the future); commands for mission vehicles that
  another plant serves (a mixed swarm) are ignored, not rejected; an older command than the one
  held (a late duplicate) is ignored;
* the clamp to the mission's vehicle limits (counted and logged);
* the command timeout, on one clock: a vehicle's command lapses ``command_timeout_s`` after it
  was *received*, measured on the plant's clock (the simulated time it publishes under
  ``--sim-time``, wall time otherwise), as ArduPilot's GUID_TIMEOUT counts from receipt. A
  lapsed, missing or holding command reaches the backend as zero velocity.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from interfaces.messages import Command, CommandBatch, Pose, PoseBatch

from services.core.service import Service
from services.core.vehicle_input import (
    CONFLICT, NEWER, ORDER_REASONS, SAME_AGAIN, VehicleInput, count_order, order_code, order_codes, taken,
)

# The service names under which a plant side runs: the simulated plant (and any user backend)
# and the MAVLink bridge. Peers watch these to learn that the vehicles went away.
PLANT_SERVICES = ("plant", "bridge")
POSE_FORMS = ("batch", "vehicle", "both")

# CommandSet.state codes: why a vehicle is (not) driving.
DRIVING, NO_COMMAND, TIMED_OUT, HOLDING = 0, 1, 2, 3
STATE_NAMES = {DRIVING: "", NO_COMMAND: "no command", TIMED_OUT: "command timeout", HOLDING: "hold"}


@dataclass(frozen=True)
class PoseSample:
    """Poses of some of a backend's vehicles: ``index`` into the backend's ``ids`` (int64, (k,)),
    then per entry the stamp on the plant's clock (ns: when the pose was measured or received)
    and the pose (ENU world frame, m, rad) with the velocity being applied (m/s, rad/s)."""

    index: np.ndarray
    stamp_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    theta_rad: np.ndarray
    v_m_s: np.ndarray
    w_rad_s: np.ndarray

    @classmethod
    def of_all(cls, stamp_ns: int, state: np.ndarray, v_m_s: np.ndarray, w_rad_s: np.ndarray) -> "PoseSample":
        """Every vehicle at one instant: ``state`` (n, 3) as x, y, theta."""
        n = state.shape[0]
        return cls(np.arange(n, dtype=np.int64), np.full(n, stamp_ns, dtype=np.int64), state[:, 0],
                   state[:, 1], state[:, 2], v_m_s, w_rad_s)

    def without(self, drop: np.ndarray) -> "PoseSample":
        """The entries whose index is not in ``drop`` (fault injection: silenced vehicles)."""
        keep = ~np.isin(self.index, drop)
        return PoseSample(*(a[keep] for a in (self.index, self.stamp_ns, self.x_m, self.y_m,
                                              self.theta_rad, self.v_m_s, self.w_rad_s)))


@dataclass(frozen=True)
class CommandSet:
    """What each of a backend's vehicles should drive at now, in the order of its ``ids``:
    ``v_m_s``, ``w_rad_s`` (already zero where the vehicle is not driving, and within the
    mission's limits) and ``state`` (DRIVING, NO_COMMAND, TIMED_OUT or HOLDING; int8)."""

    v_m_s: np.ndarray
    w_rad_s: np.ndarray
    state: np.ndarray

    def reason(self, i: int) -> str:
        """Why vehicle ``i`` is not driving ('' when it is)."""
        return STATE_NAMES[int(self.state[i])]


class PlantBackend(Protocol):
    """What moves the vehicles behind a :class:`PlantPort` (see the module docstring)."""

    ids: tuple[str, ...]

    def sample(self, timeout_s: float) -> PoseSample | None: ...

    def apply(self, commands: CommandSet) -> None: ...

    def close(self) -> None: ...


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
        with open(self.path, "w", encoding="utf-8") as f:
            json.dump(self.lists, f)


def served_indices(mission_ids: tuple[str, ...], ids: tuple[str, ...]) -> np.ndarray:
    """For each mission vehicle, its index in ``ids`` (-1: served elsewhere). ``ids`` must be
    distinct mission vehicles (ValueError naming the first that is not)."""
    where = {vid: i for i, vid in enumerate(mission_ids)}
    out = np.full(len(mission_ids), -1, dtype=np.int64)
    for j, vid in enumerate(ids):
        if vid not in where:
            raise ValueError(f"vehicle {vid!r} is not in the mission (its vehicles: {', '.join(mission_ids)})")
        if out[where[vid]] >= 0:
            raise ValueError(f"vehicle {vid!r} is given twice")
        out[where[vid]] = j
    return out


class PlantPort:
    """Poses out and commands in for one backend's vehicles, on ``svc``'s bus and clock.

    ``now_ns`` is the plant's clock (simulated or wall ns); ``v_max_m_s`` / ``w_max_rad_s`` the
    mission's limits. Thread-safe: commands arrive on Zenoh threads, the backend's loop reads."""

    def __init__(self, svc: Service, mission_ids: tuple[str, ...], ids: tuple[str, ...], *,
                 now_ns: Callable[[], int], command_timeout_s: float, v_max_m_s: float, w_max_rad_s: float,
                 pose_form: str = "batch", latency: LatencyLog | None = None,
                 inputs_now_ns: Callable[[], int] | None = None, clock_rate: Callable[[], float] = lambda: 1.0,
                 stamp_tolerance_s: float | None = None) -> None:
        if pose_form not in POSE_FORMS:
            raise ValueError(f"pose form {pose_form!r}: one of {', '.join(POSE_FORMS)}")
        self.svc, self.ids = svc, tuple(ids)
        self._ours = served_indices(tuple(mission_ids), self.ids)
        n = len(self.ids)
        self.now_ns = now_ns
        self.timeout_ns = round(command_timeout_s * 1e9)
        self.v_max, self.w_max = float(v_max_m_s), float(w_max_rad_s)
        self.latency = latency
        self.clamped = 0
        self._v = np.zeros(n)
        self._w = np.zeros(n)
        self._hold = np.zeros(n, dtype=bool)
        self._rx_ns = np.full(n, np.iinfo(np.int64).min // 2, dtype=np.int64)  # receipt, plant clock
        self.cmd_stamp_ns = np.full(n, -1, dtype=np.int64)  # the newest command's stamp
        self._form = np.full(n, -1, dtype=np.int8)  # of the command held: 0 per vehicle, 1 batch
        self._cmd_seq = np.full(n, -1, dtype=np.int64)  # its message's seq
        self.last_rx_monotonic = -np.inf  # any command: is a controller sending?
        self.cond = threading.Condition()
        tolerance = {} if stamp_tolerance_s is None else {"future_tolerance_s": stamp_tolerance_s}
        self.inputs = VehicleInput(tuple(mission_ids), svc.keys, svc.rejects, inputs_now_ns or now_ns,
                                   clock_rate=clock_rate, **tolerance)
        self._pose_pubs = ([svc.publisher(svc.keys.plant_pose(v), Pose) for v in self.ids]
                           if pose_form in ("vehicle", "both") else [])
        self._batch_pub = svc.publisher(svc.keys.plant_poses, PoseBatch) if pose_form in ("batch", "both") else None
        self._pose_seq = np.zeros(n, dtype=np.int64)
        svc.subscribe(svc.keys.command_all, Command, self._on_command)
        svc.subscribe(svc.keys.commands, CommandBatch, self._on_command_batch)

    # -- commands in ---------------------------------------------------------------------------
    def _take(self, j: np.ndarray, v: np.ndarray, w: np.ndarray, hold: np.ndarray, stamp_ns: int, what: str,
              seq: int = -1) -> None:
        """Hold the commands for our vehicles ``j`` unless a newer one is held (a stale, duplicate
        or conflicting one is counted; a hold at the same stamp is always taken); clamp and count."""
        rx = self.now_ns()
        vc = np.clip(v, -self.v_max, self.v_max)
        wc = np.clip(w, -self.w_max, self.w_max)
        with self.cond:
            codes = order_codes(self.cmd_stamp_ns[j], (self._v[j], self._w[j], self._hold[j]), self._cmd_seq[j],
                                self._form[j], np.full(j.shape, stamp_ns, dtype=np.int64), (vc, wc, hold), seq, 1)
            codes[(codes == CONFLICT) & hold] = NEWER  # stopping is always believed
            newer, j_all = taken(codes), j
            if not newer.all():
                j, v, w, hold, vc, wc = j[newer], v[newer], w[newer], hold[newer], vc[newer], wc[newer]
            self._v[j], self._w[j], self._hold[j] = vc, wc, hold
            self._form[j], self._cmd_seq[j] = 1, seq
            self._rx_ns[j] = rx
            self.cmd_stamp_ns[j] = stamp_ns
            self.last_rx_monotonic = time.monotonic()
            self.cond.notify_all()
        if not newer.all():
            count_order(self.svc.rejects, what, codes, f"stamp_ns {stamp_ns}", self.ids, j_all)
        clamped = int(np.count_nonzero((vc != v) | (wc != w)))
        if clamped:
            self.clamped += clamped
            self.svc.rejects.add(f"{what}: clamped to the vehicle's limits",
                                 f"{clamped} command(s) beyond |v| <= {self.v_max:g} m/s, |w| <= {self.w_max:g} "
                                 f"rad/s, e.g. v_m_s = {v[0]!r}, w_rad_s = {w[0]!r}")

    def _take_one(self, j: int, cmd: Command) -> None:
        """:meth:`_take` for one Command, in scalars (the per-vehicle path: n messages a tick)."""
        v = min(max(cmd.v_m_s, -self.v_max), self.v_max)
        w = min(max(cmd.w_rad_s, -self.w_max), self.w_max)
        rx = self.now_ns()
        with self.cond:
            code = order_code(int(self.cmd_stamp_ns[j]), (float(self._v[j]), float(self._w[j]), bool(self._hold[j])),
                              int(self._cmd_seq[j]), int(self._form[j]), cmd.stamp_ns, (v, w, cmd.hold), cmd.seq, 0)
            if code == CONFLICT and cmd.hold:
                code = NEWER  # stopping is always believed
            if code not in (NEWER, SAME_AGAIN):
                if code in ORDER_REASONS:
                    self.svc.rejects.add(f"Command: {ORDER_REASONS[code]}", f"{self.ids[j]}: stamp_ns {cmd.stamp_ns}")
                return
            self._v[j], self._w[j], self._hold[j] = v, w, cmd.hold
            self._form[j], self._cmd_seq[j] = 0, cmd.seq
            self._rx_ns[j] = rx
            self.cmd_stamp_ns[j] = cmd.stamp_ns
            self.last_rx_monotonic = time.monotonic()
            self.cond.notify_all()
        if v != cmd.v_m_s or w != cmd.w_rad_s:
            self.clamped += 1
            self.svc.rejects.add("Command: clamped to the vehicle's limits",
                                 f"{self.ids[j]}: v_m_s = {cmd.v_m_s!r}, w_rad_s = {cmd.w_rad_s!r} beyond "
                                 f"|v| <= {self.v_max:g} m/s, |w| <= {self.w_max:g} rad/s")

    def _on_command(self, cmd: Command, key: str, rx_ns: int) -> None:
        i = self.inputs.accept(cmd, key)
        if i is None or self._ours[i] < 0:
            return
        self._take_one(int(self._ours[i]), cmd)
        if self.latency is not None and cmd.pose_stamp_ns >= 0:
            self.latency.add(rx_ns - cmd.pose_stamp_ns, rx_ns - cmd.stamp_ns)

    def _on_command_batch(self, batch: CommandBatch, key: str, rx_ns: int) -> None:
        entries, idx = self.inputs.accept_batch(batch, key, batch.stamp_ns)
        j = self._ours[idx]
        mine = j >= 0
        if not mine.any():
            return
        entries = entries[mine]
        self._take(j[mine], batch.v_m_s[entries], batch.w_rad_s[entries], batch.hold[entries],
                   batch.stamp_ns, "CommandBatch", batch.seq)
        if self.latency is not None:
            used = batch.pose_stamp_ns[entries]
            used = used[used >= 0]
            if used.size:  # the oldest pose of the tick: one figure per batch
                self.latency.add(rx_ns - int(used.min()), rx_ns - batch.stamp_ns, batch=True)

    def commands(self, now_ns: int | None = None) -> CommandSet:
        """The commands in force at ``now_ns`` (default: the plant clock now)."""
        now = self.now_ns() if now_ns is None else now_ns
        with self.cond:
            state = np.where(self.cmd_stamp_ns < 0, NO_COMMAND,
                             np.where(now - self._rx_ns > self.timeout_ns, TIMED_OUT,
                                      np.where(self._hold, HOLDING, DRIVING))).astype(np.int8)
            driving = state == DRIVING
            return CommandSet(np.where(driving, self._v, 0.0), np.where(driving, self._w, 0.0), state)

    def wait_commands(self, tick_ns: int, timeout_s: float, stop: threading.Event) -> bool:
        """Wait (at most ``timeout_s`` wall s) until every vehicle holds a command stamped at
        ``tick_ns`` or later; True if they do."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while self.cmd_stamp_ns.min(initial=tick_ns) < tick_ns:
                left = deadline - time.monotonic()
                if left <= 0 or stop.is_set():
                    return False
                self.cond.wait(min(left, 0.05))
        return True

    # -- poses out -----------------------------------------------------------------------------
    def publish(self, sample: PoseSample) -> None:
        """One PoseBatch of the sample's entries and/or one Pose per entry (as ``pose_form`` says)."""
        if sample.index.size == 0:
            return
        seqs = self._pose_seq[sample.index]
        if self._batch_pub is not None:
            stamps = sample.stamp_ns
            self._batch_pub.publish(stamp_ns=int(stamps.max()), vehicle_ids=self._ids_of(sample.index),
                                    pose_seq=seqs, pose_stamp_ns=stamps, x_m=sample.x_m, y_m=sample.y_m,
                                    theta_rad=sample.theta_rad, v_m_s=sample.v_m_s, w_rad_s=sample.w_rad_s)
        if self._pose_pubs:
            rows = zip(sample.index.tolist(), seqs.tolist(), sample.stamp_ns.tolist(), sample.x_m.tolist(),
                       sample.y_m.tolist(), sample.theta_rad.tolist(), sample.v_m_s.tolist(), sample.w_rad_s.tolist())
            for j, seq, stamp, x, y, th, v, w in rows:
                self._pose_pubs[j].put(Pose(vehicle_id=self.ids[j], seq=seq, stamp_ns=stamp, x_m=x, y_m=y,
                                            theta_rad=th, v_m_s=v, w_rad_s=w))
        self._pose_seq[sample.index] += 1

    def _ids_of(self, index: np.ndarray) -> tuple[str, ...]:
        if index.size == len(self.ids) and (index == np.arange(len(self.ids))).all():
            return self.ids  # the common case: every vehicle, in order (no per-vehicle work)
        return tuple(self.ids[j] for j in index.tolist())


def run_backend(svc: Service, port: PlantPort, backend: PlantBackend, wait_s: float = 0.005) -> None:
    """The loop of a backend that runs in real time by itself (a user's vehicles): until
    ``svc.stop``, apply the commands in force and publish what the backend measured, waiting at
    most ``wait_s`` for it (so a command reaches the backend within about that)."""
    failures = 0
    while not svc.stop.is_set():
        svc.beat()
        try:
            backend.apply(port.commands())
            sample = backend.sample(wait_s)
        except Exception:  # a backend's fault is logged and counted; the loop keeps its rate
            failures += 1
            if failures == 1 or failures % 1000 == 0:
                svc.log.exception("backend failed (%d times so far)", failures)
            svc.detail = f"backend failures={failures}"
            svc.stop.wait(wait_s)
            continue
        if sample is not None:
            port.publish(sample)
