"""The ROS 2 types the bridge publishes: RIHS01 hashes against the values ROS's own generator
wrote, and CDR bytes read back by an independent reader (mcap_ros2's, and by hand)."""

from __future__ import annotations

import math
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from interfaces.messages import ControllerStatus, Health, MissionStatus
from services.nodes.ros2.convert import (
    CLOCK, DIAGNOSTIC_ARRAY, ODOMETRY, TWIST_STAMPED, DiagStatus, RosCodec, controller_diag, health_diag,
    mission_diag, split_stamp, yaw_quaternion,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "integration" / "ros2"))
from rmw_zenoh_reader import decoder  # noqa: E402

# The hashes rosidl_generator_type_description (REP-2011) computed for these types, as the
# generated <type>__description.c files of the ROS 2 message packages carry them
# (``static rosidl_type_hash_t hash = {1, {...}}``); std_msgs/String's is the one in rmw_zenoh's
# own talker example token. Identical in Jazzy, Kilted and Rolling (the definitions did not change).
ROS_GENERATED_HASHES = {
    "nav_msgs/msg/Odometry": "3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/TwistStamped": "5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "diagnostic_msgs/msg/DiagnosticArray": "5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
    "rosgraph_msgs/msg/Clock": "692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
    # and what they are built from
    "geometry_msgs/msg/PoseStamped": "10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "geometry_msgs/msg/Pose": "d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa",
    "geometry_msgs/msg/Vector3": "cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a2a1f37f7dbb0765d",
    "builtin_interfaces/msg/Time": "b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
    "std_msgs/msg/String": "df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}


@pytest.fixture(scope="module")
def codec() -> RosCodec:
    return RosCodec("jazzy")


@pytest.mark.parametrize("distro", ["jazzy", "kilted"])
def test_type_hashes_match_ros_generated_sources(distro):
    c = RosCodec(distro)
    for name, expected in ROS_GENERATED_HASHES.items():
        assert c.store.hash_rihs01(name) == "RIHS01_" + expected, name
    assert {t.name for t in c.types.values()} == {ODOMETRY, TWIST_STAMPED, DIAGNOSTIC_ARRAY, CLOCK}


def test_odometry_bytes_read_back_by_an_independent_reader(codec):
    msg = codec.odometry("map", "ugv0/base_link")
    theta = 2.5
    (qz,), (qw,) = yaw_quaternion(np.array([theta]))
    codec.fill_odometry(msg, 12, 345_000_000, 10.25, -3.5, float(qz), float(qw), 0.8, -0.2)
    data = codec.serialize(msg, ODOMETRY)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation, options 0
    m = decoder(ODOMETRY)(data)
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (12, 345_000_000, "map")
    assert m.child_frame_id == "ugv0/base_link"
    p, q = m.pose.pose.position, m.pose.pose.orientation
    assert (p.x, p.y, p.z) == (10.25, -3.5, 0.0)
    assert (q.x, q.y) == (0.0, 0.0) and math.isclose(q.z ** 2 + q.w ** 2, 1.0, rel_tol=1e-15)
    assert math.isclose(2 * math.atan2(q.z, q.w), theta, rel_tol=1e-15)  # yaw back, CCW from +x (east)
    t = m.twist.twist
    assert (t.linear.x, t.linear.y, t.angular.z, t.angular.x) == (0.8, 0.0, -0.2, 0.0)
    assert list(m.pose.covariance) == [0.0] * 36 and list(m.twist.covariance) == [0.0] * 36


def test_twist_stamped_layout_by_hand(codec):
    msg = codec.twist_stamped("ugv12/base_link")
    codec.fill_twist(msg, 7, 999_999_999, 1.5, 0.25)
    data = codec.serialize(msg, TWIST_STAMPED)
    # After the 4-byte header, offsets count from the first byte of the body (plain CDR):
    # int32 sec, uint32 nanosec, uint32 length incl. NUL, the string, pad to 8, 6 float64.
    body = data[4:]
    sec, nsec, n = struct.unpack_from("<iII", body, 0)
    frame = body[12:12 + n]
    assert (sec, nsec, frame) == (7, 999_999_999, b"ugv12/base_link\x00")
    start = (12 + n + 7) // 8 * 8
    assert struct.unpack_from("<6d", body, start) == (1.5, 0.0, 0.0, 0.0, 0.0, 0.25)
    assert len(body) == start + 48
    m = decoder(TWIST_STAMPED)(data)
    assert (m.twist.linear.x, m.twist.angular.z, m.header.frame_id) == (1.5, 0.25, "ugv12/base_link")


def test_clock_and_diagnostics_read_back(codec):
    m = decoder(CLOCK)(codec.serialize(codec.clock(3_000_000_007), CLOCK))
    assert (m.clock.sec, m.clock.nanosec) == (3, 7)
    status = DiagStatus(2, "lbcs/x: mission", "failed: collision", "m-1", (("a", "1.5"), ("b", "x")))
    d = decoder(DIAGNOSTIC_ARRAY)(codec.serialize(codec.diagnostic_array(5_500_000_000, [status]), DIAGNOSTIC_ARRAY))
    assert (d.header.stamp.sec, d.header.stamp.nanosec) == (5, 500_000_000)
    (s,) = d.status
    assert (s.level, s.name, s.message, s.hardware_id) == (2, "lbcs/x: mission", "failed: collision", "m-1")
    assert [(kv.key, kv.value) for kv in s.values] == [("a", "1.5"), ("b", "x")]


def test_stamps_split_as_builtin_interfaces_time():
    sec, nsec = split_stamp(np.array([0, 1, 999_999_999, 1_000_000_000, 1_797_791_238_284_966_992]))
    assert sec.tolist() == [0, 0, 0, 1, 1_797_791_238]
    assert nsec.tolist() == [0, 1, 999_999_999, 0, 284_966_992]


def _status(**kw):
    base = dict(seq=0, stamp_ns=1, mission_id="m", state="running", reason="", landmark_index=2, n_landmarks=2,
                distance_to_target_m=41.25, min_separation_m=3.4, collisions=0, stalled=False, elapsed_s=12.0)
    return MissionStatus(**{**base, **kw})


def test_mission_levels_and_values():
    ok = mission_diag("lbcs/a", _status())
    assert ok.level == 0 and ok.name == "lbcs/a: mission" and ok.message == "running: landmark 2/3, 41.2 m to target"
    values = dict(ok.values)
    assert float(values["distance_to_target_m"]) == 41.25 and values["landmark_index"] == "2"
    assert mission_diag("p", _status(stalled=True)).level == 1
    assert mission_diag("p", _status(state="failed", reason="collision")).level == 2
    assert mission_diag("p", _status(state="aborted")).level == 1
    assert mission_diag("p", _status(state="succeeded")).level == 0


def test_controller_and_health_values_are_plottable_numbers():
    cs = ControllerStatus(seq=0, stamp_ns=1, tick=5, subsystem=2, n_subsystems=3, lyapunov=(4.0, 2.5, 9.0),
                          centroid_x_m=1.0, centroid_y_m=2.0, distance_to_target_m=30.0, lateness_ns=0,
                          compute_ns=400_000, missed_ticks=1, pose_age_ns=(1, 2), stale=("ugv1",),
                          switch_times_s=(3.0,), stalled=False, converged=False, rejected=0, mission_id="m")
    d = controller_diag("p", cs)
    values = dict(d.values)
    assert d.level == 1  # a held vehicle
    assert [float(values[f"lyapunov_L{p}"]) for p in (1, 2, 3)] == [4.0, 2.5, 9.0]
    assert float(values["compute_ms"]) == 0.4
    h = Health(seq=0, stamp_ns=1, service="plant", instance="h-1", state="running", received=10, rejected=2,
               rejected_by_reason={"Command: clamped": 2}, rate_hz=50.0, detail="")
    assert health_diag("p", h, stale=False).level == 1
    assert health_diag("p", h, stale=True).level == 3
    assert dict(health_diag("p", h, stale=False).values)["rejected: Command: clamped"] == "2"
