"""Which simulated Clock a service believes: one plant's, advancing plausibly.

Every time under ``--sim-time`` comes from the plant's ``Clock`` messages, and every stamp is
checked against that time, so the Clock itself must be checked against something: a Clock is
accepted only as a plausible continuation of the one before from the plant that owns the clock.

- **Owner**: the clock belongs to one plant instance, named in ``Clock.instance`` and present on
  the bus by its liveliness token ``alive/plant/<instance>``. The first live plant whose Clock
  arrives owns it; a Clock from any other instance (or from no live plant: a replayed recording,
  a stray tool) is rejected. A Clock before any plant's token (the first ones can overtake it)
  or from the owner after its token went (the last ones in flight as it exits) is rejected as
  an expected race: counted, not warned about. When the owner's token goes (the plant died or
  was killed by the launcher's watchdog) and a plant with a live token publishes, that is a
  plant restart: its
  clock is followed from where it starts (a restarted plant resumes near the mission's last
  poses, so its time may be a little behind or ahead).
- **Continuation**: from the owner, time never goes back, the speed-up never changes, and it
  advances no faster than the speed-up allows: a token bucket refilled at ``speedup`` simulated
  seconds per wall second of receipt, holding at most ``jitter_s`` wall seconds' worth. A wall
  gap between two Clocks (a receiver that was stalled, a link that was down) credits the whole
  gap at once, as a plant that ran meanwhile delivers its backlog in a burst. A forged Clock can
  so move time at most ``speedup * jitter_s`` ahead (the pose stamp tolerance already allows
  such stamps), however many are sent.

Identity on the open loopback peer is a claim (anyone may declare a token or name an instance);
under the secure profile the router's access control lets only the plant put on ``clock``.
Pure logic: the wall clock is injected; rejections go to the caller as counting keys.
"""

from __future__ import annotations

from dataclasses import dataclass

# The service whose instances may own the simulated clock (docs/interfaces.md, Clock).
CLOCK_OWNER_SERVICE = "plant"
# Wall seconds of simulated time a Clock may run ahead of what its speed-up allows.
CLOCK_JITTER_S = 0.25
# Plus this much simulated time, whatever the speed-up (a few physics steps).
CLOCK_MIN_STEP_NS = 50_000_000
# A speed-up this small means "as fast as the loop allows" (lockstep): its rate is unknown; bound it
# by what a loop of 100 Hz physics steps can do at all.
UNKNOWN_RATE = 1000.0

JUMP_AHEAD = "Clock: jump ahead"
WENT_BACK = "Clock: went back"
NOT_OWNER = "Clock: not the clock's owner"
NO_LIVE_PLANT = "Clock: not from a live plant"
# No clock followed yet and the sender's token not seen yet: the usual start-up race (a plant's
# first Clocks can overtake its liveliness token). Rejected and counted, but not warned about.
BEFORE_TOKEN = "Clock: before any plant's token"
# From the owner after its token went: a plant's last Clocks still in flight when it exits (the end
# of every run, a restart). Rejected and counted, but not warned about.
AFTER_TOKEN = "Clock: after its plant's token went"
# The races every run has: counted in Health, never warned about (by the service or the launcher).
EXPECTED_REJECTIONS = frozenset({BEFORE_TOKEN, AFTER_TOKEN})
SPEEDUP_CHANGED = "Clock: speed-up changed"


@dataclass(frozen=True)
class ClockVerdict:
    accepted: bool
    reason: str = ""  # the counting key when rejected
    detail: str = ""  # what was wrong, for the log
    restarted: bool = False  # accepted as the first Clock of a new owner after the old one left

    @property
    def expected(self) -> bool:
        """Rejected as a race of every run (EXPECTED_REJECTIONS): nothing to warn about."""
        return self.reason in EXPECTED_REJECTIONS


class ClockGate:
    """Decides on each Clock; not thread-safe by itself (SimClock calls it under its lock)."""

    def __init__(self, jitter_s: float = CLOCK_JITTER_S, min_step_ns: int = CLOCK_MIN_STEP_NS) -> None:
        self.jitter_s = jitter_s
        self.min_step_ns = min_step_ns
        self.owner: str | None = None
        self.alive: set[str] = set()  # plant instances whose token is up now
        self._owner_left = False  # the owner's token went since it was adopted
        self._last_ns = -1
        self._last_rx_s = 0.0
        self._speedup = 0.0
        self._credit_ns = 0.0  # steady credit, at most _cap_ns
        self._extra_ns = 0.0  # a wall gap's worth, for the burst that follows it
        self._extra_until_s = 0.0

    def on_token(self, instance: str, alive: bool) -> None:
        """A plant's liveliness token appeared or went."""
        (self.alive.add if alive else self.alive.discard)(instance)
        if instance == self.owner and not alive:
            self._owner_left = True

    @staticmethod
    def rate(speedup: float) -> float:
        """Simulated seconds per wall second that a Clock with this speed-up may advance."""
        return UNKNOWN_RATE if speedup < 1e-6 else speedup

    def _cap_ns(self, speedup: float) -> float:
        return self.rate(speedup) * self.jitter_s * 1e9

    def _adopt(self, instance: str, stamp_ns: int, speedup: float, rx_s: float) -> None:
        self.owner, self._owner_left = instance, False
        self._last_ns, self._last_rx_s, self._speedup = stamp_ns, rx_s, speedup
        self._credit_ns, self._extra_ns = self._cap_ns(speedup), 0.0

    def offer(self, instance: str, stamp_ns: int, speedup: float, rx_s: float) -> ClockVerdict:
        """Judge one Clock from ``instance`` received at wall ``rx_s`` (monotonic seconds)."""
        if instance not in self.alive:
            if self.owner is None:
                return ClockVerdict(False, BEFORE_TOKEN, f"instance {instance!r}: no clock followed yet and "
                                    f"its token alive/{CLOCK_OWNER_SERVICE}/<instance> not seen yet")
            if instance == self.owner and self._owner_left:
                return ClockVerdict(False, AFTER_TOKEN, f"instance {instance!r}: the clock's owner, whose "
                                    f"token alive/{CLOCK_OWNER_SERVICE}/<instance> went")
            return ClockVerdict(False, NO_LIVE_PLANT, f"instance {instance!r} has no live token "
                                                      f"alive/{CLOCK_OWNER_SERVICE}/<instance>")
        if self.owner is None or self._owner_left or (instance != self.owner and self.owner not in self.alive):
            restarted = self.owner is not None
            self._adopt(instance, stamp_ns, speedup, rx_s)
            return ClockVerdict(True, restarted=restarted)
        if instance != self.owner:
            return ClockVerdict(False, NOT_OWNER, f"instance {instance!r}: the clock is {self.owner!r}'s")
        if speedup != self._speedup:
            return ClockVerdict(False, SPEEDUP_CHANGED, f"speed-up {speedup:g}, the plant's is {self._speedup:g}")
        step = stamp_ns - self._last_ns
        if step < 0:
            return ClockVerdict(False, WENT_BACK, f"stamp {stamp_ns} is {-step * 1e-9:.3f} s before "
                                                  f"the clock's {self._last_ns}")
        gap_s = max(rx_s - self._last_rx_s, 0.0)
        refill = self.rate(speedup) * gap_s * 1e9
        credit = min(self._credit_ns + refill, self._cap_ns(speedup))
        extra, until = self._extra_ns, self._extra_until_s
        if gap_s > self.jitter_s:  # a stalled receiver or a link that was down: a backlog may follow
            extra, until = refill, rx_s + gap_s
        elif rx_s > until:
            extra = 0.0
        if step > credit + extra + self.min_step_ns:
            return ClockVerdict(False, JUMP_AHEAD, f"stamp {stamp_ns} is {step * 1e-9:.3f} s after the "
                                                   f"clock's {self._last_ns}, {gap_s:.3f} s of wall time "
                                                   f"later at x{speedup:g}")
        used_extra = min(float(step), extra)
        self._extra_ns, self._extra_until_s = extra - used_extra, until
        self._credit_ns = max(credit - (step - used_extra), 0.0)
        self._last_ns, self._last_rx_s = stamp_ns, rx_s
        return ClockVerdict(True)

