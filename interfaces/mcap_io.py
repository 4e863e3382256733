"""MCAP recordings of the bus: a thread-safe writer and a reader that tolerates broken files.

Layout (documented in ``docs/recording.md``):

* one channel per Zenoh key, topic = the key itself (``lbcs/default/plant/ugv0/pose`` ...),
  message encoding ``msgpack``, the payload bytes exactly as they travelled on the bus; the
  channel's schema is the message type's JSON Schema (``interfaces/schemas``, schema encoding
  ``jsonschema``, schema name = type name, e.g. ``Pose``). Keys whose type is unknown are
  recorded raw with no schema (schema id 0).
* ``log_time`` = receive time (wall ns), ``publish_time`` = the message's ``stamp_ns`` when it
  is a plausible int64 >= 0, else the receive time.
* derived JSON channels for Foxglove (no plugin needed): ``/scene`` (``foxglove.SceneUpdate``,
  ``json``), ``/plot/lyapunov`` and ``/plot/speeds`` (``json``, small JSON Schemas).
* metadata records ``lbcs.recording`` (software version, start time, command line, prefix,
  scenario if known) and ``lbcs.mission`` (the first Mission seen: id and scenario JSON).

Chunks are small (256 KiB) and flushed at least every second, so a killed recorder loses at
most about a second of data: :func:`read_messages` recovers every complete chunk of an
unfinished file with a streaming read.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterable, Iterator, Sequence

import msgpack
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from interfaces.keys import DEFAULT_PREFIX, Keys
from interfaces.messages import MESSAGE_TYPES
from interfaces.schemas import json_schema

MCAP_MAGIC = b"\x89MCAP0\r\n"
MSG_ENCODING = "msgpack"
PROFILE = "lbcs"
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_FLUSH_S = 1.0
SCENE_TOPIC = "/scene"
LYAPUNOV_TOPIC = "/plot/lyapunov"
SPEEDS_TOPIC = "/plot/speeds"
DERIVED_TOPICS = (SCENE_TOPIC, LYAPUNOV_TOPIC, SPEEDS_TOPIC)
MAX_PATH_POINTS = 1000
INT64_MAX = 2**63 - 1


class RecordingError(Exception):
    """A recording cannot be read (missing, not MCAP, or too damaged); the message says why."""


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("lbcs-swarm")
    except Exception:
        return "unknown"


# ----------------------------------------------------------------------------------------------
# Key expressions


def key_matches(expr: str, key: str) -> bool:
    """Zenoh-style match: ``*`` is one non-empty chunk, ``**`` any number of chunks (even 0)."""
    e, k = expr.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(e):
            return j == len(k)
        if e[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        if e[i] == "*":
            return bool(k[j]) and rec(i + 1, j + 1)
        if "*" in e[i]:  # chunk with a partial wildcard, e.g. "ugv*"
            import fnmatch

            return fnmatch.fnmatchcase(k[j], e[i]) and rec(i + 1, j + 1)
        return e[i] == k[j] and rec(i + 1, j + 1)

    return rec(0, 0)


def _matcher(keys: str | Sequence[str] | None):
    if keys is None:
        return None
    exprs = [keys] if isinstance(keys, str) else list(keys)
    cache: dict[str, bool] = {}

    def match(key: str) -> bool:
        hit = cache.get(key)
        if hit is None:
            hit = cache[key] = any(key_matches(x, key) for x in exprs)
        return hit

    return match


# ----------------------------------------------------------------------------------------------
# Foxglove JSON schemas (a subset of foxglove.SceneUpdate: what we emit, same field names)


def _obj(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props, "required": list(props)}


_NUM = {"type": "number"}
_TIME = {"title": "time", "type": "object",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"title": "duration", "type": "object",
             "properties": {"sec": {"type": "integer"},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = _obj("foxglove.Vector3", {"x": _NUM, "y": _NUM, "z": _NUM})
_POINT3 = _obj("foxglove.Point3", {"x": _NUM, "y": _NUM, "z": _NUM})
_QUAT = _obj("foxglove.Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_COLOR = _obj("foxglove.Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
_POSE = _obj("foxglove.Pose", {"position": _VEC3, "orientation": _QUAT})
_ARROW = _obj("foxglove.ArrowPrimitive", {"pose": _POSE, "shaft_length": _NUM, "shaft_diameter": _NUM,
                                          "head_length": _NUM, "head_diameter": _NUM, "color": _COLOR})
_CUBE = _obj("foxglove.CubePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_CYLINDER = _obj("foxglove.CylinderPrimitive", {"pose": _POSE, "size": _VEC3, "bottom_scale": _NUM,
                                                "top_scale": _NUM, "color": _COLOR})
_LINE = _obj("foxglove.LinePrimitive", {
    "type": {"title": "foxglove.LineType", "oneOf": [
        {"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
        {"title": "LINE_LIST", "const": 2}]},
    "pose": _POSE, "thickness": _NUM, "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": _POINT3}, "color": _COLOR,
    "colors": {"type": "array", "items": _COLOR}, "indices": {"type": "array", "items": {"type": "integer"}},
})
_TEXT = _obj("foxglove.TextPrimitive", {"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _NUM,
                                        "scale_invariant": {"type": "boolean"}, "color": _COLOR,
                                        "text": {"type": "string"}})
_ENTITY_ARRAYS = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
_ENTITY = {
    "title": "foxglove.SceneEntity", "type": "object",
    "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": _DURATION, "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": _obj("foxglove.KeyValuePair", {"key": {"type": "string"},
                                                                              "value": {"type": "string"}})},
        "arrows": {"type": "array", "items": _ARROW}, "cubes": {"type": "array", "items": _CUBE},
        "spheres": {"type": "array", "items": {"type": "object"}},
        "cylinders": {"type": "array", "items": _CYLINDER}, "lines": {"type": "array", "items": _LINE},
        "triangles": {"type": "array", "items": {"type": "object"}},
        "texts": {"type": "array", "items": _TEXT}, "models": {"type": "array", "items": {"type": "object"}},
    },
    "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", *_ENTITY_ARRAYS],
}
SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene (subset of the Foxglove schema)",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": _ENTITY},
    },
    "required": ["deletions", "entities"],
}
LYAPUNOV_SCHEMA: dict[str, Any] = {
    "title": "lbcs.plot.Lyapunov", "type": "object",
    "description": "Every L_p at one controller tick (from ControllerStatus), for Foxglove's Plot panel.",
    "properties": {
        "timestamp": _TIME, "t_s": {"type": "number", "description": "mission time, s"},
        "tick": {"type": "integer"}, "subsystem": {"type": "integer", "description": "active p"},
        "active": {"type": "number", "description": "L_p of the active p"},
        "L": {"type": "object", "additionalProperties": _NUM, "description": "L1, L2 ... by p"},
        "log10": {"type": "object", "additionalProperties": _NUM, "description": "log10 of each L_p"},
        "distance_to_target_m": _NUM,
    },
}
SPEEDS_SCHEMA: dict[str, Any] = {
    "title": "lbcs.plot.Speeds", "type": "object",
    "description": "Speed and turn rate applied by each vehicle (from the plant poses), 10 Hz.",
    "properties": {
        "timestamp": _TIME, "t_s": {"type": "number", "description": "mission time, s"},
        "v": {"type": "object", "additionalProperties": _NUM, "description": "m/s by vehicle id"},
        "w": {"type": "object", "additionalProperties": _NUM, "description": "rad/s by vehicle id"},
        "max_abs_v": _NUM,
    },
}


def _time(ns: int) -> dict[str, int]:
    ns = max(int(ns), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * yaw), "w": math.cos(0.5 * yaw)}}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(stamp_ns: int, eid: str, **prims: list) -> dict[str, Any]:
    ent: dict[str, Any] = {"timestamp": _time(stamp_ns), "frame_id": "world", "id": eid,
                           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": []}
    for name in _ENTITY_ARRAYS:
        ent[name] = prims.get(name, [])
    return ent


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


class _FoxgloveDerived:
    """Builds the /scene and /plot/* JSON messages from the raw bus traffic (writer thread only)."""

    def __init__(self, keys: Keys, scene_hz: float) -> None:
        self.keys = keys
        self.period_ns = round(1e9 / scene_hz)
        self.next_ns: int | None = None
        self.plant: dict[str, dict] = {}
        self.seen: dict[str, dict] = {}
        self.scenario: dict | None = None
        self.t0_ns: int | None = None
        self.path: list[tuple[float, float]] = []
        self.path_stride = 1
        self.path_count = 0
        self._plant_prefix = keys.prefix + "/plant/"
        self._vehicle_prefix = keys.prefix + "/vehicle/"

    def feed(self, key: str, payload: bytes, log_time_ns: int) -> list[tuple[str, int, bytes]]:
        out: list[tuple[str, int, bytes]] = []
        if key.endswith("/pose") and (key.startswith(self._plant_prefix) or key.startswith(self._vehicle_prefix)):
            obj = self._unpack(payload)
            if obj is not None and isinstance(obj.get("vehicle_id"), str):
                (self.plant if key.startswith(self._plant_prefix) else self.seen)[obj["vehicle_id"]] = obj
        elif key == self.keys.controller_status:
            obj = self._unpack(payload)
            if obj is not None:
                out.append((LYAPUNOV_TOPIC, log_time_ns, self._lyapunov(obj, log_time_ns)))
        elif key == self.keys.mission:
            obj = self._unpack(payload)
            if obj is not None and isinstance(obj.get("scenario"), dict):
                self.scenario = obj["scenario"]
                if _finite(obj.get("stamp_ns")):
                    self.t0_ns = int(obj["stamp_ns"])
        if self.next_ns is None:
            self.next_ns = log_time_ns
        if log_time_ns >= self.next_ns and (self.plant or self.seen):
            out.extend(self._scene_and_speeds(log_time_ns))
            self.next_ns = log_time_ns + self.period_ns
        return out

    @staticmethod
    def _unpack(payload: bytes) -> dict | None:
        try:
            obj = msgpack.unpackb(payload, raw=False)
        except Exception:
            return None
        return obj if isinstance(obj, dict) else None

    def _t_s(self, stamp_ns: int) -> float:
        if self.t0_ns is None:
            self.t0_ns = stamp_ns
        return (stamp_ns - self.t0_ns) * 1e-9

    def _lyapunov(self, obj: dict, log_time_ns: int) -> bytes:
        stamp = int(obj["stamp_ns"]) if _finite(obj.get("stamp_ns")) else log_time_ns
        lyap = [float(x) for x in obj.get("lyapunov") or [] if _finite(x)]
        p = int(obj.get("subsystem") or 1)
        msg = {
            "timestamp": _time(stamp), "t_s": self._t_s(stamp), "tick": int(obj.get("tick") or 0),
            "subsystem": p, "active": lyap[p - 1] if 0 < p <= len(lyap) else None,
            "L": {f"L{i + 1}": x for i, x in enumerate(lyap)},
            "log10": {f"L{i + 1}": math.log10(x) for i, x in enumerate(lyap) if x > 0},
            "distance_to_target_m": float(obj.get("distance_to_target_m") or 0.0),
        }
        return json.dumps(msg, allow_nan=False).encode()

    def _scene_and_speeds(self, log_time_ns: int) -> list[tuple[str, int, bytes]]:
        poses = self.plant or self.seen
        vids = sorted(poses)
        stamp = max((int(p["stamp_ns"]) for p in poses.values() if _finite(p.get("stamp_ns"))),
                    default=log_time_ns)
        xy = [(float(poses[v]["x_m"]), float(poses[v]["y_m"])) for v in vids
              if _finite(poses[v].get("x_m")) and _finite(poses[v].get("y_m"))]
        entities = []
        sc = self.scenario or {}
        geo = sc.get("vehicle", {}) if isinstance(sc.get("vehicle"), dict) else {}
        eta, length = float(geo.get("eta", 2.0)), float(geo.get("l", 1.0))
        arrows, cubes, texts = [], [], []
        for v in vids:
            p = poses[v]
            if not (_finite(p.get("x_m")) and _finite(p.get("y_m")) and _finite(p.get("theta_rad"))):
                continue
            x, y, th = float(p["x_m"]), float(p["y_m"]), float(p["theta_rad"])
            cubes.append({"pose": _pose(x, y, 0.15, th), "size": {"x": length, "y": eta, "z": 0.3},
                          "color": _color(0.2, 0.4, 0.9, 0.8)})
            arrows.append({"pose": _pose(x, y, 0.35, th), "shaft_length": 0.8 * length, "shaft_diameter": 0.12,
                           "head_length": 0.4, "head_diameter": 0.3, "color": _color(1.0, 0.6, 0.0)})
            texts.append({"pose": _pose(x, y, 0.9), "billboard": True, "font_size": 12.0,
                          "scale_invariant": True, "color": _color(1, 1, 1), "text": v})
        entities.append(_entity(stamp, "vehicles", arrows=arrows, cubes=cubes, texts=texts))
        cyl = []
        for i, disc in enumerate(sc.get("landmarks") or []):
            cyl.append(self._disc(disc, _color(0.1, 0.8, 0.2, 0.35)))
        if isinstance(sc.get("target"), dict):
            cyl.append(self._disc(sc["target"], _color(0.9, 0.8, 0.1, 0.45)))
        for disc in sc.get("obstacles") or []:
            cyl.append(self._disc(disc, _color(0.9, 0.1, 0.1, 0.6)))
        cyl = [c for c in cyl if c is not None]
        if cyl:
            entities.append(_entity(stamp, "map", cylinders=cyl))
        if xy:
            cx, cy = sum(a for a, _ in xy) / len(xy), sum(b for _, b in xy) / len(xy)
            self.path_count += 1
            if self.path_count % self.path_stride == 0:
                self.path.append((cx, cy))
                if len(self.path) > MAX_PATH_POINTS:  # decimate: keep every other point
                    self.path = self.path[::2]
                    self.path_stride *= 2
            pts = [{"x": a, "y": b, "z": 0.05} for a, b in (*self.path, (cx, cy))]
            entities.append(_entity(stamp, "centroid_path", lines=[{
                "type": 0, "pose": _pose(0.0, 0.0), "thickness": 0.15, "scale_invariant": False,
                "points": pts, "color": _color(0.8, 0.2, 0.8), "colors": [], "indices": []}]))
        scene = json.dumps({"deletions": [], "entities": entities}, allow_nan=False).encode()
        vs = {v: float(poses[v]["v_m_s"]) for v in vids if _finite(poses[v].get("v_m_s"))}
        ws = {v: float(poses[v]["w_rad_s"]) for v in vids if _finite(poses[v].get("w_rad_s"))}
        speeds = json.dumps({"timestamp": _time(stamp), "t_s": self._t_s(stamp), "v": vs, "w": ws,
                             "max_abs_v": max((abs(x) for x in vs.values()), default=0.0)},
                            allow_nan=False).encode()
        return [(SCENE_TOPIC, log_time_ns, scene), (SPEEDS_TOPIC, log_time_ns, speeds)]

    @staticmethod
    def _disc(disc: Any, color: dict) -> dict | None:
        if not isinstance(disc, dict) or not all(_finite(disc.get(k)) for k in "xyr"):
            return None
        d = 2.0 * float(disc["r"])
        return {"pose": _pose(float(disc["x"]), float(disc["y"]), 0.05), "size": {"x": d, "y": d, "z": 0.1},
                "bottom_scale": 1.0, "top_scale": 1.0, "color": color}


# ----------------------------------------------------------------------------------------------
# Writer


class McapRecorder:
    """Thread-safe MCAP writer of raw bus payloads, one channel per key (see module doc).

    ``write(key, payload, log_time_ns)`` stores the bytes as they are. Chunks are finalised at
    ``chunk_size`` bytes and at least every ``flush_interval_s`` (checked on each write and by
    :meth:`maybe_flush`). ``close()`` finishes the file (summary, indexes); it is idempotent.
    """

    def __init__(self, path: str | Path, *, prefix: str = DEFAULT_PREFIX, scenario: dict | None = None,
                 metadata: dict[str, str] | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = "zstd", flush_interval_s: float = DEFAULT_FLUSH_S,
                 foxglove: bool = True, scene_hz: float = 10.0) -> None:
        self.path = Path(path)
        self.keys = Keys(prefix)
        self._lock = threading.Lock()
        self._file: IO[bytes] = open(self.path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression {compression!r}: must be one of {', '.join(comp)}")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp[compression])
        self._writer.start(profile=PROFILE, library=f"lbcs-swarm {software_version()} / mcap")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._flush_ns = round(flush_interval_s * 1e9)
        self._last_flush = time.monotonic_ns()
        self._closed = False
        self.written = 0
        self._mission_seen = False
        self._derived = _FoxgloveDerived(self.keys, scene_hz) if foxglove else None
        meta = {
            "software_version": software_version(),
            "start_time_ns": str(time.time_ns()),
            "start_time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command_line": " ".join(sys.argv),
            "prefix": prefix,
            "host": os.uname().nodename if hasattr(os, "uname") else "",
        }
        if scenario is not None:
            meta["scenario"] = json.dumps(scenario)
            if self._derived is not None:
                self._derived.scenario = scenario
        meta.update(metadata or {})
        self._writer.add_metadata("lbcs.recording", {k: str(v) for k, v in meta.items()})
        if self._derived is not None:
            self._channel(SCENE_TOPIC, "json", "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA)
            self._channel(LYAPUNOV_TOPIC, "json", "lbcs.plot.Lyapunov", LYAPUNOV_SCHEMA)
            self._channel(SPEEDS_TOPIC, "json", "lbcs.plot.Speeds", SPEEDS_SCHEMA)
        self._writer.flush()

    # -- channels ------------------------------------------------------------------------------
    def _schema_id(self, name: str, schema: dict) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            self._schemas[name] = sid
        return sid

    def _channel(self, topic: str, encoding: str, schema_name: str | None, schema: dict | None,
                 metadata: dict[str, str] | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schema_id(schema_name, schema) if schema_name and schema is not None else 0
            cid = self._writer.register_channel(topic, encoding, sid, metadata or {})
            self._channels[topic] = cid
            self._seq[cid] = 0
        return cid

    def _key_channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        cls = self.keys.message_type_for_key(key)
        if cls is None:
            return self._channel(key, MSG_ENCODING, None, None, {"lbcs.type": ""})
        return self._channel(key, MSG_ENCODING, cls.TYPE_NAME, json_schema(cls),
                             {"lbcs.type": cls.TYPE_NAME, "lbcs.version": str(cls.SCHEMA_VERSION)})

    # -- writing -------------------------------------------------------------------------------
    def write(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """Record one payload received on ``key`` at ``log_time_ns`` (default: now)."""
        log_time_ns = time.time_ns() if log_time_ns is None else int(log_time_ns)
        payload = bytes(payload)
        with self._lock:
            if self._closed:
                raise ValueError(f"recording {self.path} is closed")
            cid = self._key_channel(key)
            self._add(cid, log_time_ns, _publish_time(payload, log_time_ns), payload)
            self.written += 1
            if key == self.keys.mission and not self._mission_seen:
                self._mission_metadata(payload)
            if self._derived is not None:
                try:
                    extra = self._derived.feed(key, payload, log_time_ns)
                except Exception:  # the derived channels must never cost a recorded message
                    extra = []
                for topic, t_ns, data in extra:
                    self._add(self._channels[topic], t_ns, t_ns, data)
            self._maybe_flush_locked()

    def _add(self, cid: int, log_ns: int, pub_ns: int, data: bytes) -> None:
        seq = self._seq[cid]
        self._seq[cid] = (seq + 1) & 0xFFFFFFFF
        self._writer.add_message(channel_id=cid, log_time=log_ns, data=data, publish_time=pub_ns,
                                 sequence=seq)

    def _mission_metadata(self, payload: bytes) -> None:
        try:
            obj = msgpack.unpackb(payload, raw=False)
            self._writer.add_metadata("lbcs.mission", {
                "mission_id": str(obj.get("mission_id", "")), "stamp_ns": str(obj.get("stamp_ns", "")),
                "scenario": json.dumps(obj.get("scenario"))})
            self._mission_seen = True
        except Exception:
            pass

    def _maybe_flush_locked(self) -> None:
        now = time.monotonic_ns()
        if now - self._last_flush >= self._flush_ns:
            self._writer.flush()
            self._last_flush = now

    def maybe_flush(self) -> None:
        """Finalise the chunk in progress if the flush interval has passed (call when idle)."""
        with self._lock:
            if not self._closed:
                self._maybe_flush_locked()

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._writer.flush()
                self._last_flush = time.monotonic_ns()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.flush()
                try:
                    os.fsync(self._file.fileno())
                except OSError:
                    pass
                self._file.close()

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _publish_time(payload: bytes, fallback: int) -> int:
    """The payload's stamp_ns when it is a sane int64 >= 0, found without a full decode."""
    try:
        obj = msgpack.unpackb(payload, raw=False)
        stamp = obj.get("stamp_ns") if isinstance(obj, dict) else None
    except Exception:
        return fallback
    if type(stamp) is int and 0 <= stamp <= INT64_MAX:
        return stamp
    return fallback


# ----------------------------------------------------------------------------------------------
# Reader


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    key: str  # the Zenoh key (the MCAP topic)
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    type_name: str | None  # schema name (message type), None when recorded raw
    encoding: str  # MCAP message encoding: "msgpack" for bus messages, "json" for derived ones


def _check_file(path: Path) -> None:
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a regular file")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if len(head) == 0:
        raise RecordingError(f"{path}: empty file, not an MCAP recording")
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (bad magic {head[:8]!r})")


def _make(schema: Schema | None, channel: Channel, message: Message) -> RecordedMessage:
    return RecordedMessage(channel.topic, bytes(message.data), message.log_time, message.publish_time,
                           schema.name if schema is not None and schema.id != 0 else None,
                           channel.message_encoding)


def read_messages(path: str | Path, keys: str | Sequence[str] | None = None, start_ns: int | None = None,
                  end_ns: int | None = None, *, include_derived: bool = False) -> Iterator[RecordedMessage]:
    """The recorded messages in log-time order; ``keys``: key expression(s) to keep.

    ``start_ns``/``end_ns`` bound log_time (inclusive start, exclusive end, absolute ns). The
    derived Foxglove channels are skipped unless ``include_derived``. A truncated or unfinished
    file (recorder killed) is read with a streaming read: every complete chunk is returned and a
    :class:`RecordingWarning`-style ``UserWarning`` says what was lost. A file that is not MCAP
    raises :class:`RecordingError`.
    """
    path = Path(path)
    _check_file(path)
    match = _matcher(keys)

    def want(ch: Channel) -> bool:
        if not include_derived and ch.message_encoding != MSG_ENCODING:
            return False
        return match is None or match(ch.topic)

    def in_range(t: int) -> bool:
        return (start_ns is None or t >= start_ns) and (end_ns is None or t < end_ns)

    f = open(path, "rb")
    try:
        seek_error: BaseException | None = None
        reader = None
        try:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise RecordingError("no summary section")
        except Exception as exc:
            seek_error = exc
        if seek_error is None:
            topics = [ch.topic for ch in summary.channels.values() if want(ch)]
            if not topics:
                return
            try:
                for schema, channel, message in reader.iter_messages(
                        topics=topics, starting_at=start_ns, ending_before=end_ns, log_time_order=True):
                    yield _make(schema, channel, message)
            except RecordingError:
                raise
            except Exception as exc:
                raise RecordingError(f"{path}: damaged MCAP file ({type(exc).__name__}: {exc})") from None
            return
        f.seek(0)
        yield from _stream_read(f, path, want, in_range, seek_error)
    finally:
        f.close()


def _stream_read(f, path: Path, want, in_range, why: BaseException) -> list[RecordedMessage]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out: list[RecordedMessage] = []
    problem = None
    try:
        for rec in StreamReader(f, skip_magic=False, validate_crcs=True).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is not None and want(ch) and in_range(rec.log_time):
                    out.append(_make(schemas.get(ch.schema_id), ch, rec))
    except Exception as exc:  # the end of a file cut mid-record: keep what came before
        problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if problem is None and not out and not channels:
        raise RecordingError(f"{path}: MCAP file holds no readable channels ({why})")
    warnings.warn(
        f"{path}: recording is truncated or was not finished (recorder killed?); "
        f"recovered {len(out)} messages from its complete chunks"
        + (f" (stopped at: {problem})" if problem else "") + f"; index unusable: {why}",
        UserWarning, stacklevel=3)
    out.sort(key=lambda m: m.log_time_ns)
    return out


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every metadata record by name (the last one wins); works on unfinished files too."""
    path = Path(path)
    _check_file(path)
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            for md in reader.iter_metadata():
                out[md.name] = dict(md.metadata)
            return out
        except Exception:
            f.seek(0)
        from mcap.records import Metadata

        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Metadata):
                    out[rec.name] = dict(rec.metadata)
        except Exception:
            pass
    return out


def is_finished(path: str | Path) -> bool:
    """True when the file has a valid summary (make_reader works and the footer is present)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:
        return False


def known_types() -> dict[str, type]:
    return {cls.TYPE_NAME: cls for cls in MESSAGE_TYPES}


def count_messages(path: str | Path, keys: str | Sequence[str] | None = None) -> int:
    return sum(1 for _ in read_messages(path, keys))


def write_messages(path: str | Path, items: Iterable[tuple[str, bytes, int]], **kwargs: Any) -> int:
    """Convenience: write ``(key, payload, log_time_ns)`` items into a new recording."""
    n = 0
    with McapRecorder(path, **kwargs) as rec:
        for key, payload, t in items:
            rec.write(key, payload, t)
            n += 1
    return n
