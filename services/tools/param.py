"""``lbcs param``: read and change the running controller's parameters.

``lbcs param set NAME VALUE`` sends a ParamChange as a query on ``controller/param/set``; the
controller checks it as a scenario file's value would be checked, applies it at its next tick
and answers with the tick from which it acts (the acknowledgement), or with why not. It also
puts the applied change on ``controller/param``, so a recording holds it and ``lbcs rerun``
applies it at the same tick. ``lbcs param get [NAME]`` prints the values in force.

Exit codes: 0 done, 1 no answer within ``--timeout`` (with the likely cause), 2 a bad name or
value (the controller's reason names the field and the value).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import zenoh

from interfaces.codec import encode, try_decode
from interfaces.messages import ParamChange, ParamValues
from interfaces.session import add_session_args, keys_from_args, open_session, session_config_from_args
from interfaces.session_errors import explain_no_ack

from services.core.live_params import NAMES, ParamError, encode_value, name_problem, parse_value

from services.core.args import positive_duration_s
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE  # 1: no answer within --timeout
DEFAULT_TIMEOUT_S = 10.0
RETRY_S = 0.2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = ("examples:\n"
                     "  lbcs param set controller.beta 12\n"
                     "  lbcs param set controller.switching distance\n"
                     "  lbcs param get controller.beta\n"
                     f"names: {', '.join(NAMES)}")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    put = sub.add_parser("set", help="change one parameter (acknowledged with the tick it acts from)",
                         description="change one controller parameter of the running mission")
    put.add_argument("name", metavar="NAME", help="SECTION.KEY as in a scenario file, e.g. controller.beta")
    put.add_argument("value", metavar="VALUE",
                     help="as in a scenario file, JSON: 12, true, [0.1, 0.2], or plain text: paper")
    get = sub.add_parser("get", help="print the parameters in force (all, or NAME)",
                         description="print the running controller's parameters")
    get.add_argument("name", metavar="NAME", nargs="?", default=None, help="one parameter (default: all)")
    for p in (put, get):
        add_session_args(p)
        p.add_argument("--timeout", type=positive_duration_s, default=DEFAULT_TIMEOUT_S, metavar="S",
                       help=f"how long to wait for the controller's answer (default {DEFAULT_TIMEOUT_S:g} s)")


def run(args: argparse.Namespace) -> int:
    if args.name is not None and (problem := name_problem(args.name)) is not None:
        print(f"lbcs param: error: {problem}", file=sys.stderr)
        return EXIT_USAGE
    keys = keys_from_args(args)
    with open_session(session_config_from_args(args)) as session:
        deadline = time.monotonic() + args.timeout
        values = _current(session, keys.param_get, deadline)
        if values is None:
            print(f"lbcs param: error: {_why(session, keys, keys.param_get, args)}", file=sys.stderr)
            return EXIT_FAILED
        if args.action == "get":
            return _print_values(values, args.name)
        return _set(session, keys, values, deadline, args)


def _current(session: zenoh.Session, key: str, deadline: float) -> ParamValues | None:
    """Ask until the controller answers: a just-opened session may not route to it yet."""
    while True:
        left = deadline - time.monotonic()
        for reply in session.get(key, timeout=max(min(left, 2.0), 0.1)):
            if reply.ok is not None:
                msg = try_decode(ParamValues, reply.ok.payload.to_bytes()).msg
                if msg is not None:
                    return msg
        if time.monotonic() + RETRY_S >= deadline:
            return None
        time.sleep(RETRY_S)


def _print_values(values: ParamValues, name: str | None) -> int:
    for key in (name,) if name else sorted(values.values):
        print(f"{key} = {json.dumps(values.values.get(key))}")
    return EXIT_OK


def _set(session: zenoh.Session, keys, values: ParamValues, deadline: float, args: argparse.Namespace) -> int:
    try:
        value_json = encode_value(parse_value(args.value))
    except ParamError as exc:
        print(f"lbcs param: error: {args.name}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    request = ParamChange(0, time.time_ns(), values.mission_id, args.name, value_json, False, "", -1, -1)
    left = max(deadline - time.monotonic(), 1.0)  # the tick that applies it answers: at most a period
    queued = False
    for reply in session.get(keys.param_set, payload=encode(request), timeout=left,
                             consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            why = reply.err.payload.to_bytes().decode(errors="replace") if reply.err is not None else "no reason given"
            if queued:  # Zenoh's own "Timeout", or the controller stopped before its next tick
                return _not_applied(args, value_json, why)
            print(f"lbcs param: error: the controller did not apply it: {why}", file=sys.stderr)
            return EXIT_FAILED
        ack = try_decode(ParamChange, reply.ok.payload.to_bytes()).msg
        if ack is None:
            continue
        if not ack.applied and not ack.reason:
            queued = True  # accepted; the tick that applies it answers next
            continue
        if not ack.applied:
            print(f"lbcs param: error: rejected by the controller: {ack.reason}", file=sys.stderr)
            return EXIT_USAGE
        print(f"{ack.name} = {ack.value_json} (acknowledged by the controller: from tick {ack.from_tick}, "
              f"t = {ack.from_stamp_ns * 1e-9:.3f} s, mission {ack.mission_id})")
        return EXIT_OK
    if queued:
        return _not_applied(args, value_json, "")
    print(f"lbcs param: error: {_why(session, keys, keys.param_set, args)}", file=sys.stderr)
    return EXIT_FAILED


def _not_applied(args: argparse.Namespace, value_json: str, why: str) -> int:
    said = f" ({why})" if why and why != "Timeout" else ""
    print(f"lbcs param: error: {args.name} = {value_json} accepted by the controller but not applied within "
          f"{args.timeout:g} s{said}: it has not ticked since (simulated clock paused or stopped?); it applies "
          "at its next tick if it runs one (lbcs param get shows the values in force)", file=sys.stderr)
    return EXIT_FAILED


def _why(session: zenoh.Session, keys, key: str, args: argparse.Namespace) -> str:
    return explain_no_ack(session, keys.prefix, "controller", key, args.timeout, args.zenoh_config)
