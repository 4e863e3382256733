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
from typing import Protocol

from interfaces.messages import Clock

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
    """Simulated time from the plant's Clock messages; it stands still when they stop."""

    def __init__(self) -> None:
        self._t_ns = -1
        self._speedup = 1.0
        self._cond = threading.Condition()

    @property
    def started(self) -> bool:
        return self._t_ns >= 0

    @property
    def speedup(self) -> float:
        return self._speedup

    def now_ns(self) -> int:
        return max(self._t_ns, 0)

    def on_clock(self, msg: Clock, key: str = "", rx_ns: int = 0) -> None:
        with self._cond:
            if msg.stamp_ns < self._t_ns:
                LOG.warning("simulated clock went back from %d to %d ns (plant restarted?)",
                            self._t_ns, msg.stamp_ns)
            self._t_ns, self._speedup = msg.stamp_ns, msg.speedup
            self._cond.notify_all()

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        with self._cond:
            while self._t_ns < t_ns:
                if stop.is_set():
                    return False
                self._cond.wait(0.05)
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
