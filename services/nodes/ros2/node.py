"""``lbcs ros2``: publish the running swarm as ROS 2 topics that a ROS 2 node on rmw_zenoh takes
as its own (``ros2 topic list``, ``ros2 topic echo``, ``ros2 node list``, RViz, PlotJuggler).

    lbcs ros2 [--ros-domain-id N] [--ros-connect EP | --ros-listen EP] [--rate HZ] [Zenoh options]

A service like any other (liveliness, health, orderly stop): it fetches the mission, follows the
plant's poses (``plant/poses`` and ``plant/<id>/pose``), the controller's commands
(``vehicle/cmds`` and ``vehicle/<id>/cmd``), the mission's and controller's status, every
service's health and the simulated clock (under ``--sim-time``: the Service's own clock, gated to the
plant that owns it), and puts on its ROS-side Zenoh session, as the ROS 2
node ``<namespace>/lbcs_bridge``:

==========================================  ==================================  ================
topic                                       type                                from
==========================================  ==================================  ================
``<namespace>/<vehicle>/odom``              nav_msgs/msg/Odometry               plant poses
``<namespace>/<vehicle>/cmd_vel``           geometry_msgs/msg/TwistStamped      commands
``/diagnostics``                            diagnostic_msgs/msg/DiagnosticArray statuses, health
``/clock``                                  rosgraph_msgs/msg/Clock             simulated clock
==========================================  ==================================  ================

The namespace is the key prefix (``lbcs/default`` -> ``/lbcs/default``); vehicle ids become ROS
name tokens ('-' and '.' as '_'). It reads only: nothing the ROS side sends reaches the swarm.
On SIGINT/SIGTERM its tokens are undeclared (the node and its topics leave the ROS graph) and
both sessions close; a killed bridge's tokens vanish when its TCP links close. See docs/ros2.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import zenoh

from interfaces.messages import (
    Command, CommandBatch, ControllerStatus, Health, MissionStatus, Pose, PoseBatch,
)
from interfaces.session import SessionConfig, SessionOpenError, build_zenoh_config

from services.core.args import positive
from services.core.clock import SimClock
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from services.nodes.ros2 import graph
from services.nodes.ros2.bridge import BridgeState, schedule_for
from services.nodes.ros2.cdr_batch import OdometryBatch, TwistBatch
from services.nodes.ros2.convert import (
    CLOCK, DIAGNOSTIC_ARRAY, DISTROS, ODOMETRY, TWIST_STAMPED, RosCodec, controller_diag, health_diag,
    mission_diag, split_stamp, yaw_quaternion,
)
from services.nodes.ros2.endpoints import RosSide, add_ros_arguments, default_domain_id, resolve_ros_side

NODE_NAME = "lbcs_bridge"
DEFAULT_RATE_HZ = 10.0
DEFAULT_BUDGET = 4000.0
QOS = graph.QoS()  # reliable, volatile, keep-last 10: rclcpp's default publisher QoS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.core.service import add_common_args

    add_ros_arguments(parser)
    group = parser.add_argument_group("what is published")
    group.add_argument("--ros-namespace", default=None, metavar="NS",
                       help="namespace of the node and the vehicle topics (default: the key prefix, "
                            "/lbcs/default)")
    group.add_argument("--world-frame", default="map", metavar="FRAME",
                       help="frame_id of the poses (default map; the child frames are <vehicle>/base_link)")
    group.add_argument("--rate", type=positive, default=DEFAULT_RATE_HZ, metavar="HZ",
                       help=f"Odometry and cmd_vel per vehicle, Hz (wall time; default {DEFAULT_RATE_HZ:g})")
    group.add_argument("--budget", type=positive, default=DEFAULT_BUDGET, metavar="N",
                       help=f"at most N vehicle samples a second in all; the rate is lowered to fit "
                            f"(default {DEFAULT_BUDGET:g}: n = 1000 gets 2 Hz)")
    group.add_argument("--diag-rate", type=positive, default=1.0, metavar="HZ",
                       help="/diagnostics, Hz (default 1)")
    group.add_argument("--distro", choices=sorted(DISTROS), default="jazzy",
                       help="ROS 2 distribution whose message definitions and type hashes to use (default jazzy)")
    group.add_argument("--mission-timeout", type=positive, default=60.0, metavar="S",
                       help="wait this long for the mission (default 60)")
    add_common_args(parser)


def ros_side_config(side: RosSide) -> zenoh.Config:
    """The ROS-side session: rmw_zenoh's session settings (multicast scouting off, connect retried
    in the background so a router started later is still found) or, listening, a router."""
    config = build_zenoh_config(SessionConfig(mode=side.mode, connect=side.connect, listen=side.listen,
                                              multicast_scouting=False, gossip_scouting=True))
    for key, value in (("connect/timeout_ms", {"router": -1, "peer": -1, "client": 0}),
                       ("connect/exit_on_failure", {"router": False, "peer": False, "client": True}),
                       ("connect/retry", {"period_init_ms": 1000, "period_max_ms": 4000,
                                          "period_increase_factor": 2}),
                       ("timestamping/enabled", {"router": True, "peer": True, "client": True})):
        config.insert_json5(key, json.dumps(value))
    return config


class RosPublisher:
    """One ROS 2 publisher: its data key, its liveliness token, its GID and its sequence numbers."""

    def __init__(self, session: zenoh.Session, node: graph.NodeName, entity_id: int, topic: str,
                 ros_type: str, type_hash: str) -> None:
        self.topic = topic
        self.key = graph.topic_key(node.domain_id, topic, ros_type, type_hash)
        self.token_key = graph.publisher_token(node, entity_id, topic, ros_type, type_hash, QOS)
        self.gid = graph.gid(self.token_key)
        self.seq = 0
        # As rmw_zenoh for a reliable keep-last publisher: reliable, DROP when congested (a slow
        # ROS subscriber never holds this process up).
        self._pub = session.declare_publisher(self.key, reliability=zenoh.Reliability.RELIABLE,
                                              congestion_control=zenoh.CongestionControl.DROP)
        self._token = session.liveliness().declare_token(self.token_key)

    def put(self, payload: bytes) -> None:
        self.seq += 1
        self._pub.put(payload, attachment=graph.attachment(self.seq, time.time_ns(), self.gid))

    def close(self) -> None:
        self._token.undeclare()
        self._pub.undeclare()


class Ros2Node:
    """The bridge inside a running :class:`Service`."""

    def __init__(self, svc: Any, args: argparse.Namespace, vehicle_ids: tuple[str, ...],
                 side: RosSide) -> None:
        self.svc, self.args = svc, args
        self.codec = RosCodec(args.distro)
        self.schedule = schedule_for(len(vehicle_ids), args.rate, args.budget)
        self.state = BridgeState(vehicle_ids, self.schedule, svc.vehicle_input(vehicle_ids))
        self.namespace = args.ros_namespace or graph.namespace_for_prefix(svc.keys.prefix)
        graph.check_fully_qualified(self.namespace, "namespace")
        self.names = graph.vehicle_topic_names(vehicle_ids)
        self.side = side
        self.session = zenoh.open(ros_side_config(side))
        svc.on_close(self.session.close)
        domain = args.ros_domain_id if args.ros_domain_id is not None else default_domain_id()
        self.node = graph.NodeName(domain, str(self.session.info.zid()), 0, self.namespace, NODE_NAME)
        self._node_token = self.session.liveliness().declare_token(graph.node_token(self.node))
        svc.on_close(self._node_token.undeclare)
        self._next_id = 1
        types = self.codec.types
        self.odom = [self._publisher(f"{self.namespace}/{self.names[v]}/odom", types[ODOMETRY].type_hash, ODOMETRY)
                     for v in vehicle_ids]
        self.cmd = [self._publisher(f"{self.namespace}/{self.names[v]}/cmd_vel", types[TWIST_STAMPED].type_hash,
                                    TWIST_STAMPED) for v in vehicle_ids]
        self.diag = self._publisher("/diagnostics", types[DIAGNOSTIC_ARRAY].type_hash, DIAGNOSTIC_ARRAY)
        self.clock = self._publisher("/clock", types[CLOCK].type_hash, CLOCK)
        frames = [f"{self.names[v]}/base_link" for v in vehicle_ids]
        self._odom_cdr = OdometryBatch(self.codec, args.world_frame, frames)
        self._cmd_cdr = TwistBatch(self.codec, frames)
        self.published = 0
        self._routers = self._peers = 0
        self._said_alone = False
        self._subscribe()

    def _publisher(self, topic: str, type_hash: str, ros_type: str) -> RosPublisher:
        pub = RosPublisher(self.session, self.node, self._next_id, topic, ros_type, type_hash)
        self._next_id += 1
        self.svc.on_close(pub.close)  # before the session closes: the tokens go first
        return pub

    def _subscribe(self) -> None:
        svc, st, k = self.svc, self.state, self.svc.keys
        svc.subscribe(k.plant_poses, PoseBatch, st.on_pose_batch)
        svc.subscribe(k.plant_pose_all, Pose, st.on_pose)
        svc.subscribe(k.commands, CommandBatch, st.on_command_batch)
        svc.subscribe(k.command_all, Command, st.on_command)
        svc.subscribe(k.mission_status, MissionStatus, st.on_mission_status)
        svc.subscribe(k.controller_status, ControllerStatus, st.on_controller_status)
        svc.subscribe(k.health_all, Health, lambda msg, key, rx: st.on_health(msg, time.monotonic()))

    # -- the timer -----------------------------------------------------------------------------
    def run(self) -> None:
        period = 1.0 / self.schedule.tick_hz
        diag_period = 1.0 / self.args.diag_rate
        start = time.monotonic()
        next_diag, tick = start, 0
        window_start, window_count = start, 0
        while not self.svc.stop.is_set():
            now = time.monotonic()
            count = self._put_vehicles(tick)
            if now >= next_diag:
                next_diag = now + diag_period
                count += self._put_diagnostics(now)
            self.published += count
            window_count += count
            if now - window_start >= 2.0:
                self.svc.rate_hz = window_count / (now - window_start)
                window_start, window_count = now, 0
                self.svc.detail = self._detail()
                self._say_connection(now - start)
            tick += 1
            due = start + tick * period
            late = time.monotonic() - due
            if late > period:  # behind by a whole tick: skip what cannot be made up, never burst
                skipped = int(late // period)
                tick += skipped
                due += skipped * period
            self.svc.stop.wait(max(0.0, due - time.monotonic()))

    def _sim_now_ns(self) -> int | None:
        """The simulated time this service follows (``--sim-time``: the Service's SimClock, gated
        to the owning plant like every service's), None in wall time or before the first Clock."""
        clock = self.svc.clock
        return clock.now_ns() if isinstance(clock, SimClock) and clock.started else None

    def _put_vehicles(self, tick: int) -> int:
        due, count = self.state.due(tick, self._sim_now_ns()), 0
        if len(due.pose_idx):
            p = due.pose
            sec, nsec = split_stamp(p["stamp_ns"])
            qz, qw = yaw_quaternion(p["theta_rad"])
            payloads = self._odom_cdr.payloads(due.pose_idx, sec, nsec, p["x_m"], p["y_m"], qz, qw,
                                               p["v_m_s"], p["w_rad_s"])
            for i, payload in zip(due.pose_idx.tolist(), payloads):
                self.odom[i].put(payload)
            count += len(payloads)
        if len(due.cmd_idx):
            c = due.cmd
            sec, nsec = split_stamp(c["stamp_ns"])
            payloads = self._cmd_cdr.payloads(due.cmd_idx, sec, nsec, c["v_m_s"], c["w_rad_s"])
            for i, payload in zip(due.cmd_idx.tolist(), payloads):
                self.cmd[i].put(payload)
            count += len(payloads)
        if due.clock_ns is not None:
            self.clock.put(self.codec.serialize(self.codec.clock(due.clock_ns), CLOCK))
            count += 1
        return count

    def _put_diagnostics(self, now_s: float) -> int:
        st, prefix = self.state, self.svc.keys.prefix
        statuses = []
        if st.mission is not None:
            statuses.append(mission_diag(prefix, st.mission))
        if st.controller is not None:
            statuses.append(controller_diag(prefix, st.controller))
        stale = st.stale_services(now_s)
        statuses += [health_diag(prefix, h, s in stale) for s, (h, _) in sorted(st.health.items())]
        if not statuses:
            return 0
        self.diag.put(self.codec.serialize(self.codec.diagnostic_array(self.svc.clock.now_ns(), statuses),
                                           DIAGNOSTIC_ARRAY))
        return 1

    def _say_connection(self, running_s: float) -> None:
        """Log once when the ROS side has been alone for 5 s, and when it is reached after that."""
        linked = bool(self._routers or self._peers)
        if not linked and running_s >= 5.0 and not self._said_alone:
            self._said_alone = True
            where = ", ".join(self.side.connect) or ", ".join(self.side.listen)
            self.svc.log.warning("no ROS 2 router or node on the ROS side yet (%s %s): is rmw_zenohd running "
                                 "there (ros2 run rmw_zenoh_cpp rmw_zenohd)? still trying",
                                 "connecting to" if self.side.connect else "listening on", where)
        elif linked and self._said_alone:
            self._said_alone = False
            self.svc.log.info("the ROS side is connected: %d router(s), %d peer(s)", self._routers, self._peers)

    def _detail(self) -> str:
        routers = self._routers = len(list(self.session.info.routers_zid()))
        peers = self._peers = len(list(self.session.info.peers_zid()))
        return (f"ROS domain {self.node.domain_id}, {self.namespace}: {len(self.odom)} vehicles at "
                f"{self.schedule.vehicle_hz:.3g} Hz; ROS side {self.side.mode}, {routers} router(s), "
                f"{peers} peer(s); {self.published} samples put")


def run(args: argparse.Namespace) -> int:
    from services.core.mission_client import fetch_mission
    from services.core.service import Service, ServiceOptions

    try:
        namespace = args.ros_namespace
        if namespace is not None:
            graph.check_fully_qualified(namespace, "namespace")
        if args.ros_domain_id is None:
            default_domain_id()
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    from interfaces.session import session_config_from_args

    side = resolve_ros_side(tuple(args.ros_connect), tuple(args.ros_listen),
                            session_config_from_args(args).connect)
    if side.note:
        print(f"lbcs ros2: {side.note}", file=sys.stderr, flush=True)
    with Service("ros2", ServiceOptions.from_args(args)) as svc:
        got = fetch_mission(svc.session, svc.keys, svc.stop, args.mission_timeout)
        if got is None:
            return EXIT_FAILED if not svc.stop.is_set() else EXIT_OK
        _, scenario = got
        try:
            node = Ros2Node(svc, args, scenario.vehicle_ids, side)
        except (SessionOpenError, zenoh.ZError) as exc:
            svc.log.error("cannot open the ROS 2 side session (%s): %s", side, exc)
            return EXIT_FAILED
        svc.log.info("ROS 2 node %s/%s on domain %d: %d vehicles, Odometry and cmd_vel at %.3g Hz each; "
                     "ROS side %s (connect %s, listen %s)", node.namespace, NODE_NAME, node.node.domain_id,
                     len(scenario.vehicle_ids), node.schedule.vehicle_hz, side.mode,
                     ",".join(side.connect) or "-", ",".join(side.listen) or "-")
        svc.running()
        node.run()
    return EXIT_OK
