"""Foxglove views derived from the bus traffic: ``/scene`` and the ``/plot/*`` channels.

``/scene`` is a ``foxglove.SceneUpdate`` (JSON) whose schema is the official one, embedded
unchanged from ``interfaces/schemas/foxglove/SceneUpdate.json`` (source and version in the
README.md beside it). ``/plot/lyapunov`` and ``/plot/speeds`` are our own small JSON types
(no Foxglove type exists for them; Foxglove's Plot panel plots any JSON field). A field that
is not known at a sample is omitted, never written as null against a number schema.

The views are built by :class:`FoxgloveDerived` from the raw bus messages, in the writer's
thread. A scene is emitted when the first message of a new period arrives, from the state
*before* that message, so every vehicle in a scene is at the same sample (the messages of one
sample share a log time in an exported simulation and arrive within a tick live).
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from interfaces.keys import Keys

SCENE_TOPIC = "/scene"
LYAPUNOV_TOPIC = "/plot/lyapunov"
SPEEDS_TOPIC = "/plot/speeds"
DERIVED_TOPICS = (SCENE_TOPIC, LYAPUNOV_TOPIC, SPEEDS_TOPIC)
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
MAX_PATH_POINTS = 1000
FOXGLOVE_SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas" / "foxglove"
ENTITY_ARRAYS = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


@lru_cache(maxsize=None)
def foxglove_schema(name: str) -> bytes:
    """The official JSON Schema of ``foxglove.<name>`` as embedded (bytes, unchanged)."""
    return (FOXGLOVE_SCHEMA_DIR / f"{name}.json").read_bytes()


def scene_update_schema() -> dict[str, Any]:
    return json.loads(foxglove_schema("SceneUpdate"))


_NUM = {"type": "number"}
_TIME = {"title": "time", "type": "object",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
         "required": ["sec", "nsec"]}
_BY_ID = {"type": "object", "additionalProperties": _NUM}
LYAPUNOV_SCHEMA: dict[str, Any] = {
    "title": "lbcs.plot.Lyapunov", "type": "object",
    "description": "Every L_p at one controller tick (from ControllerStatus), for Foxglove's Plot panel.",
    "properties": {
        "timestamp": _TIME, "t_s": {"type": "number", "description": "mission time, s"},
        "tick": {"type": "integer"}, "subsystem": {"type": "integer", "description": "active p"},
        "active": {"type": "number", "description": "L_p of the active p; omitted when the tick has no L_p"},
        "L": {**_BY_ID, "description": "L1, L2 ... by p (empty when the tick has no L_p)"},
        "log10": {**_BY_ID, "description": "log10 of each L_p > 0"},
        "distance_to_target_m": _NUM,
    },
    "required": ["timestamp", "t_s", "tick", "subsystem", "L", "log10", "distance_to_target_m"],
    "additionalProperties": False,
}
SPEEDS_SCHEMA: dict[str, Any] = {
    "title": "lbcs.plot.Speeds", "type": "object",
    "description": "Speeds the plant applied (from the poses) and the last commanded ones, by vehicle, 10 Hz.",
    "properties": {
        "timestamp": _TIME, "t_s": {"type": "number", "description": "mission time, s"},
        "v": {**_BY_ID, "description": "applied speed (Pose.v_m_s), m/s by vehicle id"},
        "w": {**_BY_ID, "description": "applied turn rate (Pose.w_rad_s), rad/s by vehicle id"},
        "v_cmd": {**_BY_ID, "description": "last commanded speed (Command.v_m_s), m/s by vehicle id"},
        "w_cmd": {**_BY_ID, "description": "last commanded turn rate (Command.w_rad_s), rad/s by vehicle id"},
        "max_abs_v": {"type": "number", "description": "largest |applied speed|, m/s"},
    },
    "required": ["timestamp", "t_s", "v", "w", "v_cmd", "w_cmd", "max_abs_v"],
    "additionalProperties": False,
}
DERIVED_SCHEMAS: dict[str, tuple[str, Any]] = {
    SCENE_TOPIC: (SCENE_SCHEMA_NAME, None),  # None: the embedded official file
    LYAPUNOV_TOPIC: ("lbcs.plot.Lyapunov", LYAPUNOV_SCHEMA),
    SPEEDS_TOPIC: ("lbcs.plot.Speeds", SPEEDS_SCHEMA),
}


def derived_schema_bytes(topic: str) -> tuple[str, bytes]:
    name, schema = DERIVED_SCHEMAS[topic]
    return name, foxglove_schema("SceneUpdate") if schema is None else json.dumps(schema).encode()


def _time(ns: int) -> dict[str, int]:
    ns = max(int(ns), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * yaw), "w": math.cos(0.5 * yaw)}}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(stamp_ns: int, eid: str, **prims: list[Any]) -> dict[str, Any]:
    ent: dict[str, Any] = {"timestamp": _time(stamp_ns), "frame_id": "world", "id": eid,
                           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": []}
    for name in ENTITY_ARRAYS:
        ent[name] = prims.get(name, [])
    return ent


def _finite(x: Any) -> TypeGuard[float]:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


class FoxgloveDerived:
    """Builds the /scene and /plot/* JSON messages from the decoded bus traffic (one thread)."""

    def __init__(self, keys: Keys, scene_hz: float) -> None:
        self.keys = keys
        self.period_ns = round(1e9 / scene_hz)
        self.next_ns: int | None = None
        self.plant: dict[str, dict[str, Any]] = {}
        self.seen: dict[str, dict[str, Any]] = {}
        self.commanded: dict[str, dict[str, Any]] = {}
        self.scenario: dict[str, Any] | None = None
        self.t0_ns: int | None = None
        self.path: list[tuple[float, float]] = []
        self.path_stride = 1
        self.path_count = 0
        self._plant_prefix = keys.prefix + "/plant/"
        self._vehicle_prefix = keys.prefix + "/vehicle/"
        self._dirty = False
        self._last_ns = 0
        # Swarm-wide messages since the last scene, expanded per vehicle only when a scene is made.
        self._batches: list[tuple[dict[str, dict[str, Any]], dict[str, Any]]] = []
        self._batch_keys = {keys.plant_poses: self.plant, keys.poses: self.seen, keys.commands: self.commanded}

    def finish(self) -> list[tuple[str, int, bytes]]:
        """The last scene (poses received since the last one emitted), at the end of the recording."""
        if not self._dirty or not (self.plant or self.seen or self._batches):
            return []
        self._dirty = False
        return self._scene_and_speeds(self._last_ns)

    def feed(self, key: str, obj: Any, log_time_ns: int) -> list[tuple[str, int, bytes]]:
        """The derived messages due at this bus message (``obj``: its decoded payload or None)."""
        out: list[tuple[str, int, bytes]] = []
        if self.next_ns is None:
            self.next_ns = log_time_ns
        if log_time_ns >= self.next_ns and (self.plant or self.seen or self._dirty):
            out.extend(self._scene_and_speeds(log_time_ns))  # the state before this message
            self.next_ns = log_time_ns + self.period_ns
            self._dirty = False
        self._last_ns = log_time_ns
        if not isinstance(obj, dict):
            return out
        table = self._batch_keys.get(key)
        if table is not None:
            self._batches.append((table, obj))
            self._dirty = self._dirty or table is not self.commanded
            return out
        if key.startswith(self._plant_prefix) or key.startswith(self._vehicle_prefix):
            vid = obj.get("vehicle_id")
            if isinstance(vid, str):
                if key.endswith("/pose"):
                    self._dirty = True
                    (self.plant if key.startswith(self._plant_prefix) else self.seen)[vid] = obj
                elif key.endswith("/cmd"):
                    self.commanded[vid] = obj
        elif key == self.keys.controller_status:
            out.append((LYAPUNOV_TOPIC, log_time_ns, self._lyapunov(obj, log_time_ns)))
        elif key == self.keys.mission:
            if isinstance(obj.get("scenario"), dict):
                self.scenario = obj["scenario"]
                if _finite(obj.get("stamp_ns")):
                    self.t0_ns = int(obj["stamp_ns"])
        return out

    def _t_s(self, stamp_ns: int) -> float:
        if self.t0_ns is None:
            self.t0_ns = stamp_ns
        return (stamp_ns - self.t0_ns) * 1e-9

    def _lyapunov(self, obj: dict[str, Any], log_time_ns: int) -> bytes:
        stamp = int(obj["stamp_ns"]) if _finite(obj.get("stamp_ns")) else log_time_ns
        lyap = [float(x) for x in obj.get("lyapunov") or [] if _finite(x)]
        p = int(obj.get("subsystem") or 1)
        msg: dict[str, Any] = {"timestamp": _time(stamp), "t_s": self._t_s(stamp), "tick": int(obj.get("tick") or 0),
                               "subsystem": p}
        if 0 < p <= len(lyap):
            msg["active"] = lyap[p - 1]
        msg["L"] = {f"L{i + 1}": x for i, x in enumerate(lyap)}
        msg["log10"] = {f"L{i + 1}": math.log10(x) for i, x in enumerate(lyap) if x > 0}
        dist = obj.get("distance_to_target_m")
        msg["distance_to_target_m"] = float(dist) if _finite(dist) else 0.0
        return json.dumps(msg, allow_nan=False).encode()

    def _expand_batches(self) -> None:
        """The latest entry of each vehicle from the batches since the last scene, as the
        per-vehicle dicts the scene reads (newest batch first; a malformed batch is skipped)."""
        done: set[tuple[int, str]] = set()
        for table, obj in reversed(self._batches):
            ids = obj.get("vehicle_ids")
            try:
                cols = {f: np.frombuffer(obj[f], dtype="<f8") for f in ("x_m", "y_m", "theta_rad", "v_m_s", "w_rad_s")
                        if isinstance(obj.get(f), bytes) and len(obj[f]) % 8 == 0}
                if not isinstance(ids, list) or any(len(c) != len(ids) for c in cols.values()):
                    continue
                stamps = obj.get("pose_stamp_ns")
                stamp = np.frombuffer(stamps, dtype="<i8") if isinstance(stamps, bytes) else None
            except (ValueError, TypeError):
                continue
            for i, vid in enumerate(ids):
                if not isinstance(vid, str) or (id(table), vid) in done:
                    continue
                done.add((id(table), vid))
                entry = {f: float(c[i]) for f, c in cols.items()}
                entry["stamp_ns"] = int(stamp[i]) if stamp is not None and len(stamp) == len(ids) else obj.get("stamp_ns")
                table[vid] = entry
        self._batches.clear()

    def _scene_and_speeds(self, log_time_ns: int) -> list[tuple[str, int, bytes]]:
        if self._batches:
            self._expand_batches()
        poses = self.plant or self.seen
        vids = sorted(poses)
        stamp = max((int(p["stamp_ns"]) for p in poses.values() if _finite(p.get("stamp_ns"))),
                    default=log_time_ns)
        ok = [v for v in vids if all(_finite(poses[v].get(f)) for f in ("x_m", "y_m", "theta_rad"))]
        sc = self.scenario or {}
        geo = sc.get("vehicle", {}) if isinstance(sc.get("vehicle"), dict) else {}
        eta, length = float(geo.get("eta", 2.0)), float(geo.get("l", 1.0))
        arrows, cubes, texts = [], [], []
        for v in ok:
            p = poses[v]
            x, y, th = float(p["x_m"]), float(p["y_m"]), float(p["theta_rad"])
            cubes.append({"pose": _pose(x, y, 0.15, th), "size": {"x": length, "y": eta, "z": 0.3},
                          "color": _color(0.2, 0.4, 0.9, 0.8)})
            arrows.append({"pose": _pose(x, y, 0.35, th), "shaft_length": 0.8 * length, "shaft_diameter": 0.12,
                           "head_length": 0.4, "head_diameter": 0.3, "color": _color(1.0, 0.6, 0.0)})
            texts.append({"pose": _pose(x, y, 0.9), "billboard": True, "font_size": 12.0,
                          "scale_invariant": True, "color": _color(1, 1, 1), "text": v})
        entities = [_entity(stamp, "vehicles", arrows=arrows, cubes=cubes, texts=texts)]
        cyl = [self._disc(d, _color(0.1, 0.8, 0.2, 0.35)) for d in sc.get("landmarks") or []]
        if isinstance(sc.get("target"), dict):
            cyl.append(self._disc(sc["target"], _color(0.9, 0.8, 0.1, 0.45)))
        cyl += [self._disc(d, _color(0.9, 0.1, 0.1, 0.6)) for d in sc.get("obstacles") or []]
        cyl = [c for c in cyl if c is not None]
        if cyl:
            entities.append(_entity(stamp, "map", cylinders=cyl))
        if ok:
            cx = sum(float(poses[v]["x_m"]) for v in ok) / len(ok)
            cy = sum(float(poses[v]["y_m"]) for v in ok) / len(ok)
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

        def by_id(table: dict[str, dict[str, Any]], field: str) -> dict[str, float]:
            return {v: float(table[v][field]) for v in sorted(table) if _finite(table[v].get(field))}

        vs = by_id(poses, "v_m_s")
        speeds = json.dumps({"timestamp": _time(stamp), "t_s": self._t_s(stamp), "v": vs, "w": by_id(poses, "w_rad_s"),
                             "v_cmd": by_id(self.commanded, "v_m_s"), "w_cmd": by_id(self.commanded, "w_rad_s"),
                             "max_abs_v": max((abs(x) for x in vs.values()), default=0.0)},
                            allow_nan=False).encode()
        return [(SCENE_TOPIC, log_time_ns, scene), (SPEEDS_TOPIC, log_time_ns, speeds)]

    @staticmethod
    def _disc(disc: Any, color: dict[str, Any]) -> dict[str, Any] | None:
        if not isinstance(disc, dict) or not all(_finite(disc.get(k)) for k in "xyr"):
            return None
        d = 2.0 * float(disc["r"])
        return {"pose": _pose(float(disc["x"]), float(disc["y"]), 0.05), "size": {"x": d, "y": d, "z": 0.1},
                "bottom_scale": 1.0, "top_scale": 1.0, "color": color}
