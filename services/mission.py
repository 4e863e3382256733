"""``lbcs mission SCENARIO``: the mission, the pose-path impairments, progress and the outcome.

- Publishes the mission (scenario, parameters) and answers late joiners on its queryable.
- While any pose impairment is set (Gaussian position and heading noise, delay with jitter,
  drops), relays poses from ``plant/<id>/pose`` to ``vehicle/<id>/pose`` and batches from
  ``plant/poses`` to ``vehicle/poses`` (per vehicle inside a batch, :mod:`services.relay`) and
  the controller reads the relayed poses; with none set nothing is relayed and the controller
  reads the plant's poses directly, so the mission is off the control path. The plant is never
  touched. Supplies the paper's xi to the controller (Impairment message).
  Levels change at run time through ``mission/impairment/set`` (``lbcs impair``).
- Follows progress (landmark k of m, distance, separation, collisions, stalls, held vehicles)
  and ends the mission with success or a reason, on ``mission/status``; the outcome, once
  reached, never changes, and is also put on ``mission/outcome`` with every vehicle's final
  distance to the target.
- Success is judged from what the vehicles report, not from what the controller believed
  (:mod:`sim_plant.arrival`): the centroid in the target disc, every vehicle within the arrival
  radius, every speed settled, and every command computed from a pose the plant really
  published. A controller whose commands for a vehicle come from poses the plant never published
  fails the mission with a reason naming the vehicle.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from interfaces.codec import encode, try_decode
from interfaces.messages import (
    Command, CommandBatch, ControllerStatus, Impairment, LinkHealth, Mission, MissionOutcome, MissionStatus, Pose,
    PoseBatch,
)
from interfaces.scenario import Scenario, ScenarioError, load_scenario, scenario_to_dict
from sim_plant.arrival import judge_arrival, scenario_arrival_radius_m
from sim_plant.metrics import min_pair_distance

from .relay import ImpairmentRelay
from .runtime import EXIT_FAILED, EXIT_OK, EXIT_USAGE, Service, add_common_args
from .vehicle_input import LINK_REPORT_MAX_AGE_S, LinkWatch, not_controlled_reason


VEHICLE_LOST_S = 5.0
# Commands are checked against the plant's poses this long (wall s) after they arrive, and once
# the mission has seen the plant's poses up to the one the command names (they come over another
# link, which a busy machine can delay): a pose still in flight is not one never published.
COMMAND_CHECK_DELAY_S = 0.3
# A command naming a pose later than any the plant published, this long (wall s): never published.
COMMAND_CHECK_MAX_WAIT_S = 5.0
# Poses of the plant kept per vehicle for that check (mission clock s).
POSE_MEMORY_S = 10.0
# Commands from poses the plant never published, for this long (mission clock s): a failure.
DISAGREEMENT_S = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario TOML file")
    add_common_args(parser)
    parser.add_argument("--mission-id", default=None)
    parser.add_argument("--xi", type=float, default=None, help="paper noise level (overrides the file)")
    parser.add_argument("--pos-sigma", type=float, default=None, metavar="M")
    parser.add_argument("--heading-sigma", type=float, default=None, metavar="RAD")
    parser.add_argument("--delay-ms", type=float, default=None)
    parser.add_argument("--jitter-ms", type=float, default=None)
    parser.add_argument("--drop", type=float, default=None, metavar="P", help="pose drop probability")
    parser.add_argument("--t-limit", type=float, default=None, metavar="S",
                        help="fail the mission after this much mission time (default live.t_limit_s "
                             "or simulation.t_end)")
    parser.add_argument("--exit-on-end", action="store_true", help="exit once the mission has ended")


def impairment_from_args(scenario: Scenario, args: argparse.Namespace) -> Impairment:
    imp, noise = scenario.impairment, scenario.noise

    def pick(cli, default):
        return default if cli is None else cli

    return Impairment(
        seq=0, stamp_ns=0, xi=pick(args.xi, noise.xi), xi_seed=noise.seed,
        pos_sigma_m=pick(args.pos_sigma, imp.pos_sigma_m),
        heading_sigma_rad=pick(args.heading_sigma, imp.heading_sigma_rad),
        delay_ms=pick(args.delay_ms, imp.delay_ms), jitter_ms=pick(args.jitter_ms, imp.jitter_ms),
        drop_prob=pick(args.drop, imp.drop_prob), seed=imp.seed)


def run(args: argparse.Namespace) -> int:
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    impairment = impairment_from_args(scenario, args)
    check = try_decode(Impairment, encode(impairment))  # the same validation as on the wire
    if check.msg is None:
        print(f"error: impairment {check.reason}", file=sys.stderr)
        return EXIT_USAGE
    with Service("mission", args) as svc:
        return MissionNode(svc, scenario, impairment, args).run()
    return EXIT_FAILED


def mission_id_for(scenario: Scenario) -> str:
    digest = hashlib.sha256(json.dumps(scenario_to_dict(scenario), sort_keys=True).encode()).hexdigest()
    return f"{scenario.name}-{digest[:8]}"


@dataclass
class Progress:
    landmark_index: int = 1
    distance_to_target_m: float = math.inf
    min_separation_m: float = math.inf
    collisions: int = 0
    in_collision: bool = False
    stalled: bool = False
    held: tuple[str, ...] = ()  # vehicles the controller holds (stale poses, not under control)
    settled_since_ns: int | None = None
    last_status_ns: int = -1


@dataclass
class PoseMemory:
    """The (stamp, seq) of each pose the plant published for one vehicle, for a bounded time.
    (A paused plant publishes many poses with one stamp: the pair identifies a pose.)"""

    order: deque = field(default_factory=deque)
    seen: set = field(default_factory=set)

    def add(self, stamp_ns: int, seq: int, keep_ns: int) -> None:
        self.order.append((stamp_ns, seq))
        self.seen.add((stamp_ns, seq))
        while self.order and self.order[0][0] < stamp_ns - keep_ns:
            self.seen.discard(self.order.popleft())

    @property
    def latest_ns(self) -> int:
        return self.order[-1][0] if self.order else -1

    def judge(self, stamp_ns: int, seq: int) -> bool | None:
        """True: published; False: never published; None: cannot tell (too old, or later than
        every pose seen so far: maybe still in flight)."""
        if not self.order or stamp_ns < self.order[0][0] or stamp_ns > self.order[-1][0]:
            return None
        return (stamp_ns, seq) in self.seen


class BatchMemory:
    """The pose seqs of each PoseBatch stamp the plant published, one row over all vehicles
    (-2 where a vehicle was not in it), for a bounded time: a command batch is judged with
    array lookups, not per vehicle."""

    MAX_ROWS_PER_STAMP = 64  # a paused plant repeats one stamp

    def __init__(self, n: int) -> None:
        self.n = n
        self.rows: dict[int, list[np.ndarray]] = {}
        self.order: deque[int] = deque()

    def add(self, stamp_ns: int, idx: np.ndarray, seqs: np.ndarray, keep_ns: int) -> None:
        row = np.full(self.n, -2, dtype=np.int64)
        row[idx] = seqs
        rows = self.rows.get(stamp_ns)
        if rows is None:
            rows = self.rows[stamp_ns] = []
            self.order.append(stamp_ns)
        rows.append(row)
        del rows[:-self.MAX_ROWS_PER_STAMP]
        while self.order and self.order[0] < stamp_ns - keep_ns:
            self.rows.pop(self.order.popleft(), None)

    def covers(self, stamp_ns: int) -> bool:
        return bool(self.order) and self.order[0] <= stamp_ns <= self.latest_ns

    @property
    def latest_ns(self) -> int:
        return max(self.order[-1], self.order[0]) if self.order else -1

    def matches(self, stamp_ns: int, idx: np.ndarray, seqs: np.ndarray) -> np.ndarray | None:
        """Per entry: published with this stamp and seq; None when no batch had this stamp."""
        rows = self.rows.get(stamp_ns)
        if rows is None:
            return None
        match = rows[0][idx] == seqs
        for row in rows[1:]:
            match |= row[idx] == seqs
        return match


class ViewCheck:
    """Is the controller's view of each vehicle the plant's? From the commands' pose stamps/seqs,
    per-vehicle Commands and CommandBatch entries alike, against the plant's poses of either form."""

    def __init__(self, ids: tuple[str, ...]) -> None:
        self.ids = ids
        self.memory = {vid: PoseMemory() for vid in ids}
        self.batches = BatchMemory(len(ids))
        self.pending: deque[tuple[float, Command]] = deque()
        self.pending_batches: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self.bad_since: dict[str, int] = {}
        self.bad_count: dict[str, int] = {}
        self.last_bad: dict[str, tuple[int, int]] = {}
        self.index = {vid: i for i, vid in enumerate(ids)}
        self._lock = threading.Lock()

    def on_pose(self, pose: Pose) -> None:
        with self._lock:
            self.memory[pose.vehicle_id].add(pose.stamp_ns, pose.seq, round(POSE_MEMORY_S * 1e9))

    def on_pose_batch(self, stamps: np.ndarray, idx: np.ndarray, seqs: np.ndarray) -> None:
        """Entries (mission indices ``idx``) of a plant PoseBatch."""
        keep_ns = round(POSE_MEMORY_S * 1e9)
        with self._lock:
            if stamps.size and stamps.min() == stamps.max():  # a plant's batch: one instant
                self.batches.add(int(stamps[0]), idx, seqs, keep_ns)
                return
            for s in np.unique(stamps).tolist():
                sel = stamps == s
                self.batches.add(s, idx[sel], seqs[sel], keep_ns)

    def on_command(self, cmd: Command) -> None:
        if cmd.pose_stamp_ns >= 0 and not cmd.hold:  # a hold moves nothing, whatever it saw
            with self._lock:
                self.pending.append((time.monotonic(), cmd))

    def on_command_batch(self, batch: CommandBatch, entries: np.ndarray, idx: np.ndarray) -> None:
        moving = ~batch.hold[entries] & (batch.pose_stamp_ns[entries] >= 0)
        if moving.any():
            e = entries[moving]
            with self._lock:
                self.pending_batches.append((time.monotonic(), idx[moving], batch.pose_stamp_ns[e],
                                             batch.pose_seq[e]))

    def _judge_one(self, i: int, stamp_ns: int, seq: int) -> bool | None:
        """One entry: the per-vehicle poses first, then the batches; None = cannot tell yet."""
        verdict = self.memory[self.ids[i]].judge(stamp_ns, seq)
        if verdict is not True:
            match = self.batches.matches(stamp_ns, np.array([i]), np.array([seq]))
            if match is not None and match[0]:
                return True
            if verdict is None and self.batches.covers(stamp_ns):
                return False
        return verdict

    def _in_flight(self, idx: np.ndarray, stamp_ns: int) -> bool:
        """A stamp later than every pose seen of these vehicles: maybe still on its way."""
        if stamp_ns <= self.batches.latest_ns:
            return False
        return not all(self.memory[self.ids[i]].latest_ns >= stamp_ns for i in idx.tolist())

    def _judge_batch(self, idx: np.ndarray, stamps: np.ndarray, seqs: np.ndarray,
                     wait: bool) -> np.ndarray | None:
        """Per entry 1 (published), 0 (never published), -1 (cannot tell); None: wait for poses."""
        verdict = np.full(idx.size, -1, dtype=np.int8)
        for s in np.unique(stamps).tolist():
            sel = np.nonzero(stamps == s)[0]
            match = self.batches.matches(s, idx[sel], seqs[sel])
            if match is None and wait and self._in_flight(idx[sel], s):
                return None
            if match is not None:
                verdict[sel[match]] = 1
                sel = sel[~match]
            for j in sel.tolist():  # not in a batch: per-vehicle poses (a bridge's rovers)
                one = self._judge_one(int(idx[j]), s, int(seqs[j]))
                verdict[j] = -1 if one is None else int(one)
            if not wait:
                verdict[sel[verdict[sel] == -1]] = 0 if s > self.batches.latest_ns else -1
        return verdict

    def _record(self, i: int, verdict: int, stamp_ns: int, seq: int, now_ns: int) -> None:
        vid = self.ids[i]
        if verdict == 1:
            self.bad_since.pop(vid, None)
            self.bad_count.pop(vid, None)
        elif verdict == 0:
            self.bad_since.setdefault(vid, now_ns)
            self.bad_count[vid] = self.bad_count.get(vid, 0) + 1
            self.last_bad[vid] = (stamp_ns, seq)

    def _update_batches(self, now: float, now_ns: int) -> None:
        ready = now - COMMAND_CHECK_DELAY_S
        later = []
        while self.pending_batches and self.pending_batches[0][0] <= ready:
            rx, idx, stamps, seqs = item = self.pending_batches.popleft()
            verdict = self._judge_batch(idx, stamps, seqs, wait=now - rx < COMMAND_CHECK_MAX_WAIT_S)
            if verdict is None:
                later.append(item)
                continue
            if self.bad_since:  # the good news matters only to vehicles that were bad
                for j in np.nonzero(verdict == 1)[0].tolist():
                    self._record(int(idx[j]), 1, 0, 0, now_ns)
            for j in np.nonzero(verdict == 0)[0].tolist():
                self._record(int(idx[j]), 0, int(stamps[j]), int(seqs[j]), now_ns)
        self.pending_batches.extendleft(reversed(later))

    def update(self, now_ns: int) -> tuple[str, str] | None:
        """(vehicle, reason) once a vehicle's commands have come from unknown poses for too long."""
        now = time.monotonic()
        ready = now - COMMAND_CHECK_DELAY_S
        later: list[tuple[float, Command]] = []
        with self._lock:
            while self.pending and self.pending[0][0] <= ready:
                rx, cmd = self.pending.popleft()
                memory = self.memory[cmd.vehicle_id]
                i = self.index[cmd.vehicle_id]
                verdict = self._judge_one(i, cmd.pose_stamp_ns, cmd.pose_seq)
                if verdict is None and cmd.pose_stamp_ns > max(memory.latest_ns, self.batches.latest_ns) \
                        and (memory.order or self.batches.order):
                    if now - rx < COMMAND_CHECK_MAX_WAIT_S:
                        later.append((rx, cmd))
                        continue
                    verdict = False  # a pose from the future the plant never reached
                if verdict is not None:
                    self._record(i, int(verdict), cmd.pose_stamp_ns, cmd.pose_seq, now_ns)
            self.pending.extendleft(reversed(later))
            self._update_batches(now, now_ns)
        for vid, since in self.bad_since.items():
            if (now_ns - since) * 1e-9 >= DISAGREEMENT_S and self.bad_count[vid] >= 3:
                stamp_ns, seq = self.last_bad[vid]
                return vid, (f"the controller's view of {vid} disagrees with the plant: "
                             f"{self.bad_count[vid]} commands in a row computed from poses the plant "
                             f"never published (last: pose_stamp_ns {stamp_ns}, pose_seq {seq})")
        return None


class SilenceTracker:
    """Which vehicles stopped reporting: silent for VEHICLE_LOST_S while the others report.

    When every vehicle is silent at once, the plant or bridge is down (not one vehicle); after
    such an outage every vehicle gets VEHICLE_LOST_S again to report, so a bridge restart that
    brings the vehicles back one by one is not mistaken for the loss of the late ones.
    """

    def __init__(self, n: int) -> None:
        self.last_rx_ns = np.full(n, -1, dtype=np.int64)
        self.outage_end_ns = -1

    def silent(self, now_ns: int) -> np.ndarray:
        """Indices of the vehicles lost at ``now_ns`` (empty while any was never seen)."""
        rx = self.last_rx_ns
        if np.any(rx < 0):
            return np.zeros(0, dtype=np.int64)
        age_s = (now_ns - rx) * 1e-9
        if age_s.min() > 1.0:
            self.outage_end_ns = now_ns
            return np.zeros(0, dtype=np.int64)
        if self.outage_end_ns >= 0 and (now_ns - self.outage_end_ns) * 1e-9 <= VEHICLE_LOST_S:
            return np.zeros(0, dtype=np.int64)
        return np.nonzero(age_s > VEHICLE_LOST_S)[0]


class MissionNode:
    def __init__(self, svc: Service, scenario: Scenario, impairment: Impairment,
                 args: argparse.Namespace) -> None:
        self.svc, self.scenario, self.args = svc, scenario, args
        self.ids = scenario.vehicle_ids
        self.index = {v: i for i, v in enumerate(self.ids)}
        self.start_ns = 0 if args.sim_time else time.time_ns()
        # Deterministic: a restarted mission service carries on the same mission.
        mission_id = args.mission_id or mission_id_for(scenario)
        self.mission = Mission(seq=0, stamp_ns=self.start_ns, mission_id=mission_id,
                               scenario=scenario_to_dict(scenario))
        self._mission_payload = encode(self.mission)
        self.t_limit_s = args.t_limit or scenario.live.t_limit_s or scenario.simulation.t_end
        self.arrival_radius_m = scenario_arrival_radius_m(scenario)
        self.progress = Progress()
        self.state, self.reason, self.note = "running", "", ""
        self.outcome: MissionOutcome | None = None
        self.xy = np.full((len(self.ids), 2), math.nan)
        self.speed = np.full(len(self.ids), math.inf)
        self._lock = threading.Lock()
        self._mission_pub = svc.publisher(svc.keys.mission, Mission)
        self._imp_pub = svc.publisher(svc.keys.impairment, Impairment)
        self._status_pub = svc.publisher(svc.keys.mission_status, MissionStatus)
        self._outcome_pub = svc.publisher(svc.keys.mission_outcome, MissionOutcome)
        self.relay = ImpairmentRelay(svc, self.ids, impairment)
        self.view = ViewCheck(self.ids)
        self.inputs = svc.vehicle_input(self.ids)
        # The latest raw pose of every vehicle, either form (stamp -1: none yet).
        self._last = {name: np.full(len(self.ids), -1 if name.startswith("pose_") else 0,
                                    dtype=np.int64 if name.startswith("pose_") else float)
                      for name in PoseBatch.ARRAYS}
        self.silence = SilenceTracker(len(self.ids))
        self.links = LinkWatch(LINK_REPORT_MAX_AGE_S)
        self._lost_services: set[str] = set()
        svc.queryable(svc.keys.mission, self._on_query)
        svc.queryable(svc.keys.mission_poses, self._on_poses_query)
        svc.queryable(svc.keys.impairment_set, self._on_impairment_query)
        svc.subscribe(svc.keys.plant_pose_all, Pose, self._on_plant_pose)
        svc.subscribe(svc.keys.command_all, Command, self._on_command)
        svc.subscribe(svc.keys.plant_poses, PoseBatch, self._on_plant_batch)
        svc.subscribe(svc.keys.commands, CommandBatch, self._on_command_batch)
        svc.subscribe(svc.keys.link_all, LinkHealth, self._on_link)
        svc.subscribe(svc.keys.controller_status, ControllerStatus, self._on_controller_status)
        svc.subscribe(svc.keys.impairment_set, Impairment, self._on_impairment_set)
        svc.on_stop(self._on_stop)
        svc.watch_peers(self._on_peer)

    # -- inputs --------------------------------------------------------------------------------
    def _on_query(self, query) -> None:
        query.reply(self.svc.keys.mission, self._mission_payload)

    def _on_poses_query(self, query) -> None:
        """A restarted plant resumes from the poses last seen (not from the initial ones)."""
        with self._lock:
            last = {name: a.copy() for name, a in self._last.items()}
        for i in np.nonzero(last["pose_stamp_ns"] >= 0)[0].tolist():
            pose = Pose(vehicle_id=self.ids[i], seq=int(last["pose_seq"][i]),
                        stamp_ns=int(last["pose_stamp_ns"][i]), x_m=float(last["x_m"][i]),
                        y_m=float(last["y_m"][i]), theta_rad=float(last["theta_rad"][i]),
                        v_m_s=float(last["v_m_s"][i]), w_rad_s=float(last["w_rad_s"][i]))
            query.reply(self.svc.keys.mission_poses, encode(pose))

    def _on_plant_pose(self, pose: Pose, key: str, rx_ns: int) -> None:
        i = self.inputs.accept(pose, key)
        if i is None:
            return
        with self._lock:
            for name, value in (("pose_seq", pose.seq), ("pose_stamp_ns", pose.stamp_ns), ("x_m", pose.x_m),
                                ("y_m", pose.y_m), ("theta_rad", pose.theta_rad), ("v_m_s", pose.v_m_s),
                                ("w_rad_s", pose.w_rad_s)):
                self._last[name][i] = value
            self.silence.last_rx_ns[i] = self.svc.clock.now_ns()
            self.xy[i] = (pose.x_m, pose.y_m)
            self.speed[i] = math.hypot(pose.v_m_s, 0.5 * self.scenario.geometry.eta * pose.w_rad_s)
        self.view.on_pose(pose)
        self.relay.on_pose(pose)

    def _on_plant_batch(self, batch: PoseBatch, key: str, rx_ns: int) -> None:
        entries, idx = self.inputs.accept_batch(batch, key, batch.pose_stamp_ns)
        if idx.size == 0:
            return
        eta = self.scenario.geometry.eta
        with self._lock:
            for name in PoseBatch.ARRAYS:
                self._last[name][idx] = getattr(batch, name)[entries]
            self.silence.last_rx_ns[idx] = self.svc.clock.now_ns()
            self.xy[idx, 0] = batch.x_m[entries]
            self.xy[idx, 1] = batch.y_m[entries]
            self.speed[idx] = np.hypot(batch.v_m_s[entries], 0.5 * eta * batch.w_rad_s[entries])
        self.view.on_pose_batch(batch.pose_stamp_ns[entries], idx, batch.pose_seq[entries])
        self.relay.on_pose_batch(batch, entries, idx)

    def _on_command_batch(self, batch: CommandBatch, key: str, rx_ns: int) -> None:
        # As for per-vehicle commands: the view check judges the stamps itself.
        entries, idx = self.inputs.accept_batch(batch, key, batch.stamp_ns, check_stamp=False)
        if idx.size:
            self.view.on_command_batch(batch, entries, idx)

    def _on_command(self, cmd: Command, key: str, rx_ns: int) -> None:
        # Commands arrive on the controller's link, the clock on the plant's: under load this
        # process may see a command before the clock it was stamped by. The view check judges
        # the stamps itself, against the plant's poses.
        if self.inputs.accept(cmd, key, check_stamp=False) is not None:
            self.view.on_command(cmd)

    def _on_link(self, msg: LinkHealth, key: str, rx_ns: int) -> None:
        if self.inputs.accept(msg, key) is not None:
            self.links.update(msg.vehicle_id, not_controlled_reason(msg.connected, msg.mode, msg.armed),
                              self.svc.clock.now_ns())

    def _on_controller_status(self, st: ControllerStatus, key: str, rx_ns: int) -> None:
        if st.mission_id != self.mission.mission_id:
            return
        p = self.progress
        p.landmark_index = max(p.landmark_index, st.subsystem)
        p.stalled, p.held = st.stalled, st.stale
        p.last_status_ns = self.svc.clock.now_ns()

    def _apply_impairment(self, imp: Impairment) -> None:
        self.relay.set(imp)
        self.svc.log.info("impairment changed: xi=%.3f pos_sigma=%.3f m heading_sigma=%.3f rad "
                          "delay=%.1f ms jitter=%.1f ms drop=%.3f", imp.xi, imp.pos_sigma_m,
                          imp.heading_sigma_rad, imp.delay_ms, imp.jitter_ms, imp.drop_prob)
        self._publish_impairment()

    def _on_impairment_set(self, imp: Impairment, key: str, rx_ns: int) -> None:
        self._apply_impairment(imp)

    def _on_impairment_query(self, query) -> None:
        """An acknowledged change: the reply is the impairment now in force, or why not."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        result = try_decode(Impairment, payload)
        if result.msg is None:
            self.svc.rejects.add(result.key or "Impairment: rejected", result.reason)
            query.reply_err(f"rejected: {result.reason}".encode())
            return
        self._apply_impairment(result.msg)
        query.reply(self.svc.keys.impairment_set, encode(self.relay.imp))

    def _on_peer(self, service: str, instance: str, alive: bool) -> None:
        if service in ("controller", "plant", "bridge"):
            (self._lost_services.discard if self.svc.peers.get(service) else self._lost_services.add)(service)

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> int:
        svc = self.svc
        svc.running()
        svc.log.info("mission %s: %d vehicles, %d landmarks, arrival radius %.2f m", self.mission.mission_id,
                     len(self.ids), self.scenario.landmarks.shape[0], self.arrival_radius_m)
        self._mission_pub.put(self.mission)
        self._publish_impairment()
        next_slow = 0.0
        ended_at = None
        while not svc.stop.wait(0.1):
            self._evaluate()
            self._publish_status()
            now = time.monotonic()
            if now >= next_slow:
                self._mission_pub.put(replace(self.mission, seq=self._mission_pub.next_seq()))
                self._publish_impairment()
                if self.outcome is not None:
                    self._outcome_pub.put(replace(self.outcome, seq=self._outcome_pub.next_seq()))
                next_slow = now + 1.0
            if self.state != "running":
                ended_at = ended_at or now
                if self.args.exit_on_end and now - ended_at > 0.5:
                    break
        return EXIT_OK if self.state in ("running", "succeeded", "aborted") else EXIT_FAILED

    def _elapsed_s(self) -> float:
        return max(self.svc.clock.now_ns() - self.start_ns, 0) * 1e-9

    def _evaluate(self) -> None:
        if self.state != "running":
            return
        p, scn = self.progress, self.scenario
        now = self.svc.clock.now_ns()
        with self._lock:
            xy, speed = self.xy.copy(), self.speed.copy()
        self.note = self._running_note(now)
        disagreement = self.view.update(now)
        if disagreement is not None:
            self._end("failed", disagreement[1])
            return
        if np.all(np.isfinite(xy)):
            sep = min_pair_distance(xy) if len(self.ids) > 1 else math.inf
            p.min_separation_m = min(p.min_separation_m, sep)
            colliding = sep < 2.0 * scn.geometry.r_v
            if colliding and not p.in_collision:
                p.collisions += 1
            p.in_collision = colliding
            verdict = judge_arrival(xy, scn.target, self.arrival_radius_m, self.ids)
            p.distance_to_target_m = verdict.centroid_distance_m
            settled = (p.landmark_index == scn.waypoints.shape[0] and verdict.arrived and not p.held
                       and float(speed.max()) < scn.live.settle_speed_m_s)
            p.settled_since_ns = (p.settled_since_ns if p.settled_since_ns is not None else now) if settled else None
            if p.settled_since_ns is not None and (now - p.settled_since_ns) * 1e-9 >= scn.live.settle_time_s:
                self._end("succeeded", f"at rest in the target: {verdict.reason}")
                return
        silent = self._silent_vehicles(now)
        if silent:
            self._end("failed", f"vehicle {', '.join(silent)} stopped reporting (no pose for "
                                f"{VEHICLE_LOST_S:.0f} s while the others report)")
        elif p.collisions and scn.live.fail_on_collision:
            self._end("failed", f"collision: separation {p.min_separation_m:.3f} m < 2 r_V = "
                                f"{2 * scn.geometry.r_v:.3f} m")
        elif p.stalled and not p.held:
            self._end("failed", f"stalled at landmark {p.landmark_index}, "
                                f"{p.distance_to_target_m:.1f} m from the target")
        elif self._elapsed_s() > self.t_limit_s:
            why = f"; {self.note}" if self.note else ""
            self._end("failed", f"time limit {self.t_limit_s:.0f} s reached, "
                                f"{p.distance_to_target_m:.1f} m from the target{why}")

    def _running_note(self, now_ns: int) -> str:
        """What holds the swarm right now (lost services, vehicles not under control, held ones)."""
        parts = [f"{s} lost" for s in sorted(self._lost_services)]
        parts += [f"{vid} {why}" for vid, why in self.links.current(now_ns)[:4]]
        held = self.progress.held
        if held:
            shown = ", ".join(held[:4]) + (f" +{len(held) - 4}" if len(held) > 4 else "")
            parts.append(f"held: {shown}")
        return "; ".join(parts)

    def _silent_vehicles(self, now_ns: int) -> list[str]:
        with self._lock:
            return [self.ids[i] for i in self.silence.silent(now_ns)]

    def _end(self, state: str, reason: str) -> None:
        """The outcome is final: nothing after this (a peer leaving at shutdown) changes it."""
        if self.state != "running":
            return
        self.state, self.reason = state, reason
        with self._lock:
            xy = self.xy.copy()
        verdict = judge_arrival(xy, self.scenario.target, self.arrival_radius_m, self.ids)
        p = self.progress
        self.outcome = MissionOutcome(
            seq=0, stamp_ns=self.svc.clock.now_ns(), mission_id=self.mission.mission_id, state=state,
            reason=reason[:256], elapsed_s=self._elapsed_s(), vehicle_ids=self.ids,
            distance_to_target_m=tuple(d if math.isfinite(d) else -1.0 for d in verdict.distance_to_target_m),
            arrival_radius_m=self.arrival_radius_m,
            centroid_distance_m=verdict.centroid_distance_m if math.isfinite(verdict.centroid_distance_m) else -1.0,
            min_separation_m=p.min_separation_m if math.isfinite(p.min_separation_m) else -1.0,
            collisions=p.collisions, restarts=0)
        self._outcome_pub.put(replace(self.outcome, seq=self._outcome_pub.next_seq()))
        self.svc.log.info("mission %s %s: %s", self.mission.mission_id, state, reason)

    def _on_stop(self) -> None:
        """Stopped while running: the mission was aborted, and says so before the session closes."""
        if self.state == "running":
            self._end("aborted", "stopped by signal before the mission ended")
            self._publish_status()

    def _publish_status(self) -> None:
        p = self.progress
        m = int(self.scenario.landmarks.shape[0])
        sep = p.min_separation_m if math.isfinite(p.min_separation_m) else -1.0
        dist = p.distance_to_target_m if math.isfinite(p.distance_to_target_m) else 0.0
        reason = self.reason if self.state != "running" else self.note
        self._status_pub.put(MissionStatus(
            seq=self._status_pub.next_seq(), stamp_ns=self.svc.clock.now_ns(),
            mission_id=self.mission.mission_id, state=self.state, reason=reason[:256],
            landmark_index=min(p.landmark_index, m + 1), n_landmarks=m, distance_to_target_m=dist,
            min_separation_m=sep, collisions=p.collisions, stalled=p.stalled,
            elapsed_s=self._elapsed_s()))

    def _publish_impairment(self) -> None:
        imp = self.relay.imp
        self._imp_pub.put(replace(imp, seq=self._imp_pub.next_seq(), stamp_ns=self.svc.clock.now_ns()))
