"""Typed, versioned messages exchanged between lbcs-swarm processes.

Every message is declared once: a :class:`Message` subclass under ``@message(TYPE_NAME,
version=..., max_payload=...)``, which makes it a frozen, slotted dataclass (fields in
declaration order, so positional construction follows the source) with the class constants the
codec and the schemas read. Field names carry their unit (``_m``, ``_rad``, ``_m_s``, ``_ns``
...). Every message has ``seq`` (uint64, incremented by each publisher) and
``stamp_ns`` (nanoseconds in the system clock domain: the simulated clock when a
:class:`Clock` is published, else wall ``time.time_ns()``).

Field constraints (ranges, string lengths, identifier patterns) live in the dataclass field
metadata; :mod:`interfaces.codec` enforces them at decode and :mod:`interfaces.schemas` turns
them into JSON Schemas. Frames: ENU world frame, x east, y north, theta counter-clockwise from +x.
"""

from __future__ import annotations

from dataclasses import Field, dataclass, field, fields
from typing import Any, Callable, ClassVar, TypeVar, dataclass_transform

import numpy as np

from interfaces.ids import ID_CHARS as ID_CHARS, ID_MAX_LEN as ID_MAX_LEN, ID_PATTERN as ID_PATTERN  # noqa: F401 (re-exported)
from interfaces.scenario import ScenarioError, scenario_from_dict

UINT64_MAX = 2**64 - 1
INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1
MAX_STR_LEN = 256
MAX_ITEMS = 4096
DEFAULT_MAX_PAYLOAD = 64 * 1024
# Bounds that make a well-formed value meaningful: no local ENU field is 1,000 km across, and a
# heading beyond 10^4 rad (1,600 turns unwrapped) is a broken sensor, not a vehicle.
POSITION_LIMIT_M = 1e6
HEADING_LIMIT_RAD = 1e4
MAX_VEHICLES = 100_000
# A swarm-wide message holds up to MAX_VEHICLES entries: 7 arrays of 8 bytes and an id each.
BATCH_MAX_PAYLOAD = 32 * 1024 * 1024
ARRAY_DTYPES = ("float64", "int64", "bool")

MISSION_STATES = ("running", "succeeded", "failed", "aborted")
HEALTH_STATES = ("starting", "running", "stopping")


_NO_DEFAULT: Any = object()


def spec(doc: str, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
         max_len: int = MAX_STR_LEN, ident: bool = False, choices: tuple[str, ...] | None = None,
         max_items: int = MAX_ITEMS, unique: bool = False, dtype: str | None = None,
         default: Any = _NO_DEFAULT) -> Any:
    """A dataclass field (no default) carrying validation metadata.

    ``lo``/``hi`` bound numbers (and the items of number tuples and arrays); ``lo_open`` makes
    ``lo`` exclusive. ``ident`` restricts a string to identifier characters (letters, digits,
    ``_.-``); ``unique`` forbids repeated items in a tuple. ``dtype`` (one of ``ARRAY_DTYPES``)
    marks an ``np.ndarray`` field: one contiguous little-endian buffer on the wire. ``default``
    (scalars only) is for constructors; on the wire every field is still required.
    """
    meta = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "max_len": ID_MAX_LEN if ident else max_len,
            "ident": ident, "choices": choices, "max_items": max_items, "unique": unique, "dtype": dtype}
    if default is _NO_DEFAULT:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def array_spec(doc: str, dtype: str, *, lo: float | None = None, hi: float | None = None) -> Any:
    """An ``np.ndarray`` field of a swarm-wide message: one item per entry of ``vehicle_ids``."""
    return spec(doc, lo=lo, hi=hi, max_items=MAX_VEHICLES, dtype=dtype)


# The tick of a command or status: its instant's index on the controller's grid (instant k / rate
# on the clock), not a count from 0.
TICK_DOC = "Controller tick: the index k of the tick's instant k / rate on the clock's grid (not a count from 0)."


def _seq() -> Any:
    return spec("Sequence number, incremented by 1 per message by each publisher (uint64).",
                lo=0, hi=UINT64_MAX)


def _stamp() -> Any:
    return spec("Time of the data, ns, in the system clock domain (simulated clock if a Clock is "
                "published, else wall time since the Unix epoch).", lo=0, hi=INT64_MAX)


def _vid() -> Any:
    return spec("Vehicle identifier (letters, digits, '_', '.', '-').", ident=True)


def _batch_ids() -> Any:
    return spec("Vehicles of this message, each once; entry i of every array belongs to vehicle_ids[i].",
                ident=True, max_items=MAX_VEHICLES, unique=True)


def _arrays_eq(self: Any, other: Any) -> bool:
    """Field-wise equality, arrays compared item by item (dataclass == would be ambiguous)."""
    if type(other) is not type(self):
        return NotImplemented
    for f in fields(self):
        a, b = getattr(self, f.name), getattr(other, f.name)
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            if not np.array_equal(np.asarray(a), np.asarray(b)):
                return False
        elif a != b:
            return False
    return True


class Message:
    """Base of every wire message: the class constants :func:`message` sets.

    ``TYPE_NAME`` and ``SCHEMA_VERSION`` are the ``_t`` and ``_v`` of every payload,
    ``MAX_PAYLOAD_BYTES`` bounds an encoded payload (checked before parsing), and ``ARRAYS``
    names the ``np.ndarray`` fields of a swarm-wide message, in field order (empty otherwise).
    """

    __slots__ = ()
    TYPE_NAME: ClassVar[str]
    SCHEMA_VERSION: ClassVar[int]
    MAX_PAYLOAD_BYTES: ClassVar[int]
    ARRAYS: ClassVar[tuple[str, ...]] = ()


_M = TypeVar("_M", bound=Message)


@dataclass_transform(frozen_default=True, field_specifiers=(field, Field, spec, array_spec, _seq, _stamp, _vid, _batch_ids))
def message(type_name: str, *, version: int,
            max_payload: int = DEFAULT_MAX_PAYLOAD) -> Callable[[type[_M]], type[_M]]:
    """Declare a wire message: ``@message("Pose", version=1)`` over ``class Pose(Message)``.

    The class becomes a frozen, slotted dataclass with ``TYPE_NAME``, ``SCHEMA_VERSION`` and
    ``MAX_PAYLOAD_BYTES`` set. A class with array fields (``array_spec``) gets ``ARRAYS`` and an
    item-wise ``==`` (dataclass equality of arrays would be ambiguous) and is unhashable.
    """
    if not type_name.isidentifier() or version < 1 or max_payload < 1:
        raise ValueError(f"message({type_name!r}, version={version}, max_payload={max_payload}): "
                         "an identifier, a version >= 1 and a positive payload bound")

    def declare(cls: type[_M]) -> type[_M]:
        if not issubclass(cls, Message):
            raise TypeError(f"@message({type_name!r}): {cls.__name__} must subclass interfaces.messages.Message")
        arrays = tuple(name for name, value in vars(cls).items()
                       if isinstance(value, Field) and value.metadata.get("dtype"))
        cls.TYPE_NAME, cls.SCHEMA_VERSION, cls.MAX_PAYLOAD_BYTES = type_name, version, max_payload
        if arrays:
            cls.ARRAYS = arrays
            setattr(cls, "__eq__", _arrays_eq)
            setattr(cls, "__hash__", None)
        return dataclass(frozen=True, slots=True, eq=not arrays)(cls)

    return declare


@message("Pose", version=1)
class Pose(Message):
    """Pose of one vehicle (ENU world frame) and the command the plant is applying."""


    vehicle_id: str = _vid()
    seq: int = _seq()
    stamp_ns: int = _stamp()
    x_m: float = spec("Position east of the world origin, m.", lo=-POSITION_LIMIT_M, hi=POSITION_LIMIT_M)
    y_m: float = spec("Position north of the world origin, m.", lo=-POSITION_LIMIT_M, hi=POSITION_LIMIT_M)
    theta_rad: float = spec("Heading, rad, counter-clockwise from +x (east); wrap on use.",
                            lo=-HEADING_LIMIT_RAD, hi=HEADING_LIMIT_RAD)
    v_m_s: float = spec("Forward speed the vehicle has at the pose's time (negative in reverse): what "
                        "the plant applies or measures, not the command sent, m/s.")
    w_rad_s: float = spec("Turn rate the vehicle has at the pose's time, rad/s (CCW positive): applied "
                          "or measured, not the command sent.")


@message("Command", version=1)
class Command(Message):
    """Velocity command for one vehicle, computed by the controller."""


    vehicle_id: str = _vid()
    seq: int = _seq()
    stamp_ns: int = _stamp()
    v_m_s: float = spec("Forward speed command, m/s (body frame, along the heading); a plant clamps "
                        "it to the vehicle's limit, |v| <= vehicle.v_max of the mission.")
    w_rad_s: float = spec("Turn-rate command, rad/s (CCW positive); a plant clamps it to "
                          "|w| <= 2 v_max / eta of the mission.")
    vx_m_s: float = spec("World-frame velocity of the vehicle centre, east component, m/s.")
    vy_m_s: float = spec("World-frame velocity of the vehicle centre, north component, m/s.")
    pose_seq: int = spec("seq of the Pose this command was computed from, -1 if none.", lo=-1, hi=UINT64_MAX)
    pose_stamp_ns: int = spec("stamp_ns of that Pose, ns, -1 if none.", lo=-1, hi=INT64_MAX)
    tick: int = spec(TICK_DOC, lo=0, hi=UINT64_MAX)
    hold: bool = spec("True: zero command because the pose is stale/missing or the controller is stopping.")


# Per-vehicle tuples for up to MAX_VEHICLES vehicles (about 10 bytes per vehicle each).
# Version 2: the safety layer's fields. Version 3: the lag it assumed (raised live for rover links).
@message("ControllerStatus", version=3, max_payload=BATCH_MAX_PAYLOAD)
class ControllerStatus(Message):
    """Per-tick summary published by the controller."""

    UPGRADES: ClassVar[dict[int, Any]] = {
        1: lambda m: m.update(  # recorded before the layer
            safety_filter=False, safety_modified=[], safety_braking=[], safety_exposed=[], interventions=[],
            safety_lag_s=-1.0),
        2: lambda m: m.update(safety_lag_s=-1.0),  # recorded before the layer's lag was reported
    }

    seq: int = _seq()
    stamp_ns: int = _stamp()
    tick: int = spec(TICK_DOC, lo=0, hi=UINT64_MAX)
    subsystem: int = spec("Active subsystem p (1-based, 1..n_subsystems).", lo=1, hi=INT64_MAX)
    n_subsystems: int = spec("Number of subsystems (landmarks + target).", lo=1, hi=INT64_MAX)
    lyapunov: tuple[float, ...] = spec("Every L_p at this tick, p = 1..n_subsystems.")
    centroid_x_m: float = spec("Swarm centroid, east, m.")
    centroid_y_m: float = spec("Swarm centroid, north, m.")
    distance_to_target_m: float = spec("Distance from the centroid to the target centre, m.", lo=0.0)
    lateness_ns: int = spec("Tick start minus its scheduled time, ns.", lo=INT64_MIN, hi=INT64_MAX)
    compute_ns: int = spec("Time spent computing this tick, ns.", lo=0, hi=INT64_MAX)
    missed_ticks: int = spec("Total ticks skipped so far.", lo=0, hi=UINT64_MAX)
    pose_age_ns: tuple[int, ...] = spec("Age of the latest pose per vehicle in mission order, ns, -1 = never seen.",
                                        lo=-1, hi=INT64_MAX, max_items=MAX_VEHICLES)
    stale: tuple[str, ...] = spec("Ids of vehicles whose pose is stale or missing.", ident=True,
                                  max_items=MAX_VEHICLES)
    switch_times_s: tuple[float, ...] = spec("Mission times of the subsystem switches so far, s.", lo=0.0)
    stalled: bool = spec("True when the swarm has made no progress for controller.stall_time_s.")
    converged: bool = spec("True when the swarm is at rest in the target.")
    rejected: int = spec("Total payloads rejected by the controller's decoders.", lo=0, hi=UINT64_MAX)
    mission_id: str = spec("Mission this status belongs to.")
    safety_filter: bool = spec("True: the safety layer filtered this tick's commands; False: the "
                               "controller runs without it (--no-safety-filter, set at start).",
                               default=False)
    safety_modified: tuple[str, ...] = spec(
        "Ids of vehicles whose command the safety layer changed at this tick (the law's near-miss).",
        ident=True, max_items=MAX_VEHICLES, default=())
    safety_braking: tuple[str, ...] = spec(
        "Ids of vehicles braking because the safety layer found no safe command at this tick.",
        ident=True, max_items=MAX_VEHICLES, default=())
    safety_exposed: tuple[str, ...] = spec(
        "Ids of vehicles whose command is not certified against a neighbour that misses this "
        "tick's command (a partial link loss) at this tick.", ident=True, max_items=MAX_VEHICLES,
        default=())
    interventions: tuple[int, ...] = spec(
        "Ticks at which the safety layer changed each vehicle's command so far (modified or "
        "braking), in mission order; empty without the layer.", lo=0, hi=UINT64_MAX,
        max_items=MAX_VEHICLES, default=())
    safety_lag_s: float = spec(
        "The lag the safety layer assumed at this tick, s: the scenario's safety.lag_s plus the "
        "slowest rover link's delay as learnt live; -1 without the layer (or recorded before "
        "version 3).", lo=-1.0, hi=20.0, default=-1.0)

    def check(self) -> str | None:
        if self.subsystem > self.n_subsystems:
            return f"field 'subsystem': {self.subsystem} exceeds n_subsystems {self.n_subsystems}"
        if len(self.lyapunov) not in (0, self.n_subsystems):
            return f"field 'lyapunov': {len(self.lyapunov)} values, expected n_subsystems = {self.n_subsystems}"
        return None


@message("Mission", version=1, max_payload=1024 * 1024)
class Mission(Message):
    """The mission being run: its id and the full scenario (late joiners query it)."""

    seq: int = _seq()
    stamp_ns: int = _stamp()
    mission_id: str = spec("Mission identifier.")
    scenario: dict[str, Any] = spec("interfaces.scenario.scenario_to_dict output; validated by scenario_from_dict.")

    def check(self) -> str | None:
        try:
            scenario_from_dict(self.scenario)
        except ScenarioError as exc:
            return f"field 'scenario': {exc}"
        return None


@message("Impairment", version=2)
class Impairment(Message):
    """Impairment levels of the live pose path and the paper's measurement noise."""

    seq: int = _seq()
    stamp_ns: int = _stamp()
    xi: float = spec("Paper noise level xi, dimensionless, in [0, 1].", lo=0.0, hi=1.0)
    xi_seed: int = spec("Seed of the xi noise generator.", lo=0, hi=UINT64_MAX)
    pos_sigma_m: float = spec("Std-dev of Gaussian position noise added to each pose, m.", lo=0.0)
    heading_sigma_rad: float = spec("Std-dev of Gaussian heading noise, rad.", lo=0.0)
    delay_ms: float = spec("Fixed delay added to each pose, ms.", lo=0.0)
    jitter_ms: float = spec("Std-dev of random extra delay, ms.", lo=0.0)
    drop_prob: float = spec("Probability of dropping each pose, in [0, 1].", lo=0.0, hi=1.0)
    seed: int = spec("Seed of the impairment random generator.", lo=0, hi=UINT64_MAX)
    mission_id: str = spec("Mission these levels are in force for (the mission service's id); empty in "
                           "a request. A controller takes levels only of its own mission.", default="")

    @property
    def pose_path_impaired(self) -> bool:
        """True when poses must go through the mission's relay (noise, delay, jitter or drops);
        otherwise the controller takes the plant's poses directly and nothing is relayed."""
        return (self.pos_sigma_m > 0.0 or self.heading_sigma_rad > 0.0 or self.delay_ms > 0.0
                or self.jitter_ms > 0.0 or self.drop_prob > 0.0)


@message("MissionStatus", version=1)
class MissionStatus(Message):
    """Progress and outcome of the mission."""

    seq: int = _seq()
    stamp_ns: int = _stamp()
    mission_id: str = spec("Mission identifier.")
    state: str = spec("Mission state.", choices=MISSION_STATES)
    reason: str = spec("Why the mission is in this state (free text, may be empty).")
    landmark_index: int = spec("Active subsystem k (1-based, 1..n_landmarks + 1; n_landmarks + 1 = target).",
                               lo=1, hi=INT64_MAX)
    n_landmarks: int = spec("Number of landmarks m, excluding the target.", lo=0, hi=INT64_MAX)
    distance_to_target_m: float = spec("Distance from the centroid to the target centre, m.", lo=0.0)
    min_separation_m: float = spec("Smallest centre-to-centre distance between vehicles so far, m; "
                                   "-1 with fewer than two vehicles.", lo=-1.0)
    collisions: int = spec("Number of collisions so far.", lo=0, hi=UINT64_MAX)
    stalled: bool = spec("True when the swarm has stalled.")
    elapsed_s: float = spec("Mission time elapsed, s (system clock domain).", lo=0.0)

    def check(self) -> str | None:
        if self.landmark_index > self.n_landmarks + 1:
            return f"field 'landmark_index': {self.landmark_index} exceeds n_landmarks + 1 = {self.n_landmarks + 1}"
        return None


@message("Clock", version=2)
class Clock(Message):
    """Simulated clock, published by a simulating plant; stamp_ns is the simulated time."""

    seq: int = _seq()
    stamp_ns: int = _stamp()
    speedup: float = spec("Simulated seconds per wall second (> 0).", lo=0.0, lo_open=True)
    paused: bool = spec("True while simulated time is frozen.")
    instance: str = spec("Instance of the plant publishing it, as in its liveliness token "
                         "alive/plant/<instance>: receivers follow one plant's clock.", default="")


@message("Health", version=2)
class Health(Message):
    """Periodic health report of one service instance."""

    seq: int = _seq()
    stamp_ns: int = _stamp()
    service: str = spec("Service name (letters, digits, '_', '.', '-').", ident=True)
    instance: str = spec("Instance name (letters, digits, '_', '.', '-').", ident=True)
    state: str = spec("Service state.", choices=HEALTH_STATES)
    received: int = spec("Payloads received so far.", lo=0, hi=UINT64_MAX)
    rejected: int = spec("Payloads rejected so far.", lo=0, hi=UINT64_MAX)
    rejected_by_reason: dict[str, int] = spec("Rejections per reason key.", lo=0, hi=UINT64_MAX, max_items=256)
    rate_hz: float = spec("Main loop or message rate, Hz.", lo=0.0)
    detail: str = spec("Free text.")
    progress: int = spec("Iterations of the service's main loop (tick, physics step, judge loop...): "
                         "only a working loop advances it; 0 = the service does not report progress "
                         "(a launcher's watchdog restarts a service whose progress stops).",
                         lo=0, hi=UINT64_MAX, default=0)


@message("LinkHealth", version=3)
class LinkHealth(Message):
    """State of the MAVLink link to one vehicle (published by the MAVLink bridge)."""

    POSE_TIMES: ClassVar[tuple[str, ...]] = ("timesync", "receipt")

    seq: int = _seq()
    stamp_ns: int = _stamp()
    vehicle_id: str = _vid()
    connected: bool = spec("True while heartbeats arrive within the timeout.")
    heartbeat_age_s: float = spec("Seconds since the last heartbeat, -1 if never.", lo=-1.0)
    mode: str = spec("Flight mode name reported by the autopilot (e.g. GUIDED).")
    armed: bool = spec("True when the vehicle is armed.")
    system_id: int = spec("MAVLink system id of the vehicle.", lo=0, hi=255)
    # (defaults: what a link that knows nothing yet reports)
    guid_timeout_s: float = spec("GUID_TIMEOUT the vehicle confirmed (PARAM_VALUE), s: the longest it "
                                 "drives on its last target without a new one (its blind time); -1 "
                                 "unknown.", lo=-1.0, default=-1.0)
    pose_time: str = spec("How the bridge stamps this vehicle's poses: 'timesync' (the autopilot's "
                          "time_boot_ms mapped by TIMESYNC: the true age) or 'receipt' (time of "
                          "receipt: the link delay is missing from the age).",
                          choices=POSE_TIMES, default="receipt")
    timesync_rtt_s: float = spec("Round trip of the TIMESYNC exchange the mapping rests on, s (stamps "
                                 "are within half of it); -1 when not synchronised.", lo=-1.0, default=-1.0)
    reboots: int = spec("Autopilot reboots seen since the bridge started (time_boot_ms went back).",
                        lo=0, hi=UINT64_MAX, default=0)
    rearm_after_reboot: bool = spec("True when the bridge re-enters GUIDED and re-arms this vehicle "
                                    "after a reboot (lbcs bridge --rearm-after-reboot).", default=False)
    instance: str = spec("Instance of the bridge publishing it, as in its liveliness token "
                         "alive/bridge/<instance>: only the bridge that serves the vehicle is believed.",
                         default="")


# Version 2: the safety layer's fields.
@message("MissionOutcome", version=2, max_payload=8 * 1024 * 1024)
class MissionOutcome(Message):
    """How the mission ended, judged from what the vehicles reported (published once it has)."""

    UPGRADES: ClassVar[dict[int, Any]] = {1: lambda m: m.update(safety_filter="unknown", interventions=[])}

    seq: int = _seq()
    stamp_ns: int = _stamp()
    mission_id: str = spec("Mission identifier.")
    state: str = spec("Final state (never 'running').", choices=MISSION_STATES[1:])
    reason: str = spec("Why it ended so; names the vehicle when one vehicle decided it.")
    elapsed_s: float = spec("Mission time at the end, s (system clock domain).", lo=0.0)
    vehicle_ids: tuple[str, ...] = spec("Vehicles in mission order.", ident=True, max_items=MAX_VEHICLES)
    distance_to_target_m: tuple[float, ...] = spec(
        "Each vehicle's last reported distance to the target centre, m, in mission order; -1 if it "
        "never reported.", lo=-1.0, max_items=MAX_VEHICLES)
    arrival_radius_m: float = spec("Radius around the target centre every vehicle must be within: "
                                   "target radius plus the formation's spread, m.", lo=0.0)
    centroid_distance_m: float = spec("Distance from the reported centroid to the target centre, m; "
                                      "-1 if unknown.", lo=-1.0)
    min_separation_m: float = spec("Smallest centre-to-centre distance seen, m; -1 if unknown.", lo=-1.0)
    collisions: int = spec("Number of collisions.", lo=0, hi=UINT64_MAX)
    restarts: int = spec("Restarts of this mission service that carried its statistics over (0 for "
                         "the first instance; see docs/summaries.md).",
                         lo=0, hi=UINT64_MAX)
    safety_filter: str = spec("Whether the controller ran the safety layer, as its statuses said: "
                              "'on', 'off' (--no-safety-filter), 'mixed' (a restarted controller "
                              "changed it) or 'unknown' (no status seen).",
                              choices=("on", "off", "mixed", "unknown"), default="unknown")
    interventions: tuple[int, ...] = spec(
        "Ticks at which the safety layer changed each vehicle's command, in mission order (summed "
        "over controller restarts); empty if the layer never ran.", lo=0, hi=UINT64_MAX,
        max_items=MAX_VEHICLES, default=())

    def check(self) -> str | None:
        if len(self.distance_to_target_m) != len(self.vehicle_ids):
            return (f"field 'distance_to_target_m': {len(self.distance_to_target_m)} values for "
                    f"{len(self.vehicle_ids)} vehicle_ids")
        if self.interventions and len(self.interventions) != len(self.vehicle_ids):
            return (f"field 'interventions': {len(self.interventions)} values for "
                    f"{len(self.vehicle_ids)} vehicle_ids")
        return None


@message("ParamChange", version=1, max_payload=8 * 1024 * 1024)
class ParamChange(Message):
    """A run-time change of one controller parameter (``lbcs param set``): the request (a query
    on ``controller/param/set``), the controller's answer to it, and, once applied, the record
    the controller puts on ``controller/param`` (what ``lbcs rerun`` replays)."""

    seq: int = _seq()
    stamp_ns: int = _stamp()
    mission_id: str = spec("Mission the change belongs to; empty in a request (the running mission).")
    name: str = spec("Parameter as SECTION.KEY of a scenario file, e.g. controller.beta.", ident=True)
    value_json: str = spec("The value as JSON text, as a scenario file would give it (number, string, "
                           "boolean, or a list for per-vehicle and per-pair values).",
                           max_len=8 * 1024 * 1024 - 1024)
    applied: bool = spec("Answer and record: True when applied from from_tick on; False: rejected "
                         "(reason says why). Ignored in a request.")
    reason: str = spec("Why the change was rejected (names the field and the value); empty otherwise.",
                       max_len=4096)
    from_tick: int = spec("Controller tick from which the value acts (applied before that tick is "
                          "computed); -1 in a request or a rejection.", lo=-1, hi=INT64_MAX)
    from_stamp_ns: int = spec("Scheduled time of from_tick, ns (system clock domain); -1 in a request "
                              "or a rejection.", lo=-1, hi=INT64_MAX)


@message("ParamValues", version=1, max_payload=8 * 1024 * 1024)
class ParamValues(Message):
    """The controller's run-time parameters now in force (the answer to ``lbcs param get``)."""

    seq: int = _seq()
    stamp_ns: int = _stamp()
    mission_id: str = spec("Mission identifier.")
    tick: int = spec("Ticks computed so far (the next tick's number is at least this).", lo=0, hi=UINT64_MAX)
    values: dict[str, Any] = spec("Every parameter that can change at run time, SECTION.KEY -> value "
                                  "as a scenario file gives it.")
    changes: int = spec("Run-time changes applied so far.", lo=0, hi=UINT64_MAX)




def _lengths_problem(msg: Any, names: tuple[str, ...]) -> str | None:
    n = len(msg.vehicle_ids)
    for name in names:
        k = len(getattr(msg, name))
        if k != n:
            return f"field '{name}': {k} values for {n} vehicle_ids"
    return None


@message("PoseBatch", version=1, max_payload=BATCH_MAX_PAYLOAD)
class PoseBatch(Message):
    """Poses of many vehicles (one plant, or a relay) in one message: ids once, then arrays.

    Entry i is the same pose a per-vehicle Pose of vehicle_ids[i] would carry, with its own
    pose_seq and pose_stamp_ns (what a Command names); seq and stamp_ns are the batch's."""

    seq: int = _seq()
    stamp_ns: int = spec("Time the batch was published, ns, system clock domain; no pose in it is "
                         "stamped later.", lo=0, hi=INT64_MAX)
    vehicle_ids: tuple[str, ...] = _batch_ids()
    pose_seq: np.ndarray = array_spec("Per-vehicle pose sequence number (the seq a per-vehicle Pose "
                                      "of this vehicle would carry), int64.", "int64", lo=0, hi=INT64_MAX)
    pose_stamp_ns: np.ndarray = array_spec("Time of each pose, ns, int64.", "int64", lo=0, hi=INT64_MAX)
    x_m: np.ndarray = array_spec("Position east of the world origin, m, float64.", "float64",
                                 lo=-POSITION_LIMIT_M, hi=POSITION_LIMIT_M)
    y_m: np.ndarray = array_spec("Position north of the world origin, m, float64.", "float64",
                                 lo=-POSITION_LIMIT_M, hi=POSITION_LIMIT_M)
    theta_rad: np.ndarray = array_spec("Heading, rad, counter-clockwise from +x, float64.", "float64",
                                       lo=-HEADING_LIMIT_RAD, hi=HEADING_LIMIT_RAD)
    v_m_s: np.ndarray = array_spec("Forward speed at the pose's time (as Pose.v_m_s), m/s, float64.", "float64")
    w_rad_s: np.ndarray = array_spec("Turn rate at the pose's time (as Pose.w_rad_s), rad/s, float64.", "float64")

    def check(self) -> str | None:
        problem = _lengths_problem(self, self.ARRAYS)
        if problem is None and len(self.pose_stamp_ns) and int(self.pose_stamp_ns.max()) > self.stamp_ns:
            i = int(np.argmax(self.pose_stamp_ns))
            problem = (f"field 'pose_stamp_ns[{i}]': {int(self.pose_stamp_ns[i])} is after the batch's "
                       f"stamp_ns {self.stamp_ns}")
        return problem


@message("CommandBatch", version=1, max_payload=BATCH_MAX_PAYLOAD)
class CommandBatch(Message):
    """Velocity commands of one controller tick for many vehicles: ids once, then arrays.

    Entry i means what a per-vehicle Command of vehicle_ids[i] at this tick would."""

    seq: int = _seq()
    stamp_ns: int = _stamp()
    tick: int = spec(TICK_DOC, lo=0, hi=UINT64_MAX)
    vehicle_ids: tuple[str, ...] = _batch_ids()
    v_m_s: np.ndarray = array_spec("Forward speed command, m/s, float64 (as Command.v_m_s).", "float64")
    w_rad_s: np.ndarray = array_spec("Turn-rate command, rad/s, float64 (as Command.w_rad_s).", "float64")
    vx_m_s: np.ndarray = array_spec("World-frame velocity of the centre, east, m/s, float64.", "float64")
    vy_m_s: np.ndarray = array_spec("World-frame velocity of the centre, north, m/s, float64.", "float64")
    pose_seq: np.ndarray = array_spec("pose seq each command was computed from, -1 if none, int64.",
                                      "int64", lo=-1, hi=INT64_MAX)
    pose_stamp_ns: np.ndarray = array_spec("stamp of that pose, ns, -1 if none, int64.", "int64",
                                           lo=-1, hi=INT64_MAX)
    hold: np.ndarray = array_spec("True: zero command (stale or missing pose, or stopping); one byte "
                                  "per vehicle, 0 or 1.", "bool")

    def check(self) -> str | None:
        return _lengths_problem(self, self.ARRAYS)


# Every message declared above, in declaration order (the codec, the schemas and the recorder
# iterate this).
MESSAGE_TYPES: tuple[type[Message], ...] = tuple(
    v for v in tuple(globals().values()) if isinstance(v, type) and issubclass(v, Message) and v is not Message)
MESSAGE_TYPES_BY_NAME: dict[str, type[Message]] = {cls.TYPE_NAME: cls for cls in MESSAGE_TYPES}
