"""Compile every numba kernel once, before anything needs it: ``python -m sim_plant.warm SCENARIO``.

The kernels are compiled with ``cache=True``: the first process of a fresh checkout compiles
them (about 40 s of CPU for the offline loop alone) and writes them to ``__pycache__``; every
later process loads them in about a second. Without this step the first processes to start
(a test suite's workers, the controller, plant and simulator of the first run) would all
compile the same kernels at once. The setup (scripts/ensure-venv.sh) runs it after an install.

It runs a second of each path that has its own kernels, for both forms of the law: the offline
compiled loop with and without the safety layer, and the sampled simulator, which runs the
live controller's tick, its safety layer and the plant's physics and command rules; then a
few ticks of a swarm past ``LARGE_MIN_N`` (the large-swarm kernels) and the compiled
plant step of ``lbcs plant``.
Prints one JSON line: what ran and how long it took.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from interfaces.scenario import Scenario, ScenarioError, load_scenario
from lbcs_control.controller import LARGE_MIN_N

from sim_plant.from_scenario import make_plant
from sim_plant.sampled import simulate_sampled
from sim_plant.simulate import simulate

FORMS = ("paper", "exact")


def _large(scenario: Scenario, spacing_m: float = 6.0) -> Scenario:
    """The scenario with a square grid of just over LARGE_MIN_N vehicles."""
    side = int(np.ceil(np.sqrt(LARGE_MIN_N + 1)))
    ij = np.indices((side, side)).reshape(2, -1).T[: LARGE_MIN_N + 1]
    poses = np.column_stack([ij * spacing_m + scenario.poses[0, :2], np.zeros(len(ij))])
    return dataclasses.replace(scenario, poses=poses, vehicle_ids=tuple(f"w{i}" for i in range(len(ij))))


def warm(scenario: Scenario, t_end_s: float = 1.0) -> dict[str, float]:
    """Seconds each path took (compiling, or loading what an earlier run compiled)."""
    short = dataclasses.replace(scenario, simulation=dataclasses.replace(scenario.simulation, t_end=t_end_s))
    took: dict[str, float] = {}
    for form in FORMS:
        for safety in (False, True):
            t0 = time.perf_counter()
            simulate(short, form=form, safety_filter=safety)
            took[f"offline {form}{' + safety' if safety else ''}"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    simulate_sampled(short, t_end_s=t_end_s, safety_filter=True)
    took["sampled (live tick, safety layer, plant)"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    simulate_sampled(_large(short), t_end_s=0.2, safety_filter=True)
    took[f"sampled, {LARGE_MIN_N + 1} vehicles"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    for steering_limit in (False, True):
        make_plant(short, steering_limit, compiled=True).step(0.01)
    took["compiled plant step"] = round(time.perf_counter() - t0, 2)
    return took


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_plant.warm", description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", metavar="SCENARIO", help="a scenario TOML file")
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
    except (OSError, ScenarioError) as exc:
        print(f"sim_plant.warm: error: {exc}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    took = warm(scenario)
    print(json.dumps({"seconds": round(time.perf_counter() - t0, 2), "paths": took}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
