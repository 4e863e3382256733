"""``lbcs topic list | echo | hz``: look at the bus as ``ros2 topic`` does.

    lbcs topic list [--window S] [--json]
    lbcs topic echo KEY [--count N] [--timeout S] [--json]
    lbcs topic hz KEY [--window S] [--count N] [--json]

KEY is relative to ``--prefix`` (``plant/v0/pose``) or a full key under it
(``lbcs/default/plant/v0/pose``), and may hold Zenoh wildcards (``plant/*/pose``,
``vehicle/**``). Payloads are decoded with the message type of their key
(:meth:`interfaces.keys.Keys.message_type_for_key`); a payload that does not decode is shown
with the codec's reason (naming the field), never dropped silently.

``--json`` prints JSON for other programs: ``list`` one object, ``echo`` one object per
message (``{"key", "type", "rx_ns", "msg"}`` or ``{"key", "type", "rx_ns", "error"}``), ``hz``
one object per report. Rates are measured at receipt on this machine (wall time; under a
sped-up plant they are the sped-up rates).

Exit codes: 0 ok (also on Ctrl-C, and when the reader of a pipe goes away, ``... | head``),
1 nothing arrived (``echo --timeout``, ``list`` with nobody publishing), 2 bad option.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import re
import sys
import time
from collections import deque
from dataclasses import asdict
from typing import Any, Callable, Iterable

from services.core.exit_codes import EXIT_FAILED as EXIT_NOTHING, EXIT_OK, EXIT_USAGE as EXIT_BAD


class PipeClosed(Exception):
    """The reader of stdout went away (``lbcs topic echo KEY | head``)."""


# ----------------------------------------------------------------------------------------------
# Output shared by the bus tools (also used by services.tools.node)


def emit(text: str) -> None:
    """Print one line (or block) and flush; a closed pipe becomes :class:`PipeClosed`."""
    try:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    except BrokenPipeError:
        raise PipeClosed() from None


def quiet_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush does not complain."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def run_quietly(body: Callable[[], int]) -> int:
    """Run a tool: Ctrl-C and a closed pipe end it with code 0 and no traceback."""
    try:
        return body()
    except KeyboardInterrupt:
        return EXIT_OK
    except PipeClosed:
        quiet_stdout()
        return EXIT_OK


def json_value(value: Any) -> Any:
    """A message field as JSON data: tuples become lists, non-finite floats null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [json_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): json_value(v) for k, v in value.items()}
    return value


def message_to_json(msg: Any) -> dict[str, Any]:
    """A decoded message as a JSON object (field names as in interfaces/messages.py)."""
    return {k: json_value(v) for k, v in asdict(msg).items()}


def positive(kind: type, name: str) -> Callable[[str], Any]:
    """An argparse type: a number > 0 (``kind`` int or float), else one line naming the option."""
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {text!r}: not {'an integer' if kind is int else 'a number'}") from None
        if not value > 0 or (isinstance(value, float) and not math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{name} = {text}: must be > 0")
        return value
    return parse


# ----------------------------------------------------------------------------------------------
# Keys and decoding


def resolve_key(text: str, prefix: str) -> str:
    """KEY relative to the prefix, or a full key under it; checked as a Zenoh key expression."""
    import zenoh

    key = text.strip()
    if not key:
        raise ValueError(f"KEY {text!r}: empty")
    if key != prefix and not key.startswith(prefix + "/"):
        key = f"{prefix}/{key.lstrip('/')}"
    try:
        zenoh.KeyExpr(key)
    except Exception as exc:  # zenoh's ZError, with the Rust source location at the end
        why = re.sub(r"\s+at \S+:\d+\.?$", "", str(exc)).strip()
        raise ValueError(f"KEY {text!r}: {key!r} is not a valid Zenoh key expression ({why})") from None
    return key


def decode_sample(keys: Any, key: str, payload: bytes) -> tuple[str | None, Any, str | None]:
    """(type name, message or None, rejection reason or None) of one payload on ``key``.

    The type comes from the key layout; on a key outside it, from the payload's ``_t``."""
    from interfaces.codec import try_decode
    from interfaces.messages import MESSAGE_TYPES_BY_NAME
    from interfaces.recording.wire_json import unpack

    cls = keys.message_type_for_key(key)
    if cls is None:
        obj = unpack(payload)
        name = obj.get("_t") if isinstance(obj, dict) else None
        cls = MESSAGE_TYPES_BY_NAME.get(name) if isinstance(name, str) else None
        if cls is None:
            return None, None, f"unknown key, payload of {len(payload)} bytes is not a typed message"
    result = try_decode(cls, payload)
    return cls.TYPE_NAME, result.msg, result.reason


class Inbox:
    """Samples from Zenoh's callback thread, taken one by one in the main thread."""

    def __init__(self) -> None:
        self._q: queue.Queue[tuple[str, bytes, int, float]] = queue.Queue()

    def __call__(self, sample: Any) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.PUT:
            return
        self._q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(), time.monotonic()))

    def get(self, timeout_s: float) -> tuple[str, bytes, int, float] | None:
        try:
            return self._q.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    def drain(self) -> Iterable[tuple[str, bytes, int, float]]:
        while True:
            try:
                yield self._q.get_nowait()
            except queue.Empty:
                return


def _session(args: argparse.Namespace):
    from interfaces.session import open_session, session_config_from_args

    return open_session(session_config_from_args(args))


# ----------------------------------------------------------------------------------------------
# list


def period_stats(times_s: list[float]) -> dict[str, float | None]:
    """Rate and period statistics of arrival times (s), as ``ros2 topic hz`` gives them."""
    if len(times_s) < 2:
        return {"rate_hz": None, "min_period_s": None, "max_period_s": None, "std_period_s": None}
    periods = [b - a for a, b in zip(times_s, times_s[1:])]
    mean = sum(periods) / len(periods)
    std = math.sqrt(sum((p - mean) ** 2 for p in periods) / len(periods))
    return {"rate_hz": 1.0 / mean if mean > 0 else None, "min_period_s": min(periods),
            "max_period_s": max(periods), "std_period_s": std}


def topic_list(args: argparse.Namespace) -> int:
    from interfaces.session import keys_from_args

    keys = keys_from_args(args)
    inbox = Inbox()
    seen: dict[str, dict[str, Any]] = {}
    with _session(args) as session:
        sub = session.declare_subscriber(keys.everything, inbox)
        try:
            deadline = time.monotonic() + args.window
            while (left := deadline - time.monotonic()) > 0:
                item = inbox.get(min(left, 0.1))
                if item is None:
                    continue
                key, payload, _, t = item
                type_name, _, reason = decode_sample(keys, key, payload)
                entry = seen.setdefault(key, {"type": type_name, "times": [], "rejected": 0})
                entry["rejected"] += reason is not None
                entry["times"].append(t)
        finally:
            sub.undeclare()
    topics: list[dict[str, Any]] = []
    for key in sorted(seen):
        e = seen[key]
        topics.append({"key": key, "type": e["type"], "count": len(e["times"]),
                       "rate_hz": period_stats(e["times"])["rate_hz"],
                       "rejected": e["rejected"]})
    if args.json:
        emit(json.dumps({"prefix": keys.prefix, "window_s": args.window, "topics": topics}))
    else:
        width = max((len(row["key"]) for row in topics), default=3)
        for row in topics:
            rate = "-" if row["rate_hz"] is None else f"{row['rate_hz']:.1f} Hz"
            bad = f"  ({row['rejected']} of {row['count']} payloads do not decode)" if row["rejected"] else ""
            emit(f"{row['key']:<{width}}  {row['type'] or '?':<16}  {rate:>10}{bad}")
    if not topics:
        print(f"lbcs topic list: nothing published under {keys.prefix}/** within {args.window:g} s "
              "(is a system running with this --prefix, and can this tool reach it: --connect)",
              file=sys.stderr)
        return EXIT_NOTHING
    return EXIT_OK


# ----------------------------------------------------------------------------------------------
# echo


def format_message(key: str, type_name: str | None, msg: Any, reason: str | None) -> str:
    """The human form of one message: a header line, then one ``field: value`` line per field."""
    head = f"--- {key}  [{type_name or '?'}]"
    if msg is None:
        return f"{head}\n  rejected: {reason}"
    lines = [head]
    for name, value in message_to_json(msg).items():
        text = json.dumps(value) if isinstance(value, (dict, list, str)) else repr(value)
        lines.append(f"  {name}: {text if len(text) <= 200 else text[:197] + '...'}")
    return "\n".join(lines)


def topic_echo(args: argparse.Namespace) -> int:
    from interfaces.session import keys_from_args

    keys = keys_from_args(args)
    try:
        expr = resolve_key(args.key, keys.prefix)
    except ValueError as exc:
        print(f"lbcs topic echo: error: {exc}", file=sys.stderr)
        return EXIT_BAD
    inbox = Inbox()
    shown = 0
    with _session(args) as session:
        sub = session.declare_subscriber(expr, inbox)
        try:
            deadline = None if args.timeout is None else time.monotonic() + args.timeout
            while args.count is None or shown < args.count:
                wait = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
                if deadline is not None and wait <= 0:
                    break
                item = inbox.get(wait)
                if item is None:
                    continue
                key, payload, rx_ns, _ = item
                type_name, msg, reason = decode_sample(keys, key, payload)
                if args.json:
                    body: dict[str, Any] = {"key": key, "type": type_name, "rx_ns": rx_ns}
                    body.update({"msg": message_to_json(msg)} if msg is not None else {"error": reason})
                    emit(json.dumps(body))
                else:
                    emit(format_message(key, type_name, msg, reason))
                shown += 1
        finally:
            sub.undeclare()
    if args.count is not None and shown < args.count:
        print(f"lbcs topic echo: {shown} of {args.count} messages on {expr} within {args.timeout:g} s",
              file=sys.stderr)
        return EXIT_NOTHING
    return EXIT_OK


# ----------------------------------------------------------------------------------------------
# hz


def topic_hz(args: argparse.Namespace) -> int:
    from interfaces.session import keys_from_args

    keys = keys_from_args(args)
    try:
        expr = resolve_key(args.key, keys.prefix)
    except ValueError as exc:
        print(f"lbcs topic hz: error: {exc}", file=sys.stderr)
        return EXIT_BAD
    inbox = Inbox()
    times: deque[float] = deque()
    seen_keys: set[str] = set()
    reports = 0
    with _session(args) as session:
        sub = session.declare_subscriber(expr, inbox)
        try:
            next_report = time.monotonic() + 1.0
            while args.count is None or reports < args.count:
                item = inbox.get(min(0.1, next_report - time.monotonic()))
                if item is not None:
                    times.append(item[3])
                    seen_keys.add(item[0])
                now = time.monotonic()
                if now < next_report:
                    continue
                next_report = now + 1.0
                while times and times[0] < now - args.window:
                    times.popleft()
                stats = period_stats(list(times))
                reports += 1
                if args.json:
                    emit(json.dumps({"key": expr, "samples": len(times), "window_s": args.window,
                                     "keys": len(seen_keys), **stats}))
                elif stats["rate_hz"] is None:
                    emit(f"no new messages on {expr}" if not times else f"1 message on {expr} in the last {args.window:g} s")
                else:
                    emit(f"average rate: {stats['rate_hz']:.3f}\n"
                         f"\tmin: {stats['min_period_s']:.3f}s max: {stats['max_period_s']:.3f}s "
                         f"std dev: {stats['std_period_s']:.5f}s window: {len(times)}")
        finally:
            sub.undeclare()
    return EXIT_OK


# ----------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from interfaces.session import add_session_args

    parser.epilog = ("examples: lbcs topic list; lbcs topic echo 'plant/v0/pose' --count 3; "
                     "lbcs topic hz 'vehicle/*/cmd' --window 5")
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("list", help="keys published under the prefix, with message type and rate",
                       description="Listen for --window seconds and list every key that carried a "
                                   "message, with its message type and rate.",
                       epilog="example: lbcs topic list --window 3 --json")
    p.add_argument("--window", type=positive(float, "--window"), default=2.0, metavar="S",
                   help="how long to listen, s (default 2; health is published once a second)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_session_args(p)
    p = sub.add_parser("echo", help="print the messages on KEY, decoded, with their type",
                       description="Print every message on KEY (wildcards allowed), decoded with its "
                                   "message type.",
                       epilog="examples: lbcs topic echo plant/v0/pose --count 3 --json; "
                              "lbcs topic echo 'health/*'")
    p.add_argument("key", metavar="KEY", help="key or key expression, relative to --prefix or full")
    p.add_argument("--count", type=positive(int, "--count"), default=None, metavar="N",
                   help="stop after N messages (default: until Ctrl-C)")
    p.add_argument("--timeout", type=positive(float, "--timeout"), default=None, metavar="S",
                   help="stop after S seconds; with --count, exit 1 if fewer arrived (default: no limit)")
    p.add_argument("--json", action="store_true", help="one JSON object per message")
    add_session_args(p)
    p = sub.add_parser("hz", help="rate of the messages on KEY, with min/max/std of the period",
                       description="Once a second, print the rate of the messages on KEY over the last "
                                   "--window seconds and the min, max and std-dev of their period "
                                   "(receipt times on this machine).",
                       epilog="example: lbcs topic hz 'plant/*/pose' --window 5 --count 10")
    p.add_argument("key", metavar="KEY", help="key or key expression, relative to --prefix or full")
    p.add_argument("--window", type=positive(float, "--window"), default=10.0, metavar="S",
                   help="statistics over the last S seconds (default 10)")
    p.add_argument("--count", type=positive(int, "--count"), default=None, metavar="N",
                   help="stop after N reports (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="one JSON object per report")
    add_session_args(p)


ACTIONS: dict[str, Callable[[argparse.Namespace], int]] = {
    "list": topic_list, "echo": topic_echo, "hz": topic_hz,
}


def run(args: argparse.Namespace) -> int:
    return run_quietly(lambda: ACTIONS[args.action](args))
