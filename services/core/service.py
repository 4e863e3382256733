"""What every service shares: lifecycle, liveliness, health, pub/sub (clocks: :mod:`services.core.clock`).

A service is a thin adapter: it builds its pure core, then runs inside :class:`Service`, which
opens the Zenoh session, declares the liveliness token, publishes health once a second, turns
SIGINT/SIGTERM into an orderly stop (the service's own stop hooks first, e.g. zero velocity,
then the session closed) and yields the exit code.

Clock domain: with ``--sim-time`` a service follows the plant's ``Clock`` messages (like ROS's
``use_sim_time``): rates and timeouts are in simulated time and stamps are simulated ns.
Otherwise stamps are wall ``time.time_ns()``.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import signal
import socket
import threading
from dataclasses import dataclass
from typing import Callable, TypeVar

import zenoh

from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import Clock, Health
from interfaces.session import (
    Publisher, SessionConfig, add_session_args, keys_from_args, open_session, session_config_from_args,
    subscribe_typed,
)

from services.core.args import UsageError, positive_duration_s
from services.core.clock import ClockSource, SimClock, Tick, TickTimer, WallClock  # noqa: F401 (re-exported)
from services.core.clock_check import CLOCK_OWNER_SERVICE, ClockGate  # noqa: F401 (ClockGate re-exported)
from services.core.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE  # noqa: F401 (re-exported)
from services.core.vehicle_input import DEFAULT_FUTURE_TOLERANCE_S, VehicleInput

LOG = logging.getLogger("lbcs")

M = TypeVar("M")


def add_common_args(parser: argparse.ArgumentParser) -> None:
    add_session_args(parser)
    parser.add_argument("--sim-time", action="store_true",
                        help="follow the plant's simulated clock (rates and timeouts in sim time)")
    parser.add_argument("--instance", default=None, help="instance name (default host-pid)")
    parser.add_argument("--stamp-tolerance", type=positive_duration_s, default=DEFAULT_FUTURE_TOLERANCE_S,
                        metavar="S", help="reject a pose or command stamped more than S seconds ahead "
                        f"of this service's clock (default {DEFAULT_FUTURE_TOLERANCE_S})")


@dataclass(frozen=True)
class ServiceOptions:
    """What every service takes from its command line (:func:`add_common_args`), built once."""

    session: SessionConfig
    keys: Keys
    instance: str | None = None  # None: host-pid
    sim_time: bool = False       # follow the plant's Clock
    stamp_tolerance_s: float = DEFAULT_FUTURE_TOLERANCE_S

    @classmethod
    def from_args(cls, args: argparse.Namespace, *, prefix: str | None = None) -> "ServiceOptions":
        """``prefix``: the one a command decided (a replay: its recording's) where ``--prefix`` is
        not given; the system is found under it as under ``--prefix``."""
        if prefix is not None and getattr(args, "prefix", None) is None:
            args = argparse.Namespace(**{**vars(args), "prefix": prefix, "_lbcs_target": None})
        return cls(session=session_config_from_args(args), keys=keys_from_args(args),
                   instance=getattr(args, "instance", None), sim_time=bool(getattr(args, "sim_time", False)),
                   stamp_tolerance_s=getattr(args, "stamp_tolerance", DEFAULT_FUTURE_TOLERANCE_S))


class Service:
    """Scoped lifecycle of one service process. Use as ``with Service(...) as svc: ...``."""

    def __init__(self, name: str, options: ServiceOptions) -> None:
        self.name = name
        self.options = options
        self.instance = options.instance or f"{socket.gethostname()}-{os.getpid()}"
        self.keys: Keys = options.keys
        self.stop = threading.Event()
        self.rejects = RejectCounter(logging.getLogger(f"lbcs.{name}"))
        self.received = 0
        self.rate_hz = 0.0
        self.progress = 0  # advanced by the main loop only (beat()): the watchdog's proof of work
        self.detail = ""
        self.state = "starting"
        self.log = logging.getLogger(f"lbcs.{name}")
        self._stop_hooks: list[Callable[[], None]] = []
        self._cleanup: list[Callable[[], None]] = []
        self._session: zenoh.Session | None = None
        self.clock: ClockSource = WallClock()
        self._signal = 0
        self._graph: dict[tuple[str, str], set[str]] = {}  # (kind, pattern) -> keys announced

    # -- lifecycle -----------------------------------------------------------------------------
    @property
    def session(self) -> zenoh.Session:
        """The open session (from ``with Service(...)`` on)."""
        if self._session is None:
            raise RuntimeError(f"{self.name}: the session is used before the service started")
        return self._session

    def __enter__(self) -> "Service":
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        self._session = open_session(self.options.session)
        self._cleanup.append(self._session.close)
        token = self.session.liveliness().declare_token(self.keys.alive(self.name, self.instance))
        self._cleanup.append(token.undeclare)
        if self.options.sim_time:
            self.clock = self._follow_clock()
        self._health_pub = Publisher(self.session, self.keys.health(self.name), Health)
        self.announce("pub", self.keys.health(self.name))
        threading.Thread(target=self._health_loop, name=f"{self.name}-health", daemon=True).start()
        self.log.info("%s %s started (prefix %s)", self.name, self.instance, self.keys.prefix)
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.state = "stopping"
        self.stop.set()
        if isinstance(exc, UsageError):  # found once the mission was known: services.cli prints it
            self.log.error("%s", exc)
        elif exc is not None and not isinstance(exc, (KeyboardInterrupt, SystemExit)):
            self.log.error("%s failed: %s", self.name, exc, exc_info=(exc_type, exc, tb))
        for hook in self._stop_hooks:  # e.g. zero velocity, flush recordings
            self._run_quietly(hook)
        self._publish_health()
        for fn in reversed(self._cleanup):
            self._run_quietly(fn)
        self.log.info("%s %s stopped", self.name, self.instance)
        return isinstance(exc, KeyboardInterrupt)

    def _follow_clock(self) -> "SimClock":
        """The plant's clock, from the plant that owns it (its liveliness token known first)."""
        sim = SimClock(self.rejects)
        owners = f"{self.keys.prefix}/alive/{CLOCK_OWNER_SERVICE}/*"

        def on_token(sample: zenoh.Sample) -> None:
            sim.on_token(str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT)

        for reply in self.session.liveliness().get(owners, timeout=1.0):  # the plants up now
            if reply.ok is not None:
                on_token(reply.ok)
        sub = self.session.liveliness().declare_subscriber(owners, on_token, history=True)
        self._cleanup.append(sub.undeclare)
        self.subscribe(self.keys.clock, Clock, sim.on_clock)
        return sim

    def _run_quietly(self, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception:
            self.log.exception("during shutdown of %s", self.name)

    def _on_signal(self, signum: int, frame) -> None:
        self._signal = signum
        self.stop.set()

    @property
    def interrupted(self) -> bool:
        return self._signal != 0

    def on_stop(self, hook: Callable[[], None]) -> None:
        """Run ``hook`` first thing when stopping (before the session closes)."""
        self._stop_hooks.append(hook)

    def on_close(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` while closing, before what was opened earlier (undeclare a queryable...)."""
        self._cleanup.append(fn)

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        """Answer queries on ``key``; an exception in ``handler`` is logged, never raised."""
        def guarded(query: zenoh.Query) -> None:
            try:
                handler(query)
            except Exception:
                self.log.exception("answering a query on %s", key)

        self.on_close(self.session.declare_queryable(key, guarded).undeclare)
        self.announce("query", key)

    # Past this many keys of one per-vehicle pattern, the pattern stands for the rest (a plant of
    # 10,000 vehicles on per-vehicle keys declares 64 tokens and plant/*/pose, not 10,000).
    GRAPH_KEYS_PER_PATTERN = 64

    def announce(self, kind: str, key: str) -> None:
        """Declare the graph token saying that this instance publishes (``pub``), subscribes to
        (``sub``) or answers (``query``) ``key``: what ``lbcs topic info`` reads, as ``ros2 topic
        info`` reads rmw_zenoh's tokens. Best effort: a token that cannot be declared is logged."""
        announced = self._graph
        if not key.startswith(self.keys.prefix + "/"):
            return  # the graph of a prefix holds its own keys only
        try:
            vid = self.keys.vehicle_id_from_key(key)
            pattern = key.replace(f"/{vid}/", "/*/", 1)
        except ValueError:
            pattern = key
        group = announced.setdefault((kind, pattern), set())
        if key in group or pattern in group:
            return
        if key != pattern and len(group) >= self.GRAPH_KEYS_PER_PATTERN:
            key = pattern
        try:
            token = self.session.liveliness().declare_token(self.keys.graph(self.name, self.instance, kind, key))
        except Exception as exc:  # zenoh's ZError; the graph is for tools, never worth a failure
            self.log.warning("cannot declare the graph token of %s %s: %s", kind, key, exc)
            return
        group.add(key)
        self._cleanup.append(token.undeclare)

    def running(self) -> None:
        """Start-up is over: move what it allocated out of the collector's way, so that a
        full collection (tens of ms with a big heap) does not stall a tick."""
        gc.collect()
        gc.freeze()
        self.state = "running"

    def beat(self) -> None:
        """The main loop made progress (a tick, a step, a judgement, or a bounded wait for one)."""
        self.progress += 1

    def beat_while_waiting(self, also: Callable[[], None] | None = None) -> None:
        """From now on, waiting for simulated time (a plant that is restarting) is progress too:
        call once the loop has shown it works (after a first tick, which may compile for ~20 s).
        ``also`` runs beside each beat (every ~50 ms of the wait)."""
        if isinstance(self.clock, SimClock):
            def on_wait() -> None:
                self.beat()
                if also is not None:
                    also()
            self.clock.on_wait = on_wait

    # -- messaging -----------------------------------------------------------------------------
    def publisher(self, key: str, cls: type[M]) -> Publisher[M]:
        # BLOCK, not Zenoh's default DROP: under a burst (lockstep, speed-up) a dropped pose or
        # command is a lost control input; a full queue should slow the sender instead.
        pub: Publisher[M] = Publisher(self.session, key, cls, congestion_control=zenoh.CongestionControl.BLOCK)
        self._cleanup.append(pub.close)
        self.announce("pub", key)
        return pub

    def subscribe(self, key: str, cls: type, handler) -> zenoh.Subscriber:
        def counted(msg, k, rx_ns):
            if self.stop.is_set():  # shutting down: publishers may be gone already
                return
            self.received += 1
            handler(msg, k, rx_ns)

        sub = subscribe_typed(self.session, key, cls, counted, self.rejects, logger=self.log)
        self._cleanup.append(sub.undeclare)
        self.announce("sub", key)
        return sub

    def watch_peers(self, on_change: Callable[[str, str, bool], None] | None = None) -> None:
        """Follow every service's liveliness token: log joins and leaves (a killed peer's token
        goes within milliseconds, a hung one's at lease expiry) and call
        ``on_change(service, instance, alive)``. ``self.peers`` holds who is alive now."""
        self.peers: dict[str, set[str]] = {}

        def on_sample(sample: zenoh.Sample) -> None:
            parts = str(sample.key_expr).split("/")
            service, instance = (parts[-2], parts[-1]) if len(parts) >= 2 else ("?", "?")
            alive = sample.kind == zenoh.SampleKind.PUT
            group = self.peers.setdefault(service, set())
            was = bool(group)
            (group.add if alive else group.discard)(instance)
            if (service, instance) != (self.name, self.instance):
                restarted = alive and was
                self.log.info("peer %s/%s %s", service, instance,
                              "joined (another instance is up)" if restarted else ("joined" if alive else "left"))
                if on_change is not None:
                    on_change(service, instance, alive)

        sub = self.session.liveliness().declare_subscriber(self.keys.alive_all, on_sample, history=True)
        self._cleanup.append(sub.undeclare)

    def is_alive(self, service: str, instance: str) -> bool:
        """Whether ``service``/``instance`` has a live liveliness token (needs watch_peers())."""
        return instance in getattr(self, "peers", {}).get(service, ())

    def vehicle_input(self, ids: tuple[str, ...]) -> VehicleInput:
        """The per-vehicle message checks (mission ids, key, clock) counted in ``rejects``."""
        clock = self.clock

        def now_ns() -> int:
            return clock.now_ns() if getattr(clock, "started", True) else -1

        def rate() -> float:
            # A run "as fast as possible" publishes a tiny speed-up: its rate is unknown, allow 20x.
            speedup = getattr(clock, "speedup", 1.0)
            return 20.0 if speedup < 1e-6 else speedup

        return VehicleInput(ids, self.keys, self.rejects, now_ns,
                            self.options.stamp_tolerance_s, rate)

    def wait_clock(self, timeout_s: float = 30.0) -> bool:
        """With --sim-time, wait for the first Clock message; True at once on wall time."""
        if isinstance(self.clock, SimClock):
            ok = self.clock.wait_started(self.stop, timeout_s)
            if not ok and not self.stop.is_set():
                self.log.error("no simulated clock on %s within %.0f s", self.keys.clock, timeout_s)
            return ok
        return True

    # -- health --------------------------------------------------------------------------------
    def _health_loop(self) -> None:
        while not self.stop.wait(1.0):
            self._publish_health()

    def _publish_health(self) -> None:
        try:
            snap = self.rejects.snapshot()
            self._health_pub.publish(
                stamp_ns=self.clock.now_ns(), service=self.name,
                instance=self.instance, state=self.state, received=self.received,
                rejected=self.rejects.total, rejected_by_reason={k[:256]: v for k, v in snap.items()},
                rate_hz=float(self.rate_hz), detail=self.detail[:256], progress=self.progress)
        except Exception:
            self.log.exception("cannot publish health")
