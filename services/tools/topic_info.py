"""``lbcs topic info KEY``: type, rate, publishers and subscribers of a key, as ``ros2 topic info -v``.

Who publishes and who subscribes comes from the graph tokens every service declares for its
publishers, subscribers and queryables (``<prefix>/graph/<service>/<instance>/<kind>/<key>``,
:meth:`interfaces.keys.Keys.graph`; rmw_zenoh's ``@ros2_lv`` tokens are the same idea). A
token's key expression matches KEY when the two intersect (``plant/*/pose`` subscribes to
``plant/v0/pose``). For a per-vehicle key, the publishers of the batch that carries it
(``plant/poses`` for ``plant/v0/pose``) are listed too, marked with that batch.

Programs that are not our services (another ``topic echo``, a ROS 2 bridge) declare no token;
for a key without wildcards Zenoh's own matching status tells whether *any* subscriber outside
this tool exists (``other_subscribers``: true or false).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from typing import Any, Callable

from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from services.tools.common import Inbox, VehicleView, batch_sources, emit, say, tool_session


class GraphSet:
    """(service, instance, kind, key expression) of the graph tokens, kept current by a
    liveliness subscriber with history."""

    def __init__(self, keys: Any) -> None:
        self._keys = keys
        self._lock = threading.Lock()
        self._tokens: set[tuple[str, str, str, str]] = set()

    def __call__(self, sample: Any) -> None:
        import zenoh

        parsed = self._keys.parse_graph(str(sample.key_expr))
        if parsed is None:
            return
        with self._lock:
            (self._tokens.add if sample.kind == zenoh.SampleKind.PUT else self._tokens.discard)(parsed)

    def snapshot(self) -> set[tuple[str, str, str, str]]:
        with self._lock:
            return set(self._tokens)


def matching(tokens: set[tuple[str, str, str, str]], expr: str, kind: str) -> list[dict[str, str]]:
    """The instances whose ``kind`` token intersects ``expr``, sorted."""
    import zenoh

    want = zenoh.KeyExpr(expr)
    rows = {(svc, inst, key) for svc, inst, k, key in tokens if k == kind and want.intersects(zenoh.KeyExpr(key))}
    return [{"service": s, "instance": i, "key": k} for s, i, k in sorted(rows)]


def topic_info(args: argparse.Namespace) -> int:
    import zenoh

    from interfaces.session import keys_from_args
    from services.tools.common import expr_type, period_stats, resolve_key

    keys = keys_from_args(args)
    try:
        expr = resolve_key(args.key, keys.prefix)
    except ValueError as exc:
        say("topic info", f"error: {exc}")
        return EXIT_USAGE
    cls = expr_type(keys, expr)
    concrete = not any(c in expr for c in "*$")
    graph = GraphSet(keys)
    inbox = Inbox()
    times: list[float] = []
    via: set[str] = set()
    others: bool | None = None
    with tool_session(args) as session:
        live = session.liveliness().declare_subscriber(keys.graph_all, graph, history=True)
        view = VehicleView(session, keys, expr, inbox)
        probe = (session.declare_publisher(expr, allowed_destination=zenoh.Locality.REMOTE)
                 if concrete else None)
        try:
            deadline = time.monotonic() + args.window
            while (left := deadline - time.monotonic()) > 0:
                item = inbox.get(min(left, 0.1))
                if item is not None:
                    times.append(item.t)
                    if item.via:
                        via.add(item.via)
            if probe is not None:
                status = probe.matching_status
                others = bool(getattr(status, "matching", status))
        finally:
            if probe is not None:
                probe.undeclare()
            view.close()
            live.undeclare()
    tokens = graph.snapshot()
    publishers = matching(tokens, expr, "pub")
    for batch, _ in batch_sources(expr, keys.prefix):
        for row in matching(tokens, batch, "pub"):
            publishers.append({**row, "batch": batch})
    doc = {"key": expr, "type": cls.TYPE_NAME if cls else None, "count": len(times),
           "rate_hz": period_stats(times)["rate_hz"], "window_s": args.window, "via": sorted(via),
           "publishers": publishers, "subscribers": matching(tokens, expr, "sub"),
           "queryables": matching(tokens, expr, "query"), "other_subscribers": others}
    if args.json:
        emit(json.dumps(doc))
    else:
        emit(format_info(doc))
    if not (times or publishers or doc["subscribers"] or doc["queryables"]):
        say("topic info", f"nobody publishes or subscribes to {expr} under {keys.prefix} (no message and no "
                          f"graph token within {args.window:g} s)")
        return EXIT_FAILED
    return EXIT_OK


def format_info(doc: dict[str, Any]) -> str:
    rate = "-" if doc["rate_hz"] is None else f"{doc['rate_hz']:.1f} Hz"
    via = f", from {', '.join(doc['via'])}" if doc["via"] else ""
    lines = [f"Key: {doc['key']}", f"Type: {doc['type'] or '?'}",
             f"Rate: {rate} ({doc['count']} messages in {doc['window_s']:g} s{via})"]

    def block(title: str, rows: list[dict[str, str]]) -> None:
        lines.append(f"{title}: {len(rows)}")
        for r in rows:
            where = f"in the batch {r['batch']}" if r.get("batch") else f"on {r['key']}"
            lines.append(f"  {r['service']}/{r['instance']}  {where}")

    block("Publishers", doc["publishers"])
    block("Subscribers", doc["subscribers"])
    if doc["queryables"]:
        block("Queryables", doc["queryables"])
    if doc["other_subscribers"] is not None:
        lines.append(f"Any subscriber besides this tool (Zenoh matching): {'yes' if doc['other_subscribers'] else 'no'}")
    return "\n".join(lines)


def add_parser(sub: Any, listen_arg: Callable[[argparse.ArgumentParser, float, str], None]) -> None:
    from interfaces.session import add_session_args

    p = sub.add_parser("info", help="type, rate, publishers and subscribers of KEY",
                       description="Listen for --window seconds: the message type of KEY, its rate, and "
                                   "the service instances that publish, subscribe to or answer it (from "
                                   "their graph tokens), as ros2 topic info -v.",
                       epilog="examples: lbcs topic info plant/v0/pose; lbcs topic info vehicle/cmds --json")
    p.add_argument("key", metavar="KEY", help="key or key expression, relative to --prefix or full")
    listen_arg(p, 2.0, "how long to listen, s")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_session_args(p)
