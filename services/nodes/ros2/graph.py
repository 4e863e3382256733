"""rmw_zenoh's wire conventions: what makes a Zenoh sample a ROS 2 message and a liveliness
token a ROS 2 node or publisher. Pure: names and numbers in, strings and bytes out.

Built to rmw_zenoh_cpp as released for ROS 2 Jazzy, Kilted and Rolling (the 0.2.x, 0.6.x and
0.7+ lines share this format; Humble's and Iron's rmw_zenoh differ and are not targeted):

- data key ``<domain>/<topic without the leading and trailing '/'>/<type>/<hash>``
  (``TopicInfo::TopicInfo`` in rmw_zenoh_cpp/src/detail/liveliness_utils.cpp), the type as
  ``geometry_msgs::msg::dds_::TwistStamped_`` (``_create_type_name`` in
  src/detail/type_support_common.hpp) and the hash as ``RIHS01_<64 hex>`` (REP-2011;
  ``rosidl_stringify_type_hash``);
- liveliness token ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/
  <node>[/<topic>/<type>/<hash>/<qos>]`` with every '/' inside a part written '%'
  (``Entity::Entity``, ``mangle_name``); ``ros2 node list`` and ``ros2 topic list`` read these
  (src/detail/graph_cache.cpp, ``GraphCache::parse_put``);
- QoS text ``<rel>:<dur>:<hist>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>``
  with every value equal to rmw_zenoh's default left empty (``qos_to_keyexpr``; the defaults are
  in src/detail/qos.cpp: keep-last 42, reliable, volatile, infinite durations, automatic);
- GID: the 128-bit XXH3 of the entity's token, low 64 bits then high 64 bits, little-endian
  (``Entity::Entity``, src/detail/simplified_xxhash3.cpp);
- attachment on every put: int64 sequence number (1, 2, ... per publisher), int64 source
  timestamp (ns, the publisher's system clock), then the 16-byte GID as a Zenoh-serialised
  sequence (its length 16 as one LEB128 byte): 33 bytes (src/detail/attachment_helpers.cpp,
  ``AttachmentData::serialize_to_zbytes``, zenoh-cpp's ``zenoh::ext::Serializer``).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import xxhash

from services.nodes.ros2.endpoints import check_domain_id

ADMIN_SPACE = "@ros2_lv"
SLASH_REPLACEMENT = "%"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
GID_SIZE = 16
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE

# rmw's enum values (rmw/types.h) that the QoS text carries.
RELIABILITY_RELIABLE, RELIABILITY_BEST_EFFORT = 1, 2
DURABILITY_TRANSIENT_LOCAL, DURABILITY_VOLATILE = 1, 2
HISTORY_KEEP_LAST, HISTORY_KEEP_ALL = 1, 2
LIVELINESS_AUTOMATIC = 1
DURATION_INFINITE = (9223372036, 854775807)  # RMW_DURATION_INFINITE as (sec, nsec)

_RIHS01 = re.compile(r"^RIHS01_[0-9a-f]{64}$")
_ROS_TYPE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg)/([A-Z][A-Za-z0-9]*)$")
_NAME_TOKEN = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class QoS:
    """The QoS policies a token carries (rmw_qos_profile_t's fields, durations as (sec, nsec))."""

    reliability: int = RELIABILITY_RELIABLE
    durability: int = DURABILITY_VOLATILE
    history: int = HISTORY_KEEP_LAST
    depth: int = 10  # rclcpp::QoS(10), the depth most ROS 2 publishers ask for
    deadline: tuple[int, int] = DURATION_INFINITE
    lifespan: tuple[int, int] = DURATION_INFINITE
    liveliness: int = LIVELINESS_AUTOMATIC
    liveliness_lease: tuple[int, int] = DURATION_INFINITE


# rmw_zenoh's own defaults (src/detail/qos.cpp): a value equal to one of these is left out.
RMW_ZENOH_DEFAULT_QOS = QoS(depth=42)


def qos_text(qos: QoS) -> str:
    """The QoS part of a liveliness token, as rmw_zenoh writes it (``qos_to_keyexpr``)."""
    d = RMW_ZENOH_DEFAULT_QOS

    def part(value: int, default: int) -> str:
        return "" if value == default else str(value)

    return ":".join((
        part(qos.reliability, d.reliability),
        part(qos.durability, d.durability),
        f"{part(qos.history, d.history)},{part(qos.depth, d.depth)}",
        f"{part(qos.deadline[0], d.deadline[0])},{part(qos.deadline[1], d.deadline[1])}",
        f"{part(qos.lifespan[0], d.lifespan[0])},{part(qos.lifespan[1], d.lifespan[1])}",
        f"{part(qos.liveliness, d.liveliness)},{part(qos.liveliness_lease[0], d.liveliness_lease[0])},"
        f"{part(qos.liveliness_lease[1], d.liveliness_lease[1])}",
    ))


def mangle(name: str) -> str:
    """A name as one key chunk: every '/' written '%' (rmw_zenoh's ``mangle_name``)."""
    return name.replace("/", SLASH_REPLACEMENT)


def dds_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_`` (what rmw_zenoh keys by)."""
    match = _ROS_TYPE.match(ros_type)
    if match is None:
        raise ValueError(f"ROS type {ros_type!r}: expected <package>/msg/<Name>")
    package, kind, name = match.groups()
    return f"{package}::{kind}::dds_::{name}_"


def check_type_hash(type_hash: str) -> str:
    if not isinstance(type_hash, str) or _RIHS01.match(type_hash) is None:
        raise ValueError(f"type hash {type_hash!r}: expected RIHS01_ and 64 lowercase hex digits")
    return type_hash


def topic_key(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The Zenoh key a ROS 2 message of ``ros_type`` on ``topic`` is put on."""
    check_fully_qualified(topic, "topic")
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{check_type_hash(type_hash)}"


@dataclass(frozen=True)
class NodeName:
    """Where a ROS 2 node sits in the graph."""

    domain_id: int
    zid: str  # the Zenoh session's id, as Zenoh prints it
    node_id: int
    namespace: str  # "/" or "/a/b"
    name: str
    enclave: str = "/"

    def __post_init__(self) -> None:
        check_domain_id(self.domain_id)
        if not re.fullmatch(r"[0-9a-f]{1,32}", self.zid):
            raise ValueError(f"Zenoh id {self.zid!r}: expected up to 32 lowercase hex digits")
        if self.namespace != "/":
            check_fully_qualified(self.namespace, "namespace")
        if _NAME_TOKEN.match(self.name) is None:
            raise ValueError(f"node name {self.name!r}: letters, digits and '_', starting with a letter")


def node_token(node: NodeName) -> str:
    """The node's liveliness token (what ``ros2 node list`` reads)."""
    return _token(node, node.node_id, NODE, ())


def publisher_token(node: NodeName, entity_id: int, topic: str, ros_type: str, type_hash: str,
                    qos: QoS) -> str:
    """A publisher's liveliness token (what ``ros2 topic list`` and ``topic info`` read)."""
    check_fully_qualified(topic, "topic")
    return _token(node, entity_id, PUBLISHER,
                  (mangle(topic), mangle(dds_type_name(ros_type)), check_type_hash(type_hash), qos_text(qos)))


def subscription_token(node: NodeName, entity_id: int, topic: str, ros_type: str, type_hash: str,
                       qos: QoS) -> str:
    """A subscription's liveliness token."""
    check_fully_qualified(topic, "topic")
    return _token(node, entity_id, SUBSCRIPTION,
                  (mangle(topic), mangle(dds_type_name(ros_type)), check_type_hash(type_hash), qos_text(qos)))


def _token(node: NodeName, entity_id: int, kind: str, topic_parts: tuple[str, ...]) -> str:
    parts = (ADMIN_SPACE, str(node.domain_id), node.zid, str(node.node_id), str(entity_id), kind,
             mangle(node.enclave), mangle(node.namespace), mangle(node.name), *topic_parts)
    return "/".join(parts)


def gid(token: str) -> bytes:
    """The entity's 16-byte GID: XXH3-128 of its token, low then high 64 bits, little-endian."""
    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & 0xFFFF_FFFF_FFFF_FFFF).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


_ATTACHMENT = struct.Struct("<qqB16s")


def attachment(sequence_number: int, source_timestamp_ns: int, source_gid: bytes) -> bytes:
    """The 33 bytes rmw_zenoh attaches to every put (``AttachmentData::serialize_to_zbytes``)."""
    if len(source_gid) != GID_SIZE:
        raise ValueError(f"GID of {len(source_gid)} bytes, expected {GID_SIZE}")
    return _ATTACHMENT.pack(sequence_number, source_timestamp_ns, GID_SIZE, source_gid)


def check_fully_qualified(name: str, what: str) -> str:
    """A fully qualified ROS name: '/', then tokens of letters, digits and '_', each starting with
    a letter (rmw_validate_full_topic_name's rules, leading '_' avoided: it hides a topic)."""
    if not isinstance(name, str) or not name.startswith("/") or name.endswith("/") or "//" in name:
        raise ValueError(f"ROS {what} {name!r}: must start with '/', with no empty or trailing part")
    for token in name[1:].split("/"):
        if _NAME_TOKEN.match(token) is None:
            raise ValueError(f"ROS {what} {name!r}: part {token!r} must be letters, digits and '_', "
                             "starting with a letter")
    return name


def ros_name_token(text: str) -> str:
    """``text`` (an lbcs id: letters, digits, '_', '.', '-') as one ROS name token: '.' and '-'
    become '_', and a token that would not start with a letter gets a leading 'v'."""
    token = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return token if token[:1].isalpha() else f"v{token}"


def vehicle_topic_names(vehicle_ids: tuple[str, ...]) -> dict[str, str]:
    """vehicle id -> its ROS name token, unique (a clash gets ``_2``, ``_3`` ... in mission order)."""
    out: dict[str, str] = {}
    taken: set[str] = set()
    for vid in vehicle_ids:
        base = ros_name_token(vid)
        name, k = base, 2
        while name in taken:
            name, k = f"{base}_{k}", k + 1
        taken.add(name)
        out[vid] = name
    return out


def namespace_for_prefix(prefix: str) -> str:
    """Our key prefix ``lbcs/default`` as the ROS namespace ``/lbcs/default``."""
    return "/" + "/".join(ros_name_token(chunk) for chunk in prefix.split("/"))
