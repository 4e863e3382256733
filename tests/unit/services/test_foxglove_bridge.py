"""The live Foxglove bridge with its transport injected (a list sink, a fake wall clock), and
the handshake rewrite that lets a foxglove.websocket.v1 client reach the SDK server."""

from __future__ import annotations

import json

from interfaces.batches import pose_batch
from interfaces.codec import RejectCounter, encode
from interfaces.keys import Keys
from interfaces.messages import ControllerStatus, Pose
from services.nodes.foxglove.bridge import LiveBridge
from services.nodes.foxglove.subprotocol import offered, rewrite_request, rewrite_response

K = Keys()
MS = 1_000_000


class ListChannel:
    def __init__(self, topic: str, schema_name: str, schema: bytes) -> None:
        self.topic, self.schema_name, self.schema = topic, schema_name, json.loads(schema)
        self.sent: list[tuple[int, dict]] = []

    def log(self, data: bytes, *, log_time: int | None = None) -> None:
        self.sent.append((log_time or 0, json.loads(data)))

    def has_sinks(self) -> bool:
        return True


class ListSink:
    def __init__(self) -> None:
        self.channels: dict[str, ListChannel] = {}

    def channel(self, topic: str, schema_name: str, schema: bytes) -> ListChannel:
        self.channels[topic] = ListChannel(topic, schema_name, schema)
        return self.channels[topic]


def _pose(vid: str, k: int) -> Pose:
    return Pose(vid, k, 1000 + k, float(k), 1.0, 0.0, 0.5, 0.0)


def test_each_key_at_most_max_hz_latest_first_and_split_per_vehicle() -> None:
    sink, rejects = ListSink(), RejectCounter()
    bridge = LiveBridge(K, sink, rejects, scene_hz=10.0, max_hz=20.0, vehicle_hz=20.0)
    # 1 s of a 200 Hz batch, pumped every 1 ms of fake wall time
    for t in range(1000):
        if t % 5 == 0:
            bridge.offer(K.plant_poses, encode(pose_batch([_pose("a", t), _pose("b", t)], seq=t)), t * MS)
        bridge.pump(t * MS)
    sent = sink.channels[K.plant_poses].sent
    assert 19 <= len(sent) <= 21  # 20 Hz, not 200
    assert bridge.stats.coalesced > 150  # the rest replaced in the mailbox, never queued
    assert sent[-1][1]["x_m"][0] >= 940.0  # what goes out is recent, not the oldest
    a = sink.channels[K.plant_pose("a")].sent
    assert sink.channels[K.plant_pose("a")].schema_name == "Pose" and 19 <= len(a) <= 21
    assert a[-1][1]["_t"] == "Pose" and a[-1][1]["vehicle_id"] == "a"
    scenes = sink.channels["/scene"].sent
    assert 9 <= len(scenes) <= 11  # 10 Hz on the fake wall clock
    assert rejects.total == 0


def test_invalid_payload_is_counted_never_forwarded() -> None:
    sink, rejects = ListSink(), RejectCounter()
    bridge = LiveBridge(K, sink, rejects)
    bridge.offer(K.plant_pose("a"), b"\xc1 not msgpack", 0)
    bridge.offer(K.controller_status, encode(ControllerStatus(
        1, 5, 1, 3, 2, (1.0, 2.0), 0.0, 0.0, 1.0, 0, 0, 0, (), (), (), False, False, 0, "m")), 0)  # p > n
    bridge.pump(0)
    assert rejects.total == 2 and not any(ch.sent for ch in sink.channels.values())


def test_own_per_vehicle_messages_win_over_the_batch() -> None:
    sink = ListSink()
    bridge = LiveBridge(K, sink, RejectCounter(), max_hz=1000.0, vehicle_hz=1000.0)
    bridge.offer(K.plant_pose("a"), encode(_pose("a", 7)), 0)
    bridge.pump(0)
    bridge.offer(K.plant_poses, encode(pose_batch([_pose("a", 8), _pose("b", 8)], seq=1)), 5 * MS)
    bridge.pump(5 * MS)
    assert [m["seq"] for _, m in sink.channels[K.plant_pose("a")].sent] == [7]  # not doubled from the batch
    assert [m["seq"] for _, m in sink.channels[K.plant_pose("b")].sent] == [8]


def test_handshake_rewrite_both_ways() -> None:
    old = b"GET / HTTP/1.1\r\nHost: h\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n"
    head, back = rewrite_request(old)
    assert back and offered(head) == ["foxglove.sdk.v1"]
    answer = rewrite_response(b"HTTP/1.1 101 Switching Protocols\r\nsec-websocket-protocol: foxglove.sdk.v1\r\n\r\n")
    assert offered(answer) == ["foxglove.websocket.v1"]
    both = b"GET / HTTP/1.1\r\nSec-WebSocket-Protocol: foxglove.websocket.v1, foxglove.sdk.v1\r\n\r\n"
    assert rewrite_request(both) == (both, False)  # the SDK's own name is offered: nothing to do
