"""A ROS 2 graph reader that sees the Zenoh network as a ROS 2 node on rmw_zenoh does, written
from rmw_zenoh_cpp's sources (not from our bridge): ``Entity::make(keyexpr)`` in
src/detail/liveliness_utils.cpp parses the tokens, graph_cache.cpp builds the node and topic
lists, ``AttachmentData(const zenoh::Bytes &)`` in src/detail/attachment_helpers.cpp reads the
attachment (here with zenoh-python's own deserialiser, the Python twin of zenoh-cpp's), and
mcap_ros2's CDR reader (not rosbags, which the bridge writes with) decodes the payloads from
the .msg definitions written out below from the ROS 2 message packages.

Its session uses rmw_zenoh's default session settings (DEFAULT_RMW_ZENOH_SESSION_CONFIG.json5:
peer, multicast scouting off, gossip to routers only, greater-zid autoconnect to peers).
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from typing import Any, Callable

import zenoh
import zenoh.ext
from mcap_ros2._dynamic import generate_dynamic

ROS_DEFAULTS = {
    "mode": "peer",
    "listen/endpoints": ["tcp/127.0.0.1:0"],
    "scouting/multicast/enabled": False,
    "scouting/gossip/enabled": True,
    "scouting/gossip/target": {"router": ["router", "peer"], "peer": ["router"]},
    "scouting/gossip/autoconnect": {"router": [], "peer": ["router", "peer"]},
    "scouting/gossip/autoconnect_strategy": {"peer": {"to_router": "always", "to_peer": "greater-zid"}},
    "timestamping/enabled": {"router": True, "peer": True, "client": True},
    "connect/timeout_ms": {"router": -1, "peer": -1, "client": 0},
    "connect/exit_on_failure": {"router": False, "peer": False, "client": True},
}
ROUTER_DEFAULTS = {  # rmw_zenohd (DEFAULT_RMW_ZENOH_ROUTER_CONFIG.json5), on loopback
    "mode": "router",
    "scouting/multicast/enabled": False,
    "timestamping/enabled": {"router": True, "peer": True, "client": True},
}


def open_with(settings: dict[str, Any]) -> zenoh.Session:
    config = zenoh.Config()
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


# -- the token format, read as rmw_zenoh reads it ---------------------------------------------
@dataclass(frozen=True)
class Entity:
    domain_id: int
    zid: str
    nid: str
    eid: str
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str | None = None
    type_name: str | None = None  # demangled, still in the dds_ form
    type_hash: str | None = None
    qos: str | None = None
    keyexpr: str = ""

    @property
    def ros_type(self) -> str:
        """``nav_msgs::msg::dds_::Odometry_`` -> ``nav_msgs/msg/Odometry`` (graph_cache's demangling)."""
        assert self.type_name is not None
        package, kind, _, name = self.type_name.split("::")
        return f"{package}/{kind}/{name.removesuffix('_')}"

    @property
    def topic_keyexpr(self) -> str:
        assert self.topic is not None
        return f"{self.domain_id}/{self.topic.strip('/')}/{self.type_name}/{self.type_hash}"


def parse_token(keyexpr: str) -> Entity:
    """``Entity::make(keyexpr)``: at least 9 non-empty parts, 13 for a topic entity."""
    parts = keyexpr.split("/")
    if len(parts) < 9 or any(not p for p in parts) or parts[0] != "@ros2_lv":
        raise ValueError(f"invalid liveliness token {keyexpr!r}")
    if parts[5] not in ("NN", "MP", "MS", "SS", "SC"):
        raise ValueError(f"invalid entity {parts[5]!r} in {keyexpr!r}")
    demangle = lambda s: s.replace("%", "/")  # noqa: E731
    topic = {}
    if parts[5] != "NN":
        if len(parts) < 13:
            raise ValueError(f"topic entity without topic parts: {keyexpr!r}")
        parse_qos(parts[12])
        topic = dict(topic=demangle(parts[9]), type_name=demangle(parts[10]), type_hash=demangle(parts[11]),
                     qos=parts[12])
    return Entity(int(parts[1]), parts[2], parts[3], parts[4], parts[5], demangle(parts[6]), demangle(parts[7]),
                  demangle(parts[8]), keyexpr=keyexpr, **topic)


def parse_qos(text: str) -> dict[str, Any]:
    """``keyexpr_to_qos``: 6 ':'-parts; empty values are rmw_zenoh's defaults."""
    parts = text.split(":")
    if len(parts) < 6:
        raise ValueError(f"QoS {text!r}: {len(parts)} parts, expected 6")
    hist, deadline, lifespan, live = (p.split(",") for p in parts[2:6])
    if len(hist) < 2 or len(deadline) < 2 or len(lifespan) < 2 or len(live) < 3:
        raise ValueError(f"QoS {text!r}: malformed")

    def num(s: str, default: int) -> int:
        return default if s == "" else int(s)

    return {"reliability": num(parts[0], 1), "durability": num(parts[1], 2), "history": num(hist[0], 1),
            "depth": num(hist[1], 42)}


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) with zenoh's own deserialiser."""
    seq, stamp, gid = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, list[zenoh.ext.UInt8]],
                                              zenoh.ZBytes(data))
    return seq, stamp, bytes(gid)


# -- the message definitions, from the ROS 2 packages' .msg files (fields only) ----------------
_TIME = "int32 sec\nuint32 nanosec"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id"
_VECTOR3 = "float64 x\nfloat64 y\nfloat64 z"
_TWIST = "Vector3 linear\nVector3 angular"
_DEPS = {
    "std_msgs/Header": _HEADER, "builtin_interfaces/Time": _TIME, "geometry_msgs/Vector3": _VECTOR3,
    "geometry_msgs/Twist": _TWIST, "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance",
    "diagnostic_msgs/DiagnosticStatus": ("byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\n"
                                         "string name\nstring message\nstring hardware_id\nKeyValue[] values"),
    "diagnostic_msgs/KeyValue": "string key\nstring value",
}
_TOP = {
    "nav_msgs/msg/Odometry": ("std_msgs/Header header\nstring child_frame_id\n"
                              "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist",
                              ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/PoseWithCovariance",
                               "geometry_msgs/Pose", "geometry_msgs/Point", "geometry_msgs/Quaternion",
                               "geometry_msgs/TwistWithCovariance", "geometry_msgs/Twist", "geometry_msgs/Vector3")),
    "geometry_msgs/msg/TwistStamped": ("std_msgs/Header header\nTwist twist",
                                       ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Twist",
                                        "geometry_msgs/Vector3")),
    "diagnostic_msgs/msg/DiagnosticArray": ("std_msgs/Header header\nDiagnosticStatus[] status",
                                            ("std_msgs/Header", "builtin_interfaces/Time",
                                             "diagnostic_msgs/DiagnosticStatus", "diagnostic_msgs/KeyValue")),
    "rosgraph_msgs/msg/Clock": ("builtin_interfaces/Time clock", ("builtin_interfaces/Time",)),
}


def decoder(ros_type: str) -> Callable[[bytes], Any]:
    text, deps = _TOP[ros_type]
    full = text + "".join(f"\n{'=' * 80}\nMSG: {d}\n{_DEPS[d]}" for d in deps)
    return generate_dynamic(ros_type, full)[ros_type]


# -- the reader ---------------------------------------------------------------------------------
@dataclass
class Sample:
    key: str
    payload: bytes
    attachment: bytes | None


class RosGraphReader:
    """Follows ``@ros2_lv/<domain>/**`` (query, then subscription, as rmw_zenoh's context does)
    and records every sample on the data keys it is asked for."""

    def __init__(self, session: zenoh.Session, domain_id: int) -> None:
        self.session = session
        self.domain_id = domain_id
        self.tokens: set[str] = set()
        self.deleted: set[str] = set()
        self.samples: dict[str, list[Sample]] = {}
        self._lock = threading.Lock()
        self._subs: list[Any] = []
        self._live = session.liveliness().declare_subscriber(f"@ros2_lv/{domain_id}/**", self._on_token,
                                                             history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.tokens.add(key)
                self.deleted.discard(key)
            else:
                self.tokens.discard(key)
                self.deleted.add(key)

    def entities(self) -> list[Entity]:
        with self._lock:
            return [parse_token(t) for t in sorted(self.tokens)]

    def node_list(self) -> list[str]:
        """What ``ros2 node list`` prints."""
        return sorted({(e.namespace.rstrip("/") + "/" + e.node) for e in self.entities() if e.kind == "NN"})

    def topic_list(self) -> dict[str, set[str]]:
        """What ``ros2 topic list -t`` prints: topic -> types."""
        out: dict[str, set[str]] = {}
        for e in self.entities():
            if e.kind in ("MP", "MS"):
                out.setdefault(e.topic or "", set()).add(e.ros_type)
        return out

    def subscribe(self, keyexpr: str) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            with self._lock:
                self.samples.setdefault(str(sample.key_expr), []).append(
                    Sample(str(sample.key_expr), sample.payload.to_bytes(), att))

        self._subs.append(self.session.declare_subscriber(keyexpr, on_sample))

    def received(self, key: str) -> list[Sample]:
        with self._lock:
            return list(self.samples.get(key, []))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._live.undeclare()
