"""What a service accepts on a per-vehicle key: well-formed is not the same as right.

The codec has already checked the payload (types, ranges, NaN). This adds the checks that need
the mission and the clock, in one place for every consumer of poses and commands:

- ``unknown vehicle``: the id is not in the mission;
- ``key/payload mismatch``: the key names one vehicle and the payload another
  (``plant/A/pose`` carrying ``vehicle_id = B``);
- ``stamp from the future``: the stamp is ahead of the receiver's clock by more than the
  tolerance. Such a message would otherwise be latched as the newest and shadow every real one.
  In wall time across machines this needs clocks synchronised well within the tolerance.

Then, against what the receiver already holds for that vehicle (:func:`order_codes`):

- ``stale``: stamped before the pose (or command) held in the same form: a late, replayed or
  reordered message. An older one in the *other* form is a late copy (a plant publishing both
  forms, whose per-vehicle pose of one instant arrives after its next batch): not taken, and not
  counted either, since nothing about it is wrong;
- ``duplicate``: the same stamp, values and seq again, in the same form (a byte-identical
  replay). The same pose with a new seq (a paused plant re-sending its frozen instant) or in
  the other form (a plant publishing both a batch and per-vehicle poses) is what such a plant
  does: taken (its seq is the one a command names), not counted;
- ``conflict``: the same stamp and different values: one vehicle cannot be in two places at one
  instant, so the second is refused (the first stays; a forgery that comes first still meets
  the mission's check against the plant's poses).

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

from services.core.link_watch import (  # noqa: F401 (re-exported)
    LINK_OWNER_SERVICE, LINK_REPORT_MAX_AGE_S, LinkOwners, LinkWatch, not_controlled_reason,
)

DEFAULT_FUTURE_TOLERANCE_S = 1.0


# order_codes: what a message is against the one held for its vehicle.
NEWER, STALE, DUPLICATE, CONFLICT, SAME_AGAIN, LATE_COPY = 0, 1, 2, 3, 4, 5
ORDER_REASONS = {STALE: "stale", DUPLICATE: "duplicate", CONFLICT: "conflict"}


def taken(codes: np.ndarray) -> np.ndarray:
    """The entries a receiver takes: newer ones, and the same pose again (a re-send)."""
    return (codes == NEWER) | (codes == SAME_AGAIN)


def order_codes(held_stamp: np.ndarray, held_values: tuple[np.ndarray, ...], held_seq: np.ndarray,
                held_form: np.ndarray, stamp: np.ndarray, values: tuple[np.ndarray, ...], seq: np.ndarray | int,
                form: int) -> np.ndarray:
    """Per entry, NEWER or SAME_AGAIN (take it: :func:`taken`), STALE, DUPLICATE, CONFLICT or
    LATE_COPY (older, in the other form: not taken, not counted).

    ``held_*`` describe what is held for each entry's vehicle (stamp -1: nothing), ``values``
    the fields compared at equal stamps, ``seq`` the publisher's sequence number of the entry and
    ``form`` 0 for a per-vehicle message, 1 for a swarm-wide one. At an equal stamp: other values
    are a CONFLICT; the same values with the same seq in the same form a DUPLICATE (a replay);
    the same values otherwise SAME_AGAIN, taken as before, uncounted: a plant paused at one
    instant re-sends it with a new seq (and a command names the latest), a plant publishing both
    forms sends each pose twice."""
    codes = np.where(stamp > held_stamp, NEWER, np.where(held_form == form, STALE, LATE_COPY)).astype(np.int8)
    same = stamp == held_stamp
    if same.any():
        equal = np.ones(stamp.shape, dtype=bool)
        for a, b in zip(held_values, values):
            equal &= a == b
        codes[same & ~equal] = CONFLICT
        again = same & equal
        replayed = again & (held_seq == seq) & (held_form == form)
        codes[again] = SAME_AGAIN
        codes[replayed] = DUPLICATE
    return codes


def order_code(held_stamp: int, held_values: tuple, held_seq: int, held_form: int, stamp: int, values: tuple,
               seq: int, form: int) -> int:
    """:func:`order_codes` for one message, in scalars (the per-vehicle path)."""
    if stamp > held_stamp:
        return NEWER
    if stamp < held_stamp:
        return STALE if held_form == form else LATE_COPY
    if held_values != values:
        return CONFLICT
    return DUPLICATE if held_seq == seq and held_form == form else SAME_AGAIN


def count_order(rejects: RejectCounter, kind: str, codes: np.ndarray, key: str, ids: tuple[str, ...],
                entries: np.ndarray) -> None:
    """Count the stale, duplicate and conflicting entries of one message (one count per reason
    and message); ``codes[k]`` belongs to ``ids[entries[k]]``."""
    for code, reason in ORDER_REASONS.items():
        hit = codes == code
        if hit.any():
            vid = ids[int(entries[int(np.argmax(hit))])]
            rejects.add(f"{kind}: {reason}", f"{key}: {int(np.count_nonzero(hit))} entries {reason}, e.g. {vid!r}")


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
            tolerance_s = self.clock_tolerance_s()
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

    def clock_tolerance_s(self) -> float:
        """The stamp tolerance now, in the receiver's clock (the wall tolerance times its rate)."""
        return self.tolerance_s * max(self.clock_rate(), 1.0)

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
            tolerance_s = self.clock_tolerance_s()
            if ahead_ns * 1e-9 > tolerance_s:
                self.rejects.add(f"{kind}: stamp from the future",
                                 f"{key}: stamp_ns {msg.stamp_ns} is {ahead_ns * 1e-9:.3f} s ahead of the "
                                 f"clock (tolerance {tolerance_s:.3f} s)")
                return None
        return i
