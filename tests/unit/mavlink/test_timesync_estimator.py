"""interfaces.mavlink_time: TIMESYNC exchanges against a scripted autopilot clock (fake time).

The autopilot answers as ArduPilot does (GCS_MAVLINK::handle_timesync): tc1 = its boot clock
(ns) when the request arrived, ts1 echoed. The link has a delay each way; the autopilot's
clock has an offset from the system clock, may run at another rate, jump, or restart.
"""

from __future__ import annotations

import random

import pytest

from interfaces.mavlink_time import BOOT_MS_WRAP, TimeSync, timesync_offset_ns

MS = 1_000_000
S = 1_000_000_000


class FakeAutopilot:
    """Boot clock = (system time - boot_at) * rate; a link with a delay each way."""

    def __init__(self, boot_at_ns: int, up_ms: float, down_ms: float, rate: float = 1.0,
                 jitter_ms: float = 0.0, seed: int = 1) -> None:
        self.boot_at_ns, self.rate = boot_at_ns, rate
        self.up_ns, self.down_ns = up_ms * MS, down_ms * MS
        self.jitter_ns = jitter_ms * MS
        self.rng = random.Random(seed)

    def boot_ns(self, system_ns: float) -> int:
        return int((system_ns - self.boot_at_ns) * self.rate)

    def _jit(self) -> float:
        return self.rng.uniform(0.0, self.jitter_ns)

    def exchange(self, ts: TimeSync, now_ns: int) -> tuple[str, int]:
        """One request sent at now_ns; returns (verdict, receipt time of the reply)."""
        ts1 = ts.request(now_ns)
        arrive = now_ns + self.up_ns + self._jit()
        tc1 = self.boot_ns(arrive)
        back = int(arrive + self.down_ns + self._jit())
        return ts.on_reply(tc1, ts1, back), back

    def telemetry(self, sent_system_ns: int) -> tuple[int, int]:
        """(time_boot_ms of a message sent at that system time, its receipt time)."""
        return self.boot_ns(sent_system_ns) // MS, int(sent_system_ns + self.down_ns + self._jit())


def synced(ap: FakeAutopilot, t0_ns: int = 100 * S, n: int = 6, every_ns: int = S // 5) -> tuple[TimeSync, int]:
    ts = TimeSync()
    t = t0_ns
    for _ in range(n):
        ap.exchange(ts, t)
        t += every_ns
    return ts, t


def test_offset_of_one_exchange():
    # sent at 1000, answered at boot 400 (arrived at system 1100), back at 1200: offset 700
    assert timesync_offset_ns(1000, 400, 1200) == 700


@pytest.mark.parametrize("delay_ms", [0.2, 50.0, 500.0])
def test_symmetric_delay_gives_the_true_age(delay_ms):
    """Each way delay_ms: a pose sent at system time T arrives at T + delay and is stamped T."""
    ap = FakeAutopilot(boot_at_ns=37 * S, up_ms=delay_ms, down_ms=delay_ms)
    ts, t = synced(ap)
    assert ts.synced and ts.rtt_ns == pytest.approx(2 * delay_ms * MS, abs=1)
    sent = t + 123 * MS
    boot_ms, rx = ap.telemetry(sent)
    stamp = ts.stamp_ns(boot_ms, rx)
    age_ms = (rx - stamp) / MS
    assert age_ms == pytest.approx(delay_ms, abs=1.0)   # time_boot_ms is whole ms


def test_asymmetric_delay_error_is_within_half_the_round_trip():
    ap = FakeAutopilot(boot_at_ns=5 * S, up_ms=10.0, down_ms=490.0)
    ts, t = synced(ap)
    boot_ms, rx = ap.telemetry(t)
    age_ms = (rx - ts.stamp_ns(boot_ms, rx)) / MS
    true_ms = 490.0
    assert abs(age_ms - true_ms) <= ts.rtt_ns / 2 / MS + 1.0
    assert age_ms == pytest.approx(250.0, abs=1.0)   # what symmetric-delay arithmetic gives


def test_the_smallest_round_trip_wins_and_jitter_is_filtered():
    ap = FakeAutopilot(boot_at_ns=9 * S, up_ms=20.0, down_ms=20.0, jitter_ms=200.0, seed=3)
    ts, t = synced(ap, n=30)
    true_offset = 9 * S
    assert ts.rtt_ns < 2 * (20 + 200) * MS
    assert abs(ts.offset_ns - true_offset) <= ts.rtt_ns / 2
    assert abs(ts.offset_ns - true_offset) < 60 * MS   # far better than a mean over the jitter


def test_needs_two_agreeing_samples_and_rejects_replies_it_did_not_ask_for():
    ap = FakeAutopilot(boot_at_ns=0, up_ms=1.0, down_ms=1.0)
    ts = TimeSync()
    assert ap.exchange(ts, 10 * S)[0] == "accepted" and not ts.synced
    assert ap.exchange(ts, 11 * S)[0] == "synced" and ts.synced
    assert ts.on_reply(5 * S, 123456, 12 * S) == "not ours"
    ts1 = ts.request(13 * S)
    assert ts.on_reply(5 * S, ts1, 13 * S + 11 * S) == "bad round trip"   # 11 s > max_rtt_s
    assert ts.on_reply(5 * S, ts1, 14 * S) == "not ours"                  # answered once only
    assert ts.counts.not_ours == 2 and ts.counts.bad_rtt == 1


def test_an_outlier_is_rejected_a_jump_rebuilds_the_estimate():
    ap = FakeAutopilot(boot_at_ns=50 * S, up_ms=5.0, down_ms=5.0)
    ts, t = synced(ap)
    before = ts.offset_ns
    # one reply delayed by 300 ms on the way up only: its interval still contains the truth
    ap.up_ns = 305 * MS
    assert ap.exchange(ts, t)[0] == "accepted"
    ap.up_ns = 5 * MS
    # the autopilot's clock jumps 2 s forward: 3 disagreeing samples, then a new estimate
    ap.boot_at_ns -= 2 * S
    verdicts = [ap.exchange(ts, t + k * S)[0] for k in range(1, 4)]
    assert verdicts == ["outlier", "outlier", "resynced"]
    ap.exchange(ts, t + 5 * S)
    assert ts.synced and ts.offset_ns == pytest.approx(before - 2 * S, abs=1 * MS)
    assert ts.counts.resyncs == 1 and ts.counts.outliers == 3


def test_a_clock_at_another_rate_never_synchronises():
    """mavsim --speedup 2 behind a wall-clock bridge: no two samples agree, so the caller
    stamps at receipt and says so instead of using a wrong offset."""
    ap = FakeAutopilot(boot_at_ns=0, up_ms=1.0, down_ms=1.0, rate=2.0)
    ts, _ = synced(ap, n=20)
    assert not ts.synced and ts.stamp_ns(1234, 99 * S) is None


def test_a_slightly_drifting_crystal_stays_synchronised():
    ap = FakeAutopilot(boot_at_ns=0, up_ms=3.0, down_ms=3.0, rate=1.0 + 50e-6)   # 50 ppm
    ts, t = synced(ap, n=300, every_ns=S)
    assert ts.synced and ts.counts.resyncs == 0 and ts.counts.outliers == 0
    boot_ms, rx = ap.telemetry(t)
    assert (rx - ts.stamp_ns(boot_ms, rx)) / MS == pytest.approx(3.0, abs=1.5)


def test_reboot_is_seen_in_time_boot_ms_and_resets_the_mapping():
    ap = FakeAutopilot(boot_at_ns=0, up_ms=2.0, down_ms=2.0)
    ts, t = synced(ap, t0_ns=600 * S)
    assert ts.on_boot_ms(ap.telemetry(t)[0]) is False
    assert ts.on_boot_ms(ap.telemetry(t + 50 * MS)[0]) is False
    # the autopilot restarts: its clock begins again at 0 (1.5 s of boot before it talks)
    ap.boot_at_ns = t + S
    assert ts.on_boot_ms(ap.telemetry(t + int(2.5 * S))[0]) is True
    assert not ts.synced and ts.counts.reboots == 1
    # a reply to a request from before the reboot is not taken
    assert ts.on_reply(1, 42, t + 3 * S) == "not ours"
    ts2, _ = synced(ap, t0_ns=t + 3 * S)
    for k in range(3):
        ap.exchange(ts, t + 3 * S + k * S // 5)
    assert ts.synced and ts.offset_ns == pytest.approx(ts2.offset_ns, abs=1 * MS)


def test_boot_ms_wraps_after_49_days_without_a_reboot():
    ts = TimeSync()
    assert ts.on_boot_ms(BOOT_MS_WRAP - 500) is False
    assert ts.on_boot_ms(300) is False
    assert ts.boot_ns(300) == (BOOT_MS_WRAP + 300) * MS
    assert ts.on_boot_ms(40) is True                  # after the wrap, going back is a reboot
    assert ts.boot_ns(40) == 40 * MS


def test_a_stamp_is_never_later_than_its_receipt():
    ap = FakeAutopilot(boot_at_ns=0, up_ms=1.0, down_ms=1.0)
    ts, t = synced(ap)
    boot_ms = ap.boot_ns(t + 10 * S) // MS           # a message "from" 10 s in the future
    assert ts.stamp_ns(boot_ms, t) == t
    assert ts.counts.ahead == 1
