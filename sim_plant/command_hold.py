"""The plant's command rules, written once: newer-than, too old, the clamp, the timeout.

Every plant applies them the same way, the live ones (``services.plant.port.PlantPort``, for
every backend) and the offline sampled simulator: a command older than the one held is a late
duplicate and ignored; a moving command already older on arrival (``rx_ns - stamp_ns``) than
``max_age_ns`` is not taken, though a hold always is. Live, ``max_age_ns`` is the safety
layer's lag (``safety.lag_s``: the layer certifies each command to act within that of its
stamp, from where the vehicles were then; a command that comes later starts from a state the
layer never checked). A command beyond ``|v| <= v_max``, ``|w| <= w_max`` is clamped (and
counted), as a motor controller would; a command lapses ``timeout_ns`` after it was *received*,
on the plant's clock, as ArduPilot's GUID_TIMEOUT counts; it is *fresh* while it is within
``max_age_ns`` of its stamp (a backend whose vehicles keep a target on their own sends it only
while fresh, see :meth:`CommandHold.fresh`). Pure: times are passed in (ns), no lock (the port
holds its own).
"""

from __future__ import annotations

import numpy as np

# Why a vehicle is (not) driving: the ``state`` of what is in force.
DRIVING, NO_COMMAND, TIMED_OUT, HOLDING = 0, 1, 2, 3
STATE_NAMES = {DRIVING: "", NO_COMMAND: "no command", TIMED_OUT: "command timeout", HOLDING: "hold"}
_NEVER = np.iinfo(np.int64).min // 2


class CommandHold:
    """The latest command of each of ``n`` vehicles, checked, clamped and timed out."""

    def __init__(self, n: int, *, v_max_m_s: float, w_max_rad_s: float, timeout_ns: int,
                 max_age_ns: int | None = None) -> None:
        """``max_age_ns``: the oldest a moving command may be on arrival and still be taken (None:
        the timeout). Live it is the safety layer's lag, plus the bound on the clocks' offset
        where the stamps are another machine's clock."""
        max_age_ns = timeout_ns if max_age_ns is None else max_age_ns
        if not (v_max_m_s > 0 and w_max_rad_s > 0 and timeout_ns > 0 and max_age_ns >= 0):
            raise ValueError(f"v_max_m_s = {v_max_m_s}, w_max_rad_s = {w_max_rad_s}, timeout_ns = {timeout_ns}, "
                             f"max_age_ns = {max_age_ns}: the first three must be > 0, max_age_ns >= 0")
        self.v_max, self.w_max, self.timeout_ns = float(v_max_m_s), float(w_max_rad_s), int(timeout_ns)
        self.max_age_ns = int(max_age_ns)
        self.v = np.zeros(n)
        self.w = np.zeros(n)
        self.hold = np.zeros(n, dtype=bool)
        self.rx_ns = np.full(n, _NEVER, dtype=np.int64)  # receipt, plant clock
        self.stamp_ns = np.full(n, -1, dtype=np.int64)  # the newest command's stamp; -1: none yet
        self.seq = np.full(n, -1, dtype=np.int64)  # its message's seq
        self.form = np.full(n, -1, dtype=np.int8)  # its message's form: 0 per vehicle, 1 swarm-wide
        self.clamped = 0  # commands that asked for more than the limits

    @property
    def n(self) -> int:
        return int(self.v.shape[0])

    def clamp(self, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The velocities within the limits."""
        return np.clip(v, -self.v_max, self.v_max), np.clip(w, -self.w_max, self.w_max)

    def too_old(self, stamp_ns: int, rx_ns: int) -> bool:
        """Whether a command stamped ``stamp_ns`` is too old to take when received at ``rx_ns``
        (unless it holds)."""
        return rx_ns - stamp_ns > self.max_age_ns

    def refused_as_too_old(self, stamp_ns: int, rx_ns: int, hold: np.ndarray) -> np.ndarray:
        """Which entries of a batch stamped ``stamp_ns``, received at ``rx_ns``, the too-old rule
        refuses: the moving ones of a batch too old (a hold is always taken)."""
        return ~hold if self.too_old(stamp_ns, rx_ns) else np.zeros(hold.shape, dtype=bool)

    def take(self, j: np.ndarray, v: np.ndarray, w: np.ndarray, hold: np.ndarray, stamp_ns: int,
             rx_ns: int, *, seq: int = -1, form: int = 1, mask: np.ndarray | None = None) -> np.ndarray:
        """Hold the commands of vehicles ``j`` (distinct) stamped ``stamp_ns``, received at
        ``rx_ns``: those of ``mask`` (a receiver's order rules), by default those not older than
        the one held; of these, only the holds if the batch is too old. The mask of those clamped
        (among ``j``)."""
        newer = stamp_ns >= self.stamp_ns[j] if mask is None else mask
        newer = newer & ~self.refused_as_too_old(stamp_ns, rx_ns, hold)
        vc, wc = self.clamp(v, w)
        clamped = newer & ((vc != v) | (wc != w))
        j = j[newer]
        self.v[j], self.w[j], self.hold[j] = vc[newer], wc[newer], hold[newer]
        self.rx_ns[j] = rx_ns
        self.stamp_ns[j] = stamp_ns
        self.seq[j], self.form[j] = seq, form
        self.clamped += int(np.count_nonzero(clamped))
        return clamped

    def take_one(self, j: int, v: float, w: float, hold: bool, stamp_ns: int, rx_ns: int, *, seq: int = -1,
                 form: int = 0, accept: bool | None = None) -> bool | None:
        """:meth:`take` for one vehicle, in scalars (n messages a tick): None if not taken (by
        ``accept``, by default: a newer command is held; or too old), else whether this one was
        clamped."""
        if not (stamp_ns >= self.stamp_ns[j] if accept is None else accept):
            return None
        if not hold and self.too_old(stamp_ns, rx_ns):
            return None
        vc = min(max(v, -self.v_max), self.v_max)
        wc = min(max(w, -self.w_max), self.w_max)
        self.v[j], self.w[j], self.hold[j] = vc, wc, hold
        self.rx_ns[j] = rx_ns
        self.stamp_ns[j] = stamp_ns
        self.seq[j], self.form[j] = seq, form
        clamped = vc != v or wc != w
        self.clamped += clamped
        return clamped

    def in_force(self, now_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(v_m_s, w_rad_s, state)`` at ``now_ns``: zero velocity wherever ``state`` (int8) is
        not DRIVING (no command yet, timed out, or holding)."""
        state = np.where(self.stamp_ns < 0, NO_COMMAND,
                         np.where(now_ns - self.rx_ns > self.timeout_ns, TIMED_OUT,
                                  np.where(self.hold, HOLDING, DRIVING))).astype(np.int8)
        driving = state == DRIVING
        return np.where(driving, self.v, 0.0), np.where(driving, self.w, 0.0), state

    def fresh(self, now_ns: int) -> np.ndarray:
        """(n,) bool: the command held is still within ``max_age_ns`` of its stamp at ``now_ns``,
        so it may still be (re)sent to a vehicle that keeps a target on its own (a rover drives
        on a target for its GUID_TIMEOUT after it received it: re-sent later, it would drive on
        past what the safety layer assumed). A hold is always fresh: stopping is always safe."""
        return (self.stamp_ns >= 0) & (self.hold | (now_ns - self.stamp_ns <= self.max_age_ns))
