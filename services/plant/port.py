"""The plant port: the bus side of whatever moves the vehicles, once for every backend.

The backend (:mod:`services.plant.api`: the data types and the protocol, no Zenoh) moves the
vehicles; :class:`PlantPort` does everything else:

* pose publication, swarm-wide (``PoseBatch`` on ``plant/poses``), per vehicle (``Pose`` on
  ``plant/<id>/pose``) or both, with one seq per vehicle across both forms;
* command intake in either form (``CommandBatch`` on ``vehicle/cmds``, ``Command`` on
  ``vehicle/<id>/cmd``), with the checks every consumer makes (:class:`VehicleInput`: unknown
  vehicle, key/payload mismatch, stamp from the future); commands for mission vehicles that
  another plant serves (a mixed swarm) are ignored, not rejected;
* the command rules of :class:`sim_plant.command_hold.CommandHold` (their one owner), with the
  receivers' order rules (:func:`services.core.vehicle_input.order_codes`: an older command is
  stale, the same again in the same form a duplicate, other values at the same stamp a conflict,
  each counted; a hold is always believed): a command beyond the mission's limits is clamped
  (counted and logged), and
  a command lapses ``command_timeout_s`` after it was *received*, on the plant's clock (the
  simulated time it publishes under ``--sim-time``, wall time otherwise), as ArduPilot's
  GUID_TIMEOUT counts. A lapsed, missing or holding command reaches the backend as zero velocity.
  A moving command that arrives later than the safety layer's lag after its stamp
  (``safety.lag_s`` of the mission: a controller whose tick was late, a link that held it back)
  is never taken (counted as ``too old``; a hold is still believed): the layer certified it to
  act within that lag, from where the vehicles were then. Its age is judged on the plant's clock
  against ``stamp_ns``: exactly where the plant's clock is the one the stamps are in (the
  simulated time it publishes, or the wall clock of one machine), else plus
  ``--clock-offset-max``, the bound on the clocks' offset across machines.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

import numpy as np

from interfaces.messages import Command, CommandBatch, Pose, PoseBatch
from sim_plant.command_hold import CommandHold

from services.core.roles import PLANT_SERVICES  # noqa: F401 (re-exported)
from services.core.service import Service
from services.core.vehicle_input import (
    CONFLICT, NEWER, ORDER_REASONS, SAME_AGAIN, VehicleInput, count_order, order_code, order_codes, taken,
)
from services.plant.latency import LatencyLog  # noqa: F401 (re-exported)
from services.plant.api import (  # noqa: F401 (re-exported: backends written before api.py import them here)
    DRIVING, HOLDING, NO_COMMAND, POSE_FORMS, STATE_NAMES, TIMED_OUT, CommandSet, PlantBackend, PoseSample,
)


# Below this deadline (s) on a wall clock, the transit from the controller alone misses it.
MIN_WALL_DEADLINE_S = 0.005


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
    mission's limits. Thread-safe: commands arrive on Zenoh threads, the backend's loop reads.
    :meth:`for_mission` builds one from the mission.
    """

    def __init__(self, svc: Service, mission_ids: tuple[str, ...], ids: tuple[str, ...], *,
                 now_ns: Callable[[], int], command_timeout_s: float, v_max_m_s: float, w_max_rad_s: float,
                 pose_form: str = "batch", latency: LatencyLog | None = None,
                 clock_rate: Callable[[], float] = lambda: 1.0, stamp_tolerance_s: float | None = None,
                 own_clock: bool = False, deadline_s: float | None = None, clock_offset_s: float = 0.0) -> None:
        """``deadline_s``: the oldest a moving command may be on arrival (the safety layer's lag;
        None: the timeout). ``clock_offset_s``: how far the commands' clock may be from
        ``now_ns``'s (0 on one machine), added to it unless ``own_clock``: the commands are
        stamped in ``now_ns``'s clock itself (the simulated time this plant publishes)."""
        if not (clock_offset_s >= 0.0 and (deadline_s is None or deadline_s >= 0.0)):
            raise ValueError(f"deadline_s = {deadline_s}, clock_offset_s = {clock_offset_s}: each must be >= 0")
        if pose_form not in POSE_FORMS:
            raise ValueError(f"pose form {pose_form!r}: one of {', '.join(POSE_FORMS)}")
        self.svc, self.ids = svc, tuple(ids)
        self._ours = served_indices(tuple(mission_ids), self.ids)
        n = len(self.ids)
        self.now_ns = now_ns
        self.latency = latency
        self.last_rx_monotonic = -np.inf  # any command: is a controller sending?
        self.cond = threading.Condition()
        tolerance = {} if stamp_tolerance_s is None else {"future_tolerance_s": stamp_tolerance_s}
        self.inputs = VehicleInput(tuple(mission_ids), svc.keys, svc.rejects, now_ns, clock_rate=clock_rate,
                                   **tolerance)
        timeout_ns = round(command_timeout_s * 1e9)
        # On its own clock a command's age is exact; otherwise allow the clocks' offset.
        self.clock_offset_s = 0.0 if own_clock else float(clock_offset_s)
        self.deadline_s = command_timeout_s if deadline_s is None else float(deadline_s)
        self.hold = CommandHold(n, v_max_m_s=v_max_m_s, w_max_rad_s=w_max_rad_s, timeout_ns=timeout_ns,
                                max_age_ns=round((self.deadline_s + self.clock_offset_s) * 1e9))
        if not own_clock and self.deadline_s + self.clock_offset_s < MIN_WALL_DEADLINE_S:
            svc.log.warning("a moving command is taken only %.3f s after its stamp (safety.lag_s + "
                            "--clock-offset-max): on a wall clock hardly any arrives that soon, so the "
                            "vehicles will not move; set safety.lag_s to the real tick-to-actuator lag",
                            self.deadline_s + self.clock_offset_s)
        self._pose_pubs = ([svc.publisher(svc.keys.plant_pose(v), Pose) for v in self.ids]
                           if pose_form in ("vehicle", "both") else [])
        self._batch_pub = svc.publisher(svc.keys.plant_poses, PoseBatch) if pose_form in ("batch", "both") else None
        self._pose_seq = np.zeros(n, dtype=np.int64)
        svc.subscribe(svc.keys.command_all, Command, self._on_command)
        svc.subscribe(svc.keys.commands, CommandBatch, self._on_command_batch)

    @classmethod
    def for_mission(cls, svc: Service, scenario: Any, ids: tuple[str, ...], *, now_ns: Callable[[], int],
                    pose_form: str = "batch", command_timeout_s: float | None = None,
                    latency: LatencyLog | None = None, clock_rate: Callable[[], float] = lambda: 1.0,
                    stamp_tolerance_s: float | None = None, own_clock: bool = False,
                    clock_offset_s: float = 0.0) -> PlantPort:
        """The port of vehicles ``ids`` of ``scenario``'s mission: its vehicles and limits, its
        ``live.command_timeout_s`` unless ``command_timeout_s`` is given, its ``safety.lag_s`` as
        the commands' deadline, the service's ``--stamp-tolerance`` (None: the default)."""
        g = scenario.geometry
        timeout = scenario.live.command_timeout_s if command_timeout_s is None else command_timeout_s
        return cls(svc, scenario.vehicle_ids, ids, now_ns=now_ns, command_timeout_s=timeout, v_max_m_s=g.v_max,
                   w_max_rad_s=g.w_max, pose_form=pose_form, latency=latency, clock_rate=clock_rate,
                   stamp_tolerance_s=stamp_tolerance_s, own_clock=own_clock, deadline_s=scenario.safety.lag_s,
                   clock_offset_s=clock_offset_s)

    @property
    def clamped(self) -> int:
        """Commands clamped to the vehicles' limits so far."""
        return self.hold.clamped

    @property
    def cmd_stamp_ns(self) -> np.ndarray:
        """The stamp of each vehicle's newest command (-1: none yet)."""
        return self.hold.stamp_ns

    # -- commands in ---------------------------------------------------------------------------
    def _too_old(self, kind: str, rx_ns: int, stamp_ns: int, detail: str) -> None:
        self.svc.rejects.add(f"{kind}: too old", f"{detail}: stamp_ns {stamp_ns} is {(rx_ns - stamp_ns) * 1e-9:.3f} s "
                             f"old on arrival (more than {self.hold.max_age_ns * 1e-9:.3f} s: the safety layer's "
                             f"lag {self.deadline_s:.3f} s + the clocks' offset bound {self.clock_offset_s:.3f} s)")

    def _hold_batch(self, j: np.ndarray, v: np.ndarray, w: np.ndarray, hold: np.ndarray, stamp_ns: int,
                    seq: int = -1) -> None:
        """The commands of our vehicles ``j`` from one CommandBatch into the hold (a stale,
        duplicate or conflicting one counted, not taken; a hold at the same stamp always taken)."""
        rx = self.now_ns()
        h = self.hold
        vc, wc = h.clamp(v, w)
        with self.cond:
            codes = order_codes(h.stamp_ns[j], (h.v[j], h.w[j], h.hold[j]), h.seq[j], h.form[j],
                                np.full(j.shape, stamp_ns, dtype=np.int64), (vc, wc, hold), seq, 1)
            codes[(codes == CONFLICT) & hold] = NEWER  # stopping is always believed
            clamped = h.take(j, v, w, hold, stamp_ns, rx, seq=seq, form=1, mask=taken(codes))
            self.last_rx_monotonic = time.monotonic()
            self.cond.notify_all()
        if not taken(codes).all():
            count_order(self.svc.rejects, "CommandBatch", codes, f"stamp_ns {stamp_ns}", self.ids, j)
        refused = taken(codes) & h.refused_as_too_old(stamp_ns, rx, hold)
        if refused.any():
            self._too_old("CommandBatch", rx, stamp_ns, f"{int(np.count_nonzero(refused))} entries")
        k = int(np.count_nonzero(clamped))
        if k:
            i = int(np.argmax(clamped))
            self.svc.rejects.add("CommandBatch: clamped to the vehicle's limits",
                                 f"{k} command(s) beyond |v| <= {self.hold.v_max:g} m/s, |w| <= {self.hold.w_max:g} "
                                 f"rad/s, e.g. v_m_s = {v[i]!r}, w_rad_s = {w[i]!r}")

    def _hold_one(self, j: int, cmd: Command) -> None:
        """One per-vehicle Command into the hold (in scalars: n messages a tick)."""
        rx = self.now_ns()
        h = self.hold
        v, w = min(max(cmd.v_m_s, -h.v_max), h.v_max), min(max(cmd.w_rad_s, -h.w_max), h.w_max)
        with self.cond:
            code = order_code(int(h.stamp_ns[j]), (float(h.v[j]), float(h.w[j]), bool(h.hold[j])), int(h.seq[j]),
                              int(h.form[j]), cmd.stamp_ns, (v, w, cmd.hold), cmd.seq, 0)
            if code == CONFLICT and cmd.hold:
                code = NEWER  # stopping is always believed
            accepted = code in (NEWER, SAME_AGAIN)  # by the order rules (a late copy is neither)
            clamped = h.take_one(j, cmd.v_m_s, cmd.w_rad_s, cmd.hold, cmd.stamp_ns, rx, seq=cmd.seq, form=0,
                                 accept=accepted)
            if clamped is None:
                if code in ORDER_REASONS:
                    self.svc.rejects.add(f"Command: {ORDER_REASONS[code]}", f"{self.ids[j]}: stamp_ns {cmd.stamp_ns}")
                elif accepted:  # so refused as too old
                    self._too_old("Command", rx, cmd.stamp_ns, self.ids[j])
                return
            self.last_rx_monotonic = time.monotonic()
            self.cond.notify_all()
        if clamped:
            self.svc.rejects.add("Command: clamped to the vehicle's limits",
                                 f"{self.ids[j]}: v_m_s = {cmd.v_m_s!r}, w_rad_s = {cmd.w_rad_s!r} beyond "
                                 f"|v| <= {self.hold.v_max:g} m/s, |w| <= {self.hold.w_max:g} rad/s")

    def _on_command(self, cmd: Command, key: str, rx_ns: int) -> None:
        i = self.inputs.accept(cmd, key)
        if i is None or self._ours[i] < 0:
            return
        self._hold_one(int(self._ours[i]), cmd)
        if self.latency is not None and cmd.pose_stamp_ns >= 0:
            self.latency.add(rx_ns - cmd.pose_stamp_ns, rx_ns - cmd.stamp_ns)

    def _on_command_batch(self, batch: CommandBatch, key: str, rx_ns: int) -> None:
        entries, idx = self.inputs.accept_batch(batch, key, batch.stamp_ns)
        j = self._ours[idx]
        mine = j >= 0
        if not mine.any():
            return
        entries = entries[mine]
        self._hold_batch(j[mine], batch.v_m_s[entries], batch.w_rad_s[entries], batch.hold[entries],
                         batch.stamp_ns, batch.seq)
        if self.latency is not None:
            used = batch.pose_stamp_ns[entries]
            used = used[used >= 0]
            if used.size:  # the oldest pose of the tick: one figure per batch
                self.latency.add(rx_ns - int(used.min()), rx_ns - batch.stamp_ns, batch=True)

    def commands(self, now_ns: int | None = None, *, fresh: bool = True) -> CommandSet:
        """The commands in force at ``now_ns`` (default: the plant clock now); ``fresh``: with
        which may still be sent (a backend stepped by the driver is told every step: it needs
        none, and this runs every physics step)."""
        now = self.now_ns() if now_ns is None else now_ns
        with self.cond:
            return CommandSet(*self.hold.in_force(now), fresh=self.hold.fresh(now) if fresh else None)

    def wait_commands(self, tick_ns: int, timeout_s: float, stop: threading.Event) -> bool:
        """Wait (at most ``timeout_s`` wall s) until every vehicle holds a command stamped at
        ``tick_ns`` or later; True if they do."""
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while self.hold.stamp_ns.min(initial=tick_ns) < tick_ns:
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
