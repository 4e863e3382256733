"""``lbcs node list``: the service instances on the bus, as ``ros2 node list`` shows nodes.

    lbcs node list [--window S | --timeout S] [--json]

Who is up comes from the liveliness tokens ``<prefix>/alive/<service>/<instance>`` (a
liveliness subscriber with history, so instances that started before this tool are seen); what each one is doing comes from the
latest Health message of that instance on ``<prefix>/health/<service>`` (published once a
second): state, rate, payloads received and rejected, and the top rejection reasons. The tool
listens for at least 1.5 s (a health period and then some), then stops once the tokens and the
health reports name the same instances, or after ``--window`` seconds.

An instance that publishes health but holds no token is listed with ``alive: false`` (its
token went, e.g. a hung process at lease expiry); one with a token but no health within the
window has ``state: null``.

Exit codes: 0 ok (also on Ctrl-C and a closed pipe), 1 nobody on the bus, 2 bad option.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

from services.core.args import positive
from services.core.exit_codes import EXIT_FAILED, EXIT_OK
from services.tools.common import emit, run_quietly, tool_session

TOP_REASONS = 3
MIN_LISTEN_S = 1.5  # more than the 1 s health period


class AliveSet:
    """(service, instance) of the liveliness tokens under ``alive/**``, kept current by a
    liveliness subscriber with history (tokens of peers arrive as this session meets them)."""

    def __init__(self, prefix: str) -> None:
        self._head = prefix + "/alive/"
        self._lock = threading.Lock()
        self._alive: set[tuple[str, str]] = set()

    def __call__(self, sample: Any) -> None:
        import zenoh

        key = str(sample.key_expr)
        parts = key[len(self._head):].split("/") if key.startswith(self._head) else []
        if len(parts) != 2:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add((parts[0], parts[1]))
            else:
                self._alive.discard((parts[0], parts[1]))

    def snapshot(self) -> set[tuple[str, str]]:
        with self._lock:
            return set(self._alive)


def node_rows(alive: set[tuple[str, str]], health: dict[tuple[str, str], Any]) -> list[dict[str, Any]]:
    """One row per instance: liveliness joined with its latest Health (either may be missing)."""
    rows = []
    for service, instance in sorted(alive | set(health)):
        h = health.get((service, instance))
        reasons = sorted((h.rejected_by_reason.items() if h else ()), key=lambda kv: (-kv[1], kv[0]))
        rows.append({
            "service": service, "instance": instance, "alive": (service, instance) in alive,
            "state": h.state if h else None, "rate_hz": h.rate_hz if h else None,
            "received": h.received if h else None, "rejected": h.rejected if h else None,
            "top_rejections": [{"reason": k, "count": v} for k, v in reasons[:TOP_REASONS]],
            "detail": h.detail if h else None,
        })
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    head = ("SERVICE", "INSTANCE", "STATE", "RATE_HZ", "RECEIVED", "REJECTED", "TOP REJECTIONS")
    table = [head]
    for r in rows:
        state = r["state"] or "no health"
        if not r["alive"]:
            state += " (no token)"
        top = "; ".join(f"{t['reason']} x{t['count']}" for t in r["top_rejections"])
        table.append((r["service"], r["instance"], state,
                      "-" if r["rate_hz"] is None else f"{r['rate_hz']:.1f}",
                      "-" if r["received"] is None else str(r["received"]),
                      "-" if r["rejected"] is None else str(r["rejected"]), top))
    widths = [max(len(row[i]) for row in table) for i in range(len(head) - 1)]
    return "\n".join(("  ".join(c.ljust(w) for c, w in zip(row[:-1], widths)) + "  " + row[-1]).rstrip()
                     for row in table)


def node_list(args: argparse.Namespace) -> int:
    from interfaces.codec import RejectCounter
    from interfaces.messages import Health
    from interfaces.session import keys_from_args, subscribe_typed

    keys = keys_from_args(args)
    health: dict[tuple[str, str], Health] = {}
    lock = threading.Lock()

    def on_health(msg: Health, key: str, rx_ns: int) -> None:
        with lock:
            health[(msg.service, msg.instance)] = msg

    alive = AliveSet(keys.prefix)
    with tool_session(args) as session:
        sub = subscribe_typed(session, keys.health_all, Health, on_health, RejectCounter())
        live = session.liveliness().declare_subscriber(keys.alive_all, alive, history=True)
        try:
            # Peers are met one by one and each reports its health once a second: listen for at
            # least a health period, then stop once tokens and health reports name the same
            # instances (or at the end of the window).
            t0 = time.monotonic()
            while (elapsed := time.monotonic() - t0) < args.window:
                if elapsed >= min(MIN_LISTEN_S, args.window):
                    with lock:
                        reported = set(health)
                    tokens = alive.snapshot()
                    if tokens and tokens == reported:
                        break
                time.sleep(0.05)
        finally:
            live.undeclare()
            sub.undeclare()
    with lock:
        rows = node_rows(alive.snapshot(), dict(health))
    if args.json:
        emit(json.dumps({"prefix": keys.prefix, "nodes": rows}))
    elif rows:
        emit(format_rows(rows))
    if not rows:
        print(f"lbcs node list: no service under {keys.prefix} (no liveliness token, no health within "
              f"{args.window:g} s; is a system running with this --prefix, and can this tool reach it: "
              "--connect)", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from interfaces.session import add_session_args

    parser.epilog = "examples: lbcs node list; lbcs node list --json --prefix lbcs/swarm2"
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("list", help="service instances: liveliness and latest health",
                       description="List the service instances on the bus (liveliness tokens) with "
                                   "their latest health: state, rate, received, rejected and the top "
                                   "rejection reasons.",
                       epilog="examples: lbcs node list; lbcs node list --json --prefix lbcs/swarm2")
    p.add_argument("--window", "--timeout", dest="window", type=positive, default=3.0,
                   metavar="S", help="wait at most S seconds for every instance's health (default 3; "
                                     "health comes once a second; --timeout is the same)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_session_args(p)


def run(args: argparse.Namespace) -> int:
    return run_quietly(lambda: node_list(args))
