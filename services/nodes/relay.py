"""The mission's impairment relay: the pose path plant -> controller with drops, noise and delay.

Per-vehicle poses go from ``plant/<id>/pose`` to ``vehicle/<id>/pose``; swarm-wide batches from
``plant/poses`` to ``vehicle/poses``, with the impairments drawn per vehicle inside a batch
(whole-array draws): a dropped entry is left out, and a delayed batch is released in parts,
each part holding the entries due at one instant. Stamps and seqs stay the plant's, so a
command names the pose it used. Delays are in the service clock.
"""

from __future__ import annotations

import heapq
import threading
from dataclasses import dataclass, replace

import numpy as np

from interfaces.messages import Impairment, Pose, PoseBatch
from interfaces.session import Publisher


@dataclass
class _Delayed:
    """The entries of one batch still to be released (mission order ids, due times)."""

    due_ns: np.ndarray
    ids: np.ndarray  # object array of vehicle ids
    arrays: dict[str, np.ndarray]


class ImpairmentRelay:
    """Pose path plant -> controller: drop, add noise, delay (with jitter), in the service clock."""

    def __init__(self, svc, ids: tuple[str, ...], impairment: Impairment) -> None:
        self.svc = svc
        self.ids = np.array(ids, dtype=object)
        self._pubs: dict[str, Publisher[Pose]] = {}  # per-vehicle, made on first use
        self._batch_pub = svc.publisher(svc.keys.poses, PoseBatch)
        self.set(impairment)
        self._heap: list[tuple[int, int, Pose]] = []
        self._delayed: list[_Delayed] = []
        self._order = 0
        self._cond = threading.Condition()
        self.relayed = self.dropped = 0
        threading.Thread(target=self._release_loop, name="pose-delay", daemon=True).start()

    def set(self, imp: Impairment) -> None:
        self.imp = imp
        self.rng = np.random.default_rng(imp.seed)

    def on_pose(self, pose: Pose) -> None:
        imp, rng = self.imp, self.rng
        if not imp.pose_path_impaired:
            return  # the controller reads the plant's poses directly
        if imp.drop_prob > 0.0 and rng.random() < imp.drop_prob:
            self.dropped += 1
            return
        if imp.pos_sigma_m > 0.0 or imp.heading_sigma_rad > 0.0:
            dx, dy = rng.normal(0.0, imp.pos_sigma_m, 2) if imp.pos_sigma_m > 0 else (0.0, 0.0)
            dth = rng.normal(0.0, imp.heading_sigma_rad) if imp.heading_sigma_rad > 0 else 0.0
            pose = replace(pose, x_m=pose.x_m + float(dx), y_m=pose.y_m + float(dy),
                           theta_rad=pose.theta_rad + float(dth))
        delay_ms = imp.delay_ms + (abs(rng.normal(0.0, imp.jitter_ms)) if imp.jitter_ms > 0 else 0.0)
        if delay_ms <= 0.0:
            self._send(pose)
            return
        due = self.svc.clock.now_ns() + round(delay_ms * 1e6)
        with self._cond:
            heapq.heappush(self._heap, (due, self._order, pose))
            self._order += 1
            self._cond.notify()

    def on_pose_batch(self, batch: PoseBatch, entries: np.ndarray, idx: np.ndarray) -> None:
        """The ``entries`` of ``batch`` (mission indices ``idx``), impaired per vehicle."""
        imp, rng = self.imp, self.rng
        if not imp.pose_path_impaired or idx.size == 0:
            return
        if imp.drop_prob > 0.0:
            kept = rng.random(idx.size) >= imp.drop_prob
            self.dropped += int(idx.size - np.count_nonzero(kept))
            entries, idx = entries[kept], idx[kept]
        k = idx.size
        arrays = {name: getattr(batch, name)[entries] for name in PoseBatch.ARRAYS}
        if imp.pos_sigma_m > 0.0:
            arrays["x_m"] = arrays["x_m"] + rng.normal(0.0, imp.pos_sigma_m, k)
            arrays["y_m"] = arrays["y_m"] + rng.normal(0.0, imp.pos_sigma_m, k)
        if imp.heading_sigma_rad > 0.0:
            arrays["theta_rad"] = arrays["theta_rad"] + rng.normal(0.0, imp.heading_sigma_rad, k)
        delay_ms = np.full(k, imp.delay_ms)
        if imp.jitter_ms > 0:
            delay_ms += np.abs(rng.normal(0.0, imp.jitter_ms, k))
        part = _Delayed(self.svc.clock.now_ns() + np.round(delay_ms * 1e6).astype(np.int64), self.ids[idx], arrays)
        if k == 0:  # every entry dropped: nothing to hold (an empty part would have no due time)
            return
        if delay_ms.max() <= 0.0:
            self._send_part(part, np.ones(k, dtype=bool))
            return
        with self._cond:
            self._delayed.append(part)
            self._cond.notify()

    def _send(self, pose: Pose) -> None:
        pub = self._pubs.get(pose.vehicle_id)
        if pub is None:
            pub = self._pubs[pose.vehicle_id] = self.svc.publisher(self.svc.keys.pose(pose.vehicle_id), Pose)
        pub.put(pose)  # stamp and seq stay the plant's: commands name the pose they used
        self.relayed += 1

    def _send_part(self, part: _Delayed, due: np.ndarray) -> None:
        a = {name: v[due] for name, v in part.arrays.items()}
        if not a["pose_seq"].size:
            return
        pub = self._batch_pub
        stamp = max(int(a["pose_stamp_ns"].max()), self.svc.clock.now_ns())
        pub.publish(stamp_ns=stamp, vehicle_ids=tuple(part.ids[due]), **a)
        self.relayed += int(a["pose_seq"].size)

    def _next_due(self) -> int | None:
        dues = [self._heap[0][0]] if self._heap else []
        dues += [int(p.due_ns.min()) for p in self._delayed]
        return min(dues) if dues else None

    def _release_loop(self) -> None:
        stop = self.svc.stop
        while not stop.is_set():
            with self._cond:
                while self._next_due() is None and not stop.is_set():
                    self._cond.wait(0.1)
                if stop.is_set():
                    return
                due = self._next_due()
            if not self.svc.clock.wait_until(due, stop):
                return
            with self._cond:
                ready, parts = [], []
                now = self.svc.clock.now_ns()
                while self._heap and self._heap[0][0] <= now:
                    ready.append(heapq.heappop(self._heap)[2])
                for p in self._delayed:
                    parts.append((p, p.due_ns <= now))
                self._delayed = [_Delayed(p.due_ns[~d], p.ids[~d], {k: v[~d] for k, v in p.arrays.items()})
                                 for p, d in parts if not d.all()]
            for pose in ready:
                self._send(pose)
            for p, d in parts:
                if d.any():
                    self._send_part(p, d)
