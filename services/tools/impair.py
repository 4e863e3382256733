"""``lbcs impair``: change noise and impairment levels of a running mission.

Reads the mission's current Impairment, changes the fields given, and sends the result as a
query on ``mission/impairment/set``; the mission applies it to the pose path, republishes it
and replies with the levels now in force (the acknowledgement), and the controller takes the
new xi from there. Only the fields given change. No acknowledgement within ``--timeout`` is an
error that names the likely causes (nobody listening, or access control denying this client).
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import replace

import zenoh

from interfaces.codec import RejectCounter, encode, try_decode
from interfaces.messages import Impairment
from interfaces.session_errors import explain_no_ack
from interfaces.session import (
    add_session_args, keys_from_args, open_session, session_config_from_args, subscribe_typed,
)

from services.core.args import UsageError, non_negative, positive_duration_s, probability, seed
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE

FIELDS = {"xi": "xi", "xi_seed": "xi_seed", "pos_sigma": "pos_sigma_m",
          "heading_sigma": "heading_sigma_rad", "delay_ms": "delay_ms", "jitter_ms": "jitter_ms",
          "drop": "drop_prob", "seed": "seed"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_args(parser)
    keep = "default: unchanged"
    parser.add_argument("--xi", type=probability, help=f"the paper's noise level in [0, 1] of (31) ({keep})")
    parser.add_argument("--xi-seed", type=seed, help=f"seed of the xi noise ({keep})")
    parser.add_argument("--pos-sigma", type=non_negative, metavar="M", help=f"position noise std-dev, m ({keep})")
    parser.add_argument("--heading-sigma", type=non_negative, metavar="RAD", help=f"heading noise std-dev, rad ({keep})")
    parser.add_argument("--delay-ms", type=non_negative, metavar="MS", help=f"fixed delay of each pose, ms ({keep})")
    parser.add_argument("--jitter-ms", type=non_negative, metavar="MS", help=f"std-dev of extra random delay, ms ({keep})")
    parser.add_argument("--drop", type=probability, metavar="P", help=f"pose drop probability in [0, 1] ({keep})")
    parser.add_argument("--seed", type=seed, help=f"seed of the impairment generator ({keep})")
    parser.add_argument("--timeout", type=positive_duration_s, default=10.0, metavar="S",
                        help="how long to wait for the mission's impairment and acknowledgement (default 10 s)")
    parser.epilog = "examples:  lbcs impair --drop 0.1 --delay-ms 50   |   lbcs impair --xi 0.5 --pos-sigma 0.01"


def check(args: argparse.Namespace) -> None:
    if all(getattr(args, arg) is None for arg in FIELDS):
        raise UsageError("", "nothing to change (give at least one of --xi, --pos-sigma, --heading-sigma, "
                         "--delay-ms, --jitter-ms, --drop, --seed, --xi-seed)")


def run(args: argparse.Namespace) -> int:
    changes = {field: getattr(args, arg) for arg, field in FIELDS.items() if getattr(args, arg) is not None}
    keys = keys_from_args(args)
    current: list[Impairment] = []
    got = threading.Event()

    def on_impairment(msg: Impairment, key: str, rx_ns: int) -> None:
        current.append(msg)
        got.set()

    with open_session(session_config_from_args(args)) as session:
        sub = subscribe_typed(session, keys.impairment, Impairment, on_impairment, RejectCounter())
        try:
            if not got.wait(args.timeout):
                print(f"error: no mission published its impairment on {keys.impairment} within "
                      f"{args.timeout:.0f} s (is a mission running with this --prefix, and can this "
                      f"client reach it: --connect)", file=sys.stderr)
                return EXIT_FAILED
            new = replace(current[-1], seq=current[-1].seq + 1, **changes)
            check = try_decode(Impairment, encode(new))  # the mission would reject it the same way
            if check.msg is None:
                print(f"error: {check.reason}", file=sys.stderr)
                return EXIT_USAGE
            return _request(session, keys, new, changes, args)
        finally:
            sub.undeclare()


def _request(session, keys, new: Impairment, changes: dict, args: argparse.Namespace) -> int:
    """Send the change as a query; the mission's reply is the acknowledgement."""
    key, timeout_s = keys.impairment_set, args.timeout
    replies = session.get(key, payload=encode(new), timeout=timeout_s,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is not None:
            applied = try_decode(Impairment, reply.ok.payload.to_bytes()).msg
            if applied is None:
                continue
            print("impairment set (acknowledged by the mission): "
                  + ", ".join(f"{k} = {getattr(applied, k)}" for k in changes))
            return EXIT_OK
        print(f"error: the mission refused the change: {reply.err.payload.to_bytes().decode(errors='replace')}",
              file=sys.stderr)
        return EXIT_FAILED
    print(f"error: {explain_no_ack(session, keys.prefix, 'mission', key, timeout_s, args.zenoh_config)}",
          file=sys.stderr)
    return EXIT_FAILED
