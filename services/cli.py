"""The ``lbcs`` console script: one subcommand per service or tool.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; the module is imported only when its subcommand runs, so ``lbcs sim``
does not pay for Zenoh and ``lbcs plant`` does not pay for matplotlib.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from types import ModuleType

from services.core.args import OneLineParser, UsageError
from services.core.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE

COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("services.launch.up", "start the whole live system and run a mission to its end"),
    "sim": ("services.tools.sim", "offline closed-loop simulation of a scenario (no network)"),
    "controller": ("services.nodes.controller", "the switched controller service (fixed-rate tick)"),
    "plant": ("services.plant.cli", "vehicles on the bus: the simulated swarm, MAVLink rovers or your backend"),
    "mission": ("services.nodes.mission", "mission service: scenario, impairments, progress, outcome"),
    "impair": ("services.tools.impair", "change noise and impairment levels of a running mission"),
    "param": ("services.tools.param", "read or change the running controller's parameters (acknowledged)"),
    "bridge": ("services.plant.cli", "MAVLink rovers on the bus (lbcs plant --backend mavlink)"),
    "mavsim": ("services.mavlink.mavsim", "ArduPilot-Rover-like MAVLink simulator of N rovers"),
    "foxglove": ("services.nodes.foxglove", "live Foxglove view of the running system (Foxglove WebSocket protocol)"),
    "record": ("services.nodes.record", "record the bus into an MCAP file"),
    "replay": ("services.nodes.replay", "replay an MCAP recording onto the bus"),
    "rerun": ("services.tools.rerun", "re-run the controller against a recording and compare"),
    "plot": ("services.tools.analysis", "the paper's figures from a recording"),
    "report": ("services.tools.analysis", "the JSON summary from a recording"),
    "info": ("services.tools.info", "what a recording holds: channels, types, counts, rates, time range"),
    "recover": ("services.tools.recover", "rewrite the intact part of a cut or damaged recording"),
    "check": ("services.tools.sim", "validate a scenario file and print what it defines"),
    "router": ("services.nodes.router", "a Zenoh router (for deployments across machines)"),
    "sweep": ("services.sweep.cli", "parameter sweeps of scenarios, offline or live, with tables and plots"),
    "topic": ("services.tools.topic", "bus keys: list (types, rates), echo KEY (decoded), hz KEY (rate)"),
    "node": ("services.tools.node", "service instances on the bus: liveliness and latest health"),
    "ros2": ("services.nodes.ros2.node", "the swarm as ROS 2 topics on rmw_zenoh (Odometry, cmd_vel, /diagnostics)"),
}


def version() -> str:
    """The installed lbcs-swarm version, with a hint when the package is not installed."""
    from interfaces.version import UNKNOWN, software_version

    found = software_version()
    return f"{found} (not installed: pip install -e .)" if found == UNKNOWN else found


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: lbcs COMMAND [options]   (lbcs COMMAND --help for its options; lbcs --version)", "",
             "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    try:
        return _dispatch(argv)
    except KeyboardInterrupt:  # Ctrl-C at any point, start-up included: interrupted, quietly
        return EXIT_INTERRUPTED


def _dispatch(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return EXIT_OK if argv else EXIT_USAGE
    if argv[0] == "--version":
        print(f"lbcs-swarm {version()}")
        return EXIT_OK
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"lbcs: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return EXIT_USAGE
    try:
        module, parser = build_parser(name)
    except ModuleNotFoundError as exc:
        print(f"lbcs {name}: not available in this build ({exc.name} missing)", file=sys.stderr)
        return EXIT_USAGE
    args = parser.parse_args(rest)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    from interfaces.session_errors import SessionConfigError, SessionOpenError

    try:
        if hasattr(args, "zenoh_config"):  # a command with a Zenoh session: its options first
            from interfaces.session import check_session_args

            check_session_args(args)
        check = getattr(module, "check", None)  # rules over several options, before anything starts
        if check is not None:
            check(args)
        return int(module.run(args) or 0)
    except UsageError as exc:  # found after parsing (rules over options, the mission): argparse's line
        parser.usage_error(exc)
    except BrokenPipeError:  # the reader went away (lbcs report F | head): stop quietly
        _quiet_stdout()
        return EXIT_OK
    except SessionOpenError as exc:  # a refused or unreachable router: the cause, no traceback
        print(f"lbcs {_verb(name, args)}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except SessionConfigError as exc:  # a config file, endpoint or system the user named wrongly
        print(f"lbcs {_verb(name, args)}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


def _verb(name: str, args: argparse.Namespace) -> str:
    """``topic echo`` for a command with actions, else ``name``."""
    action = getattr(args, "action", None)
    return f"{name} {action}" if isinstance(action, str) else name


def build_parser(name: str) -> tuple[ModuleType, OneLineParser]:
    """(module, argument parser) of subcommand ``name``; ModuleNotFoundError if not installed."""
    module_name, text = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = OneLineParser(prog=f"lbcs {name}", description=text)
    parser.set_defaults(command=name)  # the verb, for modules that serve two (report/plot, sim/check)
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="least severe log messages shown on stderr (default INFO)")
    module.add_arguments(parser, name) if _takes_name(module) else module.add_arguments(parser)
    return module, parser


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush does not complain."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError) as exc:  # no stdout at all: nothing left to quieten
        print(f"lbcs: stdout closed ({exc})", file=sys.stderr)


def _takes_name(module) -> bool:
    return getattr(module, "ADD_ARGUMENTS_TAKES_NAME", False)


if __name__ == "__main__":
    sys.exit(main())
