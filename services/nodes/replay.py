"""``lbcs replay FILE``: republish a recording's raw payloads on their original keys.

    lbcs replay FILE [--rate X] [--keys EXPR] [--start S] [--end S] [--loop] [Zenoh options]

Timing follows the recording's log times (receive times): message i goes out at
``wall0 + (log_i - log_0) / rate`` on a wall-clock schedule computed from the start, so errors
never accumulate (a late message does not delay the ones after it). ``--start``/``--end`` are
seconds from the first message of the recording. The last replayed Mission is also answered on
the mission queryable, so a controller started against the replay finds its mission.
``--prefix P`` moves every replayed key from the recording's prefix to ``P`` (as ``ros2 bag
play --remap``), so that a replay never lands on a live system's keys; without it the keys are
the recorded ones. A live service takes nothing of another mission or run (docs/interfaces.md,
*Meaning checks*): a replay onto a running system's prefix is rejected and counted there.
Only the bus channels are replayed (as their exact msgpack wire bytes, whether the recording
stored them as JSON or as msgpack), never the derived Foxglove ones. A damaged or cut file is
replayed from its intact part, with a warning saying how much was lost.

End of replay: Zenoh's session close drains the transmit queue for a bounded time only, so a
subscriber that is behind (a loaded machine, ``--rate 5``) lost the last messages. Before it
closes, the replayer sends a query on ``{prefix}/@sync/**`` and waits (``--sync-timeout``) for
every answer: a query travels behind the data on the same link and priority, so an answer
means that subscriber has received everything (its subscriber callbacks must be direct,
``zenoh.handlers.Callback(fn, indirect=False)``, as the recorder's are, so that they run in
order with the query's). ``lbcs record`` answers it (see :func:`declare_sync_queryable`); a
subscriber that does not answer gets no such guarantee.

Exit codes: 0 done (or interrupted), 2 bad file or option (one clear line, no traceback).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
import warnings
from dataclasses import dataclass, replace
from typing import NoReturn

from services.core.args import UsageError
from services.core.exit_codes import EXIT_OK
from services.core.timing import sleep_until
LOG = logging.getLogger("lbcs.replay")
SYNC_CHUNK = "@sync"


def sync_key(prefix: str, name: str = "**") -> str:
    """The key expression of the end-of-replay sync queryables (``name``: one subscriber's)."""
    return f"{prefix}/{SYNC_CHUNK}/{name}"


def declare_sync_queryable(session, prefix: str, name: str, info=None):
    """Answer the replayer's end-of-replay sync query (``info()``: optional reply text); returns it."""
    import zenoh

    key = sync_key(prefix, f"{name}/{session.info.zid}")

    def answer(query: zenoh.Query) -> None:
        query.reply(key, (info() if info is not None else name).encode())

    # Direct (not indirect) callback: it runs on the receiving thread, in order with the direct
    # subscriber callbacks of the data that came before the query.
    return session.declare_queryable(key, zenoh.handlers.Callback(answer, indirect=False))


@dataclass(frozen=True)
class ReplayOptions:
    """``lbcs replay``'s options, built once from the command line."""

    file: str
    rate: float = 1.0
    keys: tuple[str, ...] | None = None
    start_s: float | None = None
    end_s: float | None = None
    loop: bool = False
    spin_us: float = 500.0
    wait_subscribers_s: float = 0.0
    sync_timeout_s: float = 60.0
    prefix: str | None = None  # None: the recorded keys as they are

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "ReplayOptions":
        if args.start is not None and args.end is not None and args.end <= args.start:
            raise UsageError("--end", f"must be after --start = {args.start:g}, got {args.end:g}")
        return cls(file=args.file, rate=args.rate, keys=tuple(args.keys) if args.keys else None,
                   start_s=args.start, end_s=args.end, loop=args.loop, spin_us=args.spin_us,
                   wait_subscribers_s=args.wait_subscribers, sync_timeout_s=args.sync_timeout, prefix=args.prefix)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.core.args import duration_s, finite, key_expression, non_negative, positive
    from services.core.service import add_common_args

    parser.add_argument("file", metavar="FILE", help="MCAP recording (lbcs record)")
    parser.add_argument("--rate", type=positive, default=1.0, help="speed factor (2 = twice as fast; default 1)")
    parser.add_argument("--keys", action="append", default=None, metavar="EXPR", type=key_expression,
                        help="key expression(s) to replay, e.g. 'lbcs/default/plant/**' (repeatable; default all)")
    parser.add_argument("--start", type=duration_s, default=None, metavar="S",
                        help="start at S seconds from the first recorded message")
    parser.add_argument("--end", type=duration_s, default=None, metavar="S",
                        help="stop at S seconds from the first recorded message")
    parser.add_argument("--loop", action="store_true", help="start over at the end until interrupted")
    parser.add_argument("--spin-us", type=finite(0.0, 1e6), default=500.0,
                        help="busy-wait this long before each send for accuracy (default 500 us)")
    parser.add_argument("--wait-subscribers", type=duration_s, default=0.0, metavar="S",
                        help="wait up to S seconds for a subscriber to match before starting (default 0)")
    parser.add_argument("--sync-timeout", type=non_negative, default=60.0, metavar="S",
                        help="at the end, wait up to S seconds for the subscribers that answer the sync query "
                             "to have received everything (default 60; 0 = do not wait)")
    add_common_args(parser)
    # No --prefix: the recorded keys as they are. --prefix P: every recorded key moved under P.
    parser.set_defaults(prefix=None)


def source_prefix(meta: dict, keys: list[str]) -> str | None:
    """The prefix the recording was made under: its metadata's, else the one under which its
    first typed key parses (None if no key does)."""
    from interfaces.keys import Keys

    recorded = (meta.get("lbcs.recording") or {}).get("prefix")
    if recorded and all(k.startswith(recorded + "/") for k in keys):
        return recorded
    for key in keys:
        parts = key.split("/")
        for k in range(1, len(parts)):
            try:
                candidate = Keys("/".join(parts[:k]))
            except ValueError:
                continue
            if candidate.message_type_for_key(key) is not None:
                return candidate.prefix
    return None


def remap(key: str, source: str, target: str) -> str:
    """``key`` moved from under ``source`` to under ``target`` (as ``ros2 bag play --remap``)."""
    return target + key[len(source):] if key.startswith(source + "/") else key


def _error(msg: str) -> NoReturn:
    raise UsageError("", msg)


def run(args: argparse.Namespace) -> int:
    from interfaces.recording import RecordingError, read_messages

    options = ReplayOptions.from_args(args)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            first = next(iter(read_messages(options.file)), None)
            if first is None:
                return _error(f"{options.file}: the recording holds no bus messages")
            t_first = first.log_time_ns
            start_ns = None if options.start_s is None else t_first + round(options.start_s * 1e9)
            end_ns = None if options.end_s is None else t_first + round(options.end_s * 1e9)
            messages = list(read_messages(options.file, list(options.keys) if options.keys else None,
                                          start_ns, end_ns))
        for w in caught[-1:]:
            LOG.warning("%s", w.message)
            print(f"lbcs replay: warning: {w.message}", file=sys.stderr)
    except RecordingError as exc:
        return _error(str(exc))
    except OSError as exc:
        return _error(f"{options.file}: {exc.strerror or exc}")
    if not messages:
        return _error("no messages match the selected keys and time range")
    from interfaces.recording import read_metadata

    source = source_prefix(read_metadata(options.file), sorted({m.key for m in messages}))
    target = options.prefix
    if target is None:
        target = source or "lbcs/default"
    elif source is None:
        raise UsageError("--prefix", f"{target}: the recording's own prefix is unknown (no metadata, no "
                         "typed key), so its keys cannot be moved")
    elif source != target:
        messages = [replace(m, key=remap(m.key, source, target)) for m in messages]
        outside = sum(not m.key.startswith(target + "/") for m in messages)
        LOG.info("keys moved from %s/... to %s/...%s", source, target,
                 f" ({outside} messages outside {source}/ left as they are)" if outside else "")
    from services.core.service import ServiceOptions

    return _replay(ServiceOptions.from_args(args, prefix=target), options, messages)


def _replay(service_options, options: ReplayOptions, messages) -> int:
    import zenoh

    from interfaces.session import MSGPACK_ENCODING

    from services.core.service import Service

    with Service("replay", service_options) as svc:
        pubs: dict[str, zenoh.Publisher] = {}
        enc = zenoh.Encoding(MSGPACK_ENCODING)
        for m in messages:
            if m.key not in pubs:
                pubs[m.key] = svc.session.declare_publisher(
                    m.key, encoding=enc, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
                svc.announce("pub", m.key)
        def undeclare_all() -> None:
            for p in pubs.values():
                p.undeclare()

        svc.on_close(undeclare_all)
        last_mission: list[bytes] = []
        lock = threading.Lock()

        def answer(query: zenoh.Query) -> None:
            with lock:
                payload = last_mission[-1] if last_mission else None
            if payload is not None:
                query.reply(svc.keys.mission, payload, encoding=enc)

        if any(m.key == svc.keys.mission for m in messages):
            svc.queryable(svc.keys.mission, answer)
        if options.wait_subscribers_s > 0:
            deadline = time.monotonic() + options.wait_subscribers_s
            # zenoh's stub types matching_status as bool; at run time it is a MatchingStatus
            while not any(p.matching_status.matching for p in pubs.values()):  # type: ignore[attr-defined]
                if time.monotonic() > deadline or svc.stop.wait(0.01):
                    svc.log.warning("no subscriber after %.1f s: replaying anyway", options.wait_subscribers_s)
                    break
            else:
                svc.stop.wait(0.2)  # let the new route settle before the first put
        svc.running()
        spin_ns = round(options.spin_us * 1e3)
        t0 = messages[0].log_time_ns
        span_s = (messages[-1].log_time_ns - t0) * 1e-9
        svc.log.info("replaying %d messages on %d keys, %.2f s of recording at rate %g",
                     len(messages), len(pubs), span_s, options.rate)
        sent, rounds = 0, 0
        scale = 1.0 / options.rate
        while not svc.stop.is_set():
            wall0 = time.perf_counter_ns()
            for m in messages:
                due = wall0 + round((m.log_time_ns - t0) * scale)
                if not sleep_until(due, svc.stop, time.perf_counter_ns, spin_ns, spin=True):
                    break
                pubs[m.key].put(m.payload)
                if m.key == svc.keys.mission:
                    with lock:
                        last_mission[:] = [m.payload]
                sent += 1
            rounds += 1
            svc.rate_hz = sent / max((time.perf_counter_ns() - wall0) * 1e-9, 1e-9)
            if not options.loop:
                break
        synced = _final_sync(svc, options.sync_timeout_s) if options.sync_timeout_s > 0 and not svc.stop.is_set() else None
        svc.log.info("replay done: %d messages sent in %d round(s)", sent, rounds)
        tail = "" if synced is None else (f", received by every one of {len(synced)} sync-aware subscriber(s)"
                                          if synced else ", no subscriber answered the sync query "
                                          "(delivery of the last messages not confirmed)")
        print(f"replayed {sent} messages{tail}", file=sys.stderr)
    return EXIT_OK


def _final_sync(svc, timeout_s: float) -> list[str]:
    """Query every sync queryable behind the data just sent; the names of those that answered."""
    names = []
    try:
        for reply in svc.session.get(sync_key(svc.keys.prefix), timeout=timeout_s):
            if reply.ok is not None:
                names.append(str(reply.ok.key_expr))
    except Exception as exc:  # a failed sync must not turn a finished replay into an error
        svc.log.warning("end-of-replay sync failed: %s", exc)
    return names
