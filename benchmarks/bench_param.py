"""Run-time parameter changes (lbcs param set): what a change costs the controller, by swarm size.

A request is checked and prepared when it arrives (the query thread: the whole scenario is
validated with the change in, and the law's parameters rebuilt); the tick that applies it only
swaps them in. Prints milliseconds per change for both, median and max of --repeats changes.

Run: python benchmarks/bench_param.py [--sizes 10 100 1000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from interfaces.codec import encode
from interfaces.messages import ParamChange
from interfaces.scenario import Scenario, scenario_from_dict
from services.core.live_params import LiveParams, ParamDesk
from sim_plant.from_scenario import make_controller


def grid_scenario(n: int) -> Scenario:
    """n vehicles 4 m apart on a square grid, a target far away."""
    side = int(np.ceil(np.sqrt(n)))
    poses = [[4.0 * (k % side), 4.0 * (k // side), 0.0] for k in range(n)]
    return scenario_from_dict({"vehicles": {"poses": poses}, "target": {"x": 500.0, "y": 500.0, "r": 5.0}})


def bench(n: int, repeats: int) -> tuple[list[float], list[float]]:
    scenario = grid_scenario(n)
    ctrl = make_controller(scenario)
    desk = ParamDesk(LiveParams(scenario), "bench")
    offer_ms, tick_ms = [], []
    for k in range(repeats):
        payload = encode(ParamChange(0, 1, "", "controller.beta", str(10 + k), False, "", -1, -1))
        t0 = time.perf_counter()
        answer = desk.offer(payload, k, 1)
        t1 = time.perf_counter()
        acks = desk.apply_due(ctrl, k, 1)
        t2 = time.perf_counter()
        if answer.reason or len(acks) != 1:
            raise SystemExit(f"n = {n}: the change was not applied: {answer.reason}")
        offer_ms.append((t1 - t0) * 1e3)
        tick_ms.append((t2 - t1) * 1e3)
    return offer_ms, tick_ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000], help="swarm sizes (default 10 100 1000)")
    ap.add_argument("--repeats", type=int, default=7, help="changes per size (default 7)")
    args = ap.parse_args()
    print("| n | check + prepare (query thread) median / max ms | apply at the tick median / max ms |")
    print("|---:|---|---|")
    for n in args.sizes:
        offer, tick = bench(n, args.repeats)
        print(f"| {n} | {np.median(offer):.2f} / {max(offer):.2f} | {np.median(tick):.4f} / {max(tick):.4f} |")


if __name__ == "__main__":
    main()
