"""``lbcs impair``: change noise and impairment levels of a running mission.

Reads the mission's current Impairment, changes the fields given, and puts the result on
``mission/impairment/set``; the mission applies it to the pose path and republishes it, and
the controller takes the new xi from there. Only the fields given change.
"""

from __future__ import annotations

import argparse
import threading
from dataclasses import replace

from interfaces.codec import RejectCounter, encode, try_decode
from interfaces.messages import Impairment
from interfaces.session import (
    Publisher, add_session_args, keys_from_args, open_session, session_config_from_args,
    subscribe_typed,
)

FIELDS = {"xi": "xi", "xi_seed": "xi_seed", "pos_sigma": "pos_sigma_m",
          "heading_sigma": "heading_sigma_rad", "delay_ms": "delay_ms", "jitter_ms": "jitter_ms",
          "drop": "drop_prob", "seed": "seed"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_args(parser)
    parser.add_argument("--xi", type=float, help="paper noise level in [0, 1]")
    parser.add_argument("--xi-seed", type=int)
    parser.add_argument("--pos-sigma", type=float, metavar="M", help="position noise std-dev, m")
    parser.add_argument("--heading-sigma", type=float, metavar="RAD")
    parser.add_argument("--delay-ms", type=float)
    parser.add_argument("--jitter-ms", type=float)
    parser.add_argument("--drop", type=float, metavar="P", help="pose drop probability")
    parser.add_argument("--seed", type=int, help="impairment random seed")
    parser.add_argument("--timeout", type=float, default=10.0, metavar="S",
                        help="how long to wait for the mission's current impairment")


def run(args: argparse.Namespace) -> int:
    changes = {field: getattr(args, arg) for arg, field in FIELDS.items() if getattr(args, arg) is not None}
    if not changes:
        print("error: nothing to change (give at least one of --xi, --pos-sigma, --heading-sigma, "
              "--delay-ms, --jitter-ms, --drop, --seed, --xi-seed)")
        return 2
    keys = keys_from_args(args)
    current: list[Impairment] = []
    got = threading.Event()

    def on_impairment(msg: Impairment, key: str, rx_ns: int) -> None:
        current.append(msg)
        got.set()

    with open_session(session_config_from_args(args)) as session:
        sub = subscribe_typed(session, keys.impairment, Impairment, on_impairment, RejectCounter())
        if not got.wait(args.timeout):
            print(f"error: no mission answered on {keys.impairment} within {args.timeout:.0f} s")
            sub.undeclare()
            return 1
        new = replace(current[-1], seq=current[-1].seq + 1, **changes)
        check = try_decode(Impairment, encode(new))  # the mission would reject it the same way
        if check.msg is None:
            print(f"error: {check.reason}")
            sub.undeclare()
            return 2
        pub = Publisher(session, keys.impairment_set, Impairment)
        pub.put(new)
        print("impairment set: " + ", ".join(f"{k} = {v}" for k, v in changes.items()))
        pub.close()
        sub.undeclare()
    return 0
