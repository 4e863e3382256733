"""services/timing.py on a fake clock: what the service loops wait with and measure with."""

from __future__ import annotations

import threading

from services.timing import RateMeter, sleep_until


class FakeClock:
    def __init__(self) -> None:
        self.t_ns = 0

    def now_ns(self) -> int:
        return self.t_ns

    def now_s(self) -> float:
        return self.t_ns * 1e-9


class AdvancingStop(threading.Event):
    """A stop event whose waits advance the fake clock instead of sleeping."""

    def __init__(self, clock: FakeClock) -> None:
        super().__init__()
        self.clock = clock
        self.waits: list[float] = []

    def wait(self, timeout: float | None = None) -> bool:
        self.waits.append(float(timeout or 0.0))
        self.clock.t_ns += round((timeout or 0.0) * 1e9)
        return self.is_set()


def test_sleep_until_waits_in_bounded_steps_then_finishes():
    clock = FakeClock()
    stop = AdvancingStop(clock)
    assert sleep_until(350_000_000, stop, clock.now_ns, fine_ns=0)
    assert clock.t_ns >= 350_000_000
    assert max(stop.waits) <= 0.1 + 1e-12 and len(stop.waits) == 4  # 0.1 + 0.1 + 0.1 + 0.05


def test_sleep_until_returns_false_once_stopped():
    clock = FakeClock()
    stop = AdvancingStop(clock)
    stop.set()
    assert not sleep_until(10**9, stop, clock.now_ns)
    assert not sleep_until(0, stop, clock.now_ns)  # already due, but stopped


def test_rate_meter_reports_once_per_window():
    clock = FakeClock()
    meter = RateMeter(window_s=1.0, now_s=clock.now_s)
    clock.t_ns = 500_000_000
    assert meter.update(10) is None           # window not closed yet
    clock.t_ns = 2_000_000_000
    assert meter.update(40) == 20.0            # 40 events in 2 s
    clock.t_ns = 2_500_000_000
    assert meter.update(45) is None
    clock.t_ns = 3_000_000_000
    assert meter.update(40) == 0.0             # nothing new in the last second
