"""Is the controller's view of each vehicle the plant's? The mission's check of every command.

Each command names the pose it was computed from (``pose_stamp_ns``, ``pose_seq``); the plant's
poses are remembered for a bounded time, per vehicle (:class:`PoseMemory`, per-vehicle Poses)
and per instant over the whole swarm (:class:`BatchMemory`, PoseBatches, judged with array
lookups). A controller whose commands for a vehicle come from poses the plant never published
fails the mission, naming the vehicle.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from interfaces.messages import Command, CommandBatch, Pose

# Commands are checked against the plant's poses this long (wall s) after they arrive, and once
# the mission has seen the plant's poses up to the one the command names (they come over another
# link, which a busy machine can delay): a pose still in flight is not one never published.
COMMAND_CHECK_DELAY_S = 0.3
# A command naming a pose later than any the plant published while the plant's poses kept coming
# in for this long (wall s) after it: never published. (Counted from what arrived, not from the
# clock: a mission that was itself stalled has seen no poses since, and cannot tell yet.)
COMMAND_CHECK_MAX_WAIT_S = 5.0
# Poses of the plant kept per vehicle for that check (mission clock s).
POSE_MEMORY_S = 10.0
# Commands from poses the plant never published, for this long (mission clock s): a failure.
DISAGREEMENT_S = 1.0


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
    """The pose seqs of each PoseBatch stamp the plant published, over all vehicles, for a
    bounded time: a command batch is judged with array lookups, not per vehicle.

    Per stamp, each vehicle's lowest and highest seq. A plant numbers each vehicle's poses one
    by one, so the seqs it publishes at one stamp are a run: a paused plant re-sends its stamp
    for as long as the controller takes to start (hundreds of times on a busy machine), and every
    one of those poses stays known, in two rows whatever their number."""

    _NONE = np.iinfo(np.int64).max  # lo of a vehicle not in any batch of a stamp (hi: -2)

    def __init__(self, n: int) -> None:
        self.n = n
        self.rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.order: deque[int] = deque()

    def add(self, stamp_ns: int, idx: np.ndarray, seqs: np.ndarray, keep_ns: int) -> None:
        got = self.rows.get(stamp_ns)
        if got is None:
            got = self.rows[stamp_ns] = (np.full(self.n, self._NONE, dtype=np.int64),
                                         np.full(self.n, -2, dtype=np.int64))
            self.order.append(stamp_ns)
        lo, hi = got
        lo[idx] = np.minimum(lo[idx], seqs)
        hi[idx] = np.maximum(hi[idx], seqs)
        while self.order and self.order[0] < stamp_ns - keep_ns:
            self.rows.pop(self.order.popleft(), None)

    def covers(self, stamp_ns: int) -> bool:
        return bool(self.order) and self.order[0] <= stamp_ns <= self.latest_ns

    @property
    def latest_ns(self) -> int:
        return max(self.order[-1], self.order[0]) if self.order else -1

    def matches(self, stamp_ns: int, idx: np.ndarray, seqs: np.ndarray) -> np.ndarray | None:
        """Per entry: published with this stamp and seq; None when no batch had this stamp."""
        got = self.rows.get(stamp_ns)
        if got is None:
            return None
        lo, hi = got
        return (lo[idx] <= seqs) & (seqs <= hi[idx])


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
        self.last_pose_rx = -1e18  # monotonic s of the latest plant pose taken in

    def on_pose(self, pose: Pose) -> None:
        with self._lock:
            self.last_pose_rx = time.monotonic()
            self.memory[pose.vehicle_id].add(pose.stamp_ns, pose.seq, round(POSE_MEMORY_S * 1e9))

    def on_pose_batch(self, stamps: np.ndarray, idx: np.ndarray, seqs: np.ndarray) -> None:
        """Entries (mission indices ``idx``) of a plant PoseBatch."""
        keep_ns = round(POSE_MEMORY_S * 1e9)
        with self._lock:
            self.last_pose_rx = time.monotonic()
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

    def _may_be_in_flight(self, rx: float) -> bool:
        """Whether a pose later than all seen, named by a command that arrived at ``rx``, may
        still come: unless the plant's poses went on arriving for the whole wait after it."""
        return self.last_pose_rx - rx < COMMAND_CHECK_MAX_WAIT_S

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
            verdict = self._judge_batch(idx, stamps, seqs, wait=self._may_be_in_flight(rx))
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
                    if self._may_be_in_flight(rx):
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
