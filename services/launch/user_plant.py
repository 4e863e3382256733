"""``lbcs up --plant MODULE:FACTORY``: the mission on your plant backend, supervised as any other.

The launcher starts ``lbcs plant --backend MODULE:FACTORY`` in place of the simulated plant,
with the same progress lines, summary, restarts and exit code. Time: a backend that steps
(``advance_to``, :mod:`services.plant.api`) runs on the plant's simulated clock, as the simulated
swarm does (``--speedup``, ``--lockstep``); one that runs in its own real time runs everything
on wall time (then ``--speedup`` and ``--lockstep`` are refused). Whether it steps is read from
the factory before anything starts: a class with ``advance_to``, or a function annotated to
return one; the plant checks the backend it built again.
"""

from __future__ import annotations

import argparse
import signal
import sys
import typing
from pathlib import Path
from typing import Any, Callable

from services.core.args import UsageError, module_factory
from services.launch.supervisor import Launcher
from services.plant.api import steps
from services.plant.cli import load_backend_factory

BUILTIN_PLANTS = ("sim", "mavlink")


def plant_arg(text: str) -> str:
    """``sim``, ``mavlink`` or ``MODULE:FACTORY``."""
    return text if text in BUILTIN_PLANTS else module_factory(text)


def factory_steps(factory: Callable[..., Any]) -> bool:
    """True when the backends ``factory`` makes can step (a class, or a function's return type)."""
    if isinstance(factory, type):
        return steps(factory)
    try:
        made = typing.get_type_hints(factory).get("return")
    except Exception:  # unresolvable annotations: not declared
        return False
    return isinstance(made, type) and steps(made)


class UserPlantLauncher(Launcher):
    """:class:`Launcher` with ``lbcs plant --backend SPEC`` as the plant, on simulated time if the
    backend steps, else on wall time."""

    def __init__(self, args: argparse.Namespace, scenario_path: Path, stepped: bool) -> None:
        super().__init__(args, scenario_path)
        self.stepped = stepped

    def common(self) -> list[str]:
        base = ["--connect", self.endpoint, "--prefix", self.args.prefix, "--log-level", "INFO"]
        return base + (["--sim-time"] if self.stepped else [])

    def _start_plant(self, common: list[str]) -> int | None:
        a = self.args
        plant = ["plant", *common, "--backend", a.plant]
        if self.stepped:
            plant += ["--speedup", str(a.speedup), "--start-paused"] + (["--lockstep"] if a.lockstep else [])
        plant += ["--steering-limit"] if a.steering_limit else []
        return None if self._start_and_wait("plant", plant) else self._failed_start("plant")

    def _running_note(self) -> str:
        return f" with plant backend {self.args.plant} ({'simulated time' if self.stepped else 'wall time'})"


def run_user_plant(args: argparse.Namespace, scenario_path: Path) -> int:
    """``lbcs up --plant MODULE:FACTORY``: exit code 0 only when the mission succeeded."""
    try:
        factory = load_backend_factory(args.plant)
    except ValueError as exc:
        raise UsageError("--plant", exc.args[0].removeprefix("--backend ")) from None
    stepped = factory_steps(factory)
    if not stepped and (args.lockstep or args.speedup != 1.0):
        raise UsageError(f"--plant {args.plant}", "--speedup and --lockstep need a backend that steps "
                         "(advance_to, docs/plant_backends.md); this one runs in its own real time")
    if args.mav_vehicles:
        raise UsageError("--vehicle ID=URL", "is for --plant mavlink")
    launcher = UserPlantLauncher(args, scenario_path, stepped)

    def on_signal(signum, frame):
        launcher.stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return launcher.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
