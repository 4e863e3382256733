"""Clocks of a service: wall time, the plant's simulated time, and the fixed-rate tick timer.

Clock domain: with ``--sim-time`` a service follows the plant's ``Clock`` messages (like ROS's
``use_sim_time``): rates and timeouts are in simulated time and stamps are simulated ns.
Otherwise stamps are wall ``time.time_ns()``. A tick falls on the same grid in every process.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

from interfaces.codec import RejectCounter
from interfaces.messages import Clock

from services.core.clock_check import ClockGate
from services.core.timing import sleep_until

LOG = logging.getLogger("lbcs")


class ClockSource(Protocol):
    def now_ns(self) -> int: ...

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        """Block until now_ns() >= t_ns; False if ``stop`` was set first."""
        ...


class WallClock:
    def now_ns(self) -> int:
        return time.time_ns()

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        return sleep_until(t_ns, stop, time.time_ns)


class SimClock:
    """Simulated time from the plant's Clock messages; it stands still when they stop.

    Each Clock is judged by a :class:`ClockGate` (one owner plant, a plausible continuation);
    a rejected one is counted in ``rejects`` under its reason and changes nothing."""

    def __init__(self, rejects: RejectCounter | None = None, gate: ClockGate | None = None,
                 wall_s: Callable[[], float] = time.monotonic) -> None:
        self._t_ns = -1
        self._speedup = 1.0
        self._paused = False
        self._cond = threading.Condition()
        self.gate = gate or ClockGate()
        self.rejects = rejects or RejectCounter(LOG)
        self._wall_s = wall_s
        self.on_wait: Callable[[], None] = lambda: None  # called while waiting (the watchdog's beat)

    @property
    def started(self) -> bool:
        return self._t_ns >= 0

    @property
    def speedup(self) -> float:
        return self._speedup

    @property
    def paused(self) -> bool:
        """The last accepted Clock said simulated time is frozen (a plant waiting at t = 0)."""
        return self._paused

    def now_ns(self) -> int:
        return max(self._t_ns, 0)

    def on_token(self, instance: str, alive: bool) -> None:
        with self._cond:
            self.gate.on_token(instance, alive)

    def on_clock(self, msg: Clock, key: str = "", rx_ns: int = 0) -> None:
        with self._cond:
            verdict = self.gate.offer(msg.instance, msg.stamp_ns, msg.speedup, self._wall_s())
            if not verdict.accepted:
                self.rejects.add(verdict.reason, f"{key}: {verdict.detail}", warn=not verdict.expected)
                if verdict.expected:
                    LOG.debug("clock: set aside, %s", verdict.detail)
                return
            if verdict.restarted:
                LOG.warning("the plant restarted: following the clock of %s from %.3f s (was %.3f s)",
                            msg.instance, msg.stamp_ns * 1e-9, self._t_ns * 1e-9)
            # Time never goes back for a receiver: a restarted plant behind it is waited for.
            self._t_ns, self._speedup = max(self._t_ns, msg.stamp_ns), msg.speedup
            self._paused = bool(msg.paused)
            self._cond.notify_all()

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        while True:
            with self._cond:
                if self._t_ns >= t_ns:
                    break
                if stop.is_set():
                    return False
                self._cond.wait(0.05)
            self.on_wait()  # outside the lock: it may publish, and Clocks must keep coming in
        return not stop.is_set()

    def wait_started(self, stop: threading.Event, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._t_ns < 0 and not stop.is_set() and time.monotonic() < deadline:
                self._cond.wait(0.05)
        return self._t_ns >= 0


@dataclass
class Tick:
    index: int
    scheduled_ns: int
    lateness_ns: int
    skipped: int  # ticks skipped just before this one


class TickTimer:
    """Fixed-rate ticks on a clock. On overrun the missed ticks are skipped, never burst."""

    def __init__(self, clock: ClockSource, period_ns: int, offset_ns: int = 0) -> None:
        """Ticks at k * period + offset of the clock: on the same grid in every process."""
        self.clock = clock
        self.period_ns = int(period_ns)
        self.offset_ns = int(offset_ns)
        self._next_index = -(-(clock.now_ns() - self.offset_ns) // self.period_ns)
        self.missed = 0

    def _at(self, index: int) -> int:
        return index * self.period_ns + self.offset_ns

    def wait(self, stop: threading.Event) -> Tick | None:
        index = self._next_index
        if not self.clock.wait_until(self._at(index), stop):
            return None
        now = self.clock.now_ns()
        behind = (now - self._at(index)) // self.period_ns
        skipped = 0
        if behind >= 1:  # a whole period late: drop the ticks we cannot make up
            skipped = int(behind)
            index += skipped
            self.missed += skipped
        self._next_index = index + 1
        return Tick(index, self._at(index), now - self._at(index), skipped)
