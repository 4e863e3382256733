"""The short mission through MAVLink (``lbcs mavsim`` + ``lbcs bridge``, wall time, 1x), with
and without the simulator's front-steered limits, against the offline sampled-data ideal.

For each configuration: ``services.mavlink.launch.run_mavlink`` (what ``lbcs up --plant
mavlink`` runs: mission, mavsim, bridge --arm, controller as separate processes, MAVLink 2 over
UDP on loopback) with a subscription on the launcher's Zenoh session to poses and commands.
Prints a Markdown table:

* completion: mission time at success (the mission clock starts before the vehicles are armed,
  so it includes ~2-3 s of start-up);
* path deviation: per vehicle, the Hausdorff distance between the live path and the offline
  ideal path (``simulate_sampled``, no steering limit), max over vehicles; and the same against
  the steering-limited offline run (``simulate_sampled(steering_limit=True)``);
* final-position difference from the ideal run (where each vehicle comes to rest);
* min separation (vs 2 r_V);
* steering: share of moving commands, and of controller ticks with at least one such command,
  whose (v, w) needs a steering angle atan(eta |w| / |v|) above phi_max = atan 2; the offline
  ideal run's share of moving commands for comparison.

    python benchmarks/bench_mavlink.py [--scenario scenarios/short_mission.toml] [--only limited]

Takes about 2 x 80 s with the short mission.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from interfaces.codec import RejectCounter  # noqa: E402
from interfaces.keys import Keys  # noqa: E402
from interfaces.messages import Command, MissionStatus, Pose  # noqa: E402
from interfaces.scenario import Scenario, load_scenario  # noqa: E402
from interfaces.session import subscribe_typed  # noqa: E402
from services.launch.up import add_arguments  # noqa: E402
from services.mavlink.launch import run_mavlink  # noqa: E402
from sim_plant.analysis.metrics import min_separation_from_poses, path_deviation, paths_from_poses  # noqa: E402
from sim_plant.sampled import simulate_sampled  # noqa: E402

MOVING_M_S = 1e-3  # a command moves the vehicle when its centre speed exceeds this (as simulate)


class Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.poses: list[Pose] = []
        self.cmds: list[Command] = []
        self.status: MissionStatus | None = None
        self.subs: list = []  # keep the subscribers referenced while the session is open

    def subscribe(self, keys: Keys):
        def on_session(session) -> None:
            for key, cls, fn in ((keys.plant_pose_all, Pose, self.poses), (keys.command_all, Command, self.cmds)):
                self.subs.append(subscribe_typed(session, key, cls, lambda m, k, t, fn=fn: self._add(fn, m),
                                                 RejectCounter()))
            self.subs.append(subscribe_typed(session, keys.mission_status, MissionStatus, self._on_status,
                                             RejectCounter()))
        return on_session

    def _add(self, into: list, msg) -> None:
        with self.lock:
            into.append(msg)

    def _on_status(self, msg: MissionStatus, key: str, rx_ns: int) -> None:
        if self.status is None or self.status.state == "running":
            self.status = msg


def needs_more(v: np.ndarray, w: np.ndarray, eta: float, phi_max: float) -> tuple[np.ndarray, np.ndarray]:
    """(moving, needs a steering angle above phi_max) per command."""
    moving = np.hypot(v, 0.5 * eta * w) > MOVING_M_S
    return moving, moving & (np.arctan2(eta * np.abs(w), np.abs(v)) > phi_max)


def steering_shares(cmds: list[Command], eta: float, phi_max: float) -> tuple[float, float]:
    live = [c for c in cmds if not c.hold]
    if not live:
        return math.nan, math.nan
    v = np.array([c.v_m_s for c in live])
    w = np.array([c.w_rad_s for c in live])
    moving, above = needs_more(v, w, eta, phi_max)
    ticks: dict[int, bool] = {}
    for c, m, a in zip(live, moving, above):
        if m:
            ticks[c.tick] = ticks.get(c.tick, False) or bool(a)
    return float(above.sum() / max(moving.sum(), 1)), sum(ticks.values()) / max(len(ticks), 1)


def run_one(scenario_path: Path, scenario: Scenario, limited: bool, workdir: Path, quiet: bool) -> dict:
    prefix = f"lbcs/benchmav{'lim' if limited else 'free'}{int(time.time()) % 100000}"
    argv = [str(scenario_path), "--prefix", prefix, "--log-dir", str(workdir / ("limited" if limited else "free"))]
    argv += ["--steering-limit"] if limited else []
    argv += ["--quiet"] if quiet else []
    parser = argparse.ArgumentParser(prog="bench_mavlink")
    add_arguments(parser)
    args = parser.parse_args(argv)
    args.plant = "mavlink"
    col = Collector()
    t0 = time.monotonic()
    rc = run_mavlink(args, scenario_path, on_session=col.subscribe(Keys(prefix)))
    wall = time.monotonic() - t0
    ids, g = scenario.vehicle_ids, scenario.geometry
    with col.lock:
        poses, cmds = list(col.poses), list(col.cmds)
    st = col.status
    ideal = simulate_sampled(scenario)
    t_end = (st.elapsed_s if st else scenario.simulation.t_end) + 10.0
    offline_limited = simulate_sampled(scenario, steering_limit=True, t_end_s=t_end)
    paths = paths_from_poses(poses, ids)
    dev_ideal, final_ideal = path_deviation(paths, ideal.poses, ids)
    dev_limited, _ = path_deviation(paths, offline_limited.poses, ids)
    share_cmd, share_tick = steering_shares(cmds, g.eta, g.phi_max)
    moving, above = needs_more(ideal.v.ravel(), ideal.w.ravel(), g.eta, g.phi_max)
    return {
        "config": "steering-limited" if limited else "ideal actuation",
        "rc": rc, "state": st.state if st else "-", "reason": st.reason if st else "",
        "completion_s": st.elapsed_s if st and st.state == "succeeded" else math.nan,
        "offline_s": float(ideal.t[-1]), "wall_s": wall,
        "dev_ideal_m": dev_ideal, "final_ideal_m": final_ideal, "dev_offline_limited_m": dev_limited,
        "min_sep_m": min_separation_from_poses(poses, ids), "two_rv_m": 2.0 * g.r_v,
        "share_cmd": share_cmd, "share_tick": share_tick,
        "offline_share_cmd": float(above.sum() / max(moving.sum(), 1)),
        "poses": len(poses), "cmds": len(cmds),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default=str(ROOT / "scenarios" / "short_mission.toml"))
    parser.add_argument("--only", choices=("free", "limited"), default=None)
    parser.add_argument("--verbose", action="store_true", help="the launcher's progress lines")
    a = parser.parse_args(argv)
    path = Path(a.scenario)
    scenario = load_scenario(path)
    configs = [False, True] if a.only is None else [a.only == "limited"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_mavlink_") as tmp:
        for limited in configs:
            print(f"running {scenario.name} over MAVLink{' (steering-limited)' if limited else ''} ...",
                  file=sys.stderr, flush=True)
            rows.append(run_one(path, scenario, limited, Path(tmp), quiet=not a.verbose))
    print(f"\n{scenario.name}: {scenario.n} vehicles over MAVLink (mavsim + bridge, UDP loopback, 1x wall "
          f"time); offline ideal converges at {rows[0]['offline_s']:.1f} s; 2 r_V = {rows[0]['two_rv_m']:.3f} m; "
          f"phi_max = atan 2\n")
    print("| configuration | outcome | completion (mission s) | path deviation from ideal (m) | "
          "final-position diff (m) | deviation from offline steering-limited (m) | min separation (m) | "
          "moving commands > phi_max | ticks with a command > phi_max |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['config']} | {r['state']} | {r['completion_s']:.1f} | {r['dev_ideal_m']:.3f} | "
              f"{r['final_ideal_m']:.3f} | {r['dev_offline_limited_m']:.3f} | {r['min_sep_m']:.3f} | "
              f"{100 * r['share_cmd']:.1f}% | {100 * r['share_tick']:.1f}% |")
    print(f"\noffline ideal run: {100 * rows[0]['offline_share_cmd']:.1f}% of moving commands need more "
          f"than phi_max")
    for r in rows:
        if r["state"] != "succeeded":
            print(f"{r['config']}: mission {r['state']}: {r['reason']} (launcher exit {r['rc']})")
    return 0 if all(r["state"] == "succeeded" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
