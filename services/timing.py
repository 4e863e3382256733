"""Waiting for a moment and measuring a rate: the two timing helpers every service loop uses."""

from __future__ import annotations

import threading
import time
from typing import Callable

COARSE_WAIT_S = 0.1  # longest single wait, so a stop is noticed within it


def sleep_until(due_ns: int, stop: threading.Event, now_ns: Callable[[], int] = time.monotonic_ns,
                fine_ns: int = 2_000_000, spin: bool = False) -> bool:
    """Wait until ``now_ns() >= due_ns``; False if ``stop`` was set first.

    Waits on ``stop`` (at most ``COARSE_WAIT_S`` at a time) until ``fine_ns`` before the moment,
    then finishes with ``time.sleep`` or, with ``spin``, a busy wait (sub-millisecond accuracy
    for the replayer's schedule, at the cost of a core for that last stretch).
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
