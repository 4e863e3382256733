"""rmw_zenoh's wire conventions as services/nodes/ros2/graph.py writes them, checked against
rmw_zenoh_cpp's sources (liveliness_utils.cpp, qos.cpp, attachment_helpers.cpp) and read back
with a parser written from ``Entity::make(keyexpr)`` (tests/integration/ros2/rmw_zenoh_reader.py)."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import pytest
import xxhash
import zenoh
import zenoh.ext

from services.nodes.ros2 import graph

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "integration" / "ros2"))
from rmw_zenoh_reader import parse_attachment, parse_qos, parse_token  # noqa: E402

ODOM_HASH = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
NODE = graph.NodeName(domain_id=3, zid="e7d3e9ad6864d45581424243854bb100", node_id=0,
                      namespace="/lbcs/default", name="lbcs_bridge")


def test_qos_text_leaves_rmw_zenoh_defaults_out():
    # rmw_zenoh's defaults (qos.cpp): reliable, volatile, keep-last 42, infinite durations.
    assert graph.qos_text(graph.QoS(depth=42)) == "::,:,:,:,,"
    assert graph.qos_text(graph.QoS()) == "::,10:,:,:,,"  # rclcpp::QoS(10)
    # tf_static-like: transient local, depth 1; sensor data: best effort, depth 5
    assert graph.qos_text(graph.QoS(durability=graph.DURABILITY_TRANSIENT_LOCAL, depth=1)) == ":1:,1:,:,:,,"
    assert graph.qos_text(graph.QoS(reliability=graph.RELIABILITY_BEST_EFFORT, depth=5)) == "2::,5:,:,:,,"
    assert graph.qos_text(graph.QoS(deadline=(1, 500), history=graph.HISTORY_KEEP_ALL)) == "::2,10:1,500:,:,,"
    assert parse_qos("::,10:,:,:,,") == {"reliability": 1, "durability": 2, "history": 1, "depth": 10}


def test_node_token_has_every_part_of_entity_make():
    token = graph.node_token(NODE)
    assert token == "@ros2_lv/3/e7d3e9ad6864d45581424243854bb100/0/0/NN/%/%lbcs%default/lbcs_bridge"
    e = parse_token(token)
    assert (e.domain_id, e.kind, e.enclave, e.namespace, e.node, e.nid, e.eid) == \
        (3, "NN", "/", "/lbcs/default", "lbcs_bridge", "0", "0")


def test_publisher_token_and_data_key():
    topic = "/lbcs/default/ugv0/odom"
    token = graph.publisher_token(NODE, 7, topic, "nav_msgs/msg/Odometry", ODOM_HASH, graph.QoS())
    assert token == ("@ros2_lv/3/e7d3e9ad6864d45581424243854bb100/0/7/MP/%/%lbcs%default/lbcs_bridge/"
                     "%lbcs%default%ugv0%odom/nav_msgs::msg::dds_::Odometry_/" + ODOM_HASH + "/::,10:,:,:,,")
    e = parse_token(token)
    assert (e.kind, e.topic, e.ros_type, e.type_hash) == ("MP", topic, "nav_msgs/msg/Odometry", ODOM_HASH)
    key = graph.topic_key(3, topic, "nav_msgs/msg/Odometry", ODOM_HASH)
    assert key == f"3/lbcs/default/ugv0/odom/nav_msgs::msg::dds_::Odometry_/{ODOM_HASH}"
    assert key == e.topic_keyexpr  # what a subscriber built from the token listens on
    zenoh.KeyExpr(key), zenoh.KeyExpr(token)  # both valid Zenoh key expressions


def test_gid_is_xxh3_128_of_the_token_low_half_first():
    token = graph.node_token(NODE)
    digest = xxhash.xxh3_128_digest(token.encode())  # canonical: high 64 bits first, big-endian
    high, low = digest[:8][::-1], digest[8:][::-1]
    assert graph.gid(token) == low + high
    # A token and GID pair published for rmw_zenoh's talker demo (std_msgs/String on /chatter)
    demo = ("@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/"
            "std_msgs::msg::dds_::String_/" + STRING_HASH + "/::,7:,:,:,,")
    assert graph.gid(demo).hex() == "31b1bb10e2fda68e3b7018e216540748"


def test_attachment_is_what_zenoh_cpp_serializer_writes():
    gid = bytes(range(16))
    att = graph.attachment(5, 1_700_000_000_123_456_789, gid)
    assert len(att) == graph.ATTACHMENT_SIZE == 33
    # zenoh-python's serialiser (the same format as zenoh-cpp's ext::Serializer) gives the same bytes
    ref = zenoh.ext.z_serialize((zenoh.ext.Int64(5), zenoh.ext.Int64(1_700_000_000_123_456_789),
                                 [zenoh.ext.UInt8(b) for b in gid])).to_bytes()
    assert att == ref
    assert parse_attachment(att) == (5, 1_700_000_000_123_456_789, gid)
    assert struct.unpack_from("<qqB", att) == (5, 1_700_000_000_123_456_789, 16)
    with pytest.raises(ValueError, match="GID of 15 bytes"):
        graph.attachment(1, 1, bytes(15))


def test_type_names_as_rmw_zenoh_keys_them():
    assert graph.dds_type_name("geometry_msgs/msg/TwistStamped") == "geometry_msgs::msg::dds_::TwistStamped_"
    with pytest.raises(ValueError, match="expected <package>/msg/<Name>"):
        graph.dds_type_name("geometry_msgs/TwistStamped")
    with pytest.raises(ValueError, match="RIHS01_"):
        graph.topic_key(0, "/a", "std_msgs/msg/String", "RIHS01_xyz")


def test_ros_names_from_lbcs_ids():
    assert graph.ros_name_token("ugv-0.a") == "ugv_0_a"
    assert graph.ros_name_token("0") == "v0"  # a token must start with a letter
    assert graph.ros_name_token("_x") == "v_x"  # a leading '_' would hide the topic
    names = graph.vehicle_topic_names(("ugv-0", "ugv_0", "ugv.0", "b"))
    assert names == {"ugv-0": "ugv_0", "ugv_0": "ugv_0_2", "ugv.0": "ugv_0_3", "b": "b"}
    assert graph.namespace_for_prefix("lbcs/default") == "/lbcs/default"
    assert graph.namespace_for_prefix("lbcs/run-2") == "/lbcs/run_2"
    for bad in ("lbcs", "/lbcs/", "/lbcs//x", "/lbcs/2x", "/lbcs/a-b"):
        with pytest.raises(ValueError, match="ROS namespace"):
            graph.check_fully_qualified(bad, "namespace")


def test_node_name_checks():
    with pytest.raises(ValueError, match="0..232"):
        graph.NodeName(233, "ab", 0, "/", "n")
    with pytest.raises(ValueError, match="Zenoh id"):
        graph.NodeName(0, "XYZ", 0, "/", "n")
    with pytest.raises(ValueError, match="node name"):
        graph.NodeName(0, "ab", 0, "/", "2n")
    assert graph.node_token(graph.NodeName(0, "ab", 4, "/", "n")) == "@ros2_lv/0/ab/4/4/NN/%/%/n"
