"""The summary of one run: :class:`RunSummary`, built once for ``lbcs sim``, ``lbcs report`` and
the sweep; its JSON form (:meth:`RunSummary.to_json`) is documented field by field in
``docs/tools.md`` (*Run summaries*).

A summary is also a read-only mapping of its JSON field names (``summary["converged"]``,
``set(summary)``), so a reader of the JSON and a reader of the object use the same names.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from sim_plant.analysis.metrics import RunningMetrics


def json_safe(value: Any) -> Any:
    """Plain JSON data: numpy scalars and arrays unwrapped, NaN and inf as None."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist"):  # numpy scalar or array
        return json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@dataclass(frozen=True)
class RunSummary(Mapping[str, Any]):
    """What a run did (lengths in m, times in s of mission time, angles in rad)."""

    scenario: str
    form: str
    switching: str
    xi: float
    n: int
    converged: bool
    t_converged: float | None
    stop_reason: str
    stalled: bool
    final_subsystem: int
    landmarks_visited: bool
    final_centroid_error: float
    arrived: bool
    arrival_reason: str
    arrival_radius_m: float
    vehicle_distance_to_target_m: dict[str, float]
    min_separation: float
    protective_radius: float
    collision_free: bool
    min_obstacle_clearance: float | None
    landmark_closest_approach: list[float]
    target_closest_approach: float
    switch_times: list[float]
    switch_reasons: list[str]
    lyapunov_monotone: bool
    lyapunov_violations: int
    lyapunov_max_rel_increase: float
    max_speed: float
    max_turn_rate: float
    turn_rate_bound: float
    max_steering_angle: float
    phi_max: float
    steering_limit_exceeded_fraction: float
    t_end: float
    steps: int
    wall_time_s: float
    safety_filter: bool | None  # the safety layer ran (None: not known, e.g. an old recording)
    safety_interventions: dict[str, int] | None  # per vehicle: steps/ticks it changed the command
    safety_braking: dict[str, int] | None  # per vehicle: of which braking, no safe command

    def __getitem__(self, key: str) -> Any:
        if key not in self._names():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    @classmethod
    def _names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def to_json(self) -> dict[str, Any]:
        """The documented JSON form: plain data, NaN and inf as null."""
        return json_safe({name: getattr(self, name) for name in self._names()})


@dataclass(frozen=True)
class RecordedRunSummary(RunSummary):
    """``lbcs report``: a :class:`RunSummary` plus what only a recording has."""

    applied_speeds: dict[str, Any] | None  # None: no plant poses with speeds recorded
    controller_timing: dict[str, Any]
    partial: bool = False  # the recording began mid-mission: figures cover the recorded part only
    recording_starts_s: float = 0.0  # mission time of the first recorded pose


@dataclass(frozen=True)
class RunOutcome:
    """How a run ended, as its producer (simulator or recording) knows it."""

    form: str
    switching: str
    xi: float
    t_converged: float | None
    stop_reason: str
    stalled: bool
    final_subsystem: int
    switch_times: list[float]
    switch_reasons: list[str]
    t_end: float
    steps: int
    wall_time_s: float
    safety_filter: bool | None = False  # None: not known
    interventions: list[int] | None = None  # per vehicle in mission order; None: layer off/unknown
    braking: list[int] | None = None


def summarize_run(scenario: Any, metrics: "RunningMetrics", final_poses: np.ndarray, final_centroid: np.ndarray,
                  outcome: RunOutcome) -> RunSummary:
    """The summary of a run of ``scenario``: the accumulated ``metrics``, where the vehicles ended
    (``final_poses`` (n, 3), judged for arrival as the mission judges it) and the ``outcome``."""
    return RunSummary(**run_summary_fields(scenario, metrics, final_poses, final_centroid, outcome))


def run_summary_fields(scenario: Any, metrics: "RunningMetrics", final_poses: np.ndarray,
                       final_centroid: np.ndarray, outcome: RunOutcome,
                       arrival_radius_m: float | None = None) -> dict[str, Any]:
    """The keyword arguments of :class:`RunSummary` (for a subclass adding its own).
    ``arrival_radius_m``: the radius the run was judged with (a live mission's, after run-time
    parameter changes); default: the scenario's."""
    from sim_plant.analysis.arrival import judge_arrival, scenario_arrival_radius_m  # numba: only when summarizing

    geo, target = scenario.geometry, scenario.target
    radius = scenario_arrival_radius_m(scenario) if arrival_radius_m is None else arrival_radius_m
    arrival = judge_arrival(final_poses[:, :2], target, radius, scenario.vehicle_ids)
    return dict(
        scenario=scenario.name, form=outcome.form, switching=outcome.switching, xi=float(outcome.xi),
        n=scenario.n, converged=outcome.t_converged is not None, t_converged=outcome.t_converged,
        stop_reason=outcome.stop_reason, stalled=bool(outcome.stalled),
        final_subsystem=int(outcome.final_subsystem),
        landmarks_visited=int(outcome.final_subsystem) == scenario.waypoints.shape[0],
        final_centroid_error=float(np.hypot(*(final_centroid - target[:2]))),
        arrived=arrival.arrived, arrival_reason=arrival.reason, arrival_radius_m=arrival.arrival_radius_m,
        vehicle_distance_to_target_m=dict(zip(scenario.vehicle_ids, arrival.distance_to_target_m)),
        min_separation=metrics.min_separation, protective_radius=geo.r_v,
        collision_free=metrics.min_separation >= 2.0 * geo.r_v and metrics.min_obstacle_clearance >= geo.r_v,
        min_obstacle_clearance=(None if math.isinf(metrics.min_obstacle_clearance)
                                else metrics.min_obstacle_clearance),
        landmark_closest_approach=metrics.landmark_closest[:-1],
        target_closest_approach=metrics.landmark_closest[-1],
        switch_times=list(outcome.switch_times), switch_reasons=list(outcome.switch_reasons),
        lyapunov_monotone=metrics.lyapunov_violations == 0,
        lyapunov_violations=metrics.lyapunov_violations,
        lyapunov_max_rel_increase=metrics.lyapunov_max_rel_increase,
        max_speed=metrics.max_speed, max_turn_rate=metrics.max_turn_rate, turn_rate_bound=geo.w_max,
        max_steering_angle=metrics.max_steering_angle, phi_max=geo.phi_max,
        steering_limit_exceeded_fraction=metrics.steering_exceeded_fraction,
        t_end=float(outcome.t_end), steps=int(outcome.steps), wall_time_s=float(outcome.wall_time_s),
        safety_filter=outcome.safety_filter,
        safety_interventions=_per_vehicle(scenario.vehicle_ids, outcome.interventions),
        safety_braking=_per_vehicle(scenario.vehicle_ids, outcome.braking),
    )


def _per_vehicle(ids: tuple[str, ...], counts: list[int] | None) -> dict[str, int] | None:
    if counts is None or len(counts) != len(ids):
        return None
    return {vid: int(c) for vid, c in zip(ids, counts)}


@dataclass(frozen=True)
class LiveRunSummary:
    """``lbcs up --json``: how a live mission ended, as the launcher saw it on the bus (a live
    run has no trajectory here: ``lbcs report`` on its recording gives the :class:`RunSummary`).
    None: not known (no status, outcome or controller status received)."""

    state: str  # the mission's outcome: succeeded, failed or aborted (stopped before it reached one)
    reason: str
    mission_id: str | None
    mission_time_s: float | None
    wall_time_s: float
    speedup_asked: float | None  # None: not on simulated time
    speedup_achieved: float | None
    landmark_index: int | None
    min_separation_m: float | None
    collisions: int | None
    missed_ticks: int | None
    arrival_radius_m: float | None
    centroid_distance_m: float | None
    vehicle_distance_to_target_m: dict[str, float] | None
    restarts: list[dict[str, Any]]
    recordings: list[str]
    log_dir: str
    ended_by: str | None = None  # mission (its own outcome), launcher (reason says why), interrupt
    mission_restarts: int | None = None  # the outcome's restarts: mission restarts that resumed its state
    carried_over: list[str] | None = None  # statistics a restarted service carried over
    foreign_missions: dict[str, int] | None = None  # messages of other missions/runs seen on the prefix
    safety_filter: bool | None = None  # the controller ran the safety layer (None: no status seen)
    safety_interventions: dict[str, int] | None = None  # per vehicle: ticks it changed the command

    def to_json(self) -> dict[str, Any]:
        """The documented JSON form: plain data, NaN and inf as null."""
        return json_safe({f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "LiveRunSummary":
        """From the JSON form; a missing field is None (an empty list for restarts, recordings)."""
        values = {f.name: data.get(f.name) for f in fields(cls)}
        values["restarts"] = list(values["restarts"] or [])
        values["recordings"] = list(values["recordings"] or [])
        values["state"] = values["state"] or ""
        values["reason"] = values["reason"] or ""
        return cls(**values)  # type: ignore[arg-type]  # the JSON form is checked by its readers
