"""The launcher's watchdog, like systemd's ``WatchdogSec``: a service must prove progress.

Every service's Health carries ``progress``, a counter that only its main loop advances (the
controller's ticks, the plant's physics steps, the mission's judge loop, the recorder's loop;
:meth:`services.core.service.Service.beat`). A service whose counter has not moved for
``timeout_s`` (wall seconds, as the launcher receives its Health) is hung: alive, holding its
sockets and its liveliness token, doing nothing (SIGSTOP, a deadlock, a blocked call). The
launcher kills it and restarts it as it restarts a dead one.

A service is held to ``timeout_s`` once it has reported progress twice; before that (start-up,
a first numba compilation, may take long) it is held to ``START_TIMEOUT_S``, like systemd's
``TimeoutStartSec``, once its loop has run at all (progress > 0: a service still waiting for its
first tick waits on another service, which is watched itself). So a service stopped in its first
seconds is caught too, later. Only the instance the launcher started (``--instance``) is watched:
Health of another run on the same prefix (a replay) is not this run's. A SIGSTOPped process
publishes no Health at all; that stops its counter too. Pure logic, the clock injected.

A stall is counted only while the launcher hears the bus: up to ``DEAF_AFTER_S`` after the last
Health from any watched service. A launcher starved of CPU (a busy machine) or whose Health
arrives late, all at once, has heard nothing, which is no evidence that any one service is hung;
without this rule it woke to find every counter 5 s old and killed a healthy service. A service
stopped alone is still caught: the others' Health goes on arriving.
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_WATCHDOG_S = 5.0  # below Zenoh's lease (10 s), above the slowest loop's beat (1 s) + Health's period
MIN_WATCHDOG_S = 2.0
START_TIMEOUT_S = 30.0  # a first tick's compilation takes ~20 s on a cold cache
DEAF_AFTER_S = 2.0  # every service publishes Health once a second: silence from all of them is ours


@dataclass
class _Seen:
    progress: int
    changed_s: float
    moves: int = 0


class Watchdog:
    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._seen: dict[str, _Seen] = {}  # instance -> its progress
        self._heard_s = -float("inf")  # the last Health from any watched instance

    def on_health(self, instance: str, progress: int, now_s: float) -> None:
        self._heard_s = max(self._heard_s, now_s)
        seen = self._seen.get(instance)
        if seen is None:
            self._seen[instance] = _Seen(progress, now_s)
        elif progress != seen.progress:
            seen.progress, seen.changed_s, seen.moves = progress, now_s, seen.moves + 1

    def forget(self, instance: str) -> None:
        self._seen.pop(instance, None)

    def stalled_s(self, instance: str, now_s: float) -> float:
        """Wall seconds without progress of a watched instance while the bus was heard (0 while
        not watched: never heard, or its loop not run yet)."""
        seen = self._seen.get(instance)
        if seen is None or seen.progress <= 0:
            return 0.0
        return max(min(now_s, self._heard_s + DEAF_AFTER_S) - seen.changed_s, 0.0)

    def limit_s(self, instance: str) -> float:
        """The stall that makes this instance hung: the timeout, or the start-up allowance."""
        seen = self._seen.get(instance)
        started = seen is not None and seen.moves >= 2
        return self.timeout_s if started else max(self.timeout_s, START_TIMEOUT_S)

    def hung(self, instance: str, now_s: float) -> bool:
        return self.timeout_s > 0 and self.stalled_s(instance, now_s) > self.limit_s(instance)
