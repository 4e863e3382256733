"""The tick timer and the adaptive tick offset, on a fake clock."""

from __future__ import annotations

import threading

from services.nodes.controller import ArrivalLag
from services.core.service import TickTimer


class FakeClock:
    def __init__(self, t_ns: int = 0) -> None:
        self.t_ns = t_ns

    def now_ns(self) -> int:
        return self.t_ns

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        self.t_ns = max(self.t_ns, t_ns)  # time jumps to the deadline
        return not stop.is_set()


def test_ticks_fall_on_the_grid_plus_the_offset():
    clock = FakeClock(1_234_567)
    timer = TickTimer(clock, 50_000_000, offset_ns=3_000_000)
    ticks = [timer.wait(threading.Event()) for _ in range(4)]
    assert [t.scheduled_ns for t in ticks] == [3_000_000, 53_000_000, 103_000_000, 153_000_000]
    assert all(t.lateness_ns == 0 and t.skipped == 0 for t in ticks)


def test_an_overrun_skips_the_missed_ticks_and_never_bursts():
    clock = FakeClock(0)
    timer = TickTimer(clock, 10_000_000)
    stop = threading.Event()
    assert timer.wait(stop).index == 0
    clock.t_ns = 35_500_000  # the tick took 35.5 ms: ticks 1, 2 and 3 are due or past
    tick = timer.wait(stop)
    assert tick.index == 3 and tick.skipped == 2 and timer.missed == 2
    assert tick.lateness_ns == 5_500_000
    assert timer.wait(stop).index == 4  # next on the grid, not a burst of the skipped ones


def test_a_set_stop_ends_the_wait():
    stop = threading.Event()
    stop.set()
    assert TickTimer(FakeClock(), 10_000_000).wait(stop) is None


def test_adaptive_offset_follows_the_arrival_lag_within_bounds():
    lag = ArrivalLag(size=100)
    assert lag.offset_ns(20_000_000) is None  # not enough samples yet
    for k in range(100):
        lag.add(1_000_000 + 10_000 * k)  # 1.00 .. 1.99 ms
    off = lag.offset_ns(20_000_000)
    assert 2_450_000 < off < 2_500_000  # p99 (~1.98 ms) + 0.5 ms
    for _ in range(100):
        lag.add(50_000_000)  # a backlog: capped at half a period
    assert lag.offset_ns(20_000_000) == 10_000_000
    for _ in range(100):
        lag.add(-5_000_000)  # skewed clocks: never below the margin
    assert lag.offset_ns(20_000_000) == ArrivalLag.MARGIN_NS
