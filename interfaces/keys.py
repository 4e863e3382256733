"""Zenoh key-expression layout, all under one prefix (default ``lbcs/default``, i.e. ``lbcs/<swarm>``).

======================================  ==================  ==========================================
key                                     message             meaning
======================================  ==================  ==========================================
``{p}/plant/{vid}/pose``                Pose                raw pose from the plant or MAVLink bridge
``{p}/vehicle/{vid}/pose``              Pose                pose as the controller sees it (impaired)
``{p}/vehicle/{vid}/cmd``               Command             velocity command to one vehicle
``{p}/vehicle/{vid}/link``              LinkHealth          MAVLink link state of one vehicle
``{p}/plant/poses``                     PoseBatch           raw poses of many vehicles (a plant)
``{p}/vehicle/poses``                   PoseBatch           poses as the controller sees them (impaired)
``{p}/vehicle/cmds``                    CommandBatch        one controller tick's commands, many vehicles
``{p}/controller/status``               ControllerStatus    per-tick controller summary
``{p}/controller/param``                ParamChange         a parameter change the controller applied
``{p}/controller/param/set``            ParamChange         request to change a parameter (a query)
``{p}/controller/param/get``            ParamValues         the parameters in force (a query)
``{p}/mission``                         Mission             the mission (also a queryable)
``{p}/mission/impairment``              Impairment          impairment levels in force
``{p}/mission/impairment/set``          Impairment          request to change the levels
``{p}/mission/status``                  MissionStatus       mission progress and outcome
``{p}/clock``                           Clock               simulated clock
``{p}/health/{service}``                Health              service health
``{p}/alive/{service}/{instance}``      (liveliness token)  presence of a service instance
``{p}/graph/{svc}/{inst}/{kind}/{key}`` (liveliness token)  what an instance publishes (``pub``),
                                                            subscribes to (``sub``) or answers (``query``)
======================================  ==================  ==========================================

In a graph token, ``{key}`` is the key expression relative to the prefix in one chunk: ``/`` is
written ``%`` and ``*`` is written ``~`` (``plant%~%pose`` for ``plant/*/pose``), as rmw_zenoh
writes a topic into its ``@ros2_lv`` tokens.
"""

from __future__ import annotations

from typing import Any

from dataclasses import dataclass

from interfaces.ids import ID_CHARS, id_problem
from interfaces.messages import (
    Clock, Command, CommandBatch, ControllerStatus, Health, Impairment, LinkHealth,
    Mission, MissionOutcome, MissionStatus, ParamChange, ParamValues, Pose, PoseBatch,
)

DEFAULT_PREFIX = "lbcs/default"
GRAPH_KINDS = ("pub", "sub", "query")  # publisher, subscriber, queryable


def graph_chunk(relative_key: str) -> str:
    """A key expression relative to the prefix as one key chunk (``/`` -> ``%``, ``*`` -> ``~``)."""
    return relative_key.replace("/", "%").replace("*", "~")


def graph_unchunk(chunk: str) -> str:
    return chunk.replace("%", "/").replace("~", "*")

# Key suffixes after the prefix; "*" stands for one identifier chunk.
_PATTERNS: tuple[tuple[tuple[str, ...], type], ...] = (
    (("plant", "*", "pose"), Pose),
    (("vehicle", "*", "pose"), Pose),
    (("vehicle", "*", "cmd"), Command),
    (("vehicle", "*", "link"), LinkHealth),
    # Swarm-wide: two chunks, so no vehicle id can make them collide with the per-vehicle keys.
    (("plant", "poses"), PoseBatch),
    (("vehicle", "poses"), PoseBatch),
    (("vehicle", "cmds"), CommandBatch),
    (("controller", "status"), ControllerStatus),
    (("controller", "param"), ParamChange),
    (("controller", "param", "set"), ParamChange),
    (("controller", "param", "get"), ParamValues),
    (("mission",), Mission),
    (("mission", "impairment"), Impairment),
    (("mission", "impairment", "set"), Impairment),
    (("mission", "status"), MissionStatus),
    (("mission", "outcome"), MissionOutcome),
    (("clock",), Clock),
    (("health", "*"), Health),
)


def validate_id(value: str, what: str = "id") -> str:
    """Check one key chunk (vehicle id, service, instance, prefix chunk); returns it unchanged."""
    problem = id_problem(value)
    if problem:
        raise ValueError(f"{what} {value!r}: {problem}")
    return value


def validate_prefix(prefix: str) -> str:
    """Check a key prefix such as ``lbcs/default``: '/'-separated non-empty identifier chunks."""
    if not isinstance(prefix, str) or not prefix:
        raise ValueError(f"key prefix {prefix!r}: must be a non-empty string like 'lbcs/default'")
    for chunk in prefix.split("/"):
        if not chunk:
            raise ValueError(f"key prefix {prefix!r}: empty chunk (no leading, trailing or double '/')")
        validate_id(chunk, f"key prefix {prefix!r} chunk")
    return prefix


@dataclass(frozen=True)
class Keys:
    """Every key expression of one swarm, under ``prefix``."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)

    def _vehicle(self, root: str, vid: str, leaf: str) -> str:
        return f"{self.prefix}/{root}/{validate_id(vid, 'vehicle id')}/{leaf}"

    def plant_pose(self, vid: str) -> str:
        return self._vehicle("plant", vid, "pose")

    @property
    def plant_pose_all(self) -> str:
        return f"{self.prefix}/plant/*/pose"

    def pose(self, vid: str) -> str:
        return self._vehicle("vehicle", vid, "pose")

    @property
    def pose_all(self) -> str:
        return f"{self.prefix}/vehicle/*/pose"

    def command(self, vid: str) -> str:
        return self._vehicle("vehicle", vid, "cmd")

    @property
    def command_all(self) -> str:
        return f"{self.prefix}/vehicle/*/cmd"

    @property
    def plant_poses(self) -> str:
        """Swarm-wide PoseBatch of a plant (beside or instead of ``plant/<id>/pose``)."""
        return f"{self.prefix}/plant/poses"

    @property
    def poses(self) -> str:
        """Swarm-wide PoseBatch as the controller sees it (the mission's impairment relay)."""
        return f"{self.prefix}/vehicle/poses"

    @property
    def commands(self) -> str:
        """Swarm-wide CommandBatch of one controller tick (beside ``vehicle/<id>/cmd``)."""
        return f"{self.prefix}/vehicle/cmds"

    def link(self, vid: str) -> str:
        return self._vehicle("vehicle", vid, "link")

    @property
    def link_all(self) -> str:
        return f"{self.prefix}/vehicle/*/link"

    @property
    def controller_status(self) -> str:
        return f"{self.prefix}/controller/status"

    @property
    def param(self) -> str:
        """Every parameter change the controller applied, with the tick it acts from (recorded)."""
        return f"{self.prefix}/controller/param"

    @property
    def param_set(self) -> str:
        """Queryable of the controller: change a parameter at run time; the reply is the ack."""
        return f"{self.prefix}/controller/param/set"

    @property
    def param_get(self) -> str:
        """Queryable of the controller: the parameters in force."""
        return f"{self.prefix}/controller/param/get"

    @property
    def mission(self) -> str:
        return f"{self.prefix}/mission"

    @property
    def mission_poses(self) -> str:
        """Queryable of the mission service: the latest raw Pose of every vehicle (plant restarts)."""
        return f"{self.prefix}/mission/poses"

    @property
    def impairment(self) -> str:
        return f"{self.prefix}/mission/impairment"

    @property
    def impairment_set(self) -> str:
        return f"{self.prefix}/mission/impairment/set"

    @property
    def mission_status(self) -> str:
        return f"{self.prefix}/mission/status"

    @property
    def mission_outcome(self) -> str:
        """How the mission ended (put once it has, then once a second)."""
        return f"{self.prefix}/mission/outcome"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def health(self, service: str) -> str:
        return f"{self.prefix}/health/{validate_id(service, 'service')}"

    @property
    def health_all(self) -> str:
        return f"{self.prefix}/health/*"

    def alive(self, service: str, instance: str) -> str:
        return f"{self.prefix}/alive/{validate_id(service, 'service')}/{validate_id(instance, 'instance')}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def graph(self, service: str, instance: str, kind: str, key: str) -> str:
        """The graph token of one publisher, subscriber or queryable on ``key`` (under the prefix)."""
        if kind not in GRAPH_KINDS:
            raise ValueError(f"graph kind {kind!r}: must be one of {', '.join(GRAPH_KINDS)}")
        head = self.prefix + "/"
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {self.prefix!r}")
        return (f"{self.prefix}/graph/{validate_id(service, 'service')}/{validate_id(instance, 'instance')}/"
                f"{kind}/{graph_chunk(key[len(head):])}")

    @property
    def graph_all(self) -> str:
        return f"{self.prefix}/graph/**"

    def parse_graph(self, token: str) -> tuple[str, str, str, str] | None:
        """(service, instance, kind, full key expression) of a graph token, None if it is not one."""
        parts = self._suffix(token)
        if parts is None or len(parts) != 5 or parts[0] != "graph" or parts[3] not in GRAPH_KINDS:
            return None
        return parts[1], parts[2], parts[3], f"{self.prefix}/{graph_unchunk(parts[4])}"

    @property
    def everything(self) -> str:
        """``{prefix}/**``: every key of this swarm (for a recorder)."""
        return f"{self.prefix}/**"

    def _suffix(self, key: str) -> tuple[str, ...] | None:
        head = self.prefix + "/"
        if not isinstance(key, str) or not key.startswith(head):
            return None
        return tuple(key[len(head):].split("/"))

    def vehicle_id_from_key(self, key: str) -> str:
        """The vehicle id in a ``plant/{vid}/pose`` or ``vehicle/{vid}/{pose,cmd,link}`` key."""
        parts = self._suffix(key)
        if parts is not None and len(parts) == 3 and (
            (parts[0] == "plant" and parts[2] == "pose")
            or (parts[0] == "vehicle" and parts[2] in ("pose", "cmd", "link"))
        ):
            return validate_id(parts[1], f"vehicle id in key {key!r}")
        raise ValueError(f"key {key!r} is not a per-vehicle key under {self.prefix!r}")

    def message_type_for_key(self, key: str) -> type[Any] | None:
        """The message class carried on ``key``, or None (unknown key, or a liveliness token)."""
        parts = self._suffix(key)
        if parts is None:
            return None
        for pattern, cls in _PATTERNS:
            if len(pattern) == len(parts) and all(
                p == c or (p == "*" and bool(c) and ID_CHARS.issuperset(c)) for p, c in zip(pattern, parts)
            ):
                return cls
        return None

    def patterns(self) -> tuple[tuple[str, type], ...]:
        """(key expression, message class) for every typed key, wildcards for the per-id ones."""
        return tuple((f"{self.prefix}/{'/'.join(p)}", cls) for p, cls in _PATTERNS)


def message_type_for_key(key: str, prefix: str = DEFAULT_PREFIX) -> type[Any] | None:
    """Module-level shortcut of :meth:`Keys.message_type_for_key`."""
    return Keys(prefix).message_type_for_key(key)
