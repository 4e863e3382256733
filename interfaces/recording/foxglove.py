"""Foxglove views derived from the bus traffic: ``/scene`` and the ``/plot/*`` channels.

``/scene`` is a ``foxglove.SceneUpdate`` (JSON, drawn by :mod:`interfaces.recording.scene`)
whose schema is the official one, embedded unchanged from
``interfaces/schemas/foxglove/SceneUpdate.json`` (source and version in the README.md beside
it). ``/plot/lyapunov`` and ``/plot/speeds`` are our own small JSON types (no Foxglove type
exists for them). Their schemas name every plotted field (``L.L1`` ... of the mission's
subsystems, ``v.<vehicle>`` ... of its vehicles), so Foxglove's message paths offer them;
they are built when the first message of the channel is, from what is known by then. A field
that is not known at a sample is omitted, never written as null against a number schema.

The views are built by :class:`FoxgloveDerived` from the raw bus messages, in the writer's
thread. A scene is emitted when the first message of a new period arrives, from the state
*before* that message, so every vehicle in a scene is at the same sample (the messages of one
sample share a log time in an exported simulation and arrive within a tick live).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

from interfaces.keys import Keys
from interfaces.recording.scene import SwarmView

SCENE_TOPIC = "/scene"
LYAPUNOV_TOPIC = "/plot/lyapunov"
SPEEDS_TOPIC = "/plot/speeds"
DERIVED_TOPICS = (SCENE_TOPIC, LYAPUNOV_TOPIC, SPEEDS_TOPIC)
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
FOXGLOVE_SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas" / "foxglove"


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


def _by_id(names: Sequence[str], description: str) -> dict[str, Any]:
    """An object of numbers by name: ``names`` listed (Foxglove offers them as paths), others allowed."""
    return {"type": "object", "description": description, "properties": {n: _NUM for n in names},
            "additionalProperties": _NUM}


def lyapunov_schema(n_subsystems: int = 0) -> dict[str, Any]:
    """``lbcs.plot.Lyapunov`` with ``L1`` ... ``L<n>`` named."""
    names = [f"L{i + 1}" for i in range(max(int(n_subsystems), 0))]
    return {
        "title": "lbcs.plot.Lyapunov", "type": "object",
        "description": "Every L_p at one controller tick (from ControllerStatus), for Foxglove's Plot panel.",
        "properties": {
            "timestamp": _TIME, "t_s": {"type": "number", "description": "mission time, s"},
            "tick": {"type": "integer"}, "subsystem": {"type": "integer", "description": "active p"},
            "active": {"type": "number", "description": "L_p of the active p; omitted when the tick has no L_p"},
            "L": _by_id(names, "L1, L2 ... by p (empty when the tick has no L_p)"),
            "log10": _by_id(names, "log10 of each L_p > 0"),
            "distance_to_target_m": _NUM,
        },
        "required": ["timestamp", "t_s", "tick", "subsystem", "L", "log10", "distance_to_target_m"],
        "additionalProperties": False,
    }


def speeds_schema(vehicle_ids: Sequence[str] = ()) -> dict[str, Any]:
    """``lbcs.plot.Speeds`` with every vehicle of ``vehicle_ids`` named."""
    ids = list(vehicle_ids)
    return {
        "title": "lbcs.plot.Speeds", "type": "object",
        "description": "Speeds the plant applied (from the poses) and the last commanded ones, by vehicle, 10 Hz.",
        "properties": {
            "timestamp": _TIME, "t_s": {"type": "number", "description": "mission time, s"},
            "v": _by_id(ids, "applied speed (Pose.v_m_s), m/s by vehicle id"),
            "w": _by_id(ids, "applied turn rate (Pose.w_rad_s), rad/s by vehicle id"),
            "v_cmd": _by_id(ids, "last commanded speed (Command.v_m_s), m/s by vehicle id"),
            "w_cmd": _by_id(ids, "last commanded turn rate (Command.w_rad_s), rad/s by vehicle id"),
            "max_abs_v": {"type": "number", "description": "largest |applied speed|, m/s"},
        },
        "required": ["timestamp", "t_s", "v", "w", "v_cmd", "w_cmd", "max_abs_v"],
        "additionalProperties": False,
    }


# The schemas with no names listed: what every message of the channel validates against.
LYAPUNOV_SCHEMA: dict[str, Any] = lyapunov_schema()
SPEEDS_SCHEMA: dict[str, Any] = speeds_schema()
SCHEMA_NAMES = {SCENE_TOPIC: SCENE_SCHEMA_NAME, LYAPUNOV_TOPIC: "lbcs.plot.Lyapunov", SPEEDS_TOPIC: "lbcs.plot.Speeds"}


def derived_schema_bytes(topic: str, view: SwarmView | None = None) -> tuple[str, bytes]:
    """(schema name, schema bytes) of a derived channel; ``view`` names the subsystems and vehicles."""
    if topic == SCENE_TOPIC:
        return SCENE_SCHEMA_NAME, foxglove_schema("SceneUpdate")
    if topic == LYAPUNOV_TOPIC:
        n = view.status.get("n_subsystems") if view is not None and isinstance(view.status, dict) else 0
        return SCHEMA_NAMES[topic], json.dumps(lyapunov_schema(n if isinstance(n, int) else 0)).encode()
    ids = view.vehicle_ids() if view is not None else []
    return SCHEMA_NAMES[topic], json.dumps(speeds_schema(ids)).encode()


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False).encode()


class FoxgloveDerived:
    """Builds the /scene and /plot/* JSON messages from the decoded bus traffic (one thread)."""

    def __init__(self, keys: Keys, scene_hz: float) -> None:
        self.keys = keys
        self.view = SwarmView(keys)
        self.period_ns = round(1e9 / scene_hz)
        self.next_ns: int | None = None
        self._dirty = False
        self._last_ns = 0

    @property
    def scenario(self) -> dict[str, Any] | None:
        return self.view.scenario

    @scenario.setter
    def scenario(self, value: dict[str, Any] | None) -> None:
        self.view.scenario = value

    def schema(self, topic: str) -> tuple[str, bytes]:
        """The schema of a derived channel, from what is known now (called at its first message)."""
        return derived_schema_bytes(topic, self.view)

    def finish(self) -> list[tuple[str, int, bytes]]:
        """The last scene (poses received since the last one emitted), at the end of the recording."""
        if not self._dirty or not self.view.has_poses:
            return []
        self._dirty = False
        return self._scene_and_speeds(self._last_ns)

    def feed(self, key: str, obj: Any, log_time_ns: int) -> list[tuple[str, int, bytes]]:
        """The derived messages due at this bus message (``obj``: its decoded payload or None)."""
        out: list[tuple[str, int, bytes]] = []
        if self.next_ns is None:
            self.next_ns = log_time_ns
        if log_time_ns >= self.next_ns and (self.view.has_poses or self._dirty):
            out.extend(self._scene_and_speeds(log_time_ns))  # the state before this message
            self.next_ns = log_time_ns + self.period_ns
            self._dirty = False
        self._last_ns = log_time_ns
        what = self.view.feed(key, obj)
        if what == "pose":
            self._dirty = True
        elif what == "status":
            out.append((LYAPUNOV_TOPIC, log_time_ns, _dumps(self.view.lyapunov(obj, log_time_ns))))
        return out

    def _scene_and_speeds(self, log_time_ns: int) -> list[tuple[str, int, bytes]]:
        stamp, scene = self.view.scene(log_time_ns)
        return [(SCENE_TOPIC, log_time_ns, _dumps(scene)), (SPEEDS_TOPIC, log_time_ns, _dumps(self.view.speeds(stamp)))]
