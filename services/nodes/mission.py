"""``lbcs mission SCENARIO``: the mission, the pose-path impairments, progress and the outcome.

- Publishes the mission (scenario, parameters) and answers late joiners on its queryable.
- While any pose impairment is set (Gaussian position and heading noise, delay with jitter,
  drops), relays poses from ``plant/<id>/pose`` to ``vehicle/<id>/pose`` and batches from
  ``plant/poses`` to ``vehicle/poses`` (per vehicle inside a batch, :mod:`services.nodes.relay`) and
  the controller reads the relayed poses; with none set nothing is relayed and the controller
  reads the plant's poses directly, so the mission is off the control path. The plant is never
  touched. Supplies the paper's xi to the controller (Impairment message).
  Levels change at run time through ``mission/impairment/set`` (``lbcs impair``).
- Follows progress (landmark k of m, distance, separation, collisions, stalls, held vehicles)
  and ends the mission with success or a reason, on ``mission/status``; the outcome, once
  reached, never changes, and is also put on ``mission/outcome`` with every vehicle's final
  distance to the target.
- Success is judged from what the vehicles report, not from what the controller believed
  (:mod:`sim_plant.analysis.arrival`): the centroid in the target disc, every vehicle within the arrival
  radius, every speed settled, and every command computed from a pose the plant really
  published. A controller whose commands for a vehicle come from poses the plant never published
  fails the mission with a reason naming the vehicle.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from interfaces.codec import encode, try_decode
from interfaces.messages import (
    Command, CommandBatch, ControllerStatus, Impairment, LinkHealth, Mission, MissionOutcome, MissionStatus,
    ParamChange, ParamValues, Pose, PoseBatch,
)
from interfaces.scenario import Scenario, ScenarioError, load_scenario, mission_id_for, scenario_to_dict
from sim_plant.analysis.arrival import judge_arrival, scenario_arrival_radius_m
from sim_plant.analysis.metrics import min_pair_distance

from services.core.args import UsageError, non_negative, positive_duration_s, probability
from services.core.live_params import LiveParams, ParamError, decode_value
from services.mavlink.reboot_watch import RebootWatch
from services.core.roles import PLANT_SERVICES
from services.nodes.mission_state import MissionState, StateKeeper, load_state
from services.nodes.relay import ImpairmentRelay
from services.core.service import EXIT_FAILED, EXIT_OK, Service, ServiceOptions, add_common_args
from services.core.link_watch import (
    LINK_OWNER_SERVICE, LINK_REPORT_MAX_AGE_S, LinkOwners, LinkWatch, not_controlled_reason,
)
from services.core.vehicle_input import (
    CONFLICT, NEWER, ORDER_REASONS, SAME_AGAIN, count_order, order_code, order_codes, taken,
)
from services.nodes.view_check import ViewCheck


VEHICLE_LOST_S = 5.0
STATE_CLOSE_S = 5.0  # at exit, the longest wait for the last state write (within the 10-15 s stop deadlines)



@dataclass(frozen=True)
class MissionOptions:
    """``lbcs mission``'s options, built once from the command line (None: the scenario's)."""

    scenario_path: str
    mission_id: str | None = None
    xi: float | None = None
    pos_sigma_m: float | None = None
    heading_sigma_rad: float | None = None
    delay_ms: float | None = None
    jitter_ms: float | None = None
    drop_prob: float | None = None
    t_limit_s: float | None = None
    exit_on_end: bool = False
    state_file: str | None = None
    sim_time: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "MissionOptions":
        return cls(scenario_path=args.scenario, mission_id=args.mission_id, xi=args.xi, pos_sigma_m=args.pos_sigma,
                   heading_sigma_rad=args.heading_sigma, delay_ms=args.delay_ms, jitter_ms=args.jitter_ms,
                   drop_prob=args.drop, t_limit_s=args.t_limit, exit_on_end=args.exit_on_end,
                   state_file=args.state_file, sim_time=args.sim_time)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario TOML file")
    add_common_args(parser)
    parser.add_argument("--mission-id", default=None)
    parser.add_argument("--xi", type=probability, default=None, help="paper noise level (overrides the file)")
    parser.add_argument("--pos-sigma", type=non_negative, default=None, metavar="M")
    parser.add_argument("--heading-sigma", type=non_negative, default=None, metavar="RAD")
    parser.add_argument("--delay-ms", type=non_negative, default=None)
    parser.add_argument("--jitter-ms", type=non_negative, default=None)
    parser.add_argument("--drop", type=probability, default=None, metavar="P", help="pose drop probability")
    parser.add_argument("--t-limit", type=positive_duration_s, default=None, metavar="S",
                        help="fail the mission after this much mission time (default live.t_limit_s "
                             "or simulation.t_end)")
    parser.add_argument("--exit-on-end", action="store_true", help="exit once the mission has ended")
    parser.add_argument("--state-file", default=None, metavar="FILE",
                        help="keep what the mission saw (min separation, collisions, landmark, outcome) in "
                             "FILE, written atomically once a second, and resume from it when restarted "
                             "with the same mission (lbcs up gives LOG_DIR/mission-state.json; default: none)")


def impairment_from(scenario: Scenario, options: MissionOptions) -> Impairment:
    """The starting impairment: each field from the command line, else the scenario's."""
    imp, noise = scenario.impairment, scenario.noise

    def pick(cli, default):
        return default if cli is None else cli

    return Impairment(
        seq=0, stamp_ns=0, xi=pick(options.xi, noise.xi), xi_seed=noise.seed,
        pos_sigma_m=pick(options.pos_sigma_m, imp.pos_sigma_m),
        heading_sigma_rad=pick(options.heading_sigma_rad, imp.heading_sigma_rad),
        delay_ms=pick(options.delay_ms, imp.delay_ms), jitter_ms=pick(options.jitter_ms, imp.jitter_ms),
        drop_prob=pick(options.drop_prob, imp.drop_prob), seed=imp.seed)


def run(args: argparse.Namespace) -> int:
    options = MissionOptions.from_args(args)
    try:
        scenario = load_scenario(options.scenario_path)
    except ScenarioError as exc:
        raise UsageError("", str(exc)) from None
    impairment = impairment_from(scenario, options)
    check = try_decode(Impairment, encode(impairment))  # the same validation as on the wire
    if check.msg is None:
        raise UsageError("", f"impairment {check.reason}")
    with Service("mission", ServiceOptions.from_args(args)) as svc:
        return MissionNode(svc, scenario, impairment, options).run()
    return EXIT_FAILED


@dataclass
class SafetyTally:
    """The safety layer's interventions per vehicle over the mission, as the controller's
    statuses report them (cumulative per controller instance: a restarted controller starts
    again from 0, so what the previous one had counted is kept), and whether it ran."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.before = np.zeros(n, dtype=np.int64)  # counted by controllers that have gone
        self.last = np.zeros(n, dtype=np.int64)
        self.modes: set[bool] = set()

    def update(self, st: ControllerStatus) -> None:
        self.modes.add(st.safety_filter)
        if len(st.interventions) != self.n:
            return
        now = np.asarray(st.interventions, dtype=np.int64)
        if (now < self.last).any():  # a new controller instance
            self.before += self.last
        self.last = now

    @property
    def mode(self) -> str:
        if not self.modes:
            return "unknown"
        return "mixed" if len(self.modes) > 1 else ("on" if True in self.modes else "off")

    @property
    def interventions(self) -> tuple[int, ...]:
        return tuple((self.before + self.last).tolist()) if True in self.modes else ()


class Progress:
    landmark_index: int = 1
    distance_to_target_m: float = math.inf
    min_separation_m: float = math.inf
    collisions: int = 0
    in_collision: bool = False
    stalled: bool = False
    held: tuple[str, ...] = ()  # vehicles the controller holds (stale poses, not under control)
    settled_since_ns: int | None = None
    last_status_ns: int = -1


class SilenceTracker:
    """Which vehicles stopped reporting: silent for VEHICLE_LOST_S while the others report.

    When every vehicle is silent at once, the plant or bridge is down (not one vehicle); after
    such an outage every vehicle gets VEHICLE_LOST_S again to report, so a bridge restart that
    brings the vehicles back one by one is not mistaken for the loss of the late ones.
    """

    def __init__(self, n: int) -> None:
        self.last_rx_ns = np.full(n, -1, dtype=np.int64)
        self.outage_end_ns = -1

    def silent(self, now_ns: int) -> np.ndarray:
        """Indices of the vehicles lost at ``now_ns`` (empty while any was never seen)."""
        rx = self.last_rx_ns
        if np.any(rx < 0):
            return np.zeros(0, dtype=np.int64)
        age_s = (now_ns - rx) * 1e-9
        if age_s.min() > 1.0:
            self.outage_end_ns = now_ns
            return np.zeros(0, dtype=np.int64)
        if self.outage_end_ns >= 0 and (now_ns - self.outage_end_ns) * 1e-9 <= VEHICLE_LOST_S:
            return np.zeros(0, dtype=np.int64)
        return np.nonzero(age_s > VEHICLE_LOST_S)[0]


class MissionNode:
    def __init__(self, svc: Service, scenario: Scenario, impairment: Impairment,
                 options: MissionOptions) -> None:
        self.svc, self.scenario, self.options = svc, scenario, options
        self.ids = scenario.vehicle_ids
        self.index = {v: i for i, v in enumerate(self.ids)}
        self.start_ns = 0 if options.sim_time else time.time_ns()
        # Deterministic: a restarted mission service carries on the same mission.
        mission_id = options.mission_id or mission_id_for(scenario)
        self.mission = Mission(seq=0, stamp_ns=self.start_ns, mission_id=mission_id,
                               scenario=scenario_to_dict(scenario))
        self._mission_payload = encode(self.mission)
        self.t_limit_s = options.t_limit_s or scenario.live.t_limit_s or scenario.simulation.t_end
        self.arrival_radius_m = scenario_arrival_radius_m(scenario)
        self._law = LiveParams(scenario)  # the law's parameters as the controller changed them
        self.progress = Progress()
        self.safety = SafetyTally(len(self.ids))
        self.state, self.reason, self.note = "running", "", ""
        self._unsettled = ""  # why the swarm does not count as at rest yet (see _why_not_settled)
        self.outcome: MissionOutcome | None = None
        self.xy = np.full((len(self.ids), 2), math.nan)
        self.speed = np.full(len(self.ids), math.inf)
        self._lock = threading.Lock()
        # With --state-file: what writes it (before any callback can reach an outcome).
        self._keeper = StateKeeper(options.state_file, self._on_state_error) if options.state_file else None
        if self._keeper is not None:
            svc.on_close(self._close_keeper)
        self._mission_pub = svc.publisher(svc.keys.mission, Mission)
        self._imp_pub = svc.publisher(svc.keys.impairment, Impairment)
        self._status_pub = svc.publisher(svc.keys.mission_status, MissionStatus)
        self._outcome_pub = svc.publisher(svc.keys.mission_outcome, MissionOutcome)
        self.relay = ImpairmentRelay(svc, self.ids, impairment)
        self.view = ViewCheck(self.ids)
        self.inputs = svc.vehicle_input(self.ids)
        # The latest raw pose of every vehicle, either form (stamp -1: none yet).
        self._last = {name: np.full(len(self.ids), -1 if name.startswith("pose_") else 0,
                                    dtype=np.int64 if name.startswith("pose_") else float)
                      for name in PoseBatch.ARRAYS}
        self._form = np.full(len(self.ids), -1, dtype=np.int8)  # of the pose held: 0 per vehicle, 1 batch
        self.silence = SilenceTracker(len(self.ids))
        self.links = LinkWatch(LINK_REPORT_MAX_AGE_S)
        self.link_owners = LinkOwners(lambda inst: svc.is_alive(LINK_OWNER_SERVICE, inst))
        self.reboots = RebootWatch()  # an autopilot that rebooted ends the mission (issue 19)
        self._lost_services: set[str] = set()
        svc.queryable(svc.keys.mission, self._on_query)
        svc.queryable(svc.keys.mission_poses, self._on_poses_query)
        svc.queryable(svc.keys.impairment_set, self._on_impairment_query)
        svc.subscribe(svc.keys.plant_pose_all, Pose, self._on_plant_pose)
        svc.subscribe(svc.keys.command_all, Command, self._on_command)
        svc.subscribe(svc.keys.plant_poses, PoseBatch, self._on_plant_batch)
        svc.subscribe(svc.keys.commands, CommandBatch, self._on_command_batch)
        svc.subscribe(svc.keys.link_all, LinkHealth, self._on_link)
        svc.subscribe(svc.keys.controller_status, ControllerStatus, self._on_controller_status)
        svc.subscribe(svc.keys.impairment_set, Impairment, self._on_impairment_put)
        svc.subscribe(svc.keys.param, ParamChange, self._on_param_change)
        svc.on_stop(self._on_stop)
        svc.watch_peers(self._on_peer)
        self.restarts = 0
        self.carried_over: list[str] = []
        if options.state_file:
            self._resume_state(options.state_file)

    # -- what a restart carries over ------------------------------------------------------------
    def _resume_state(self, path: str) -> None:
        state, why = load_state(path, self.mission.mission_id)
        if state is None:
            if why:
                self.svc.log.warning("%s", why)
            return
        p = self.progress
        p.min_separation_m, p.collisions = state.min_separation_m, state.collisions
        p.landmark_index = max(p.landmark_index, state.landmark_index)
        self.restarts = state.restarts + 1
        self.carried_over = [name for name, carried in (
            ("min_separation_m", math.isfinite(state.min_separation_m)), ("collisions", True),
            ("landmark_index", True), ("outcome", state.outcome is not None)) if carried]
        if state.outcome is not None:
            try:
                self.outcome = MissionOutcome(**{**state.outcome, "restarts": self.restarts,
                                                 "vehicle_ids": tuple(state.outcome["vehicle_ids"]),
                                                 "distance_to_target_m": tuple(state.outcome["distance_to_target_m"]),
                                                 "interventions": tuple(state.outcome.get("interventions", ()))})
                self.state, self.reason = self.outcome.state, self.outcome.reason
            except (TypeError, KeyError) as exc:
                self.svc.log.warning("%s: the saved outcome is unreadable (%s); judging afresh", path, exc)
                self.carried_over.remove("outcome")
        self.svc.log.info("restart %d of mission %s: carrying over %s from %s (min separation %.3f m, "
                          "%d collisions, landmark %d%s)", self.restarts, self.mission.mission_id,
                          ", ".join(self.carried_over), path, p.min_separation_m, p.collisions, p.landmark_index,
                          f", outcome {self.state}" if self.outcome is not None else "")
        self._checkpoint()

    def _checkpoint(self) -> None:
        if self._keeper is None:
            return
        p = self.progress
        outcome = None
        if self.outcome is not None and self.outcome.state != "aborted":  # a stop is no verdict to keep
            outcome = {f.name: getattr(self.outcome, f.name) for f in fields(MissionOutcome)}
        state = MissionState(self.mission.mission_id, p.min_separation_m, p.collisions, p.landmark_index,
                             self.restarts, outcome, list(self.carried_over))
        self._keeper.keep(state)

    def _on_state_error(self, path: Path, exc: Exception) -> None:
        self.svc.rejects.add("state file: not written", f"{path}: {exc}")

    # -- inputs --------------------------------------------------------------------------------
    def _on_query(self, query) -> None:
        query.reply(self.svc.keys.mission, self._mission_payload)

    def _on_poses_query(self, query) -> None:
        """A restarted plant resumes from the poses last seen (not from the initial ones)."""
        with self._lock:
            last = {name: a.copy() for name, a in self._last.items()}
        for i in np.nonzero(last["pose_stamp_ns"] >= 0)[0].tolist():
            pose = Pose(vehicle_id=self.ids[i], seq=int(last["pose_seq"][i]),
                        stamp_ns=int(last["pose_stamp_ns"][i]), x_m=float(last["x_m"][i]),
                        y_m=float(last["y_m"][i]), theta_rad=float(last["theta_rad"][i]),
                        v_m_s=float(last["v_m_s"][i]), w_rad_s=float(last["w_rad_s"][i]))
            query.reply(self.svc.keys.mission_poses, encode(pose))

    def _on_plant_pose(self, pose: Pose, key: str, rx_ns: int) -> None:
        i = self.inputs.accept(pose, key)
        if i is None:
            return
        last = self._last
        with self._lock:
            code = order_code(int(last["pose_stamp_ns"][i]), (float(last["x_m"][i]), float(last["y_m"][i]),
                                                             float(last["theta_rad"][i])), int(last["pose_seq"][i]),
                              int(self._form[i]), pose.stamp_ns, (pose.x_m, pose.y_m, pose.theta_rad), pose.seq, 0)
            if code not in (NEWER, SAME_AGAIN):
                if code in ORDER_REASONS:
                    self.svc.rejects.add(f"Pose: {ORDER_REASONS[code]}", f"{key}: stamp_ns {pose.stamp_ns}")
                if code != CONFLICT:  # a pose the plant did publish (a re-send, a late one): the view check knows it
                    self.view.on_pose(pose)
                return
            self._form[i] = 0
            for name, value in (("pose_seq", pose.seq), ("pose_stamp_ns", pose.stamp_ns), ("x_m", pose.x_m),
                                ("y_m", pose.y_m), ("theta_rad", pose.theta_rad), ("v_m_s", pose.v_m_s),
                                ("w_rad_s", pose.w_rad_s)):
                self._last[name][i] = value
            self.silence.last_rx_ns[i] = self.svc.clock.now_ns()
            self.xy[i] = (pose.x_m, pose.y_m)
            self.speed[i] = math.hypot(pose.v_m_s, 0.5 * self.scenario.geometry.eta * pose.w_rad_s)
        self.view.on_pose(pose)
        self.relay.on_pose(pose)

    def _on_plant_batch(self, batch: PoseBatch, key: str, rx_ns: int) -> None:
        entries, idx = self.inputs.accept_batch(batch, key, batch.pose_stamp_ns)
        if idx.size == 0:
            return
        eta = self.scenario.geometry.eta
        last = self._last
        with self._lock:
            codes = order_codes(last["pose_stamp_ns"][idx], (last["x_m"][idx], last["y_m"][idx], last["theta_rad"][idx]),
                                last["pose_seq"][idx], self._form[idx], batch.pose_stamp_ns[entries],
                                (batch.x_m[entries], batch.y_m[entries], batch.theta_rad[entries]),
                                batch.pose_seq[entries], 1)
            newer = taken(codes)
            if not newer.all():
                count_order(self.svc.rejects, "PoseBatch", codes, key, batch.vehicle_ids, entries)
                published = codes != CONFLICT  # the view check knows every pose the plant did publish
                late = published & ~newer
                if late.any():
                    self.view.on_pose_batch(batch.pose_stamp_ns[entries[late]], idx[late], batch.pose_seq[entries[late]])
                entries, idx = entries[newer], idx[newer]
                if idx.size == 0:
                    return
            self._form[idx] = 1
            for name in PoseBatch.ARRAYS:
                self._last[name][idx] = getattr(batch, name)[entries]
            self.silence.last_rx_ns[idx] = self.svc.clock.now_ns()
            self.xy[idx, 0] = batch.x_m[entries]
            self.xy[idx, 1] = batch.y_m[entries]
            self.speed[idx] = np.hypot(batch.v_m_s[entries], 0.5 * eta * batch.w_rad_s[entries])
        self.view.on_pose_batch(batch.pose_stamp_ns[entries], idx, batch.pose_seq[entries])
        self.relay.on_pose_batch(batch, entries, idx)

    def _on_command_batch(self, batch: CommandBatch, key: str, rx_ns: int) -> None:
        # As for per-vehicle commands: the view check judges the stamps itself.
        entries, idx = self.inputs.accept_batch(batch, key, batch.stamp_ns, check_stamp=False)
        if idx.size:
            self.view.on_command_batch(batch, entries, idx)

    def _on_command(self, cmd: Command, key: str, rx_ns: int) -> None:
        # Commands arrive on the controller's link, the clock on the plant's: under load this
        # process may see a command before the clock it was stamped by. The view check judges
        # the stamps itself, against the plant's poses.
        if self.inputs.accept(cmd, key, check_stamp=False) is not None:
            self.view.on_command(cmd)

    def _on_link(self, msg: LinkHealth, key: str, rx_ns: int) -> None:
        if self.inputs.accept(msg, key) is None:
            return
        refused = self.link_owners.refuse(msg.vehicle_id, msg.instance)
        form = int(self._form[self.index[msg.vehicle_id]])
        if refused is None and form < 0:
            return  # no pose of it yet: whose it is is not known (a bridge repeats it every second)
        if refused is None and form == 1:
            refused = ("LinkHealth: vehicle not served by a bridge",
                       f"{msg.vehicle_id}: its poses come in a plant's PoseBatch, not on its own key (a bridge's)")
        if refused is not None:
            self.svc.rejects.add(*refused)
        else:
            self.links.update(msg.vehicle_id, not_controlled_reason(msg.connected, msg.mode, msg.armed),
                              self.svc.clock.now_ns())
            n_notes = len(self.reboots.notes)
            if self.reboots.update(msg) is None and len(self.reboots.notes) > n_notes:
                self.svc.log.warning("%s", self.reboots.notes[-1])

    def _on_controller_status(self, st: ControllerStatus, key: str, rx_ns: int) -> None:
        if st.mission_id != self.mission.mission_id:
            return
        p = self.progress
        p.landmark_index = max(p.landmark_index, st.subsystem)
        p.stalled, p.held = st.stalled, st.stale
        p.last_status_ns = self.svc.clock.now_ns()
        self.safety.update(st)

    def _apply_impairment(self, imp: Impairment) -> None:
        self.relay.set(imp)
        self.svc.log.info("impairment changed: xi=%.3f pos_sigma=%.3f m heading_sigma=%.3f rad "
                          "delay=%.1f ms jitter=%.1f ms drop=%.3f", imp.xi, imp.pos_sigma_m,
                          imp.heading_sigma_rad, imp.delay_ms, imp.jitter_ms, imp.drop_prob)
        self._publish_impairment()

    def _on_impairment_put(self, imp: Impairment, key: str, rx_ns: int) -> None:
        """A plain put is not a request: only the acknowledged query changes the levels."""
        self.svc.rejects.add("Impairment: plain put ignored",
                             f"{key}: drop_prob={imp.drop_prob:g} delay_ms={imp.delay_ms:g} ...: send it as a "
                             f"query (lbcs impair), which the mission acknowledges")

    def _on_impairment_query(self, query) -> None:
        """An acknowledged change: the reply is the impairment now in force, or why not."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        result = try_decode(Impairment, payload)
        if result.msg is None:
            self.svc.rejects.add(result.key or "Impairment: rejected", result.reason)
            query.reply_err(f"rejected: {result.reason}".encode())
            return
        if result.msg.mission_id not in ("", self.mission.mission_id):
            why = f"mission_id {result.msg.mission_id!r} is not this mission's ({self.mission.mission_id!r})"
            self.svc.rejects.add("Impairment: another mission", why)
            query.reply_err(f"rejected: {why}".encode())
            return
        self._apply_impairment(result.msg)
        query.reply(self.svc.keys.impairment_set,
                    encode(replace(self.relay.imp, mission_id=self.mission.mission_id)))

    def _on_param_change(self, msg: ParamChange, key: str, rx_ns: int) -> None:
        """A parameter the controller changed at run time (``lbcs param set``): the formation the
        law rests in changes with beta, gamma and zeta, so the arrival radius is judged anew.
        The record is a notice, not a command: it is followed once the controller's own answer
        (``controller/param/get``) says the value is in force."""
        if msg.mission_id != self.mission.mission_id:
            self.svc.rejects.add("ParamChange: another mission", f"{key}: mission_id {msg.mission_id!r}")
            return
        if not msg.applied:
            return
        threading.Thread(target=self._follow_param, args=(msg,), name="mission-param", daemon=True).start()

    def _follow_param(self, msg: ParamChange) -> None:
        try:
            value = decode_value(msg.name, msg.value_json)
            in_force = self._controller_values()
            if in_force is None or msg.name not in in_force or in_force[msg.name] != value:
                self.svc.rejects.add("ParamChange: not in force at the controller",
                                     f"{msg.name} = {msg.value_json[:80]}: the controller answers "
                                     f"{None if in_force is None else in_force.get(msg.name)!r}")
                return
            with self._lock:
                changed = self._law.check(msg.name, value)
                self._law.scenario = changed
                radius = scenario_arrival_radius_m(changed)
                old, self.arrival_radius_m = self.arrival_radius_m, radius
        except ParamError as exc:
            self.svc.log.warning("controller change of %s not followed: %s", msg.name, exc)
            return
        self.svc.log.info("%s = %s from tick %d: arrival radius %.2f -> %.2f m", msg.name, msg.value_json,
                          msg.from_tick, old, radius)

    def _controller_values(self) -> dict | None:
        """The parameters in force at this mission's controller (its param/get queryable)."""
        for reply in self.svc.session.get(self.svc.keys.param_get, timeout=2.0):
            if reply.ok is None:
                continue
            got = try_decode(ParamValues, reply.ok.payload.to_bytes()).msg
            if got is not None and got.mission_id == self.mission.mission_id:
                return got.values
        return None

    def _on_peer(self, service: str, instance: str, alive: bool) -> None:
        if service in PLANT_SERVICES or service == "controller":
            (self._lost_services.discard if self.svc.peers.get(service) else self._lost_services.add)(service)

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> int:
        svc = self.svc
        svc.running()
        svc.log.info("mission %s: %d vehicles, %d landmarks, arrival radius %.2f m", self.mission.mission_id,
                     len(self.ids), self.scenario.landmarks.shape[0], self.arrival_radius_m)
        self._mission_pub.put(self.mission)
        self._publish_impairment()
        next_slow = 0.0
        ended_at = None
        while not svc.stop.wait(0.1):
            svc.beat()
            self._evaluate()
            self._publish_status()
            now = time.monotonic()
            if now >= next_slow:
                self._checkpoint()
                self._mission_pub.publish(self.mission)
                self._publish_impairment()
                if self.outcome is not None:
                    self._outcome_pub.publish(self.outcome)
                next_slow = now + 1.0
            if self.state != "running":
                ended_at = ended_at or now
                if self.options.exit_on_end and now - ended_at > 0.5:
                    break
        return EXIT_OK if self.state in ("running", "succeeded", "aborted") else EXIT_FAILED

    def _elapsed_s(self) -> float:
        return max(self.svc.clock.now_ns() - self.start_ns, 0) * 1e-9

    def _evaluate(self) -> None:
        if self.state != "running":
            return
        p, scn = self.progress, self.scenario
        now = self.svc.clock.now_ns()
        with self._lock:
            xy, speed = self.xy.copy(), self.speed.copy()
        self.note = self._running_note(now)
        disagreement = self.view.update(now)
        if disagreement is not None:
            self._end("failed", disagreement[1])
            return
        if np.all(np.isfinite(xy)):
            sep = min_pair_distance(xy) if len(self.ids) > 1 else math.inf
            p.min_separation_m = min(p.min_separation_m, sep)
            colliding = sep < 2.0 * scn.geometry.r_v
            if colliding and not p.in_collision:
                p.collisions += 1
            p.in_collision = colliding
            verdict = judge_arrival(xy, scn.target, self.arrival_radius_m, self.ids)
            p.distance_to_target_m = verdict.centroid_distance_m
            self._unsettled = self._why_not_settled(verdict, speed)
            settled = not self._unsettled
            p.settled_since_ns = (p.settled_since_ns if p.settled_since_ns is not None else now) if settled else None
            if p.settled_since_ns is not None and (now - p.settled_since_ns) * 1e-9 >= scn.live.settle_time_s:
                self._end("succeeded", f"at rest in the target: {verdict.reason}")
                return
        silent = self._silent_vehicles(now)
        if self.reboots.reason is not None:
            self._end("failed", self.reboots.reason)
        elif silent:
            self._end("failed", f"vehicle {', '.join(silent)} stopped reporting (no pose for "
                                f"{VEHICLE_LOST_S:.0f} s while the others report)")
        elif p.collisions and scn.live.fail_on_collision:
            self._end("failed", f"collision: separation {p.min_separation_m:.3f} m < 2 r_V = "
                                f"{2 * scn.geometry.r_v:.3f} m")
        elif p.stalled and not p.held:
            self._end("failed", f"stalled at landmark {p.landmark_index}, "
                                f"{p.distance_to_target_m:.1f} m from the target")
        elif self._elapsed_s() > self.t_limit_s:
            why = "".join(f"; {w}" for w in (self._unsettled, self.note) if w)
            self._end("failed", f"time limit {self.t_limit_s:.0f} s reached, "
                                f"{p.distance_to_target_m:.1f} m from the target{why}")

    def _why_not_settled(self, verdict, speed: np.ndarray) -> str:
        """What keeps the mission from succeeding now ("" when the swarm counts as at rest)."""
        p, scn = self.progress, self.scenario
        if p.landmark_index < scn.waypoints.shape[0]:
            return f"still heading for landmark {p.landmark_index} of {scn.landmarks.shape[0]}"
        if not verdict.arrived:
            return f"not arrived: {verdict.reason}"
        if p.held:
            return "vehicles held"
        fastest = int(np.argmax(speed))
        if float(speed[fastest]) >= scn.live.settle_speed_m_s:
            return (f"not at rest: {self.ids[fastest]} at {float(speed[fastest]):.3f} m/s "
                    f">= live.settle_speed_m_s {scn.live.settle_speed_m_s:g}")
        return ""

    def _running_note(self, now_ns: int) -> str:
        """What holds the swarm right now (lost services, vehicles not under control, held ones)."""
        parts = [f"{s} lost" for s in sorted(self._lost_services)]
        parts += [f"{vid} {why}" for vid, why in self.links.current(now_ns)[:4]]
        held = self.progress.held
        if held:
            shown = ", ".join(held[:4]) + (f" +{len(held) - 4}" if len(held) > 4 else "")
            parts.append(f"held: {shown}")
        return "; ".join(parts)

    def _silent_vehicles(self, now_ns: int) -> list[str]:
        with self._lock:
            return [self.ids[i] for i in self.silence.silent(now_ns)]

    def _end(self, state: str, reason: str) -> None:
        """The outcome is final: nothing after this (a peer leaving at shutdown) changes it."""
        if self.state != "running":
            return
        self.state, self.reason = state, reason
        with self._lock:
            xy = self.xy.copy()
        verdict = judge_arrival(xy, self.scenario.target, self.arrival_radius_m, self.ids)
        p = self.progress
        self.outcome = MissionOutcome(
            seq=0, stamp_ns=self.svc.clock.now_ns(), mission_id=self.mission.mission_id, state=state,
            reason=reason[:256], elapsed_s=self._elapsed_s(), vehicle_ids=self.ids,
            distance_to_target_m=tuple(d if math.isfinite(d) else -1.0 for d in verdict.distance_to_target_m),
            arrival_radius_m=self.arrival_radius_m,
            centroid_distance_m=verdict.centroid_distance_m if math.isfinite(verdict.centroid_distance_m) else -1.0,
            min_separation_m=p.min_separation_m if math.isfinite(p.min_separation_m) else -1.0,
            collisions=p.collisions, restarts=self.restarts, safety_filter=self.safety.mode,
            interventions=self.safety.interventions)
        self._checkpoint()
        self._outcome_pub.publish(self.outcome)
        self.svc.log.info("mission %s %s: %s", self.mission.mission_id, state, reason)

    def _close_keeper(self) -> None:
        if self._keeper is not None and not self._keeper.close(STATE_CLOSE_S):
            self.svc.log.warning("%s: the last mission state was not written in %.0f s", self._keeper.path,
                                 STATE_CLOSE_S)

    def _on_stop(self) -> None:
        """Stopped while running: the mission was aborted, and says so before the session closes."""
        if self.state == "running":
            self._end("aborted", "stopped by signal before the mission ended")
            self._publish_status()

    def _publish_status(self) -> None:
        p = self.progress
        m = int(self.scenario.landmarks.shape[0])
        sep = p.min_separation_m if math.isfinite(p.min_separation_m) else -1.0
        dist = p.distance_to_target_m if math.isfinite(p.distance_to_target_m) else 0.0
        reason = self.reason if self.state != "running" else self.note
        self._status_pub.publish(
            stamp_ns=self.svc.clock.now_ns(),
            mission_id=self.mission.mission_id, state=self.state, reason=reason[:256],
            landmark_index=min(p.landmark_index, m + 1), n_landmarks=m, distance_to_target_m=dist,
            min_separation_m=sep, collisions=p.collisions, stalled=p.stalled,
            elapsed_s=self._elapsed_s())

    def _publish_impairment(self) -> None:
        imp = self.relay.imp
        self._imp_pub.publish(imp, stamp_ns=self.svc.clock.now_ns(), mission_id=self.mission.mission_id)
