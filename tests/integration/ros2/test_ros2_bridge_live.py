"""The swarm seen from ROS 2, with real processes: ``lbcs up --ros2`` beside a Zenoh router that
stands in for rmw_zenohd, and a standalone ``lbcs ros2 --ros-listen`` that ROS 2 nodes connect to
directly. Everything the ROS side receives is read with rmw_zenoh_reader (a graph reader written
from rmw_zenoh's sources, mcap_ros2's CDR reader) and checked against what the plant and the
controller put on the lbcs side at the same stamps.

One mission (short_mission at 8x, about 15-30 s wall) serves every test of this module.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import xxhash

from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import Clock, CommandBatch, PoseBatch
from interfaces.session import SessionConfig, open_session, subscribe_typed
from livebus import ROOT, free_port, wait_for
from rmw_zenoh_reader import ROS_DEFAULTS, ROUTER_DEFAULTS, RosGraphReader, decoder, open_with, parse_attachment

pytestmark = pytest.mark.integration

PREFIX = "lbcs/default"
IDS = ("ugv0", "ugv1", "ugv2", "ugv3")
HASHES = {  # as ROS's own generator computed them (tests/unit/services/test_ros2_types.py)
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "diagnostic_msgs/msg/DiagnosticArray": "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
    "rosgraph_msgs/msg/Clock": "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
}
EXPECTED_TOPICS = {**{f"/lbcs/default/{v}/odom": {"nav_msgs/msg/Odometry"} for v in IDS},
                   **{f"/lbcs/default/{v}/cmd_vel": {"geometry_msgs/msg/TwistStamped"} for v in IDS},
                   "/diagnostics": {"diagnostic_msgs/msg/DiagnosticArray"}, "/clock": {"rosgraph_msgs/msg/Clock"}}


@dataclass
class Truth:
    """What the plant and the controller put, by (vehicle, stamp)."""

    poses: dict[tuple[str, int], tuple[float, ...]] = field(default_factory=dict)
    cmds: dict[tuple[str, int], list[tuple[float, float]]] = field(default_factory=dict)
    clock: list[int] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_poses(self, msg: PoseBatch, key: str, rx_ns: int) -> None:
        with self.lock:
            for i, vid in enumerate(msg.vehicle_ids):
                self.poses[(vid, int(msg.pose_stamp_ns[i]))] = (
                    float(msg.x_m[i]), float(msg.y_m[i]), float(msg.theta_rad[i]), float(msg.v_m_s[i]),
                    float(msg.w_rad_s[i]))

    def on_cmds(self, msg: CommandBatch, key: str, rx_ns: int) -> None:
        with self.lock:
            for i, vid in enumerate(msg.vehicle_ids):
                # a stopping controller may put a zero command with its last tick's stamp
                self.cmds.setdefault((vid, msg.stamp_ns), []).append((float(msg.v_m_s[i]), float(msg.w_rad_s[i])))

    def on_clock(self, msg: Clock, key: str, rx_ns: int) -> None:
        with self.lock:
            self.clock.append(msg.stamp_ns)


@dataclass
class Run:
    reader: RosGraphReader  # via the router (lbcs up --ros2)
    direct: RosGraphReader  # connected to lbcs ros2 --ros-listen
    truth: Truth
    graph_nodes: list[str]
    graph_topics: dict[str, set[str]]
    direct_tokens: set[str]
    up_tokens: set[str]
    direct_gone_s: float
    up_gone_s: float
    up_code: int
    summary: dict
    wall: tuple[int, int]  # wall ns at start and end


def _stdout_lines(proc: subprocess.Popen, lines: list[str]) -> None:
    for line in proc.stdout:  # type: ignore[union-attr]
        lines.append(line)


def _accepts(port: int) -> bool:
    import socket

    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _all_gone(reader: RosGraphReader, tokens: set[str]) -> bool:
    return tokens <= reader.deleted and not (tokens & reader.tokens)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Run:
    tmp = tmp_path_factory.mktemp("ros2")
    router_port, lbcs_port, direct_port = free_port(), free_port(), free_port()
    router = open_with({**ROUTER_DEFAULTS, "listen/endpoints": [f"tcp/127.0.0.1:{router_port}"]})
    ros = open_with({**ROS_DEFAULTS, "connect/endpoints": [f"tcp/127.0.0.1:{router_port}"]})
    ros_direct = open_with({**ROS_DEFAULTS, "connect/endpoints": [f"tcp/127.0.0.1:{direct_port}"]})
    reader, direct = RosGraphReader(ros, 0), RosGraphReader(ros_direct, 7)
    reader.subscribe("0/**")
    direct.subscribe("7/**")
    t0 = time.time_ns()
    up = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", str(ROOT / "scenarios" / "short_mission.toml"),
         "--speedup", "8", "--listen", f"tcp/127.0.0.1:{lbcs_port}", "--ros2",
         "--ros-connect", f"tcp/127.0.0.1:{router_port}", "--log-dir", str(tmp / "logs"),
         "--json", str(tmp / "summary.json"), "--timeout", "150"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=_stdout_lines, args=(up, lines), daemon=True).start()
    lbcs = standalone = None
    try:
        wait_for(lambda: _accepts(lbcs_port) or up.poll() is not None, 60, "lbcs up to listen")
        assert up.poll() is None, "".join(lines)
        truth = Truth()
        lbcs = open_session(SessionConfig(mode="peer", connect=(f"tcp/127.0.0.1:{lbcs_port}",)))
        keys = Keys(PREFIX)
        subs = [subscribe_typed(lbcs, keys.plant_poses, PoseBatch, truth.on_poses, RejectCounter()),
                subscribe_typed(lbcs, keys.commands, CommandBatch, truth.on_cmds, RejectCounter()),
                subscribe_typed(lbcs, keys.clock, Clock, truth.on_clock, RejectCounter())]
        log = open(tmp / "standalone.log", "wb")
        standalone = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "ros2", "--connect", f"tcp/127.0.0.1:{lbcs_port}", "--sim-time",
             "--ros-listen", f"tcp/127.0.0.1:{direct_port}", "--ros-domain-id", "7", "--rate", "20"],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        wait_for(lambda: set(reader.topic_list()) >= set(EXPECTED_TOPICS), 60, "the bridge's topics via the router")
        graph_nodes, graph_topics = reader.node_list(), reader.topic_list()

        def direct_has_data() -> bool:
            # every vehicle's odom and cmd_vel, and the clock (the commands come once the
            # controller ticks: on a loaded machine well after the first poses)
            return all(len(direct.received(e.topic_keyexpr)) >= 5 for e in direct.entities()
                       if e.kind == "MP" and e.topic and (e.topic.endswith(("/odom", "/cmd_vel")) or e.topic == "/clock")
                       ) and len(direct.entities()) >= 11

        wait_for(lambda: direct_has_data() or standalone.poll() is not None, 90, "samples from lbcs ros2 --ros-listen")
        assert standalone.poll() is None, (tmp / "standalone.log").read_text()
        direct_tokens = set(direct.tokens)
        standalone.send_signal(signal.SIGKILL)  # no orderly stop: the tokens must still go
        killed = time.monotonic()
        wait_for(lambda: _all_gone(direct, direct_tokens), 10, "the killed bridge's tokens to vanish")
        direct_gone_s = time.monotonic() - killed
        up_tokens = set(reader.tokens)
        code = up.wait(150)
        ended = time.monotonic()
        wait_for(lambda: _all_gone(reader, up_tokens), 10, "lbcs up's bridge tokens to vanish")
        up_gone_s = time.monotonic() - ended
        for sub in subs:
            sub.undeclare()
        summary = json.loads((tmp / "summary.json").read_text())
        yield Run(reader, direct, truth, graph_nodes, graph_topics, direct_tokens, up_tokens, direct_gone_s,
                  up_gone_s, code, summary, (t0, time.time_ns()))
    finally:
        for proc in (standalone, up):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
        if up.poll() is not None and up.returncode != 0:
            print("".join(lines)[-3000:])
        for s in (lbcs,):
            if s is not None:
                s.close()
        reader.close()
        direct.close()
        for s in (ros, ros_direct, router):
            s.close()


def test_mission_unharmed_and_the_graph_as_ros2_cli_lists_it(run):
    assert run.up_code == 0 and run.summary["state"] == "succeeded", run.summary
    assert run.graph_nodes == ["/lbcs/default/lbcs_bridge"]  # ros2 node list
    assert run.graph_topics == EXPECTED_TOPICS  # ros2 topic list -t
    kinds = {t.split("/")[5] for t in run.up_tokens}
    assert kinds == {"NN", "MP"}  # a node and its publishers; nothing subscribes on the ROS side


def test_every_sample_keyed_typed_and_attached_as_rmw_zenoh_does(run):
    for reader in (run.reader, run.direct):
        pubs = {e.topic_keyexpr: e for e in reader.entities() + _parsed(run, reader) if e.kind == "MP"}
        received = set(reader.samples)
        assert received <= set(pubs), f"samples on keys no token announced: {received - set(pubs)}"
        for key, entity in pubs.items():
            samples = reader.received(key)
            if entity.topic == "/clock" or entity.topic.endswith("/odom") or entity.topic.endswith("/cmd_vel"):
                assert samples, f"nothing on {entity.topic} (domain {entity.domain_id})"
            assert entity.type_hash == HASHES[entity.ros_type]
            assert key == f"{entity.domain_id}/{entity.topic[1:]}/{entity.type_name}/{entity.type_hash}"
            digest = xxhash.xxh3_128_digest(entity.keyexpr.encode())
            gid = digest[8:][::-1] + digest[:8][::-1]  # low 64 bits then high, little-endian
            seqs = []
            for s in samples:
                assert s.payload[:4] == b"\x00\x01\x00\x00"
                seq, stamp, sgid = parse_attachment(s.attachment)
                assert sgid == gid
                assert run.wall[0] <= stamp <= run.wall[1]  # the publisher's system clock
                seqs.append(seq)
            assert seqs == sorted(set(seqs)) and (not seqs or seqs[0] >= 1), entity.topic
            if seqs:  # reliable on loopback: none lost after the first one received
                assert seqs[-1] - seqs[0] + 1 == len(seqs), entity.topic


def _parsed(run, reader):
    from rmw_zenoh_reader import parse_token

    tokens = run.up_tokens if reader is run.reader else run.direct_tokens
    return [parse_token(t) for t in tokens]


def _by_topic(reader, tokens, suffix):
    from rmw_zenoh_reader import parse_token

    out = {}
    for t in tokens:
        e = parse_token(t)
        if e.kind == "MP" and e.topic.endswith(suffix):
            out[e.topic] = (e, reader.received(e.topic_keyexpr))
    return out


def test_odometry_is_the_plants_pose_in_ros_units_and_frames(run):
    odom = decoder("nav_msgs/msg/Odometry")
    checked = 0
    for reader, tokens in ((run.reader, run.up_tokens), (run.direct, run.direct_tokens)):
        for topic, (entity, samples) in _by_topic(reader, tokens, "/odom").items():
            vid = topic.split("/")[3]
            for s in samples:
                m = odom(s.payload)
                assert m.header.frame_id == "map" and m.child_frame_id == f"{vid}/base_link"
                stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                truth = run.truth.poses.get((vid, stamp))
                if truth is None:  # put before the test's own subscription started
                    continue
                x, y, theta, v, w = truth
                p, q = m.pose.pose.position, m.pose.pose.orientation
                assert (p.x, p.y, p.z) == (x, y, 0.0)  # ENU metres, as our frame
                assert q.x == 0.0 and q.y == 0.0 and math.isclose(math.hypot(q.z, q.w), 1.0, abs_tol=1e-12)
                yaw = 2.0 * math.atan2(q.z, q.w)
                assert abs(math.remainder(yaw - theta, 2 * math.pi)) < 1e-9  # radians, CCW from east
                t = m.twist.twist
                assert (t.linear.x, t.angular.z, t.linear.y, t.linear.z) == (v, w, 0.0, 0.0)
                checked += 1
    assert checked >= 40


def test_cmd_vel_is_the_controllers_command(run):
    twist = decoder("geometry_msgs/msg/TwistStamped")
    checked = 0
    for topic, (entity, samples) in _by_topic(run.reader, run.up_tokens, "/cmd_vel").items():
        vid = topic.split("/")[3]
        for s in samples:
            m = twist(s.payload)
            assert m.header.frame_id == f"{vid}/base_link"
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            truth = run.truth.cmds.get((vid, stamp))
            if truth is None:
                continue
            assert (m.twist.linear.x, m.twist.angular.z) in truth
            assert (m.twist.linear.y, m.twist.linear.z, m.twist.angular.x, m.twist.angular.y) == (0.0,) * 4
            checked += 1
    assert checked >= 20


def test_clock_follows_the_simulated_clock_and_diagnostics_carry_the_mission(run):
    (_, clocks), = _by_topic(run.reader, run.up_tokens, "/clock").values()
    clock = decoder("rosgraph_msgs/msg/Clock")
    ns = [clock(s.payload).clock.sec * 1_000_000_000 + clock(s.payload).clock.nanosec for s in clocks]
    assert len(ns) >= 10 and ns == sorted(ns)
    assert set(ns) <= set(run.truth.clock) | {n for n in ns if n < min(run.truth.clock)}
    assert ns[-1] < 200e9  # simulated seconds since the mission started, not the wall clock
    (_, diags), = _by_topic(run.reader, run.up_tokens, "/diagnostics").values()
    diag = decoder("diagnostic_msgs/msg/DiagnosticArray")
    names, states = set(), []
    for s in diags:
        for st in diag(s.payload).status:
            names.add(st.name)
            assert st.level in (0, 1, 2, 3)
            values = {kv.key: kv.value for kv in st.values}
            if st.name == "lbcs/default: mission":
                states.append(values["state"])
                assert 0 <= float(values["distance_to_target_m"]) < 200
    assert {"lbcs/default: mission", "lbcs/default: controller", "lbcs/default: service plant",
            "lbcs/default: service mission", "lbcs/default: service controller"} <= names
    assert "running" in states


def test_tokens_vanish_when_the_bridge_stops_or_is_killed(run):
    assert len(run.direct_tokens) == 1 + 2 * len(IDS) + 2  # node, odom and cmd_vel per vehicle, 2 more
    assert run.direct_gone_s < 10 and run.up_gone_s < 10
    print(f"tokens gone {run.direct_gone_s:.2f} s after kill -9, {run.up_gone_s:.2f} s after lbcs up ended")
