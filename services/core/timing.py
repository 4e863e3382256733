"""Waiting for a moment and measuring a rate: the timing helpers the service loops use.

Also what a fixed-rate loop uses to keep its ticks on time in a Python process shared with
Zenoh's callback threads: :class:`SlackCollector` (the cyclic garbage collector run between
ticks, not inside one) and :func:`raise_thread_priority` (a real-time priority for the tick
thread, opt-in).
"""

from __future__ import annotations

import gc
import os
import threading
import time
from typing import Callable

COARSE_WAIT_S = 0.1  # longest single wait, so a stop is noticed within it


def sleep_until(due_ns: int, stop: threading.Event, now_ns: Callable[[], int] = time.monotonic_ns,
                fine_ns: int = 2_000_000, spin: bool = False) -> bool:
    """Wait until ``now_ns() >= due_ns``; False if ``stop`` was set first.

    Waits on ``stop`` (at most ``COARSE_WAIT_S`` at a time) until ``fine_ns`` before the moment,
    then finishes with ``time.sleep`` or, with ``spin``, a busy wait (sub-millisecond accuracy
    for the replayer's schedule, at the cost of a core for that last stretch: keep ``fine_ns``
    small with ``spin``).
    """
    while True:
        left = due_ns - now_ns()
        if left <= 0:
            return not stop.is_set()
        if left > fine_ns:
            if stop.wait(min((left - fine_ns) * 1e-9, COARSE_WAIT_S)):
                return False
        elif not spin:
            time.sleep(left * 1e-9)


class RateMeter:
    """The rate of a growing count (ticks, poses, messages) over windows of at least ``window_s``."""

    def __init__(self, window_s: float = 1.0, now_s: Callable[[], float] = time.monotonic) -> None:
        self.window_s = window_s
        self._now = now_s
        self._t0 = now_s()
        self._n0 = 0

    def update(self, count: int) -> float | None:
        """The rate since the last window closed, if one closed now (else None)."""
        t = self._now()
        if t - self._t0 < self.window_s:
            return None
        rate = (count - self._n0) / (t - self._t0)
        self._t0, self._n0 = t, count
        return rate


class SlackCollector:
    """The cyclic garbage collector, run by a loop between its ticks instead of automatically.

    Automatic collection starts wherever an allocation crosses the gen-0 threshold, often in
    the middle of a tick (and on whichever thread allocated). :meth:`start` turns it off;
    :meth:`collect_due` then runs, at a moment the loop chooses (just after a tick published),
    the oldest generation whose count is over its threshold, as the collector itself would; it
    is cheap because start-up's objects were frozen (``gc.freeze``). :meth:`stop` restores the
    automatic collector. Every thread's allocations count, so garbage never piles up beyond one
    tick's worth while the loop runs.
    """

    def __init__(self, get_count: Callable[[], tuple[int, int, int]] = gc.get_count,
                 collect: Callable[[int], int] = gc.collect,
                 thresholds: tuple[int, int, int] | None = None) -> None:
        self._get_count, self._collect = get_count, collect
        self.thresholds = thresholds or gc.get_threshold()
        self.collections = [0, 0, 0]
        self._was_enabled = False

    def start(self) -> None:
        self._was_enabled = gc.isenabled()
        gc.disable()

    def stop(self) -> None:
        if self._was_enabled:
            gc.enable()

    def collect_due(self) -> int | None:
        """Collect the generation that is due, if any; returns it (None: nothing due)."""
        counts = self._get_count()
        for gen in (2, 1, 0):
            if counts[gen] >= self.thresholds[gen]:
                self._collect(gen)
                self.collections[gen] += 1
                return gen
        return None


def raise_thread_priority(priority: int) -> str | None:
    """Run the calling thread (only it: Linux schedules threads) under ``SCHED_FIFO`` at
    ``priority`` (1-99), so that other processes' work does not delay its wake-ups. Returns
    why it could not (no such policy here, no permission), None once done."""
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_FIFO is not available on this platform"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        return f"SCHED_FIFO priority {priority} refused: {exc}"
    return None
