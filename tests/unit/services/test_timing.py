"""services/core/timing.py on a fake clock: what the service loops wait with and measure with."""

from __future__ import annotations

import gc
import os
import threading

import pytest

from services.core.timing import RateMeter, SlackCollector, raise_thread_priority, sleep_until


class FakeClock:
    def __init__(self) -> None:
        self.t_ns = 0

    def now_ns(self) -> int:
        return self.t_ns

    def now_s(self) -> float:
        return self.t_ns * 1e-9


class TickingClock(FakeClock):
    """Every reading advances the clock by ``step_ns``: a busy wait on it ends."""

    def __init__(self, step_ns: int) -> None:
        super().__init__()
        self.step_ns = step_ns
        self.readings = 0

    def now_ns(self) -> int:
        self.t_ns += self.step_ns
        self.readings += 1
        return self.t_ns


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


def test_a_spin_covers_only_the_final_stretch():
    clock = TickingClock(step_ns=1_000)
    stop = AdvancingStop(clock)
    assert sleep_until(20_000_000, stop, clock.now_ns, fine_ns=300_000, spin=True)
    assert clock.t_ns >= 20_000_000
    # waited (not spun) until 0.3 ms before the moment, then polled the clock for the rest
    assert abs(sum(stop.waits) - 0.0197) < 1e-5
    assert clock.readings < 400


class FakeGC:
    def __init__(self, counts: tuple[int, int, int]) -> None:
        self.counts = counts
        self.collected: list[int] = []

    def get_count(self) -> tuple[int, int, int]:
        return self.counts

    def collect(self, gen: int) -> int:
        self.collected.append(gen)
        return 0


@pytest.mark.parametrize("counts, due", [((10, 0, 0), None), ((700, 0, 0), 0), ((700, 10, 0), 1),
                                         ((5, 3, 10), 2)])
def test_the_slack_collector_collects_the_oldest_generation_due(counts, due):
    fake = FakeGC(counts)
    collector = SlackCollector(fake.get_count, fake.collect, thresholds=(700, 10, 10))
    assert collector.collect_due() == due
    assert fake.collected == ([] if due is None else [due])
    assert sum(collector.collections) == len(fake.collected)


def test_the_slack_collector_turns_automatic_collection_off_and_back_on():
    assert gc.isenabled()
    collector = SlackCollector()
    collector.start()
    try:
        assert not gc.isenabled()
    finally:
        collector.stop()
    assert gc.isenabled()
    gc.disable()  # started with the collector off: stop leaves it off
    try:
        collector.start()
        collector.stop()
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_a_refused_real_time_priority_is_reported_not_raised():
    assert "refused" in (raise_thread_priority(100) or "")  # beyond SCHED_FIFO's 1..99
    if hasattr(os, "sched_getscheduler"):
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # nothing changed
