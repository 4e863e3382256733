"""``lbcs up [SCENARIO]``: the whole live system, each service its own OS process.

The launcher opens one Zenoh peer on loopback that every service connects to (gossip scouting
then links the services to each other directly; no router to install), starts the services in
dependency order, waits for each one's liveliness token, shows progress, waits for the
mission's outcome and stops everything in order: controller first (it sends zero commands),
then the plant or bridge, the mission, and the recorder last (it finalises the file).
Exit code 0 only when the mission succeeded.

It supervises (like systemd's ``Restart=on-failure`` or a ROS 2 launch ``respawn``): a service
that dies is restarted with backoff while the swarm holds (the plant stops vehicles without
fresh commands), a recorder into a new file; ``--no-respawn`` ends the run instead. A service
whose Health shows no progress for ``--watchdog`` seconds (hung: SIGSTOP, a deadlock) is killed
and restarted the same way (:mod:`services.launch.watchdog`). Progress lines
show the speed-up achieved, missed ticks, held vehicles and restarts; ``--json FILE`` writes the
final summary.
"""
from __future__ import annotations

import argparse
import signal
from importlib import resources
from pathlib import Path
from typing import Callable

from interfaces.scenario import ScenarioError, load_scenario
from interfaces.keys import DEFAULT_PREFIX
from interfaces.session import LOCAL_UP_ENDPOINT, validate_endpoint

from services.mavlink.launch import add_mavlink_arguments, run_mavlink
from services.launch.user_plant import plant_arg, run_user_plant
from services.core.args import (
    UsageError, non_negative, non_negative_int, positive_duration_s, probability,
)
from services.core.exit_codes import EXIT_USAGE
from services.core.out_paths import check_outputs
from services.launch.supervisor import SIM_TIME_STOPPED_S, Launcher
from services.launch.watchdog import DEFAULT_WATCHDOG_S, MIN_WATCHDOG_S

def default_scenario() -> Path:
    return Path(str(resources.files("services") / "default_scenario.toml"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default=None,
                        help="scenario TOML (default: the embedded short mission)")
    parser.add_argument("--speedup", type=non_negative, default=1.0,
                        help="simulated seconds per wall second, at most (simulated plant; default 1): "
                             "a busy machine slows the run down, and the speed-up achieved is reported")
    parser.add_argument("--lockstep", action="store_true",
                        help="plant and controller in strict lockstep: reproducible, as the offline sampled "
                             "simulation (with --speedup 0: as fast as the loop allows)")
    parser.add_argument("--record", metavar="FILE", default=None, help="record the session to MCAP (default: none)")
    parser.add_argument("--plant", type=plant_arg, default="sim", metavar="sim|mavlink|MODULE:FACTORY",
                        help="simulated vehicles (default), MAVLink rovers (mavsim, or --vehicle ID=URL), or "
                             "your plant backend (docs/plant_backends.md)")
    parser.add_argument("--form", choices=["paper", "exact"], default=None,
                        help="control law: (20)-(21) as printed, or the exact gradient (default: the scenario's)")
    parser.add_argument("--xi", type=probability, default=None,
                        help="the paper's noise level xi in [0, 1] (default: the scenario's noise.xi)")
    parser.add_argument("--pos-sigma", type=non_negative, default=None, metavar="M",
                        help="Gaussian position noise on the poses, m (default: the scenario's, 0)")
    parser.add_argument("--delay-ms", type=non_negative, default=None,
                        help="fixed pose delay, ms (default: the scenario's, 0)")
    parser.add_argument("--jitter-ms", type=non_negative, default=None,
                        help="random extra pose delay (std-dev), ms (default: the scenario's, 0)")
    parser.add_argument("--drop", type=probability, default=None, metavar="P",
                        help="pose drop probability in [0, 1] (default: the scenario's, 0)")
    parser.add_argument("--prefix", default=DEFAULT_PREFIX,
                        help=f"key prefix lbcs/<swarm> of every message (default {DEFAULT_PREFIX})")
    parser.epilog = ("examples:  lbcs up --speedup 5   |   lbcs up scenarios/ex8_3_obstacles.toml --speedup 20 "
                     "--record s.mcap --json summary.json   |   lbcs up --drop 0.1 --delay-ms 50")
    parser.add_argument("--listen", metavar="EP", default=LOCAL_UP_ENDPOINT, type=_listen_arg,
                        help=f"where the system listens (default {LOCAL_UP_ENDPOINT}, where every other "
                             "lbcs command looks when given no --connect; if it is taken, a free port is "
                             "used and printed)")
    parser.add_argument("--foxglove", metavar="[HOST:]PORT", default=None, type=_foxglove_arg,
                        help="serve the live system to Foxglove (Open connection -> ws://HOST:PORT; host "
                             "default 127.0.0.1; docs/foxglove.md), started and supervised with the rest")
    parser.add_argument("--log-dir", default=None, help="service logs (default out/logs/<time>)")
    parser.add_argument("--timeout", type=positive_duration_s, default=None, metavar="S",
                        help="wall seconds before giving up (default: none beyond the mission's own "
                             "time limit in mission time, and simulated time standing still for "
                             f"{SIM_TIME_STOPPED_S:.0f} s)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--no-respawn", action="store_true",
                        help="end the run when a service dies (default: restart it with backoff)")
    parser.add_argument("--max-restarts", type=non_negative_int, default=5, metavar="N",
                        help="restarts per service before the run fails (default 5)")
    parser.add_argument("--json", metavar="FILE", default=None, help="write the final summary as JSON")
    parser.add_argument("--no-safety-filter", action="store_true",
                        help="run the controller without the safety layer (the law's commands as they "
                             "are; every progress line and the summary say so): for studies of the law")
    parser.add_argument("--watchdog", type=_watchdog_arg, default=DEFAULT_WATCHDOG_S, metavar="S",
                        help="kill and restart a service whose Health shows no progress of its main loop "
                             f"for S wall seconds (hung, stopped, deadlocked), like systemd's WatchdogSec "
                             f"(default {DEFAULT_WATCHDOG_S:g}, at least {MIN_WATCHDOG_S:g}; 0 = off)")
    parser.add_argument("--secure", action="store_true",
                        help="run on the secure profile: a throwaway CA, a certificate and password per "
                             "service and a router with access control, removed at the end (default: an "
                             "open loopback peer that any local process can join and command vehicles on)")
    parser.add_argument("--keep-credentials", metavar="DIR", default=None,
                        help="with --secure: generate the credentials in DIR and keep them, for other "
                             "tools during the run (lbcs impair --zenoh-config DIR/operator.json5, ...)")
    parser.add_argument("--ros2", action="store_true",
                        help="also publish the swarm as ROS 2 topics on rmw_zenoh (lbcs ros2: per-vehicle "
                             "Odometry and cmd_vel, /diagnostics, /clock; docs/ros2.md)")
    from services.nodes.ros2.endpoints import add_ros_arguments

    add_ros_arguments(parser)
    add_mavlink_arguments(parser)


def _foxglove_arg(text: str) -> tuple[str, int]:
    from services.nodes.foxglove import parse_bind

    try:
        return parse_bind(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _listen_arg(text: str) -> str:
    """``--listen``: a tcp/HOST:PORT endpoint (what lbcs up listens on)."""
    if not text.startswith("tcp/"):
        raise argparse.ArgumentTypeError(f"must be a tcp/HOST:PORT endpoint, got {text}")
    try:
        return validate_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _watchdog_arg(text: str) -> float:
    """``--watchdog``: 0 (off) or at least MIN_WATCHDOG_S (the slowest loop beats once a second)."""
    value = non_negative(text)
    if 0.0 < value < MIN_WATCHDOG_S:
        raise argparse.ArgumentTypeError(f"must be 0 (off) or a number >= {MIN_WATCHDOG_S:g} (the slowest "
                                         f"loop beats once a second, Health comes once a second), got {text}")
    return value


def check(args: argparse.Namespace) -> None:
    """The rules over several options, before anything starts (UsageError: one line, exit 2)."""
    if args.keep_credentials is not None and not args.secure:
        raise UsageError("--keep-credentials DIR", "needs --secure")
    if args.ros2 and args.secure:
        raise UsageError("--ros2 with --secure", "the secure profile has no credential for the ROS 2 bridge "
                         "yet; run lbcs ros2 with an observer's --zenoh-config beside it (docs/ros2.md)")
    if not args.ros2 and (args.ros_connect or args.ros_listen or args.ros_domain_id is not None):
        raise UsageError("--ros-domain-id, --ros-connect and --ros-listen", "need --ros2")


def run(args: argparse.Namespace) -> int:
    path = Path(args.scenario) if args.scenario else default_scenario()
    try:
        load_scenario(path)
    except ScenarioError as exc:
        raise UsageError("", str(exc)) from None
    if not check_outputs("up", (args.json, "--json", False), (args.record, "--record", False),
                         (args.log_dir, "--log-dir", True)):
        return EXIT_USAGE
    return PLANT_BACKENDS.get(args.plant, run_user_plant)(args, path)


def run_sim(args: argparse.Namespace, path: Path) -> int:
    """``lbcs up --plant sim``: the simulated plant (RK4 swarm) on simulated time."""
    launcher = Launcher(args, path)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, launcher.on_signal)
    return launcher.run()


# What ``--plant`` chooses: each entry starts its plant side and runs the mission to its end.
PLANT_BACKENDS: dict[str, Callable[[argparse.Namespace, Path], int]] = {"sim": run_sim, "mavlink": run_mavlink}
