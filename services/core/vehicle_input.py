"""What a service accepts on a per-vehicle key: well-formed is not the same as right.

The codec has already checked the payload (types, ranges, NaN). This adds the checks that need
the mission and the clock, in one place for every consumer of poses and commands:

- ``unknown vehicle``: the id is not in the mission;
- ``key/payload mismatch``: the key names one vehicle and the payload another
  (``plant/A/pose`` carrying ``vehicle_id = B``);
- ``stamp from the future``: the stamp is ahead of the receiver's clock by more than the
  tolerance. Such a message would otherwise be latched as the newest and shadow every real one.
  In wall time across machines this needs clocks synchronised well within the tolerance.

Each rejection is counted in the service's :class:`RejectCounter` under ``<Type>: <reason>``.
A swarm-wide message (PoseBatch, CommandBatch) names no vehicle in its key; its entries are
checked the same way with whole-array operations (:meth:`VehicleInput.accept_batch`): the
entries that fail are dropped and counted, the others are used.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from interfaces.codec import RejectCounter
from interfaces.keys import Keys

from services.core.link_watch import LINK_REPORT_MAX_AGE_S, LinkWatch, not_controlled_reason  # noqa: F401 (re-exported)

DEFAULT_FUTURE_TOLERANCE_S = 1.0


class VehicleMessage(Protocol):
    @property
    def vehicle_id(self) -> str: ...
    @property
    def stamp_ns(self) -> int: ...


class BatchMessage(Protocol):
    @property
    def vehicle_ids(self) -> tuple[str, ...]: ...


class VehicleInput:
    """Checks per-vehicle messages against the mission's ids, their key and the clock."""

    def __init__(self, ids: tuple[str, ...], keys: Keys, rejects: RejectCounter,
                 now_ns: Callable[[], int], future_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S,
                 clock_rate: Callable[[], float] = lambda: 1.0) -> None:
        """``future_tolerance_s`` is wall time: on a simulated clock it is scaled by the clock's
        rate (``clock_rate()``: simulated s per wall s), as a busy receiver lags by wall time."""
        self.index = {vid: i for i, vid in enumerate(ids)}
        self.keys = keys
        self.rejects = rejects
        self.now_ns = now_ns
        self.clock_rate = clock_rate
        self.tolerance_s = future_tolerance_s
        # The last batch's ids and their mission indices: a plant sends the same ids every time.
        self._last_ids: tuple[tuple[str, ...], np.ndarray] = ((), np.zeros(0, dtype=np.int64))

    def _indices(self, ids: tuple[str, ...]) -> np.ndarray:
        last_ids, last_idx = self._last_ids
        if ids == last_ids:
            return last_idx
        idx = np.fromiter((self.index.get(v, -1) for v in ids), dtype=np.int64, count=len(ids))
        self._last_ids = (ids, idx)  # one assignment: safe for concurrent callback threads
        return idx

    def accept_batch(self, msg: "BatchMessage", key: str, stamps_ns: np.ndarray | int, *,
                     check_stamp: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(entries kept, their mission indices) of a swarm-wide message on ``key``; ``stamps_ns``
        are the entries' stamps (or one for all) for the future check, skipped with
        ``check_stamp=False``."""
        kind = type(msg).__name__
        idx = self._indices(msg.vehicle_ids)
        keep = idx >= 0
        if not keep.all():
            unknown = [msg.vehicle_ids[i] for i in np.nonzero(~keep)[0][:3]]
            self.rejects.add(f"{kind}: unknown vehicle", f"{key}: {int(np.count_nonzero(~keep))} entries for "
                                                        f"vehicles not in the mission, e.g. {unknown}")
        now = self.now_ns()
        if check_stamp and now >= 0:
            tolerance_s = self.tolerance_s * max(self.clock_rate(), 1.0)
            ahead = np.asarray(stamps_ns, dtype=np.int64) - now > round(tolerance_s * 1e9)
            if ahead.any():
                ahead = np.broadcast_to(ahead, keep.shape)
                i = int(np.argmax(ahead))
                stamp = int(np.broadcast_to(stamps_ns, keep.shape)[i])
                self.rejects.add(f"{kind}: stamp from the future",
                                 f"{key}: {int(np.count_nonzero(ahead))} entries stamped more than "
                                 f"{tolerance_s:.3f} s ahead of the clock, e.g. {msg.vehicle_ids[i]!r} at "
                                 f"{stamp} ({(stamp - now) * 1e-9:.3f} s ahead)")
                keep = keep & ~ahead
        entries = np.nonzero(keep)[0]
        return entries, idx[entries]

    def accept(self, msg: VehicleMessage, key: str, *, check_stamp: bool = True) -> int | None:
        """The vehicle's index in the mission if ``msg`` on ``key`` is acceptable, else None.
        ``check_stamp=False`` skips the future check (for a consumer that judges stamps itself)."""
        kind = type(msg).__name__
        i = self.index.get(msg.vehicle_id)
        if i is None:
            self.rejects.add(f"{kind}: unknown vehicle", f"{key}: vehicle_id {msg.vehicle_id!r} not in the mission")
            return None
        try:
            key_vid = self.keys.vehicle_id_from_key(key)
        except ValueError:
            key_vid = None
        if key_vid != msg.vehicle_id:
            self.rejects.add(f"{kind}: key/payload mismatch",
                             f"{key}: key names {key_vid!r}, payload vehicle_id {msg.vehicle_id!r}")
            return None
        now = self.now_ns()
        ahead_ns = msg.stamp_ns - now
        if check_stamp and now >= 0 and ahead_ns > 0:  # now < 0: no clock yet to compare with
            tolerance_s = self.tolerance_s * max(self.clock_rate(), 1.0)
            if ahead_ns * 1e-9 > tolerance_s:
                self.rejects.add(f"{kind}: stamp from the future",
                                 f"{key}: stamp_ns {msg.stamp_ns} is {ahead_ns * 1e-9:.3f} s ahead of the "
                                 f"clock (tolerance {tolerance_s:.3f} s)")
                return None
        return i
