"""From bus payloads to Foxglove channels: typed JSON with schemas, a scene, rate-limited.

:class:`LiveBridge` is the logic of ``lbcs foxglove`` with the transport injected (a
:class:`Sink` makes channels; the node gives it the Foxglove SDK's, a test a list):

* every bus key becomes a channel of the same name carrying the message's JSON form (the one a
  recording stores, :mod:`interfaces.recording.wire_json`; batches with their buffers as
  arrays) under the type's JSON Schema (``interfaces/schemas``); payloads are decoded and
  validated with the codec first, and one that fails is counted by reason, never forwarded;
* the swarm-wide batches are also split into the per-vehicle messages a per-vehicle publisher
  would have put, on the per-vehicle keys (``plant/<id>/pose``, ``vehicle/<id>/pose``,
  ``vehicle/<id>/cmd``), unless that vehicle's own per-vehicle messages are on the bus;
* ``/scene`` (``foxglove.SceneUpdate``), ``/plot/lyapunov`` and ``/plot/speeds``, drawn as in a
  recording (:mod:`interfaces.recording.scene`), so one layout opens both.

Nothing here can hold up a publisher: :meth:`offer` only stores the latest payload per key (a
mailbox of depth one: a newer message replaces an older one not yet sent), and :meth:`pump`
sends each key at most ``max_hz`` times a second (the per-vehicle messages of a batch at most
``vehicle_hz``), the scene ``scene_hz`` times, all in wall time. JSON is only built for a
channel somebody is subscribed to.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np

from interfaces.codec import RejectCounter, try_decode
from interfaces.keys import Keys
from interfaces.messages import Command, Pose
from interfaces.recording.foxglove import (
    LYAPUNOV_TOPIC, SCENE_TOPIC, SPEEDS_TOPIC, derived_schema_bytes,
)
from interfaces.recording.scene import SwarmView
from interfaces.recording.wire_json import json_form, unpack
from interfaces.recording.writer import UNTYPED_SCHEMA, UNTYPED_SCHEMA_NAME
from interfaces.schemas import json_schema

# A per-vehicle key whose own messages stopped this long ago is fed from the batches again.
DIRECT_HOLD_NS = 1_000_000_000


class Channel(Protocol):
    def log(self, data: bytes, *, log_time: int | None = None) -> None: ...

    def has_sinks(self) -> bool: ...


class Sink(Protocol):
    def channel(self, topic: str, schema_name: str, schema: bytes) -> Channel: ...


@dataclass
class BridgeStats:
    offered: int = 0
    sent: int = 0
    coalesced: int = 0  # replaced in the mailbox before they were sent
    scenes: int = 0
    by_topic: dict[str, int] = field(default_factory=dict)


_dumps = json.JSONEncoder(ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode


def _next_due(due_ns: int, period_ns: int, now_ns: int) -> int:
    """The next slot on a fixed grid (rates hold on average whatever the pump's wake-ups), or a
    period from now after a stall (no burst to catch up)."""
    nxt = due_ns + period_ns
    return nxt if now_ns - due_ns < period_ns else now_ns + period_ns


class LiveBridge:
    """Bus payloads in (:meth:`offer`), Foxglove channels out (:meth:`pump`); one thread calls both."""

    def __init__(self, keys: Keys, sink: Sink, rejects: RejectCounter, *, scene_hz: float = 20.0,
                 max_hz: float = 50.0, vehicle_hz: float = 20.0,
                 on_mission_status: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.keys = keys
        self.sink = sink
        self.rejects = rejects
        self.view = SwarmView(keys)
        self.scene_period_ns = round(1e9 / scene_hz)
        self.min_gap_ns = round(1e9 / max_hz) if max_hz > 0 else 0
        self.vehicle_gap_ns = round(1e9 / vehicle_hz) if vehicle_hz > 0 else 0
        self.stats = BridgeStats()
        self._on_mission_status = on_mission_status
        self._latest: dict[str, tuple[bytes, int]] = {}
        self._due: dict[str, int] = {}  # key -> wall ns from which it may be sent again
        self._channels: dict[str, Channel] = {}
        self._direct: dict[str, int] = {}  # per-vehicle key -> wall ns of its last own message
        self._next_scene_ns = 0
        self._scene_dirty = False
        self._split_keys = {keys.plant_poses: ("plant", "pose"), keys.poses: ("vehicle", "pose"),
                            keys.commands: ("vehicle", "cmd")}

    # -- input ---------------------------------------------------------------------------------
    def offer(self, key: str, payload: bytes, now_ns: int) -> None:
        """Keep ``payload`` as the latest of ``key`` (an older one not yet sent is dropped)."""
        self.stats.offered += 1
        if key in self._latest:
            self.stats.coalesced += 1
        self._latest[key] = (payload, now_ns)

    # -- output --------------------------------------------------------------------------------
    def pump(self, now_ns: int) -> None:
        """Send what is due: each waiting key if its rate allows, then the scene if due."""
        for key in [k for k in self._latest if now_ns >= self._due.get(k, 0)]:
            payload, rx_ns = self._latest.pop(key)
            self._due[key] = _next_due(self._due.get(key, 0), self.min_gap_ns, now_ns)
            self._emit(key, payload, rx_ns, now_ns)
        if now_ns >= self._next_scene_ns and self._scene_dirty and self.view.has_poses:
            self._next_scene_ns = _next_due(self._next_scene_ns, self.scene_period_ns, now_ns)
            self._scene_dirty = False
            self._scene(now_ns)

    def _channel(self, topic: str, schema_name: str, schema: bytes) -> Channel:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self.sink.channel(topic, schema_name, schema)
        return ch

    def _log(self, ch: Channel, topic: str, data: bytes, now_ns: int) -> None:
        ch.log(data, log_time=now_ns)
        self.stats.sent += 1
        self.stats.by_topic[topic] = self.stats.by_topic.get(topic, 0) + 1

    def _emit(self, key: str, payload: bytes, rx_ns: int, now_ns: int) -> None:
        cls = self.keys.message_type_for_key(key)
        obj = unpack(payload)
        if cls is None:
            if isinstance(obj, dict):  # a key of no known type: shown as it is, under an open schema
                ch = self._channel(key, UNTYPED_SCHEMA_NAME, json.dumps(UNTYPED_SCHEMA).encode())
                if ch.has_sinks():
                    self._send_json(ch, key, obj, now_ns)
            return
        result = try_decode(cls, payload)
        if not self.rejects.count(result):
            return
        ch = self._channel(key, cls.TYPE_NAME, json.dumps(json_schema(cls)).encode())
        if ch.has_sinks():
            self._send_json(ch, key, json_form(obj), now_ns)
        if cls in (Pose, Command):
            self._direct[key] = rx_ns
        split = self._split_keys.get(key)
        if split is not None and now_ns >= self._due.get(key + "#split", 0):
            self._due[key + "#split"] = _next_due(self._due.get(key + "#split", 0), self.vehicle_gap_ns, now_ns)
            self._split(result.msg, split, now_ns)
        what = self.view.feed(key, obj)
        if what == "pose":
            self._scene_dirty = True
        elif what == "status":
            self._lyapunov(obj, now_ns)
        elif what == "mission_status" and self._on_mission_status is not None:
            self._on_mission_status(obj)

    def _send_json(self, ch: Channel, topic: str, obj: Any, now_ns: int) -> None:
        try:
            data = _dumps(obj).encode()
        except (TypeError, ValueError) as exc:  # bytes that are no buffer of ours, NaN in an untyped map
            self.rejects.add(f"{topic}: not representable as JSON", str(exc))
            return
        self._log(ch, topic, data, now_ns)

    def _split(self, batch: Any, where: tuple[str, str], now_ns: int) -> None:
        """The per-vehicle messages of a batch, on the per-vehicle keys with no own traffic."""
        root, leaf = where
        is_pose = leaf == "pose"
        cls = Pose if is_pose else Command
        schema = json.dumps(json_schema(cls)).encode()
        cols = {name: getattr(batch, name).tolist() for name in batch.ARRAYS}
        if not is_pose:
            cols["hold"] = [bool(h) for h in np.asarray(batch.hold)]
        for i, vid in enumerate(batch.vehicle_ids):
            topic = f"{self.keys.prefix}/{root}/{vid}/{leaf}"
            if now_ns - self._direct.get(topic, -DIRECT_HOLD_NS) < DIRECT_HOLD_NS:
                continue  # this vehicle's own messages are on the bus: those are the channel
            ch = self._channel(topic, cls.TYPE_NAME, schema)
            if not ch.has_sinks():
                continue
            if is_pose:
                msg = {"_t": "Pose", "_v": 1, "vehicle_id": vid, "seq": cols["pose_seq"][i],
                       "stamp_ns": cols["pose_stamp_ns"][i], "x_m": cols["x_m"][i], "y_m": cols["y_m"][i],
                       "theta_rad": cols["theta_rad"][i], "v_m_s": cols["v_m_s"][i], "w_rad_s": cols["w_rad_s"][i]}
            else:
                msg = {"_t": "Command", "_v": 1, "vehicle_id": vid, "seq": batch.seq, "stamp_ns": batch.stamp_ns,
                       "v_m_s": cols["v_m_s"][i], "w_rad_s": cols["w_rad_s"][i], "vx_m_s": cols["vx_m_s"][i],
                       "vy_m_s": cols["vy_m_s"][i], "pose_seq": cols["pose_seq"][i],
                       "pose_stamp_ns": cols["pose_stamp_ns"][i], "tick": batch.tick, "hold": cols["hold"][i]}
            self._send_json(ch, topic, msg, now_ns)

    def _lyapunov(self, obj: dict[str, Any], now_ns: int) -> None:
        if LYAPUNOV_TOPIC not in self._channels:
            self._channel(LYAPUNOV_TOPIC, *derived_schema_bytes(LYAPUNOV_TOPIC, self.view))
        ch = self._channels[LYAPUNOV_TOPIC]
        if ch.has_sinks():
            self._send_json(ch, LYAPUNOV_TOPIC, self.view.lyapunov(obj, now_ns), now_ns)

    def _scene(self, now_ns: int) -> None:
        stamp, scene = self.view.scene(now_ns)
        self.stats.scenes += 1
        ch = self._channel(SCENE_TOPIC, *derived_schema_bytes(SCENE_TOPIC))
        if ch.has_sinks():
            self._send_json(ch, SCENE_TOPIC, scene, now_ns)
        speeds = self._channels.get(SPEEDS_TOPIC) or self._channel(
            SPEEDS_TOPIC, *derived_schema_bytes(SPEEDS_TOPIC, self.view))
        if speeds.has_sinks():
            self._send_json(speeds, SPEEDS_TOPIC, self.view.speeds(stamp), now_ns)
