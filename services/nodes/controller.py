"""``lbcs controller``: the switched controller as a service.

Keeps the latest pose per vehicle; on its own fixed-rate timer (never on message arrival)
computes the commands for all vehicles with :class:`lbcs_control.loop.SwitchedController` and
publishes them with a status message. Poses come in either form, at the same time for
different vehicles (a mixed swarm): swarm-wide ``PoseBatch`` (``plant/poses``) or per-vehicle
``Pose`` (``plant/<id>/pose``, e.g. a MAVLink bridge's rovers). Each tick puts one
``CommandBatch`` for every vehicle on ``vehicle/cmds`` and a per-vehicle ``Command`` for each
vehicle whose latest pose came on a per-vehicle key. A vehicle whose pose is older than the timeout gets a
zero (hold) command and is flagged; overrun ticks are skipped and counted, never burst.
Poses are checked before use (mission ids, key against payload, stamps from the future); a
command that comes out non-finite or beyond the vehicle's limits is replaced by a hold and
counted. While any vehicle reports (``LinkHealth``) that it is not under our control (link lost,
not GUIDED, disarmed), the whole swarm holds.

Every tick, after the law and that check, the safety layer (:mod:`lbcs_control.safety`) changes
the commands as little as needed so that no two vehicles come within 2 r_V + margin (and none
within r_V + margin of an obstacle) under the worst case it covers: each pose's true age and the
(v, w) it says is applied, the scenario's ``[safety]`` limits, the longest a vehicle keeps a
command (``live.command_timeout_s``, ``--command-timeout``, or a longer GUID_TIMEOUT a bridge
confirms on its LinkHealth). No run-time parameter
turns it off; ``--no-safety-filter`` does, at start only, and then every status says so. What it
changed is counted per vehicle and published in every ControllerStatus.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from interfaces.codec import encode
from interfaces.messages import (
    Command, CommandBatch, ControllerStatus, Impairment, LinkHealth, Mission, MissionStatus, ParamChange, Pose,
    PoseBatch,
)
from interfaces.scenario import Scenario
from interfaces.session import Publisher
from lbcs_control.loop import SwitchedController, TickResult
from lbcs_control.safety import SafetyFilter, SafetyResult
from sim_plant.from_scenario import make_controller
from sim_plant.live_tick import (  # noqa: F401 (sanitise: this module's name for it, kept)
    layer_ages_s, live_safety_filter, pose_ages_ns, sanitise, with_layer_commands,
)

from services.core.args import duration_s, finite, integer, non_negative, positive_duration_s
from services.core.live_params import LiveParams, ParamDesk, Prepared, SwarmNow, law_problem
from services.core.mission_client import fetch_mission
from services.core.roles import PLANT_SERVICES
from services.core.service import EXIT_FAILED, EXIT_OK, Service, ServiceOptions, SimClock, TickTimer, add_common_args
from services.core.timing import SlackCollector, raise_thread_priority
from services.core.link_watch import (
    LINK_OWNER_SERVICE, LINK_REPORT_MAX_AGE_S, LinkDelay, LinkOwners, LinkWatch, not_controlled_reason,
)
from services.core.vehicle_input import (
    CONFLICT, NEWER, ORDER_REASONS, SAME_AGAIN, count_order, order_code, order_codes, taken,
)

# The layer's lag is raised for a rover link's delay only by more than this (s): the round trip
# moves by a few ms between TIMESYNC exchanges, and each raise is logged.
LAG_STEP_S = 0.005
LAG_LOWER_S = 0.05  # ... and lowered only by more than this (a link that got faster again)
# How long a starting controller waits for the mission's status to learn the subsystem reached.
RESUME_WAIT_S = 2.0
# Simulated time: how long (wall s) a tick waits for a vehicle whose pose was fresh at the last
# tick and is stale now. On a busy machine the pose is usually in flight (a relay hop, a slow
# callback thread); the plant waits for this tick's commands meanwhile, so waiting costs wall
# time only. A vehicle that stays stale (drops, a dead plant) is held without waiting again.
STALE_GRACE_S = 0.25
# Python's GIL hand-over interval while the tick loop runs (default 5 ms): a tick that wakes while
# a Zenoh callback thread runs Python waits at most this long for the GIL, not a 500 Hz period.
TICK_SWITCH_INTERVAL_S = 0.0005
# While the plant holds simulated time at t = 0, the last commands go again this often (wall s).
PAUSED_RESEND_S = 0.25


class PoseTable:
    """Latest pose per vehicle, written by the subscriber threads, read by the tick.

    A pose is taken only when newer than the one held; a stale, duplicate or conflicting one
    (same stamp, other values) is refused and reported (:func:`order_codes`)."""

    def __init__(self, ids: tuple[str, ...]) -> None:
        self.index = {vid: i for i, vid in enumerate(ids)}
        n = len(ids)
        self.xy = np.full((n, 2), math.nan)
        self.theta = np.full(n, math.nan)
        self.stamp_ns = np.full(n, -1, dtype=np.int64)
        self.seq = np.full(n, -1, dtype=np.int64)
        self.v_m_s = np.zeros(n)  # what each pose says is being applied
        self.w_rad_s = np.zeros(n)
        # Stamps of the latest pose taken from a per-vehicle key and from a batch (-1: none).
        self.vehicle_stamp_ns = np.full(n, -1, dtype=np.int64)
        self.batch_stamp_ns = np.full(n, -1, dtype=np.int64)
        self.form = np.full(n, -1, dtype=np.int8)  # of the pose held: 0 per vehicle, 1 batch
        # After a switch of stream (plant <-> the mission's relay), the first pose of the new
        # stream at the stamp held is the same instant seen through the relay, not a conflict.
        self._switched = np.zeros(n, dtype=bool)
        self._lock = threading.Lock()
        self.changed = threading.Condition(self._lock)

    def switch_stream(self) -> None:
        with self._lock:
            self._switched[:] = True

    def update(self, pose: Pose) -> int:
        """NEWER if taken, else why not (STALE, DUPLICATE, CONFLICT, SAME_AGAIN); the caller has
        checked the vehicle (VehicleInput.accept)."""
        i = self.index[pose.vehicle_id]
        with self._lock:
            code = order_code(int(self.stamp_ns[i]), (float(self.xy[i, 0]), float(self.xy[i, 1]), float(self.theta[i])),
                              int(self.seq[i]), int(self.form[i]), pose.stamp_ns, (pose.x_m, pose.y_m, pose.theta_rad),
                              pose.seq, 0)
            if code == CONFLICT and self._switched[i]:
                code = NEWER
            if code in (NEWER, SAME_AGAIN):
                self.xy[i] = (pose.x_m, pose.y_m)
                self.theta[i] = pose.theta_rad
                self.v_m_s[i], self.w_rad_s[i] = pose.v_m_s, pose.w_rad_s
                self.stamp_ns[i], self.seq[i] = pose.stamp_ns, pose.seq
                self.vehicle_stamp_ns[i] = pose.stamp_ns
                self.form[i] = 0
                self._switched[i] = False
                self.changed.notify_all()
        return code

    def update_batch(self, batch: PoseBatch, entries: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """The ``entries`` of ``batch`` (mission indices ``idx``, distinct) that are newer (or the
        same pose re-sent); the order code of every entry."""
        stamps = batch.pose_stamp_ns[entries]
        x, y, th = batch.x_m[entries], batch.y_m[entries], batch.theta_rad[entries]
        with self._lock:
            codes = order_codes(self.stamp_ns[idx], (self.xy[idx, 0], self.xy[idx, 1], self.theta[idx]),
                                self.seq[idx], self.form[idx], stamps, (x, y, th), batch.pose_seq[entries], 1)
            codes[(codes == CONFLICT) & self._switched[idx]] = NEWER
            newer = taken(codes)
            if not newer.all():
                entries, idx, stamps = entries[newer], idx[newer], stamps[newer]
                x, y, th = x[newer], y[newer], th[newer]
            self.xy[idx, 0], self.xy[idx, 1], self.theta[idx] = x, y, th
            self.v_m_s[idx] = batch.v_m_s[entries]
            self.w_rad_s[idx] = batch.w_rad_s[entries]
            self.stamp_ns[idx], self.seq[idx] = stamps, batch.pose_seq[entries]
            self.batch_stamp_ns[idx] = stamps
            self.form[idx] = 1
            self._switched[idx] = False
            self.changed.notify_all()
        return codes

    def per_vehicle(self) -> np.ndarray:
        """Vehicles whose latest pose, however old, came on a per-vehicle key: they get a Command
        on their own key (a rover whose poses stopped still gets its hold there)."""
        with self._lock:
            return (self.vehicle_stamp_ns >= 0) & (self.vehicle_stamp_ns >= self.batch_stamp_ns)

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        with self._lock:
            return self.xy.copy(), self.theta.copy(), self.stamp_ns.copy(), self.seq.copy()

    def tick_snapshot(self) -> tuple[np.ndarray, ...]:
        """:meth:`snapshot` and :meth:`applied` of the same poses (one lock): xy, theta, stamp,
        seq, v, w. The layer takes the (v, w) of the pose the law used, as lbcs rerun does."""
        with self._lock:
            return (self.xy.copy(), self.theta.copy(), self.stamp_ns.copy(), self.seq.copy(),
                    self.v_m_s.copy(), self.w_rad_s.copy())

    def older_than(self, mask: np.ndarray, t_ns: int) -> np.ndarray:
        """Vehicles in ``mask`` whose latest pose is stamped before ``t_ns`` (or is missing)."""
        with self._lock:
            return mask & (self.stamp_ns < t_ns)

    def wait_fresh(self, mask: np.ndarray, t_ns: int, timeout_s: float) -> bool:
        """Wait until every vehicle in ``mask`` has a pose stamped at or after ``t_ns``."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while np.any(mask & (self.stamp_ns < t_ns)):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.changed.wait(min(left, 0.02))
        return True

    def wait_all_since(self, t_ns: int, timeout_s: float) -> bool:
        """Lockstep: wait until every vehicle has a pose stamped at or after t_ns."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while np.any(self.stamp_ns < t_ns):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.changed.wait(min(left, 0.05))
        return True


class ArrivalLag:
    """Recent pose arrival lags (receipt minus stamp, wall ns) -> the tick offset to use.

    The 99th percentile, not a median: a tick that comes before its batch samples the previous
    one (a whole pose period older), so the share of ticks that do is what the quantile leaves."""

    MARGIN_NS = 500_000
    QUANTILE = 99.0

    def __init__(self, size: int = 1024) -> None:
        self._lags = np.zeros(size, dtype=np.int64)
        self._k = 0

    def add(self, lag_ns: int) -> None:
        self._lags[self._k % self._lags.size] = lag_ns
        self._k += 1

    def offset_ns(self, period_ns: int) -> int | None:
        if self._k < 32:
            return None
        lag = float(np.percentile(self._lags[: min(self._k, self._lags.size)], self.QUANTILE))
        return int(min(max(lag + self.MARGIN_NS, self.MARGIN_NS), period_ns // 2))


@dataclass(frozen=True)
class ControllerOptions:
    """``lbcs controller``'s options, built once from the command line (None: the mission's)."""

    rate_hz: float | None = None
    pose_timeout_s: float | None = None
    form: str | None = None
    lockstep: bool = False
    tick_offset_ms: float | None = None  # None: adaptive
    rt_priority: int = 0
    mission_timeout_s: float = 60.0
    command_timeout_s: float | None = None
    safety_filter: bool = True
    sim_time: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "ControllerOptions":
        return cls(rate_hz=args.rate_hz, pose_timeout_s=args.pose_timeout, form=args.form, lockstep=args.lockstep,
                   tick_offset_ms=args.tick_offset_ms, rt_priority=args.rt_priority,
                   mission_timeout_s=args.mission_timeout, command_timeout_s=args.command_timeout,
                   safety_filter=not args.no_safety_filter, sim_time=args.sim_time)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_args(parser)
    parser.add_argument("--rate-hz", type=finite(0.1, 1000.0), default=None,
                        help="tick rate (default: the mission's live.controller_rate_hz)")
    parser.add_argument("--pose-timeout", type=positive_duration_s, default=None, metavar="S",
                        help="pose age beyond which a vehicle is held (default: the mission's)")
    parser.add_argument("--form", choices=["paper", "exact"], default=None)
    parser.add_argument("--lockstep", action="store_true",
                        help="wait (bounded) for every pose due at each tick: reproducible runs")
    parser.add_argument("--tick-offset-ms", type=non_negative, default=None, metavar="MS",
                        help="wall time only: tick this long after each grid instant, when the poses "
                             "the plant published on the same grid have arrived (default: adaptive, "
                             "the 99th percentile of pose arrival lags + 0.5 ms, within 0.5 ms and "
                             "half a period)")
    parser.add_argument("--rt-priority", type=integer(0, 99), default=0, metavar="P",
                        help="run the tick thread under SCHED_FIFO at priority P (1-99, needs the "
                             "privilege): other processes no longer delay its ticks (default 0: off)")
    parser.add_argument("--mission-timeout", type=duration_s, default=60.0, metavar="S")
    parser.add_argument("--command-timeout", type=finite(0.0, 3600.0, lo_open=True), default=None, metavar="S",
                        help="safety layer: the longest a vehicle keeps a command without a new one "
                             "(a rover's GUID_TIMEOUT). The layer assumes the largest of this, the "
                             "mission's live.command_timeout_s (the plant's and bridge's own timeout) "
                             "and the GUID_TIMEOUT each bridge confirms on its LinkHealth")
    parser.add_argument("--no-safety-filter", action="store_true",
                        help="send the law's commands without the safety layer (only at start; every "
                             "status and summary then says so): for studies of the law itself")


def run(args: argparse.Namespace) -> int:
    options = ControllerOptions.from_args(args)
    with Service("controller", ServiceOptions.from_args(args)) as svc:
        got = fetch_mission(svc.session, svc.keys, svc.stop, options.mission_timeout_s)
        if got is None:
            if svc.stop.is_set():
                return EXIT_OK
            svc.log.error("no mission answered on %s within %.0f s", svc.keys.mission, options.mission_timeout_s)
            return EXIT_FAILED
        node = ControllerNode(svc, *got, options)
        return node.run()
    return EXIT_FAILED


class ControllerNode:
    def __init__(self, svc: Service, mission: Mission, scenario: Scenario, options: ControllerOptions) -> None:
        self.svc, self.mission, self.scenario, self.options = svc, mission, scenario, options
        live = scenario.live
        self.rate_hz = options.rate_hz or live.controller_rate_hz
        self.pose_timeout_ns = round(1e9 * (options.pose_timeout_s or live.pose_timeout_s))
        self.pose_ns = round(1e9 / live.plant_rate_hz)
        self.lockstep = options.lockstep
        self.tick_offset_ms = options.tick_offset_ms  # None: adaptive
        self.lag = ArrivalLag()
        self.lockstep_timeout_s = 5.0
        self.lockstep_timeouts = 0
        self.ids = scenario.vehicle_ids
        self.ctrl: SwitchedController = make_controller(scenario, form=options.form)
        self.v_max, self.w_max = scenario.geometry.v_max, scenario.geometry.w_max
        self.safety = self._make_safety(scenario, options) if options.safety_filter else None
        self.scenario_lag_s = scenario.safety.lag_s  # the layer's lag before any link delay is learnt
        self._one_way_s: dict[str, float] = {}  # each rover link's delay to the rover, as last estimated
        self.link_delay = LinkDelay(len(scenario.vehicle_ids))
        self._tick_lag_s = scenario.safety.lag_s  # the lag the last tick's layer assumed
        self.poses = PoseTable(self.ids)
        self.inputs = svc.vehicle_input(self.ids)
        self.invalid_outputs = 0
        # A tick's commands reach the plant too old to be taken once the clock has gone on by more
        # than the safety layer's lag while it was computed (the plants' deadline: a stalled or
        # starved process): they are not sent (see _late).
        self.late_ns = round(1e9 * min(options.command_timeout_s or live.command_timeout_s, scenario.safety.lag_s))
        self._tick = 0
        self._t0_ns = mission.stamp_ns
        self._xi_seed: tuple[float, int] | None = None
        self._resume_p = threading.Event()
        self._was_fresh = np.zeros(len(self.ids), dtype=bool)
        self._per_vehicle = np.zeros(len(self.ids), dtype=bool)
        self.stale_waits = 0
        self.links = LinkWatch(LINK_REPORT_MAX_AGE_S)
        self.link_owners = LinkOwners(lambda inst: svc.is_alive(LINK_OWNER_SERVICE, inst))
        self._lock = threading.Lock()
        self._cmd_pubs: dict[int, Publisher[Command]] = {}  # per-vehicle, made when a vehicle first needs one
        self._last_sent: list[tuple[Publisher, CommandBatch | Command]] = []  # the last tick's puts
        self._last_sent_wall_s = 0.0
        self._batch_pub = svc.publisher(svc.keys.commands, CommandBatch)
        self._status_pub = svc.publisher(svc.keys.controller_status, ControllerStatus)
        # Poses come straight from the plant unless the mission impairs them (then relayed).
        self._relayed = False
        self._impairment_known = threading.Event()
        svc.subscribe(svc.keys.plant_pose_all, Pose, self._on_plant_pose)
        svc.subscribe(svc.keys.pose_all, Pose, self._on_relayed_pose)
        svc.subscribe(svc.keys.plant_poses, PoseBatch, self._on_plant_batch)
        svc.subscribe(svc.keys.poses, PoseBatch, self._on_relayed_batch)
        svc.subscribe(svc.keys.impairment, Impairment, self._on_impairment)
        svc.subscribe(svc.keys.mission_status, MissionStatus, self._on_mission_status)
        svc.subscribe(svc.keys.link_all, LinkHealth, self._on_link)
        svc.on_stop(self._hold_all)
        svc.watch_peers(self._on_peer)
        # lbcs param: changes checked on arrival, applied at the next tick boundary, recorded.
        self.params = ParamDesk(LiveParams(scenario, options.form), mission.mission_id, self._law_check)
        self._param_pub = svc.publisher(svc.keys.param, ParamChange)
        svc.queryable(svc.keys.param_set, self._on_param_set)
        svc.queryable(svc.keys.param_get, self._on_param_get)
        svc.on_stop(self._refuse_queued_params)

    def _make_safety(self, scenario: Scenario, options: ControllerOptions) -> SafetyFilter:
        # a vehicle stops on whichever timeout comes later: the plant's or bridge's own
        # (live.command_timeout_s, the controller silent) or the vehicle's (GUID_TIMEOUT: a radio
        # cut, raised when a bridge reports it); lbcs rerun builds the same layer
        return live_safety_filter(scenario, rate_hz=self.rate_hz, pose_timeout_s=self.pose_timeout_ns * 1e-9,
                                  command_timeout_s=options.command_timeout_s)

    # -- inputs (subscriber threads) -----------------------------------------------------------
    def _on_plant_pose(self, pose: Pose, key: str, rx_ns: int) -> None:
        self._take(pose, key, rx_ns, relayed=False)

    def _on_relayed_pose(self, pose: Pose, key: str, rx_ns: int) -> None:
        self._take(pose, key, rx_ns, relayed=True)

    def _take(self, pose: Pose, key: str, rx_ns: int, relayed: bool) -> None:
        if self.inputs.accept(pose, key) is None:
            return
        if relayed == self._relayed:
            code = self.poses.update(pose)
            if code in (NEWER, SAME_AGAIN):
                self.lag.add(rx_ns - pose.stamp_ns)
                if not relayed:  # a relayed pose's lag is the mission's injected delay, not a link's
                    now = self.svc.clock.now_ns()  # the stamps' clock (rx_ns is wall time)
                    self.link_delay.add(self.poses.index[pose.vehicle_id], now - pose.stamp_ns, now)
            elif code in ORDER_REASONS:
                self.svc.rejects.add(f"Pose: {ORDER_REASONS[code]}", f"{key}: stamp_ns {pose.stamp_ns}, seq {pose.seq}")

    def _on_plant_batch(self, batch: PoseBatch, key: str, rx_ns: int) -> None:
        self._take_batch(batch, key, rx_ns, relayed=False)

    def _on_relayed_batch(self, batch: PoseBatch, key: str, rx_ns: int) -> None:
        self._take_batch(batch, key, rx_ns, relayed=True)

    def _take_batch(self, batch: PoseBatch, key: str, rx_ns: int, relayed: bool) -> None:
        entries, idx = self.inputs.accept_batch(batch, key, batch.pose_stamp_ns)
        if idx.size and relayed == self._relayed:
            codes = self.poses.update_batch(batch, entries, idx)
            used = taken(codes)
            if used.any():
                self.lag.add(rx_ns - batch.stamp_ns)
            if not used.all():
                count_order(self.svc.rejects, "PoseBatch", codes, key, batch.vehicle_ids, entries)

    def _on_impairment(self, msg: Impairment, key: str, rx_ns: int) -> None:
        if msg.mission_id != self.mission.mission_id:  # a replay, another run, a stray put
            self.svc.rejects.add("Impairment: another mission", f"{key}: mission_id {msg.mission_id!r}, "
                                                                f"ours {self.mission.mission_id!r}")
            return
        if msg.pose_path_impaired != self._relayed:
            self._relayed = msg.pose_path_impaired
            self.poses.switch_stream()
            self.svc.log.info("poses from %s", "the mission's impairment relay" if self._relayed else "the plant")
        self._impairment_known.set()
        if self._xi_seed != (msg.xi, msg.xi_seed):
            with self._lock:
                self.ctrl.set_noise(msg.xi, msg.xi_seed)
            self._xi_seed = (msg.xi, msg.xi_seed)
            self.svc.log.info("noise level xi = %.3f (seed %d)", msg.xi, msg.xi_seed)

    def _on_mission_status(self, msg: MissionStatus, key: str, rx_ns: int) -> None:
        # A restarted controller resumes the subsystem the mission saw last (p is latched).
        if msg.mission_id != self.mission.mission_id:
            self.svc.rejects.add("MissionStatus: another mission", f"{key}: mission_id {msg.mission_id!r}")
            return
        if msg.landmark_index > self.ctrl.switching.p:
            with self._lock:
                if msg.landmark_index <= self.ctrl.switching.n_subsystems:
                    self.svc.log.info("resuming at subsystem %d", msg.landmark_index)
                    self.ctrl.switching.p = msg.landmark_index
        self._resume_p.set()

    def _on_link(self, msg: LinkHealth, key: str, rx_ns: int) -> None:
        if self.inputs.accept(msg, key) is None:
            return
        refused = self.link_owners.refuse(msg.vehicle_id, msg.instance)
        form = int(self.poses.form[self.poses.index[msg.vehicle_id]])
        if refused is None and form < 0:
            return  # no pose of it yet: whose it is is not known (a bridge repeats it every second)
        if refused is None and form == 1:
            refused = ("LinkHealth: vehicle not served by a bridge",
                       f"{msg.vehicle_id}: its poses come in a plant's PoseBatch, not on its own key (a bridge's)")
        if refused is not None:
            self.svc.rejects.add(*refused)
            return
        why = not_controlled_reason(msg.connected, msg.mode, msg.armed)
        if self.links.update(msg.vehicle_id, why, self.svc.clock.now_ns()):
            self.svc.log.warning("%s %s: the swarm holds", msg.vehicle_id, why) if why else \
                self.svc.log.info("%s under control again", msg.vehicle_id)
        if self.safety is not None and msg.guid_timeout_s > self.safety.limits.blind_s:
            self._longer_blind_time(self.safety, msg.vehicle_id, msg.guid_timeout_s)
        if self.safety is not None and msg.pose_time == "timesync":
            recent = self.link_delay.recent_s(self.poses.index[msg.vehicle_id], self.svc.clock.now_ns())
            self._link_lag(self.safety, msg.vehicle_id, max(0.5 * msg.timesync_rtt_s, recent))

    def _link_lag(self, layer: SafetyFilter, vehicle_id: str, one_way_s: float) -> None:
        """A rover's link delays the targets the bridge sends it (the bridge sends a command only
        within ``safety.lag_s`` of its stamp; the rover gets it that much later): by about half
        the TIMESYNC round trip, or as late as its poses now arrive if that is more (a link that
        slowed down). From the next tick the layer's lag is the scenario's plus the longest such
        delay of any rover; raised at once, lowered only once it is clearly less."""
        with self._lock:  # LinkHealth callbacks may run on several Zenoh threads
            self._one_way_s[vehicle_id] = one_way_s
            wanted = self.scenario_lag_s + min(max(self._one_way_s.values()), self.pose_timeout_ns * 1e-9)
            limits = layer.limits
            if limits.lag_s - LAG_LOWER_S <= wanted <= limits.lag_s + LAG_STEP_S:
                return
            layer.limits = replace(limits, lag_s=wanted)
        self.svc.log.warning("safety layer: %s's link delays its targets about %.3f s (the TIMESYNC round "
                             "trip, its poses' arrival); the layer now assumes a lag of %.3f s (was %.3f s)",
                             vehicle_id, one_way_s, wanted, limits.lag_s)

    def _longer_blind_time(self, layer: SafetyFilter, vehicle_id: str, seconds: float) -> None:
        """A vehicle keeps its last target longer than the layer assumed (its GUID_TIMEOUT, as
        the bridge confirmed it): from the next tick the layer assumes that for every vehicle."""
        with self._lock:
            limits = layer.limits
            layer.limits = replace(limits, blind_s=float(seconds))
        self.svc.log.warning("safety layer: %s keeps a target %.2f s without a new one (GUID_TIMEOUT); "
                             "the layer now assumes %.2f s for every vehicle (was %.2f s)", vehicle_id,
                             seconds, seconds, limits.blind_s)

    def _on_param_set(self, query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        answer = self.params.offer(payload, query, self.svc.clock.now_ns())
        if not answer.applied and answer.reason:
            self.svc.rejects.add("ParamChange: rejected", answer.reason)
        # A rejection, or "queued": the tick that applies it answers again (_apply_params).
        query.reply(self.svc.keys.param_set, encode(answer))

    def _law_check(self, change: Prepared) -> str | None:
        """A change tried on the swarm as it is now (query thread): see live_params.law_problem."""
        xy, theta, _, _ = self.poses.snapshot()
        with self._lock:
            p = self.ctrl.switching.p
        return law_problem(change.params, SwarmNow(xy, theta, p), self.ids)

    def _on_param_get(self, query) -> None:
        msg = self.params.values(self._tick, self.svc.clock.now_ns())
        query.reply(self.svc.keys.param_get, encode(msg))

    def _apply_params(self, tick) -> None:
        """Before ``tick`` is computed (caller holds self._lock): queued changes, acknowledged."""
        for ack, query in self.params.apply_due(self.ctrl, tick.index, tick.scheduled_ns):
            if ack.applied:
                ack = self._param_pub.publish(ack)
                self.svc.log.info("%s = %s from tick %d", ack.name, ack.value_json, ack.from_tick)
            self._reply(query, ack)

    def _reply(self, query, ack: ParamChange) -> None:
        try:  # the asker may have given up; the change is applied and recorded all the same
            query.reply(self.svc.keys.param_set, encode(ack))
        except Exception as exc:
            self.svc.log.warning("could not acknowledge %s: %s", ack.name, exc)

    def _refuse_queued_params(self) -> None:
        for query in self.params.drain():
            query.reply_err(b"the controller stopped before applying the change")

    def _on_peer(self, service: str, instance: str, alive: bool) -> None:
        if (service in PLANT_SERVICES or service == "mission") and not self.svc.peers.get(service):
            self.svc.log.warning("%s lost: vehicles without fresh poses are held", service)
        self.svc.detail = "peers: " + ", ".join(sorted(k for k, v in self.svc.peers.items() if v))

    # -- the tick ------------------------------------------------------------------------------
    def run(self) -> int:
        svc = self.svc
        if not svc.wait_clock():
            return EXIT_OK if svc.stop.is_set() else EXIT_FAILED
        if not self._impairment_known.wait(3.0):  # published at start and once a second
            svc.log.warning("no impairment message from the mission: taking the plant's poses")
        if not self._resume_p.wait(RESUME_WAIT_S):  # status comes at ~10 Hz from a live mission
            svc.log.warning("no mission status within %.0f s: starting at subsystem %d",
                            RESUME_WAIT_S, self.ctrl.switching.p)
        # Simulated time: ticks exactly on the grid (what the offline sampled simulator does).
        adaptive = not self.options.sim_time and self.tick_offset_ms is None
        offset_ns = 0 if self.options.sim_time else round((self.tick_offset_ms or 3.0) * 1e6)
        timer = TickTimer(svc.clock, round(1e9 / self.rate_hz), offset_ns)
        if self.options.rt_priority:
            why = raise_thread_priority(self.options.rt_priority)
            if why is not None:
                svc.log.warning("%s: the tick thread keeps the normal priority", why)
        self._warm_up()
        svc.running()
        svc.log.info("mission %s: %d vehicles at %.1f Hz%s", self.mission.mission_id, len(self.ids),
                     self.rate_hz, " (lockstep)" if self.lockstep else "")
        if self.safety is None:
            svc.log.warning("safety layer OFF (--no-safety-filter): the law's commands are sent as "
                            "they are; every status says so")
        else:
            lim = self.safety.limits
            svc.log.info("safety layer on: %.3f m apart (2 r_V + %.2f), decel %.2f m/s/s, lag %.2f s, "
                         "blind %.2f s", lim.separation_m, lim.margin_m, lim.decel_m_s2, lim.lag_s,
                         lim.blind_s)
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(TICK_SWITCH_INTERVAL_S)
        collector = SlackCollector()
        collector.start()
        try:
            self._tick_loop(timer, collector, adaptive)
        finally:
            collector.stop()
            sys.setswitchinterval(switch_interval)
        return EXIT_OK

    def _warm_up(self) -> None:
        """One tick of a copy of the law and the layer on the scenario's start, its result thrown
        away: the first call of each compiled kernel loads it (0.1-0.3 s), which would make the
        first real tick later than the plants' deadline (safety.lag_s)."""
        t0 = time.perf_counter()
        n, start = len(self.ids), self.scenario.poses
        with self._lock:
            law = copy.deepcopy(self.ctrl)  # its switching state and noise stream stay untouched
        res = law.tick(0.0, start[:, :2].copy(), start[:, 2].copy(), np.ones(n, dtype=bool))
        if self.safety is not None:
            zero = np.zeros(n)
            self.safety.check(0.0, start[:, :2].copy(), start[:, 2].copy(), res.v, res.w, res.hold, zero, zero, zero)
        self.svc.log.info("kernels loaded in %.3f s, before the first tick", time.perf_counter() - t0)

    def _tick_loop(self, timer: TickTimer, collector: SlackCollector, adaptive: bool) -> None:
        svc = self.svc
        last_rate_t, last_rate_k = time.monotonic(), 0
        while True:
            tick = timer.wait(svc.stop)
            if tick is None:
                break
            if self.lockstep:
                due = (tick.scheduled_ns // self.pose_ns) * self.pose_ns
                if not self.poses.wait_all_since(due, self.lockstep_timeout_s):
                    self.lockstep_timeouts += 1
                    svc.log.warning("lockstep: poses due at %.3f s missing after %.1f s; ticking "
                                    "with older ones (%d so far)", due * 1e-9,
                                    self.lockstep_timeout_s, self.lockstep_timeouts)
            elif self.options.sim_time and self._was_fresh.any():
                self._grace(tick.scheduled_ns)
            self._do_tick(tick, timer.missed)
            svc.beat()
            if self._tick == 1:
                svc.beat_while_waiting(also=self._resend_while_paused)
            collector.collect_due()  # the tick has published: its slack is the time to collect
            now = time.monotonic()
            if now - last_rate_t >= 1.0:
                svc.rate_hz = (self._tick - last_rate_k) / (now - last_rate_t)
                last_rate_t, last_rate_k = now, self._tick
                if adaptive:
                    self._adapt_offset(timer)

    def _grace(self, now_ns: int) -> None:
        """Give a pose that just went stale a short (wall) chance to arrive; see STALE_GRACE_S."""
        oldest_fresh = now_ns - self.pose_timeout_ns
        late = self.poses.older_than(self._was_fresh, oldest_fresh)
        if late.any():
            self.stale_waits += 1
            self.poses.wait_fresh(late, oldest_fresh, STALE_GRACE_S)

    def _adapt_offset(self, timer: TickTimer) -> None:
        """Tick just after the poses of a batch have arrived (their lag grows with n)."""
        new = self.lag.offset_ns(timer.period_ns)
        if new is not None and abs(new - timer.offset_ns) > 250_000:
            self.svc.log.info("tick offset %.2f -> %.2f ms (pose arrival lag p99 + 0.5 ms)",
                              timer.offset_ns * 1e-6, new * 1e-6)
            timer.offset_ns = new

    def _do_tick(self, tick, missed: int) -> None:
        t_start = time.perf_counter_ns()
        now_ns = tick.scheduled_ns
        xy, theta, stamp, seq, v_app, w_app = self.poses.tick_snapshot()
        self._per_vehicle = self.poses.per_vehicle()
        age = pose_ages_ns(stamp, now_ns)
        fresh = (stamp >= 0) & (age <= self.pose_timeout_ns)
        self._was_fresh = fresh.copy()
        if self.links.current(now_ns):
            fresh = np.zeros_like(fresh)
        t_s = max(now_ns - self._t0_ns, 0) * 1e-9
        with self._lock:
            self._apply_params(tick)
            res = self.ctrl.tick(t_s, xy, theta, fresh)
        res = self._sanitised(res)
        safe = (self._filtered(self.safety, res, now_ns, xy, theta, age, v_app, w_app)
                if self.safety else None)
        if safe is not None:
            res = with_layer_commands(res, safe, theta, self.ctrl.params.eta)
        compute_ns = time.perf_counter_ns() - t_start
        if not self._late(tick):
            self._publish(tick, res, stamp, seq, age, compute_ns, missed, safe)
        self._tick += 1

    def _late(self, tick) -> bool:
        """Whether the tick's result is already older than the command timeout (not sent: it was
        computed for where the vehicles were then; the plant holds them meanwhile)."""
        late_ns = self.svc.clock.now_ns() - tick.scheduled_ns
        if late_ns <= self.late_ns:
            return False
        self.svc.rejects.add("tick: computed too late, not sent",
                             f"tick {tick.index} of t = {tick.scheduled_ns * 1e-9:.3f} s done {late_ns * 1e-9:.3f} s "
                             f"later (more than the plants take: safety.lag_s, {self.late_ns * 1e-9:.3f} s)")
        return True

    def _filtered(self, layer: SafetyFilter, res: TickResult, now_ns: int, xy: np.ndarray,
                  theta: np.ndarray, age_ns: np.ndarray, v_app: np.ndarray,
                  w_app: np.ndarray) -> SafetyResult:
        with self._lock:
            self._tick_lag_s = layer.limits.lag_s  # what this tick assumed (a link raises it live)
            out = layer.apply(now_ns * 1e-9, xy, theta, res.v, res.w, res.hold, v_app, w_app,
                              layer_ages_s(age_ns))
        if out.braking.any():
            self.svc.rejects.add("safety: no safe command, braking",
                                 f"{int(out.braking.sum())} vehicle(s), first "
                                 f"{self.ids[int(np.argmax(out.braking))]}")
        return out

    def _sanitised(self, res: TickResult) -> TickResult:
        res, bad = sanitise(res, self.v_max, self.w_max)
        if bad.any():
            k = int(np.count_nonzero(bad))
            self.invalid_outputs += k
            self.svc.rejects.add("output: invalid command held",
                                 f"{k} command(s) non-finite or beyond the limits, first "
                                 f"{self.ids[int(np.argmax(bad))]}")
        return res

    def _cmd_pub(self, i: int) -> Publisher[Command]:
        pub = self._cmd_pubs.get(i)
        if pub is None:
            pub = self._cmd_pubs[i] = self.svc.publisher(self.svc.keys.command(self.ids[i]), Command)
        return pub

    def _publish(self, tick, res: TickResult, stamp, seq, age, compute_ns: int, missed: int,
                 safe: SafetyResult | None = None) -> None:
        ids, now_ns = self.ids, tick.scheduled_ns
        self._last_sent = []
        self._last_sent_wall_s = time.monotonic()
        self._sent(self._batch_pub, self._batch_pub.publish(
            stamp_ns=now_ns, tick=tick.index, vehicle_ids=ids, v_m_s=res.v,
            w_rad_s=res.w, vx_m_s=res.velocity[:, 0], vy_m_s=res.velocity[:, 1], pose_seq=seq,
            pose_stamp_ns=stamp, hold=res.hold))
        for i in np.nonzero(self._per_vehicle)[0].tolist():  # vehicles on per-vehicle keys
            pub = self._cmd_pub(i)
            self._sent(pub, pub.publish(
                vehicle_id=ids[i], stamp_ns=now_ns, v_m_s=float(res.v[i]),
                w_rad_s=float(res.w[i]), vx_m_s=float(res.velocity[i, 0]),
                vy_m_s=float(res.velocity[i, 1]), pose_seq=int(seq[i]), pose_stamp_ns=int(stamp[i]),
                tick=tick.index, hold=bool(res.hold[i])))
        lyap = tuple(float(x) for x in res.lyapunov) if np.all(np.isfinite(res.lyapunov)) else ()
        c = res.centroid if np.all(np.isfinite(res.centroid)) else np.zeros(2)
        dist = res.distance_to_target_m if math.isfinite(res.distance_to_target_m) else 0.0
        self._status_pub.publish(
            stamp_ns=now_ns, tick=tick.index, subsystem=res.p,
            n_subsystems=self.ctrl.params.n_subsystems, lyapunov=lyap, centroid_x_m=float(c[0]),
            centroid_y_m=float(c[1]), distance_to_target_m=dist, lateness_ns=int(tick.lateness_ns),
            compute_ns=int(compute_ns), missed_ticks=int(missed),
            pose_age_ns=tuple(age.tolist()),
            stale=tuple(ids[i] for i in np.nonzero(res.hold)[0]),
            switch_times_s=tuple(self.ctrl.switching.switch_times), stalled=res.stalled,
            converged=res.converged, rejected=self.svc.rejects.total, mission_id=self.mission.mission_id,
            **self._safety_fields(safe))

    def _sent(self, pub: Publisher, msg: CommandBatch | Command) -> None:
        self._last_sent.append((pub, msg))

    def _resend_while_paused(self) -> None:
        """While the plant holds simulated time (waiting at t = 0 for every vehicle's first
        command), send the last tick's commands again, each ~0.25 s of wall time. A put made
        before Zenoh has propagated the plant's subscription is dropped, not queued: under load
        the one command of t = 0 could be lost, and the plant and this controller would then
        wait for each other for ever. Same stamp and values, a new seq: taken as a repeat."""
        if not (isinstance(self.svc.clock, SimClock) and self.svc.clock.paused and self._last_sent):
            return
        if time.monotonic() - self._last_sent_wall_s < PAUSED_RESEND_S:
            return
        self._last_sent_wall_s = time.monotonic()
        for pub, msg in self._last_sent:
            pub.publish(msg)

    def _safety_fields(self, safe: SafetyResult | None) -> dict:
        if safe is None or self.safety is None:
            return dict(safety_filter=False, safety_modified=(), safety_braking=(), safety_exposed=(),
                        interventions=(), safety_lag_s=-1.0)
        ids = self.ids
        return dict(safety_filter=True, safety_lag_s=float(self._tick_lag_s),
                    safety_modified=tuple(ids[i] for i in np.nonzero(safe.modified)[0]),
                    safety_braking=tuple(ids[i] for i in np.nonzero(safe.braking)[0]),
                    safety_exposed=tuple(ids[i] for i in np.nonzero(safe.exposed > 0)[0]),
                    interventions=tuple(self.safety.interventions.tolist()))

    def _hold_all(self) -> None:
        """On stop: every vehicle gets a zero command before the session closes."""
        now_ns = max(self.svc.clock.now_ns(), 0)
        n, zero = len(self.ids), np.zeros(len(self.ids))
        none = np.full(n, -1, dtype=np.int64)
        self._batch_pub.publish(
            stamp_ns=now_ns, tick=max(self._tick, 0), vehicle_ids=self.ids,
            v_m_s=zero, w_rad_s=zero, vx_m_s=zero, vy_m_s=zero, pose_seq=none, pose_stamp_ns=none,
            hold=np.ones(n, dtype=bool))
        for i, pub in list(self._cmd_pubs.items()):  # every vehicle that ever came per-vehicle
            pub.publish(vehicle_id=self.ids[i], stamp_ns=now_ns, v_m_s=0.0, w_rad_s=0.0, vx_m_s=0.0,
                        vy_m_s=0.0, pose_seq=-1, pose_stamp_ns=-1, tick=max(self._tick, 0), hold=True)
