"""``lbcs plant``: vehicles on the bus through one plant port, whatever moves them.

    lbcs plant [--backend swarm|mavlink|MODULE:FACTORY] [--vehicles ID,...] [--sim-time ...]

``--backend`` chooses what moves the vehicles, one way for all of them: ``swarm`` (default) the
simulated RK4 swarm, ``mavlink`` MAVLink rovers (``lbcs bridge`` is this verb with it),
``MODULE:FACTORY`` yours (docs/plant_backends.md): ``FACTORY(scenario, ids[, options])``
returns the backend. The mission (``--scenario FILE``, or asked of the mission service) gives the
vehicles and their limits; ``--vehicles`` serves some of them (a mixed swarm: the others are
driven by another plant). A backend that steps (the swarm, or yours with ``advance_to``) can run
on simulated time (``--sim-time``, ``--speedup``, ``--lockstep``); see :mod:`services.plant.run`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from dataclasses import dataclass, replace
from typing import Any, Callable

from interfaces.scenario import Scenario, ScenarioError, load_scenario

from services.core.args import UsageError, duration_s, finite, id_list, key_value, module_factory, non_negative
from services.core.mission_client import fetch_last_poses, fetch_mission
from services.core.service import EXIT_FAILED, EXIT_OK, Service, ServiceOptions, add_common_args
from services.plant.api import POSE_FORMS, BackendOptions, CommandSet, Restorable, make_backend, steps
from services.plant.latency import LatencyLog
from services.plant.port import served_indices
from services.plant.run import Driver, DriverOptions


@dataclass(frozen=True)
class Builtin:
    """An in-tree backend, a module found by name (as a plugin; the plant imports none of them):
    its ``make_backend(scenario, ids, options)`` builds it, its optional ``add_options(parser)``
    declares its options and ``check_options(args)`` rejects bad ones before anything connects."""

    module: str
    service: str  # the service name on the bus (peers watch "plant" and "bridge")
    clock: str    # under --sim-time: "own" (it steps: the plant publishes the clock) or "follow"


BUILTIN_BACKENDS = {
    "swarm": Builtin("services.plant.swarm", "plant", clock="own"),
    "mavlink": Builtin("services.mavlink.bridge", "bridge", clock="follow"),
}


def backend_arg(text: str) -> str:
    """``swarm``, ``mavlink`` or ``MODULE:FACTORY``."""
    return text if text in BUILTIN_BACKENDS else module_factory(text)


def silence_arg(text: str) -> tuple[str, float]:
    """``VID@T``: vehicle VID's poses withheld from T s on."""
    vid, _, t = text.partition("@")
    try:
        return vid, finite(lo=0.0)(t or "0")
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: time {exc}") from None


@dataclass(frozen=True)
class PlantOptions:
    """``lbcs plant``'s (and ``lbcs bridge``'s) options, built once from the command line."""

    backend: str = "swarm"
    scenario_path: str | None = None     # None: ask the mission service
    mission_timeout_s: float = 60.0
    pose_form: str | None = None         # None: the backend's
    command_timeout_s: float | None = None  # None: the mission's (or the backend's)
    latency_out: str | None = None
    settings: tuple[tuple[str, str], ...] = ()
    vehicles: tuple[str, ...] | None = None  # None: every mission vehicle
    silence: tuple[tuple[str, float], ...] = ()
    resume: bool = True
    sim_time: bool = False               # --sim-time or --lockstep
    speedup: float = 1.0
    lockstep: bool = False
    lockstep_timeout_s: float = 5.0
    tick_wait_s: float = 1.0
    start_paused: bool = False
    steering_limit: bool = False
    stamp_tolerance_s: float | None = None
    clock_offset_s: float = 0.0          # --clock-offset-max

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "PlantOptions":
        return cls(backend=args.backend, scenario_path=args.scenario, mission_timeout_s=args.mission_timeout,
                   pose_form=args.pose_form, command_timeout_s=args.command_timeout_s, latency_out=args.latency_out,
                   settings=tuple(args.backend_option), vehicles=args.vehicles, silence=tuple(args.silence),
                   resume=not args.no_resume, sim_time=bool(args.sim_time or args.lockstep), speedup=args.speedup,
                   lockstep=args.lockstep, lockstep_timeout_s=args.lockstep_timeout, tick_wait_s=args.tick_wait,
                   start_paused=args.start_paused, steering_limit=args.steering_limit,
                   stamp_tolerance_s=args.stamp_tolerance, clock_offset_s=args.clock_offset_max)


# Verbs that are this one with a backend chosen (services/cli.py maps them to this module).
ALIASES = {"bridge": "mavlink"}
ADD_ARGUMENTS_TAKES_NAME = True


def add_arguments(parser: argparse.ArgumentParser, name: str = "plant") -> None:
    """The options of ``lbcs plant``, or of an alias (``lbcs bridge``: the MAVLink backend's only)."""
    backend = ALIASES.get(name)
    add_common_args(parser)
    parser.add_argument("--scenario", default=None, metavar="FILE",
                        help="the mission's vehicles and limits from this scenario (default: ask the mission service)")
    parser.add_argument("--mission-timeout", type=duration_s, default=60.0, metavar="S")
    parser.add_argument("--pose-form", choices=POSE_FORMS, default=None,
                        help="batch: one PoseBatch per instant on plant/poses; vehicle: one Pose per "
                             "vehicle on plant/<id>/pose (the hardware-style interface); both "
                             "(default: the backend's, batch for the swarm, vehicle for MAVLink)")
    parser.add_argument("--command-timeout", dest="command_timeout_s", type=finite(lo=0.0, lo_open=True),
                        default=None, metavar="S",
                        help="no command for S seconds -> zero velocity (default: the mission's live.command_timeout_s)")
    parser.add_argument("--clock-offset-max", type=finite(lo=0.0, hi=10.0), default=0.0, metavar="S",
                        help="how far the controller's clock (the commands' stamps) may be from this "
                             "plant's: a moving command older on arrival than the mission's "
                             "safety.lag_s plus this is not taken (default 0: one machine, or the "
                             "simulated clock; across machines, what your clock sync guarantees)")
    parser.add_argument("--latency-out", default=None, metavar="FILE",
                        help="on exit, write pose-to-command latencies (wall time only) as JSON")
    if backend is not None:
        parser.set_defaults(backend=backend, vehicles=None, silence=[], backend_option=[], speedup=1.0,
                            lockstep=False, lockstep_timeout=5.0, tick_wait=1.0, start_paused=False,
                            steering_limit=False, no_resume=True)
        _add_backend_options(parser, (backend,))
        return
    parser.add_argument("--backend", type=backend_arg, default="swarm", metavar="swarm|mavlink|MODULE:FACTORY",
                        help="what moves the vehicles: the simulated swarm (default), MAVLink rovers "
                             "(the options below), or FACTORY(scenario, ids[, options]) of yours "
                             "(docs/plant_backends.md)")
    parser.add_argument("--backend-option", action="append", type=key_value, default=[], metavar="KEY=VALUE",
                        help="a setting for your backend (options.settings[KEY]), repeatable")
    parser.add_argument("--vehicles", type=id_list, default=None, metavar="ID,ID,...",
                        help="serve only these mission vehicles (a mixed swarm: the others are driven "
                             "by another plant or a bridge; default: all)")
    parser.add_argument("--silence", action="append", type=silence_arg, default=[], metavar="VID@T",
                        help="fault injection: stop publishing vehicle VID's pose from time T s on")
    parser.add_argument("--no-resume", action="store_true",
                        help="start from the scenario's initial poses even if the mission knows later ones")
    g = parser.add_argument_group("time (a backend that steps: the swarm, or yours with advance_to)")
    g.add_argument("--speedup", type=non_negative, default=1.0,
                   help="simulated seconds per wall second (with --sim-time; 0 = as fast as possible)")
    g.add_argument("--lockstep", action="store_true",
                   help="advance past a controller tick only once its commands arrived (implies --sim-time)")
    g.add_argument("--lockstep-timeout", type=duration_s, default=5.0, metavar="S",
                   help="lockstep: wall seconds to wait for a tick's commands before advancing anyway")
    g.add_argument("--tick-wait", type=duration_s, default=1.0, metavar="S",
                   help="simulated time: wall seconds to wait for a tick's commands while the "
                        "controller is sending (default 1.0; 0 = free-running, never wait)")
    g.add_argument("--start-paused", action="store_true",
                   help="hold simulated time at 0 until every vehicle has a command "
                        "(default with --lockstep): the run starts when the controller does")
    g.add_argument("--steering-limit", action="store_true",
                   help="front-steered car limits: |w| <= |v| tan(phi_max) / eta")
    _add_backend_options(parser, tuple(BUILTIN_BACKENDS))


def _add_backend_options(parser: argparse.ArgumentParser, names: tuple[str, ...]) -> None:
    for name in names:
        add = getattr(importlib.import_module(BUILTIN_BACKENDS[name].module), "add_options", None)
        if add is not None:
            add(parser)


def load_backend_factory(spec: str) -> Callable[..., Any]:
    """``MODULE:NAME`` -> the callable ``NAME`` of module ``MODULE`` (ValueError saying why not)."""
    module_name, _, name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"--backend {spec!r}: cannot import {module_name!r}: {exc}") from None
    factory = getattr(module, name, None)
    if not callable(factory):
        raise ValueError(f"--backend {spec!r}: module {module_name!r} has no callable {name!r}")
    return factory


def resolve_backend(spec: str, args: argparse.Namespace, sim_time: bool) -> tuple[Callable[..., Any], str]:
    """(factory, service name) of ``--backend``; ValueError names what is wrong, before connecting
    (``args``: the backend's own options, which its ``check_options`` reads)."""
    builtin = BUILTIN_BACKENDS.get(spec)
    if builtin is None:
        factory = load_backend_factory(spec)
        if sim_time and isinstance(factory, type) and not steps(factory):
            raise ValueError(f"--backend {spec}: simulated time and lockstep need a backend that steps "
                             f"(advance_to); {factory.__name__} runs in its own real time: drop --sim-time "
                             "and --lockstep")
        return factory, "plant"
    if args.lockstep and builtin.clock != "own":
        raise ValueError(f"--lockstep needs a backend that steps; the {spec} backend's vehicles run in their own "
                         "time (with --sim-time it follows the simulated clock of another plant)")
    module = importlib.import_module(builtin.module)
    check = getattr(module, "check_options", None)
    if check is not None:
        check(args)
    return module.make_backend, builtin.service


def served_ids(mission_ids: tuple[str, ...], wanted: tuple[str, ...] | None) -> tuple[str, ...]:
    """The vehicles ``--vehicles`` names (all the mission's when None), each in the mission."""
    if wanted is None:
        return tuple(mission_ids)
    served_indices(mission_ids, wanted)  # each a mission vehicle, none twice
    return wanted


def run(args: argparse.Namespace) -> int:
    options = PlantOptions.from_args(args)
    sim_time = options.sim_time
    builtin = BUILTIN_BACKENDS.get(options.backend)
    follow = sim_time and builtin is not None and builtin.clock == "follow"
    try:
        factory, service = resolve_backend(options.backend, args, sim_time and not follow)
        scenario = load_scenario(options.scenario_path) if options.scenario_path else None
    except (ValueError, OSError, ScenarioError) as exc:
        raise UsageError("", str(exc)) from None
    # A plant that steps is the clock source: its service follows no clock; one that follows
    # (the MAVLink bridge with --sim-time) follows the plant's Clock.
    service_options = ServiceOptions.from_args(args)
    with Service(service, replace(service_options, sim_time=follow)) as svc:
        if follow and not svc.wait_clock():  # its stamps need the simulated clock first
            return EXIT_OK if svc.stop.is_set() else EXIT_FAILED
        if scenario is None:
            got = fetch_mission(svc.session, svc.keys, svc.stop, options.mission_timeout_s,
                                hint=", or give --scenario FILE")
            if got is None:
                return EXIT_OK if svc.stop.is_set() else EXIT_FAILED
            scenario = got[1]
        return serve(svc, scenario, factory, options, args, sim_time and not follow, follow)
    return EXIT_FAILED


def serve(svc: Service, scenario: Scenario, factory: Callable[..., Any], options: PlantOptions,
          backend_args: argparse.Namespace, sim_time: bool, follow: bool = False) -> int:
    """Build the backend for the mission, check what it serves, and drive it until stopped
    (``backend_args``: the command line, for a built-in backend's own options)."""
    try:
        ids = served_ids(scenario.vehicle_ids, options.vehicles)
    except ValueError as exc:
        raise UsageError("--vehicles", str(exc)) from None
    silenced = {vid: t for vid, t in options.silence}
    unknown = [vid for vid in silenced if vid not in ids]
    if unknown:
        raise UsageError(f"--silence {unknown[0]}", f"vehicle {unknown[0]!r} is not served here ({', '.join(ids)})")
    backend_options = BackendOptions(steering_limit=options.steering_limit, settings=dict(options.settings),
                                     log=svc.log, args=backend_args, service=svc)
    try:
        backend = make_backend(factory, scenario, ids, backend_options)
        served = tuple(backend.ids)
        served_indices(ids, served)  # some of the vehicles asked for, each once
    except Exception as exc:  # the user's code, or an unusable option: say what failed, no traceback
        text = f"could not start: {type(exc).__name__}: {exc}"
        if isinstance(exc, ValueError):
            raise UsageError(f"--backend {options.backend}", text) from None
        return _service_error(svc, f"--backend {options.backend}: {text}", EXIT_FAILED)
    elsewhere = [v for v in scenario.vehicle_ids if v not in served]
    if elsewhere:
        svc.log.info("mission vehicles not served here (another plant serves them): %s", ", ".join(elsewhere))
    silence = tuple((served.index(vid), t) for vid, t in silenced.items() if vid in served)
    latency = LatencyLog(options.latency_out) if options.latency_out and not sim_time else None
    driver_options = DriverOptions(sim_time=sim_time, speedup=options.speedup, lockstep=options.lockstep,
                                   lockstep_timeout_s=options.lockstep_timeout_s, tick_wait_s=options.tick_wait_s,
                                   start_paused=options.start_paused, silence=silence, follow_clock=follow,
                                   stamp_tolerance_s=options.stamp_tolerance_s,
                                   clock_offset_s=options.clock_offset_s)
    try:
        driver = Driver(svc, scenario, backend, driver_options, latency=latency,
                        pose_form=options.pose_form or getattr(backend, "pose_form", "batch"),
                        command_timeout_s=options.command_timeout_s or getattr(backend, "command_timeout_s", None))
    except ValueError as exc:
        backend.close()
        raise UsageError(f"--backend {options.backend}", str(exc)) from None

    def stop_vehicles() -> None:  # zero velocity first, then the backend goes
        try:
            backend.apply(CommandSet.stop(len(served)))
        finally:
            backend.close()
            if latency is not None:
                latency.write()

    svc.on_stop(stop_vehicles)
    if options.resume and isinstance(backend, Restorable):
        driver.resume(fetch_last_poses(svc.session, svc.keys))
    svc.running()
    svc.log.info("%d vehicles on backend %s, %s", len(served), options.backend, driver.describe())
    driver.run()
    return EXIT_OK


def _service_error(svc: Service, text: str, code: int) -> int:
    """A start-up failure found once the mission is known: logged and one line on stderr."""
    svc.log.error("%s", text)
    print(f"lbcs {svc.name}: error: {text}", file=sys.stderr)
    return code
