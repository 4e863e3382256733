"""The launcher's watchdog (issue 20 §5): progress that stops for longer than the timeout."""

from __future__ import annotations

from services.launch.watchdog import Watchdog


def test_a_service_is_hung_when_its_progress_stops_and_not_before_it_is_watched():
    wd = Watchdog(3.0)
    wd.on_health("c-1", 0, 0.0)
    wd.on_health("c-1", 0, 10.0)
    assert not wd.hung("c-1", 20.0)  # never progressed (starting, compiling): not watched
    wd.on_health("c-1", 5, 21.0)
    wd.on_health("c-1", 9, 22.0)
    assert wd.stalled_s("c-1", 24.0) == 2.0 and not wd.hung("c-1", 24.0)
    wd.on_health("c-1", 9, 25.0)  # the same counter again: no progress
    assert wd.hung("c-1", 25.5)
    wd.forget("c-1")
    assert not wd.hung("c-1", 100.0)


def test_timeout_zero_is_off():
    wd = Watchdog(0.0)
    for k, t in enumerate((0.0, 1.0, 2.0)):
        wd.on_health("p", k + 1, t)
    assert not wd.hung("p", 1e6)


def test_a_deaf_launcher_counts_no_stall_and_a_service_stopped_alone_is_still_caught():
    wd = Watchdog(3.0)
    for inst in ("c-1", "p-1"):
        for k, t in enumerate((0.0, 0.5, 1.0)):
            wd.on_health(inst, k + 1, t)
    # nothing heard from anyone for 9 s (the launcher starved, or its Health delivered late)
    assert wd.stalled_s("c-1", 10.0) == 2.0 and not wd.hung("c-1", 10.0) and not wd.hung("p-1", 10.0)
    wd.on_health("c-1", 40, 10.1)  # the queued Health arrives: progress
    assert abs(wd.stalled_s("c-1", 10.2) - 0.1) < 1e-9
    # p-1 alone stopped (SIGSTOP): c-1's Health goes on, p-1's counter stays at 3
    for k, t in enumerate((11.0, 12.0, 13.0, 14.0)):
        wd.on_health("c-1", 41 + k, t)
    assert wd.hung("p-1", 14.0) and wd.stalled_s("p-1", 14.0) == 13.0
    assert not wd.hung("c-1", 14.0)


def test_a_service_stopped_while_starting_is_caught_after_the_start_up_allowance():
    """Stopped after its loop ran but before its Health showed progress twice (SIGSTOP in its
    first seconds, as on CI): held to START_TIMEOUT_S, not left alone for ever."""
    from services.launch.watchdog import START_TIMEOUT_S
    wd = Watchdog(3.0)
    wd.on_health("c-1", 7, 0.0)
    wd.on_health("c-1", 12, 1.0)  # one move: still starting
    for t in range(2, int(START_TIMEOUT_S) + 3):
        wd.on_health("p-1", t, float(t))  # the bus is heard meanwhile
    assert wd.limit_s("c-1") == START_TIMEOUT_S
    assert not wd.hung("c-1", 1.0 + START_TIMEOUT_S - 0.5)
    assert wd.hung("c-1", 1.0 + START_TIMEOUT_S + 0.5)
    wd.on_health("c-1", 13, 40.0)
    wd.on_health("c-1", 14, 41.0)  # two moves: started, held to the timeout
    assert wd.limit_s("c-1") == 3.0
