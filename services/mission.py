"""``lbcs mission SCENARIO``: the mission, the pose-path impairments, progress and the outcome.

- Publishes the mission (scenario, parameters) and answers late joiners on its queryable.
- While any pose impairment is set (Gaussian position and heading noise, delay with jitter,
  drops), relays poses from ``plant/<id>/pose`` to ``vehicle/<id>/pose`` with them applied and
  the controller reads the relayed poses; with none set nothing is relayed and the controller
  reads the plant's poses directly, so the mission is off the control path. The plant is never
  touched. Supplies the paper's xi to the controller (Impairment message).
  Levels change at run time through ``mission/impairment/set`` (``lbcs impair``).
- Follows progress (landmark k of m, distance, separation, collisions, stalls) and ends the
  mission with success or a reason, on ``mission/status``.
"""

from __future__ import annotations

import argparse
import hashlib
import heapq
import json
import math
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from interfaces.codec import encode, try_decode
from interfaces.messages import ControllerStatus, Impairment, Mission, MissionStatus, Pose
from interfaces.scenario import Scenario, ScenarioError, load_scenario, scenario_to_dict
from sim_plant.metrics import min_pair_distance

from .runtime import EXIT_FAILED, EXIT_OK, EXIT_USAGE, Service, add_common_args


VEHICLE_LOST_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario TOML file")
    add_common_args(parser)
    parser.add_argument("--mission-id", default=None)
    parser.add_argument("--xi", type=float, default=None, help="paper noise level (overrides the file)")
    parser.add_argument("--pos-sigma", type=float, default=None, metavar="M")
    parser.add_argument("--heading-sigma", type=float, default=None, metavar="RAD")
    parser.add_argument("--delay-ms", type=float, default=None)
    parser.add_argument("--jitter-ms", type=float, default=None)
    parser.add_argument("--drop", type=float, default=None, metavar="P", help="pose drop probability")
    parser.add_argument("--t-limit", type=float, default=None, metavar="S",
                        help="fail the mission after this much mission time (default live.t_limit_s "
                             "or simulation.t_end)")
    parser.add_argument("--exit-on-end", action="store_true", help="exit once the mission has ended")


def impairment_from_args(scenario: Scenario, args: argparse.Namespace) -> Impairment:
    imp, noise = scenario.impairment, scenario.noise

    def pick(cli, default):
        return default if cli is None else cli

    return Impairment(
        seq=0, stamp_ns=0, xi=pick(args.xi, noise.xi), xi_seed=noise.seed,
        pos_sigma_m=pick(args.pos_sigma, imp.pos_sigma_m),
        heading_sigma_rad=pick(args.heading_sigma, imp.heading_sigma_rad),
        delay_ms=pick(args.delay_ms, imp.delay_ms), jitter_ms=pick(args.jitter_ms, imp.jitter_ms),
        drop_prob=pick(args.drop, imp.drop_prob), seed=imp.seed)


def run(args: argparse.Namespace) -> int:
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}")
        return EXIT_USAGE
    impairment = impairment_from_args(scenario, args)
    check = try_decode(Impairment, encode(impairment))  # the same validation as on the wire
    if check.msg is None:
        print(f"error: impairment {check.reason}")
        return EXIT_USAGE
    with Service("mission", args) as svc:
        return MissionNode(svc, scenario, impairment, args).run()
    return EXIT_FAILED


def mission_id_for(scenario: Scenario) -> str:
    digest = hashlib.sha256(json.dumps(scenario_to_dict(scenario), sort_keys=True).encode()).hexdigest()
    return f"{scenario.name}-{digest[:8]}"


class ImpairmentRelay:
    """Pose path plant -> controller: drop, add noise, delay (with jitter), in the service clock."""

    def __init__(self, svc: Service, ids: tuple[str, ...], impairment: Impairment) -> None:
        self.svc = svc
        self.pubs = {v: svc.publisher(svc.keys.pose(v), Pose) for v in ids}
        self.set(impairment)
        self._heap: list[tuple[int, int, Pose]] = []
        self._order = 0
        self._cond = threading.Condition()
        self.relayed = self.dropped = 0
        threading.Thread(target=self._release_loop, name="pose-delay", daemon=True).start()

    def set(self, imp: Impairment) -> None:
        self.imp = imp
        self.rng = np.random.default_rng(imp.seed)

    def on_pose(self, pose: Pose) -> None:
        imp, rng = self.imp, self.rng
        if not imp.pose_path_impaired:
            return  # the controller reads the plant's poses directly
        if imp.drop_prob > 0.0 and rng.random() < imp.drop_prob:
            self.dropped += 1
            return
        if imp.pos_sigma_m > 0.0 or imp.heading_sigma_rad > 0.0:
            dx, dy = rng.normal(0.0, imp.pos_sigma_m, 2) if imp.pos_sigma_m > 0 else (0.0, 0.0)
            dth = rng.normal(0.0, imp.heading_sigma_rad) if imp.heading_sigma_rad > 0 else 0.0
            pose = replace(pose, x_m=pose.x_m + float(dx), y_m=pose.y_m + float(dy),
                           theta_rad=pose.theta_rad + float(dth))
        delay_ms = imp.delay_ms + (abs(rng.normal(0.0, imp.jitter_ms)) if imp.jitter_ms > 0 else 0.0)
        if delay_ms <= 0.0:
            self._send(pose)
            return
        due = self.svc.clock.now_ns() + round(delay_ms * 1e6)
        with self._cond:
            heapq.heappush(self._heap, (due, self._order, pose))
            self._order += 1
            self._cond.notify()

    def _send(self, pose: Pose) -> None:
        pub = self.pubs[pose.vehicle_id]
        pub.put(pose)  # stamp and seq stay the plant's: commands name the pose they used
        self.relayed += 1

    def _release_loop(self) -> None:
        stop = self.svc.stop
        while not stop.is_set():
            with self._cond:
                while not self._heap and not stop.is_set():
                    self._cond.wait(0.1)
                if stop.is_set():
                    return
                due = self._heap[0][0]
            if not self.svc.clock.wait_until(due, stop):
                return
            with self._cond:
                ready = []
                now = self.svc.clock.now_ns()
                while self._heap and self._heap[0][0] <= now:
                    ready.append(heapq.heappop(self._heap)[2])
            for pose in ready:
                self._send(pose)


@dataclass
class Progress:
    landmark_index: int = 1
    distance_to_target_m: float = math.inf
    min_separation_m: float = math.inf
    collisions: int = 0
    in_collision: bool = False
    stalled: bool = False
    converged: bool = False
    settled_since_ns: int | None = None
    last_status_ns: int = -1


class MissionNode:
    def __init__(self, svc: Service, scenario: Scenario, impairment: Impairment,
                 args: argparse.Namespace) -> None:
        self.svc, self.scenario, self.args = svc, scenario, args
        self.ids = scenario.vehicle_ids
        self.index = {v: i for i, v in enumerate(self.ids)}
        self.start_ns = 0 if args.sim_time else time.time_ns()
        # Deterministic: a restarted mission service carries on the same mission.
        mission_id = args.mission_id or mission_id_for(scenario)
        self.mission = Mission(seq=0, stamp_ns=self.start_ns, mission_id=mission_id,
                               scenario=scenario_to_dict(scenario))
        self._mission_payload = encode(self.mission)
        self.t_limit_s = args.t_limit or scenario.live.t_limit_s or scenario.simulation.t_end
        self.progress = Progress()
        self.state, self.reason = "running", ""
        self.xy = np.full((len(self.ids), 2), math.nan)
        self.speed = np.full(len(self.ids), math.inf)
        self._lock = threading.Lock()
        self._mission_pub = svc.publisher(svc.keys.mission, Mission)
        self._imp_pub = svc.publisher(svc.keys.impairment, Impairment)
        self._status_pub = svc.publisher(svc.keys.mission_status, MissionStatus)
        self.relay = ImpairmentRelay(svc, self.ids, impairment)
        self._last_pose: dict[str, Pose] = {}
        self._last_rx_ns = np.full(len(self.ids), -1, dtype=np.int64)
        svc.queryable(svc.keys.mission, self._on_query)
        svc.queryable(svc.keys.mission_poses, self._on_poses_query)
        svc.subscribe(svc.keys.plant_pose_all, Pose, self._on_plant_pose)
        svc.subscribe(svc.keys.controller_status, ControllerStatus, self._on_controller_status)
        svc.subscribe(svc.keys.impairment_set, Impairment, self._on_impairment_set)
        svc.watch_peers(self._on_peer)

    # -- inputs --------------------------------------------------------------------------------
    def _on_query(self, query) -> None:
        query.reply(self.svc.keys.mission, self._mission_payload)

    def _on_poses_query(self, query) -> None:
        """A restarted plant resumes from the poses last seen (not from the initial ones)."""
        with self._lock:
            poses = list(self._last_pose.values())
        for pose in poses:
            query.reply(self.svc.keys.mission_poses, encode(pose))

    def _on_plant_pose(self, pose: Pose, key: str, rx_ns: int) -> None:
        i = self.index.get(pose.vehicle_id)
        if i is None:
            self.svc.rejects.add("unknown vehicle", f"{key}: {pose.vehicle_id!r}")
            return
        with self._lock:
            self._last_pose[pose.vehicle_id] = pose
            self._last_rx_ns[i] = self.svc.clock.now_ns()
            self.xy[i] = (pose.x_m, pose.y_m)
            self.speed[i] = math.hypot(pose.v_m_s, 0.5 * self.scenario.geometry.eta * pose.w_rad_s)
        self.relay.on_pose(pose)

    def _on_controller_status(self, st: ControllerStatus, key: str, rx_ns: int) -> None:
        if st.mission_id != self.mission.mission_id:
            return
        p = self.progress
        p.landmark_index = max(p.landmark_index, st.subsystem)
        p.stalled, p.converged = st.stalled, st.converged
        p.last_status_ns = self.svc.clock.now_ns()

    def _on_impairment_set(self, imp: Impairment, key: str, rx_ns: int) -> None:
        self.relay.set(imp)
        self.svc.log.info("impairment changed: xi=%.3f pos_sigma=%.3f m heading_sigma=%.3f rad "
                          "delay=%.1f ms jitter=%.1f ms drop=%.3f", imp.xi, imp.pos_sigma_m,
                          imp.heading_sigma_rad, imp.delay_ms, imp.jitter_ms, imp.drop_prob)
        self._publish_impairment()

    def _on_peer(self, service: str, instance: str, alive: bool) -> None:
        if service not in ("controller", "plant", "bridge"):
            return
        if not self.svc.peers.get(service):
            self.reason = f"{service} lost"
        elif self.reason == f"{service} lost":
            self.reason = ""

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> int:
        svc = self.svc
        svc.running()
        svc.log.info("mission %s: %d vehicles, %d landmarks", self.mission.mission_id,
                     len(self.ids), self.scenario.landmarks.shape[0])
        self._mission_pub.put(self.mission)
        self._publish_impairment()
        next_slow = 0.0
        ended_at = None
        while not svc.stop.wait(0.1):
            self._evaluate()
            self._publish_status()
            now = time.monotonic()
            if now >= next_slow:
                self._mission_pub.put(replace(self.mission, seq=self._mission_pub.next_seq()))
                self._publish_impairment()
                next_slow = now + 1.0
            if self.state != "running":
                ended_at = ended_at or now
                if self.args.exit_on_end and now - ended_at > 0.5:
                    break
        return EXIT_OK if self.state in ("running", "succeeded") else EXIT_FAILED

    def _elapsed_s(self) -> float:
        return max(self.svc.clock.now_ns() - self.start_ns, 0) * 1e-9

    def _evaluate(self) -> None:
        if self.state != "running":
            return
        p, scn = self.progress, self.scenario
        with self._lock:
            xy, speed = self.xy.copy(), self.speed.copy()
        if np.all(np.isfinite(xy)):
            sep = min_pair_distance(xy) if len(self.ids) > 1 else math.inf
            p.min_separation_m = min(p.min_separation_m, sep)
            colliding = sep < 2.0 * scn.geometry.r_v
            if colliding and not p.in_collision:
                p.collisions += 1
            p.in_collision = colliding
            c = xy.mean(axis=0)
            tx, ty, tr = scn.target
            p.distance_to_target_m = float(math.hypot(c[0] - tx, c[1] - ty))
            settled = (p.landmark_index == scn.waypoints.shape[0] and p.distance_to_target_m <= tr
                       and float(speed.max()) < scn.live.settle_speed_m_s)
            now = self.svc.clock.now_ns()
            p.settled_since_ns = (p.settled_since_ns if p.settled_since_ns is not None else now) if settled else None
            if p.settled_since_ns is not None and (now - p.settled_since_ns) * 1e-9 >= scn.live.settle_time_s:
                self._end("succeeded", f"at rest in the target, {p.distance_to_target_m:.2f} m from its centre")
                return
            if p.converged:
                self._end("succeeded", "controller reports convergence")
                return
        silent = self._silent_vehicles()
        if silent:
            self._end("failed", f"vehicle {', '.join(silent)} stopped reporting (no pose for "
                                f"{VEHICLE_LOST_S:.0f} s while the others report)")
        elif p.collisions and scn.live.fail_on_collision:
            self._end("failed", f"collision: separation {p.min_separation_m:.3f} m < 2 r_V = "
                                f"{2 * scn.geometry.r_v:.3f} m")
        elif p.stalled:
            self._end("failed", f"stalled at landmark {p.landmark_index}, "
                                f"{p.distance_to_target_m:.1f} m from the target")
        elif self._elapsed_s() > self.t_limit_s:
            self._end("failed", f"time limit {self.t_limit_s:.0f} s reached, "
                                f"{p.distance_to_target_m:.1f} m from the target")

    def _silent_vehicles(self) -> list[str]:
        with self._lock:
            rx = self._last_rx_ns.copy()
        if np.any(rx < 0):
            return []
        now = self.svc.clock.now_ns()
        age_s = (now - rx) * 1e-9
        if age_s.min() > 1.0:  # nobody reports: the plant or bridge is down, not one vehicle
            return []
        return [self.ids[i] for i in np.nonzero(age_s > VEHICLE_LOST_S)[0]]

    def _end(self, state: str, reason: str) -> None:
        self.state, self.reason = state, reason
        self.svc.log.info("mission %s %s: %s", self.mission.mission_id, state, reason)

    def _publish_status(self) -> None:
        p = self.progress
        m = int(self.scenario.landmarks.shape[0])
        sep = p.min_separation_m if math.isfinite(p.min_separation_m) else -1.0
        dist = p.distance_to_target_m if math.isfinite(p.distance_to_target_m) else 0.0
        self._status_pub.put(MissionStatus(
            seq=self._status_pub.next_seq(), stamp_ns=self.svc.clock.now_ns(),
            mission_id=self.mission.mission_id, state=self.state, reason=self.reason[:256],
            landmark_index=min(p.landmark_index, m + 1), n_landmarks=m, distance_to_target_m=dist,
            min_separation_m=sep, collisions=p.collisions, stalled=p.stalled,
            elapsed_s=self._elapsed_s()))

    def _publish_impairment(self) -> None:
        imp = self.relay.imp
        self._imp_pub.put(replace(imp, seq=self._imp_pub.next_seq(), stamp_ns=self.svc.clock.now_ns()))
