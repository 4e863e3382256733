"""An autopilot's clock mapped to the system clock: MAVLink TIMESYNC and ``time_boot_ms``.

Pure: no sockets and no clock; every time comes in as an argument (ns of the system clock,
whatever it is: wall ``time.time_ns()``, or the simulated clock under ``--sim-time``).

The autopilot's clock
---------------------
Every ArduPilot telemetry message (LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT...)
carries ``time_boot_ms``: ``AP_HAL::millis()`` when it was sent, ms since the autopilot booted,
a uint32 that wraps after 49.7 days. A reboot starts it again from zero; that is how a reboot is
seen (:meth:`TimeSync.on_boot_ms`).

TIMESYNC (message 111)
----------------------
A request has ``tc1 = 0`` and ``ts1`` = the requester's clock, ns. ArduPilot answers
(``GCS_MAVLINK::handle_timesync``, libraries/GCS_MAVLink/GCS_Common.cpp) with ``tc1`` = when
the request arrived, ns since boot (``AP_HAL::micros64() * 1000``: the clock ``time_boot_ms``
counts), and ``ts1`` as it came. One exchange, answered at system time ``t_rx``, gives

    offset = (ts1 + t_rx) / 2 - tc1          system time = boot time + offset

exact for a symmetric link and wrong by at most half the round trip ``t_rx - ts1`` however the
delay is split. MAVROS (``sys_time.cpp``) and MAVSDK (``timesync.cpp``) compute the same offset
(MAVROS then smooths it with an exponential filter, drops samples whose round trip exceeds
10 ms and resets after 10 consecutive samples more than 10 ms off its estimate: "time jump
detected"). A deliberately slow link (a radio, 500 ms each way) would never pass a 10 ms cap,
so here no round trip is too long (up to ``max_rtt_s``); instead, as NTP's clock filter does,
the estimate is the offset of the recent sample with the smallest round trip (the tightest
bound), and two samples count as the same clock only when their error intervals overlap
(``|o1 - o2| <= (rtt1 + rtt2) / 2`` plus a tolerance and a drift allowance).

Wrong input
-----------
* a reply to a request this side never made (another ground station's, or one from before a
  reboot), or with a round trip < 0 or > ``max_rtt_s``: rejected and counted;
* a sample whose interval does not overlap the estimate's: an outlier, rejected and counted;
  ``resync_after`` of them in a row mean the autopilot's clock jumped: the estimate is dropped
  and rebuilt from the new samples;
* not synchronised until two consecutive samples agree, so a clock that runs at another rate
  (``lbcs mavsim --speedup K`` against a wall-clock bridge) never synchronises and the caller
  says so instead of stamping with a wrong offset;
* ``time_boot_ms`` going back by more than ``REBOOT_BACK_MS``: a reboot, which resets all;
* a mapped stamp later than the message's receipt is impossible: it is clamped to the receipt,
  and counted (``ahead``) when it is later by more than the estimate's own error bound.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

BOOT_MS_WRAP = 1 << 32
REBOOT_BACK_MS = 200          # time_boot_ms this far back: the autopilot restarted its clock
WRAP_MARGIN_MS = 60_000       # near the uint32 end and back near zero: a wrap, not a reboot


def timesync_offset_ns(ts1_ns: int, tc1_ns: int, rx_ns: int) -> int:
    """System time minus autopilot boot time from one TIMESYNC exchange (see module doc)."""
    return (int(ts1_ns) + int(rx_ns)) // 2 - int(tc1_ns)


@dataclass(frozen=True, slots=True)
class TimeSample:
    offset_ns: int   # system - boot, ns
    rtt_ns: int      # round trip of the exchange, ns (the offset is within rtt / 2)
    at_ns: int       # system time the reply arrived


@dataclass
class TimeSyncCounts:
    accepted: int = 0
    outliers: int = 0
    not_ours: int = 0        # a reply to a request this side never made
    bad_rtt: int = 0         # round trip < 0 or > max_rtt_s
    resyncs: int = 0         # clock jumps: the estimate rebuilt from new samples
    reboots: int = 0
    ahead: int = 0           # mapped stamps later than receipt beyond the error bound

    def rejected(self) -> int:
        return self.outliers + self.not_ours + self.bad_rtt


@dataclass
class TimeSync:
    """The offset between one autopilot's boot clock and the system clock (module doc)."""

    window: int = 8                  # recent agreeing samples kept; the estimate is their best
    max_rtt_s: float = 10.0
    tolerance_s: float = 0.002       # clock granularity and processing between receipt and stamp
    drift_ppm: float = 500.0         # allowance for the two crystals drifting apart
    resync_after: int = 3            # consecutive outliers that mean the clock jumped
    counts: TimeSyncCounts = field(default_factory=TimeSyncCounts)

    def __post_init__(self) -> None:
        self._samples: deque[TimeSample] = deque(maxlen=self.window)
        self._candidate: TimeSample | None = None   # the last unsynchronised sample
        self._outliers_in_row = 0
        self._pending: deque[int] = deque(maxlen=32)  # ts1 of requests in flight
        self._last_ts1 = -1
        self._last_boot_ms: int | None = None
        self._wraps = 0

    # -- TIMESYNC --------------------------------------------------------------------------
    def request(self, now_ns: int) -> int:
        """The ts1 of a new request sent now (unique, remembered to match the reply)."""
        ts1 = max(int(now_ns), self._last_ts1 + 1)
        self._last_ts1 = ts1
        self._pending.append(ts1)
        return ts1

    def on_reply(self, tc1_ns: int, ts1_ns: int, rx_ns: int) -> str:
        """Take a TIMESYNC reply (tc1 != 0) received at ``rx_ns``. Returns what it did:
        'synced', 'accepted', 'resynced' (the clock jumped), or why it was rejected:
        'not ours', 'bad round trip', 'outlier'."""
        if ts1_ns not in self._pending:
            self.counts.not_ours += 1
            return "not ours"
        self._pending.remove(ts1_ns)
        rtt = int(rx_ns) - int(ts1_ns)
        if rtt < 0 or rtt > self.max_rtt_s * 1e9 or tc1_ns <= 0:
            self.counts.bad_rtt += 1
            return "bad round trip"
        s = TimeSample(timesync_offset_ns(ts1_ns, tc1_ns, rx_ns), rtt, int(rx_ns))
        if not self._samples:
            return self._try_sync(s)
        if self._agree(s, self._best()):
            self._samples.append(s)
            self._outliers_in_row = 0
            self.counts.accepted += 1
            return "accepted"
        self.counts.outliers += 1
        self._outliers_in_row += 1
        if self._outliers_in_row >= self.resync_after:
            self._samples.clear()
            self._outliers_in_row = 0
            self._candidate = None
            self.counts.resyncs += 1
            self._try_sync(s)
            return "resynced"
        return "outlier"

    def _try_sync(self, s: TimeSample) -> str:
        c, self._candidate = self._candidate, s
        if c is not None and self._agree(s, c):
            self._samples.extend((c, s))
            self._candidate = None
            self.counts.accepted += 2
            return "synced"
        return "outlier" if c is not None else "accepted"

    def _agree(self, a: TimeSample, b: TimeSample) -> bool:
        slack = (a.rtt_ns + b.rtt_ns) / 2 + self.tolerance_s * 1e9 + self.drift_ppm * 1e-6 * abs(a.at_ns - b.at_ns)
        return abs(a.offset_ns - b.offset_ns) <= slack

    def _best(self) -> TimeSample:
        return min(self._samples, key=lambda s: (s.rtt_ns, -s.at_ns))

    @property
    def synced(self) -> bool:
        return bool(self._samples)

    @property
    def offset_ns(self) -> int | None:
        """System time minus boot time, ns (None: not synchronised)."""
        return self._best().offset_ns if self._samples else None

    @property
    def rtt_ns(self) -> int | None:
        """Round trip of the sample the estimate rests on (the stamps are within half of it)."""
        return self._best().rtt_ns if self._samples else None

    def reset(self) -> None:
        """Forget the estimate and the requests in flight (a reboot, a reconnection)."""
        self._samples.clear()
        self._candidate = None
        self._outliers_in_row = 0
        self._pending.clear()

    # -- time_boot_ms ------------------------------------------------------------------------
    def on_boot_ms(self, boot_ms: int) -> bool:
        """Note a telemetry ``time_boot_ms``; True when it shows a reboot (the clock went back),
        after which everything is reset and the new boot is followed."""
        ms = int(boot_ms) & (BOOT_MS_WRAP - 1)
        last = self._last_boot_ms
        self._last_boot_ms = ms
        if last is None or ms >= last - REBOOT_BACK_MS:
            return False
        if last > BOOT_MS_WRAP - WRAP_MARGIN_MS and ms < WRAP_MARGIN_MS:
            self._wraps += 1
            return False
        self.reset()
        self._wraps = 0
        self.counts.reboots += 1
        return True

    @property
    def last_boot_ms(self) -> int | None:
        return self._last_boot_ms

    def boot_ns(self, boot_ms: int) -> int:
        """``time_boot_ms`` as ns since boot, across uint32 wraps seen so far."""
        return ((int(boot_ms) & (BOOT_MS_WRAP - 1)) + self._wraps * BOOT_MS_WRAP) * 1_000_000

    def stamp_ns(self, boot_ms: int, rx_ns: int) -> int | None:
        """The system time a message stamped ``time_boot_ms`` was sent, never later than its
        receipt ``rx_ns``; None while not synchronised (the caller stamps at receipt)."""
        if not self._samples:
            return None
        best = self._best()
        mapped = self.boot_ns(boot_ms) + best.offset_ns
        if mapped <= rx_ns:
            return mapped
        if mapped > rx_ns + best.rtt_ns / 2 + self.tolerance_s * 1e9:
            self.counts.ahead += 1  # beyond the estimate's own error bound: wrong input
        return int(rx_ns)
