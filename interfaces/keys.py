"""Zenoh key-expression layout, all under one prefix (default ``lbcs/default``, i.e. ``lbcs/<swarm>``).

The layout is one table: the body of :class:`Keys`, one row per key (its suffix after the
prefix, the message it carries, what it means). The accessors (``keys.mission_status``,
``keys.plant_pose("ugv0")``), :meth:`Keys.message_type_for_key`, :data:`KEY_TABLE` and the
table below are all made from it.

Graph tokens (``{p}/graph/{service}/{instance}/{kind}/{key}``, :meth:`Keys.graph`): what an
instance publishes (``pub``), subscribes to (``sub``) or answers (``query``); ``{key}`` is the
key expression relative to the prefix in one chunk, ``/`` written ``%`` and ``*`` written ``~``
(``plant%~%pose`` for ``plant/*/pose``), as rmw_zenoh writes a topic into its ``@ros2_lv`` tokens.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, overload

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


VID = "{vid}"
# What an identifier slot is called in an error message.
_SLOT_NAMES = {"vid": "vehicle id"}


class KeySpec:
    """One row of the key table: ``suffix`` after the prefix, the message it carries, its meaning.

    On a :class:`Keys` instance the row reads as its full key (``keys.mission_status``).
    ``message`` is None for a key that carries no payload (a liveliness token); ``typed`` rows
    are the ones :meth:`Keys.message_type_for_key` maps (not the wildcards over other rows).
    """

    def __init__(self, suffix: str, message: type[Any] | None, doc: str, *, typed: bool = True) -> None:
        self.suffix, self.message, self.doc = suffix, message, doc
        self.chunks = tuple(suffix.split("/"))
        self.slots = tuple(c[1:-1] for c in self.chunks if c.startswith("{"))
        self.typed = typed and message is not None
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @property
    def pattern(self) -> str:
        """The suffix with ``*`` for each identifier: the Zenoh expression of every such key."""
        return "/".join("*" if c.startswith("{") else c for c in self.chunks)

    @overload
    def __get__(self, obj: None, owner: type[Any]) -> KeySpec: ...
    @overload
    def __get__(self, obj: Keys, owner: type[Any]) -> str: ...

    def __get__(self, obj: Keys | None, owner: type[Any]) -> KeySpec | str:
        if obj is None:
            return self
        key = obj.__dict__[self.name] = f"{obj.prefix}/{self.suffix}"  # cached: later reads skip this
        return key


class KeyTemplate(KeySpec):
    """A row whose suffix holds identifiers in braces (``plant/{vid}/pose``).

    On a :class:`Keys` instance it reads as a function of those identifiers, each checked
    (``keys.plant_pose("ugv0")``); :meth:`all` makes the row of the wildcard over all of them.
    """

    def __init__(self, suffix: str, message: type[Any] | None, doc: str) -> None:
        super().__init__(suffix, message, doc)
        self._template = "/" + "/".join("{}" if c.startswith("{") else c for c in self.chunks)
        self._what = tuple(_SLOT_NAMES.get(slot, slot) for slot in self.slots)

    def all(self, doc: str) -> KeySpec:
        """A row for the wildcard over every identifier of this one (``plant_pose_all``)."""
        return KeySpec(self.pattern, self.message, doc, typed=False)

    def format(self, prefix: str, *ids: str) -> str:
        """The key of these identifiers under ``prefix``; ValueError names a bad identifier."""
        if len(ids) != len(self._what):
            raise TypeError(f"Keys.{self.name}() takes {len(self.slots)} identifier(s) "
                            f"({', '.join(self.slots)}), {len(ids)} given")
        for value, what in zip(ids, self._what):
            validate_id(value, what)
        return prefix + self._template.format(*ids)

    @overload  # type: ignore[override]
    def __get__(self, obj: None, owner: type[Any]) -> KeyTemplate: ...
    @overload
    def __get__(self, obj: Keys, owner: type[Any]) -> Callable[..., str]: ...

    def __get__(self, obj: Keys | None, owner: type[Any]) -> KeyTemplate | Callable[..., str]:
        if obj is None:
            return self
        fn = obj.__dict__[self.name] = self._bind(obj.prefix)  # cached: later reads skip this
        return fn

    def _bind(self, prefix: str) -> Callable[..., str]:
        if len(self._what) == 1:  # the per-vehicle keys: as fast as a hand-written method
            (name,) = self._what
            head, tail = (prefix + self._template).split("{}")

            def key(value: str) -> str:
                validate_id(value, name)
                return head + value + tail
            return key
        return partial(self.format, prefix)


@dataclass(frozen=True)
class Keys:
    """Every key expression of one swarm, under ``prefix``: the one table of the key layout."""

    prefix: str = DEFAULT_PREFIX

    # Per vehicle. ``*_all``: the wildcard over every vehicle.
    plant_pose = KeyTemplate(f"plant/{VID}/pose", Pose, "raw pose from the plant or MAVLink bridge")
    plant_pose_all = plant_pose.all("every vehicle's raw pose")
    pose = KeyTemplate(f"vehicle/{VID}/pose", Pose, "pose as the controller sees it (impaired)")
    pose_all = pose.all("every vehicle's pose as the controller sees it")
    command = KeyTemplate(f"vehicle/{VID}/cmd", Command, "velocity command to one vehicle")
    command_all = command.all("every vehicle's command")
    link = KeyTemplate(f"vehicle/{VID}/link", LinkHealth, "MAVLink link state of one vehicle")
    link_all = link.all("every vehicle's link state")
    # Swarm-wide: two chunks, so no vehicle id can make them collide with the per-vehicle keys.
    plant_poses = KeySpec("plant/poses", PoseBatch, "raw poses of many vehicles (a plant)")
    poses = KeySpec("vehicle/poses", PoseBatch, "poses as the controller sees them (the mission's impairment relay)")
    commands = KeySpec("vehicle/cmds", CommandBatch, "one controller tick's commands, many vehicles")
    # Controller.
    controller_status = KeySpec("controller/status", ControllerStatus, "per-tick controller summary")
    param = KeySpec("controller/param", ParamChange, "a parameter change the controller applied (recorded)")
    param_set = KeySpec("controller/param/set", ParamChange, "request to change a parameter (a query)")
    param_get = KeySpec("controller/param/get", ParamValues, "the parameters in force (a query)")
    # Mission.
    mission = KeySpec("mission", Mission, "the mission (also a queryable)")
    mission_poses = KeySpec("mission/poses", Pose, "the latest raw pose of every vehicle (a query)")
    impairment = KeySpec("mission/impairment", Impairment, "impairment levels in force")
    impairment_set = KeySpec("mission/impairment/set", Impairment, "request to change the levels")
    mission_status = KeySpec("mission/status", MissionStatus, "mission progress and outcome")
    mission_outcome = KeySpec("mission/outcome", MissionOutcome, "how the mission ended (put once it has)")
    clock = KeySpec("clock", Clock, "simulated clock")
    # Services.
    health = KeyTemplate("health/{service}", Health, "service health")
    health_all = health.all("every service's health")
    alive = KeyTemplate("alive/{service}/{instance}", None, "presence of a service instance (liveliness token)")
    alive_all = KeySpec("alive/**", None, "every liveliness token")
    graph_all = KeySpec("graph/**", None, "every graph token: what each instance publishes, subscribes to "
                                          "or answers (liveliness; Keys.graph)")
    everything = KeySpec("**", None, "every key of this swarm (for a recorder)")

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)

    def graph(self, service: str, instance: str, kind: str, key: str) -> str:
        """The graph token of one publisher, subscriber or queryable on ``key`` (under the prefix)."""
        if kind not in GRAPH_KINDS:
            raise ValueError(f"graph kind {kind!r}: must be one of {', '.join(GRAPH_KINDS)}")
        head = self.prefix + "/"
        if not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {self.prefix!r}")
        return (f"{self.prefix}/graph/{validate_id(service, 'service')}/{validate_id(instance, 'instance')}/"
                f"{kind}/{graph_chunk(key[len(head):])}")

    def parse_graph(self, token: str) -> tuple[str, str, str, str] | None:
        """(service, instance, kind, full key expression) of a graph token, None if it is not one."""
        parts = self._suffix(token)
        if parts is None or len(parts) != 5 or parts[0] != "graph" or parts[3] not in GRAPH_KINDS:
            return None
        return parts[1], parts[2], parts[3], f"{self.prefix}/{graph_unchunk(parts[4])}"

    def _suffix(self, key: str) -> tuple[str, ...] | None:
        head = self.prefix + "/"
        if not isinstance(key, str) or not key.startswith(head):
            return None
        return tuple(key[len(head):].split("/"))

    def vehicle_id_from_key(self, key: str) -> str:
        """The vehicle id in a ``plant/{vid}/pose`` or ``vehicle/{vid}/{pose,cmd,link}`` key."""
        parts = self._suffix(key)
        row = _row_for(parts) if parts is not None else None
        if parts is None or row is None or row.slots != (VID[1:-1],):
            raise ValueError(f"key {key!r} is not a per-vehicle key under {self.prefix!r}")
        return parts[row.chunks.index(VID)]

    def message_type_for_key(self, key: str) -> type[Any] | None:
        """The message class carried on ``key``, or None (unknown key, or a liveliness token)."""
        parts = self._suffix(key)
        row = _row_for(parts) if parts is not None else None
        return None if row is None else row.message

    def patterns(self) -> tuple[tuple[str, type[Any]], ...]:
        """(key expression, message class) for every typed key, wildcards for the per-id ones."""
        return tuple((f"{self.prefix}/{row.pattern}", row.message) for row in TYPED_KEYS
                     if row.message is not None)


KEY_TABLE: tuple[KeySpec, ...] = tuple(v for v in vars(Keys).values() if isinstance(v, KeySpec))
TYPED_KEYS: tuple[KeySpec, ...] = tuple(row for row in KEY_TABLE if row.typed)
_FIXED: dict[tuple[str, ...], KeySpec] = {row.chunks: row for row in TYPED_KEYS if not row.slots}
_WITH_IDS: tuple[KeySpec, ...] = tuple(row for row in TYPED_KEYS if row.slots)


def _row_for(parts: tuple[str, ...]) -> KeySpec | None:
    """The typed row whose suffix ``parts`` is (each identifier chunk a valid id), or None."""
    row = _FIXED.get(parts)
    if row is not None:
        return row
    for row in _WITH_IDS:
        if len(row.chunks) == len(parts) and all(
            c == p or (c.startswith("{") and bool(p) and ID_CHARS.issuperset(p)) for c, p in zip(row.chunks, parts)
        ):
            return row
    return None


def message_type_for_key(key: str, prefix: str = DEFAULT_PREFIX) -> type[Any] | None:
    """Module-level shortcut of :meth:`Keys.message_type_for_key`."""
    return Keys(prefix).message_type_for_key(key)


def table_text() -> str:
    """The key table as reStructuredText (the end of this module's docstring)."""
    rows = [(f"``{{p}}/{row.suffix}``", row.message.__name__ if row.message else "(none)", row.doc)
            for row in KEY_TABLE]
    widths = [max(len(r[i]) for r in rows + [("key", "message", "meaning")]) for i in range(3)]
    rule = "  ".join("=" * w for w in widths)
    line: Callable[[tuple[str, str, str]], str] = lambda r: "  ".join(  # noqa: E731
        c.ljust(w) for c, w in zip(r, widths)).rstrip()
    return "\n".join([rule, line(("key", "message", "meaning")), rule, *map(line, rows), rule])


__doc__ = f"{__doc__}\n{table_text()}\n"
