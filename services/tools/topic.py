"""``lbcs topic list | echo | hz | info | pub``: the bus as ``ros2 topic`` shows it.

    lbcs topic list [--window S] [--json]
    lbcs topic echo KEY [--count N] [--timeout S] [--field A.B] [--json]
    lbcs topic hz KEY [--window S] [--count N] [--timeout S] [--json]
    lbcs topic info KEY [--window S] [--json]
    lbcs topic pub KEY JSON [--count N] [--rate HZ] [--timeout S] [--json]

KEY is relative to ``--prefix`` (``plant/v0/pose``) or a full key under it
(``lbcs/default/plant/v0/pose``), and may hold Zenoh wildcards (``plant/*/pose``,
``vehicle/**``). Payloads are decoded with the message type of their key
(:meth:`interfaces.keys.Keys.message_type_for_key`); a payload that does not decode is shown
with the codec's reason (naming the field), never dropped silently. A per-vehicle key
(``plant/v0/pose``, ``vehicle/*/cmd``) is also read from the swarm-wide batch that carries it
(``plant/poses``, ``vehicle/cmds``), so it works under ``lbcs up``, whose plant publishes only
batches (:class:`services.tools.common.VehicleView`).

``--json`` prints JSON for other programs: ``list`` one object, ``echo`` one object per
message (``{"key", "type", "rx_ns", "msg"}``, ``"via"`` the batch key of an entry taken from a
batch, or ``{"key", "type", "rx_ns", "error"}``), ``hz`` one object per report. Rates are
measured at receipt on this machine (wall time; under a sped-up plant they are the sped-up rates).

Exit codes (services/core/exit_codes.py): 0 ok (also on Ctrl-C, and when the reader of a pipe
goes away, ``... | head``), 1 nothing arrived (``echo``/``hz`` stopped by ``--timeout`` or
``--count`` with no message, or fewer than ``--count``; ``list`` with nobody publishing; ``pub``
with no subscriber), 2 bad option or message.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import deque
from typing import Any, Callable

from services.core.args import positive, positive_int
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from services.tools.common import (
    Inbox, Received, VehicleView, check_field, decode_sample, emit, expr_type, field_path, field_value,
    message_to_json, period_stats, resolve_key, run_quietly, say, text_value, tool_session,
)

# kept for the tools and tests that imported them from here before services.tools.common
from services.tools.common import json_value  # noqa: F401  (re-exported)



def _keys_and_expr(args: argparse.Namespace) -> tuple[Any, str | None]:
    from interfaces.session import keys_from_args

    keys = keys_from_args(args)
    try:
        return keys, resolve_key(args.key, keys.prefix)
    except ValueError as exc:
        say(f"topic {args.action}", f"error: {exc}")
        return keys, None


def decoded(keys: Any, item: Received) -> tuple[str | None, Any, str | None]:
    """(type name, message, reason) of a received item (an entry of a batch is decoded already)."""
    if item.msg is not None:
        return type(item.msg).TYPE_NAME, item.msg, None
    return decode_sample(keys, item.key, item.payload)


# ----------------------------------------------------------------------------------------------
# list


def topic_list(args: argparse.Namespace) -> int:
    from interfaces.session import keys_from_args

    keys = keys_from_args(args)
    inbox = Inbox()
    seen: dict[str, dict[str, Any]] = {}
    with tool_session(args) as session:
        sub = session.declare_subscriber(keys.everything, inbox)
        try:
            deadline = time.monotonic() + args.window
            while (left := deadline - time.monotonic()) > 0:
                item = inbox.get(min(left, 0.1))
                if item is None:
                    continue
                type_name, msg, reason = decode_sample(keys, item.key, item.payload)
                entry = seen.setdefault(item.key, {"type": type_name, "times": [], "rejected": 0, "vehicles": None})
                entry["rejected"] += reason is not None
                entry["times"].append(item.t)
                if msg is not None and type_name in ("PoseBatch", "CommandBatch"):
                    entry["vehicles"] = len(msg.vehicle_ids)
        finally:
            sub.undeclare()
    topics: list[dict[str, Any]] = []
    for key in sorted(seen):
        e = seen[key]
        topics.append({"key": key, "type": e["type"], "count": len(e["times"]),
                       "rate_hz": period_stats(e["times"])["rate_hz"],
                       "rejected": e["rejected"], "vehicles": e["vehicles"]})
    if args.json:
        emit(json.dumps({"prefix": keys.prefix, "window_s": args.window, "topics": topics}))
    else:
        width = max((len(row["key"]) for row in topics), default=3)
        for row in topics:
            rate = "-" if row["rate_hz"] is None else f"{row['rate_hz']:.1f} Hz"
            bad = f"  ({row['rejected']} of {row['count']} payloads do not decode)" if row["rejected"] else ""
            many = f"  ({row['vehicles']} vehicles)" if row["vehicles"] is not None else ""
            emit(f"{row['key']:<{width}}  {row['type'] or '?':<16}  {rate:>10}{many}{bad}")
    if not topics:
        say("topic list", f"nothing published under {keys.prefix}/** within {args.window:g} s (is a system "
                          "running with this --prefix, and can this tool reach it: --connect)")
        return EXIT_FAILED
    return EXIT_OK


# ----------------------------------------------------------------------------------------------
# echo


def format_message(key: str, type_name: str | None, msg: Any, reason: str | None, via: str | None = None) -> str:
    """The human form of one message: a header line, then one ``field: value`` line per field."""
    head = f"--- {key}  [{type_name or '?'}]" + (f"  (from the batch {via})" if via else "")
    if msg is None:
        return f"{head}\n  rejected: {reason}"
    return "\n".join([head, *(f"  {name}: {text_value(value)}" for name, value in message_to_json(msg).items())])


def topic_echo(args: argparse.Namespace) -> int:
    keys, expr = _keys_and_expr(args)
    if expr is None:
        return EXIT_USAGE
    path = None
    if args.field is not None:
        try:
            path = field_path(args.field)
        except ValueError as exc:
            say("topic echo", f"error: {exc}")
            return EXIT_USAGE
        problem = check_field(expr_type(keys, expr), path)
        if problem is not None:
            say("topic echo", f"error: {problem}")
            return EXIT_USAGE
    inbox = Inbox()
    shown = 0
    with tool_session(args) as session:
        view = VehicleView(session, keys, expr, inbox)
        try:
            deadline = None if args.timeout is None else time.monotonic() + args.timeout
            while args.count is None or shown < args.count:
                wait = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
                if deadline is not None and wait <= 0:
                    break
                item = inbox.get(wait)
                if item is None:
                    continue
                type_name, msg, reason = decoded(keys, item)
                if path is not None and msg is not None:
                    try:
                        value = field_value(message_to_json(msg), path)
                    except KeyError as exc:
                        say("topic echo", f"error: --field {args.field}: {exc.args[0]} in {type_name} on {item.key}")
                        return EXIT_USAGE
                    emit(json.dumps({"key": item.key, "type": type_name, "rx_ns": item.rx_ns, "field": args.field,
                                     "value": value}) if args.json else text_value(value, limit=10**6))
                elif args.json:
                    body: dict[str, Any] = {"key": item.key, "type": type_name, "rx_ns": item.rx_ns}
                    body.update({"msg": message_to_json(msg)} if msg is not None else {"error": reason})
                    if item.via:
                        body["via"] = item.via
                    emit(json.dumps(body))
                else:
                    emit(format_message(item.key, type_name, msg, reason, item.via))
                shown += 1
        finally:
            view.close()
    if shown == 0 or (args.count is not None and shown < args.count):
        of = f"{shown} of {args.count} messages" if args.count is not None else "no message"
        say("topic echo", f"{of} on {expr} within {args.timeout:g} s{_batch_note(view)}")
        return EXIT_FAILED
    return EXIT_OK


def _batch_note(view: VehicleView) -> str:
    if not view.sources:
        return ""
    return f" (read from its own keys and from {', '.join(b for b, _ in view.sources)})"


# ----------------------------------------------------------------------------------------------
# hz


def topic_hz(args: argparse.Namespace) -> int:
    keys, expr = _keys_and_expr(args)
    if expr is None:
        return EXIT_USAGE
    inbox = Inbox()
    times: deque[float] = deque()
    seen_keys: set[str] = set()
    reports = total = 0
    with tool_session(args) as session:
        view = VehicleView(session, keys, expr, inbox)
        try:
            start = time.monotonic()
            end = start + args.timeout if args.timeout is not None else float("inf")
            next_report = start + 1.0
            while (args.count is None or reports < args.count) and time.monotonic() < end:
                item = inbox.get(min(0.1, next_report - time.monotonic(), end - time.monotonic()))
                if item is not None:
                    times.append(item.t)
                    seen_keys.add(item.key)
                    total += 1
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
            view.close()
    if total == 0:
        say("topic hz", f"no message on {expr} in {time.monotonic() - start:.1f} s{_batch_note(view)}")
        return EXIT_FAILED
    return EXIT_OK


# ----------------------------------------------------------------------------------------------
# CLI


def _listen_arg(p: argparse.ArgumentParser, default: float, what: str) -> None:
    """``--window S`` and its alias ``--timeout S``: how long a listing verb listens."""
    p.add_argument("--window", "--timeout", dest="window", type=positive, default=default,
                   metavar="S", help=f"{what} (default {default:g}; --timeout is the same)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from interfaces.session import add_session_args

    from services.tools import topic_info, topic_pub

    parser.epilog = ("examples: lbcs topic list; lbcs topic echo plant/v0/pose --count 3; "
                     "lbcs topic hz 'vehicle/*/cmd' --window 5; lbcs topic info plant/v0/pose")
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("list", help="keys published under the prefix, with message type and rate",
                       description="Listen for --window seconds and list every key that carried a "
                                   "message, with its message type and rate.",
                       epilog="example: lbcs topic list --window 3 --json")
    _listen_arg(p, 2.0, "how long to listen, s; health is published once a second")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_session_args(p)
    p = sub.add_parser("echo", help="print the messages on KEY, decoded, with their type",
                       description="Print every message on KEY (wildcards allowed), decoded with its "
                                   "message type; a per-vehicle key is also read from the batch that "
                                   "carries it.",
                       epilog="examples: lbcs topic echo plant/v0/pose --count 3 --json; "
                              "lbcs topic echo 'health/*'; lbcs topic echo plant/v0/pose --field x_m")
    p.add_argument("key", metavar="KEY", help="key or key expression, relative to --prefix or full")
    p.add_argument("--count", type=positive_int, default=None, metavar="N",
                   help="stop after N messages (default: until Ctrl-C)")
    p.add_argument("--timeout", type=positive, default=None, metavar="S",
                   help="stop after S seconds; exit 1 if no message (or fewer than --count) arrived "
                        "(default: no limit)")
    p.add_argument("--field", metavar="A.B", default=None,
                   help="print only this field (a dotted path, list items by index: lyapunov.0) "
                        "(default: the whole message)")
    p.add_argument("--json", action="store_true", help="one JSON object per message")
    add_session_args(p)
    p = sub.add_parser("hz", help="rate of the messages on KEY, with min/max/std of the period",
                       description="Once a second, print the rate of the messages on KEY over the last "
                                   "--window seconds and the min, max and std-dev of their period "
                                   "(receipt times on this machine).",
                       epilog="example: lbcs topic hz 'plant/*/pose' --window 5 --count 10")
    p.add_argument("key", metavar="KEY", help="key or key expression, relative to --prefix or full")
    p.add_argument("--window", type=positive, default=10.0, metavar="S",
                   help="statistics over the last S seconds (default 10)")
    p.add_argument("--count", type=positive_int, default=None, metavar="N",
                   help="stop after N reports (default: until Ctrl-C)")
    p.add_argument("--timeout", type=positive, default=None, metavar="S",
                   help="stop after S seconds; exit 1 if no message arrived (default: no limit)")
    p.add_argument("--json", action="store_true", help="one JSON object per report")
    add_session_args(p)
    topic_info.add_parser(sub, _listen_arg)
    topic_pub.add_parser(sub)


def _actions() -> dict[str, Callable[[argparse.Namespace], int]]:
    from services.tools import topic_info, topic_pub

    return {"list": topic_list, "echo": topic_echo, "hz": topic_hz, "info": topic_info.topic_info,
            "pub": topic_pub.topic_pub}


def run(args: argparse.Namespace) -> int:
    return run_quietly(lambda: _actions()[args.action](args))


__all__ = ("period_stats", "resolve_key", "format_message", "run", "add_arguments", "EXIT_FAILED", "EXIT_OK",
           "emit", "positive", "run_quietly")
