"""The simulated clock is believed only from its owner plant, advancing plausibly (issue 20 §1)."""

from __future__ import annotations

from services.core.clock_check import (
    AFTER_TOKEN, BEFORE_TOKEN, EXPECTED_REJECTIONS, JUMP_AHEAD, NO_LIVE_PLANT, NOT_OWNER, SPEEDUP_CHANGED,
    WENT_BACK, ClockGate,
)

DT = 10_000_000  # physics step, ns


def stream(gate, instance, t0_ns, rx0_s, n, speedup=5.0):
    """n Clocks one physics step apart, received at the plant's pace."""
    out = []
    for k in range(n):
        out.append(gate.offer(instance, t0_ns + k * DT, speedup, rx0_s + k * DT * 1e-9 / speedup))
    return out


def test_the_plants_own_stream_is_accepted_and_a_forgery_1000_s_ahead_is_not():
    gate = ClockGate()
    gate.on_token("plant-a", True)
    assert all(v.accepted for v in stream(gate, "plant-a", 0, 100.0, 500))
    rx = 100.0 + 500 * DT * 1e-9 / 5
    v = gate.offer("plant-a", 1000 * 10**9, 5.0, rx)
    assert not v.accepted and v.reason == JUMP_AHEAD
    # The stream goes on from where it was.
    assert gate.offer("plant-a", 500 * DT, 5.0, rx + 0.002).accepted


def test_a_burst_of_forgeries_moves_time_at_most_the_jitter_allowance():
    gate = ClockGate()
    gate.on_token("p", True)
    stream(gate, "p", 0, 0.0, 10)
    t, rx, accepted_to = 9 * DT, 0.02, 9 * DT
    for k in range(1000):  # each 0.1 s ahead of the last, sent as fast as possible
        t += 100_000_000
        if gate.offer("p", t, 5.0, rx + k * 1e-6).accepted:
            accepted_to = t
    ahead_s = (accepted_to - 9 * DT) * 1e-9
    assert ahead_s <= 5.0 * gate.jitter_s + gate.min_step_ns * 1e-9 + 1e-9, ahead_s


def test_a_clock_that_overtakes_its_plants_token_at_start_up_is_set_aside_quietly(caplog):
    """A plant's first Clocks often arrive before its liveliness token: rejected and counted under
    their own key, not warned about; once a clock is followed, a Clock from no live plant is the
    warned-about NO_LIVE_PLANT."""
    import logging

    from interfaces.codec import RejectCounter
    from interfaces.messages import Clock
    from services.core.clock import SimClock

    gate = ClockGate()
    early = gate.offer("p", 0, 5.0, 0.0)
    assert not early.accepted and early.reason == BEFORE_TOKEN and early.expected
    gate.on_token("p", True)
    assert all(v.accepted for v in stream(gate, "p", DT, 0.002, 10))
    late = gate.offer("ghost", 11 * DT, 5.0, 0.03)
    assert late.reason == NO_LIVE_PLANT and not late.expected

    wall = [0.0]
    logger = logging.getLogger("test.clock_gate")  # its own: another test may configure "lbcs"
    clock = SimClock(RejectCounter(logger), wall_s=lambda: wall[0])
    with caplog.at_level(logging.DEBUG, logger="test.clock_gate"):
        clock.on_clock(Clock(seq=0, stamp_ns=DT, speedup=5.0, paused=False, instance="p"))
        assert clock.rejects.snapshot() == {BEFORE_TOKEN: 1} and clock.now_ns() == 0
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        clock.on_token("p", True)
        clock.on_clock(Clock(seq=1, stamp_ns=2 * DT, speedup=5.0, paused=False, instance="p"))
        assert clock.now_ns() == 2 * DT
        wall[0] = 5.0
        clock.on_clock(Clock(seq=9, stamp_ns=3 * DT, speedup=5.0, paused=False, instance="ghost"))
    assert clock.rejects.snapshot() == {BEFORE_TOKEN: 1, NO_LIVE_PLANT: 1}
    assert [r for r in caplog.records if r.levelno >= logging.WARNING], "a real rejection is warned about"


def test_back_steps_other_instances_dead_publishers_and_speedup_changes_are_rejected():
    gate = ClockGate()
    gate.on_token("p", True)
    gate.on_token("q", True)
    stream(gate, "p", 0, 0.0, 10)
    assert gate.offer("p", 5 * DT, 5.0, 0.03).reason == WENT_BACK
    assert gate.offer("q", 10 * DT, 5.0, 0.03).reason == NOT_OWNER
    assert gate.offer("replayed", 10 * DT, 5.0, 0.03).reason == NO_LIVE_PLANT
    assert gate.offer("p", 10 * DT, 50.0, 0.03).reason == SPEEDUP_CHANGED


def test_a_plant_restart_is_followed_once_the_old_token_has_gone():
    gate = ClockGate()
    gate.on_token("old", True)
    stream(gate, "old", 0, 0.0, 100)
    gate.on_token("new", True)
    assert gate.offer("new", 3 * DT, 5.0, 1.0).reason == NOT_OWNER  # the old one still owns it
    gate.on_token("old", False)
    last = gate.offer("old", 100 * DT, 5.0, 1.05)  # its last Clock, in flight as it exited
    assert not last.accepted and last.reason == AFTER_TOKEN and last.expected
    v = gate.offer("new", 3 * DT, 5.0, 1.1)  # it resumes a little behind: followed, as a restart
    assert v.accepted and v.restarted
    assert gate.offer("old", 200 * DT, 5.0, 1.2).reason == NO_LIVE_PLANT


def test_a_receiver_that_stalled_takes_the_backlog_that_follows():
    gate = ClockGate()
    gate.on_token("p", True)
    stream(gate, "p", 0, 0.0, 10)
    # Stalled 2 s wall (GIL, a loaded machine): 10 s of clocks at 5x then arrive within 10 ms.
    rx = 0.02 + 2.0
    backlog = [gate.offer("p", (10 + k) * DT, 5.0, rx + k * 1e-5) for k in range(1000)]
    assert all(v.accepted for v in backlog)
    # And the stream goes on in real time after it.
    assert all(v.accepted for v in stream(gate, "p", 1010 * DT, rx + 0.02, 50))


def test_the_races_of_every_run_are_the_expected_rejections_and_no_others():
    """The launcher leaves exactly these out of its warnings (a forged or replayed Clock is not)."""
    assert EXPECTED_REJECTIONS == {BEFORE_TOKEN, AFTER_TOKEN}
    assert NO_LIVE_PLANT not in EXPECTED_REJECTIONS
