"""``lbcs plot`` and ``lbcs report``: the figures and JSON summary of ``lbcs sim``, from a recording.

    lbcs plot FILE --out DIR [--prefix P]      trajectory.png, separation.png, lyapunov.png, speeds.png
    lbcs report FILE [--json OUT] [--prefix P] the summary (same keys as lbcs sim --json)

Works on a live session's MCAP (``lbcs record``) and on a simulation exported with
:func:`services.tools.sim_export.write_sim_mcap`: a :class:`sim_plant.simulate.SimLog` is rebuilt with
one sample per ControllerStatus (controller tick): the true poses (``plant/*/pose``; the
controller's ``vehicle/*/pose`` if no plant poses were recorded) latest at the tick's stamp, the
tick's commands, every L_p, the active subsystem and the true centroid. The summary figures
are accumulated with :class:`sim_plant.analysis.metrics.RunningMetrics` over those samples (the offline
simulator takes them at every integration step, so a live min-separation is sampled at the tick
rate). The speeds the plant applied (``Pose.v_m_s`` / ``w_rad_s`` of the plant poses: the
command each vehicle was executing) are kept beside the commanded ones: ``speeds.png`` draws
both and the summary's ``applied_speeds`` says how long each vehicle was held at v = 0 while
commanded to move. ``controller_timing`` gives the recorded lateness, compute time and pose age,
or "not measured" for an exported simulation (whose ControllerStatus carries placeholders).
A cut or damaged recording is read from its intact part, with a warning saying what was lost.
Exit codes: 0 ok (report: converged), 1 report: not converged, 2 bad input.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

if TYPE_CHECKING:  # pragma: no cover
    from sim_plant.analysis.summary import RecordedRunSummary

ADD_ARGUMENTS_TAKES_NAME = True
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE


class AnalysisError(Exception):
    pass


def add_arguments(parser: argparse.ArgumentParser, name: str = "report") -> None:
    parser.add_argument("file", metavar="FILE", help="MCAP recording (live or exported simulation)")
    parser.add_argument("--prefix", default=None, help="key prefix (default: the recording's, else lbcs/default)")
    if name == "plot":
        parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                            help="directory for trajectory.png, separation.png, lyapunov.png and speeds.png (created "
                                 "if missing; run-time parameter and impairment changes are marked)")
        parser.epilog = "example:  lbcs plot session.mcap --out figs"
    else:
        parser.add_argument("--json", type=Path, default=None, metavar="FILE",
                            help="also write the JSON summary to this file (default: none)")
        parser.epilog = "examples:  lbcs report session.mcap   |   lbcs report session.mcap --json summary.json --quiet"
        parser.add_argument("--quiet", action="store_true", help="no summary text")


NOT_MEASURED = "not measured"


@dataclass
class Loaded:
    """A recording rebuilt as a simulation log, with the applied speeds beside the commanded ones."""

    log: Any  # sim_plant.simulate.SimLog: v, w = the commanded speeds
    scenario: Any
    summary: "RecordedRunSummary"
    applied_v: Any  # (K, n) Pose.v_m_s of the plant pose at each tick
    applied_w: Any
    start: dict[str, Any]  # recording_start(): does the recording hold the whole mission
    markers: list = field(default_factory=list)  # sim_plant.analysis.plots.Marker: run-time changes


def load_recording(path: str | Path, prefix: str | None = None) -> Loaded:
    """The recording rebuilt: log (commanded speeds), scenario, summary, applied speeds."""
    import numpy as np

    from interfaces.codec import try_decode
    from interfaces.keys import DEFAULT_PREFIX, Keys
    from interfaces.recording import read_messages, read_metadata
    from interfaces.batches import commands_of, poses_of
    from interfaces.messages import (
        Command, CommandBatch, ControllerStatus, Impairment, Mission, MissionOutcome, MissionStatus, ParamChange,
        Pose, PoseBatch,
    )
    from interfaces.scenario import ScenarioError, scenario_from_dict
    from sim_plant.simulate import SimLog

    meta = read_metadata(path)
    if prefix is None:
        prefix = meta.get("lbcs.recording", {}).get("prefix") or DEFAULT_PREFIX
    keys = Keys(prefix)
    missions: dict[str, Any] = {}
    plant: dict[str, list] = {}
    seen: dict[str, list] = {}
    cmds: dict[int, dict[str, Any]] = {}
    status: list = []
    impair: list = []
    mstatus: list = []
    changes: list = []
    outcomes: list = []
    t_first = t_last = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for m in read_messages(path, keys.everything):
            t_first = m.log_time_ns if t_first is None else t_first
            t_last = m.log_time_ns
            cls = keys.message_type_for_key(m.key)
            if cls not in (Mission, Pose, Command, ControllerStatus, Impairment, MissionStatus, PoseBatch,
                           CommandBatch, ParamChange, MissionOutcome):
                continue
            if cls is ParamChange and m.key != keys.param:
                continue  # requests and answers: only the controller's record of what it applied
            msg = try_decode(cls, m.payload).msg
            if msg is None:
                continue
            if cls is PoseBatch:  # swarm-wide: the same poses, one message per instant
                table = plant if m.key.startswith(keys.prefix + "/plant/") else seen
                for pose in poses_of(msg):
                    table.setdefault(pose.vehicle_id, []).append(pose)
            elif cls is CommandBatch:
                for c in commands_of(msg):
                    cmds.setdefault(c.tick, {}).setdefault(c.vehicle_id, c)
            elif cls is Mission:
                missions.setdefault(msg.mission_id, msg)
            elif cls is Pose:
                table = plant if m.key.startswith(keys.prefix + "/plant/") else seen
                table.setdefault(msg.vehicle_id, []).append(msg)
            elif cls is Command:
                cmds.setdefault(msg.tick, {}).setdefault(msg.vehicle_id, msg)
            elif cls is ControllerStatus:
                status.append(msg)
            elif cls is Impairment:
                impair.append(msg)
            elif cls is MissionStatus:
                mstatus.append(msg)
            elif cls is ParamChange:
                changes.append(msg)
            elif cls is MissionOutcome:
                outcomes.append(msg)
    for warned in caught[-1:]:
        print(f"warning: {warned.message}", file=sys.stderr)
    mission = _main_mission(missions, status)
    if mission is None:
        raise AnalysisError(f"{path}: no Mission message on {keys.mission}")
    try:
        scenario = scenario_from_dict(mission.scenario)
    except ScenarioError as exc:
        raise AnalysisError(f"{path}: mission scenario rejected: {exc}") from None
    if mission_id_filter := mission.mission_id:
        status = [s for s in status if s.mission_id == mission_id_filter]
        changes = [c for c in changes if c.mission_id == mission_id_filter and c.applied]
        outcomes = [o for o in outcomes if o.mission_id == mission_id_filter]
    if not status:
        raise AnalysisError(f"{path}: no ControllerStatus on {keys.controller_status} for mission {mission.mission_id}")
    source = plant if plant else seen
    ids = scenario.vehicle_ids
    missing = [v for v in ids if v not in source]
    if missing:
        raise AnalysisError(f"{path}: no poses recorded for vehicle(s) {', '.join(missing)}")
    tables = {}
    for vid in ids:
        ps = sorted(source[vid], key=lambda p: p.stamp_ns)
        tables[vid] = ([p.stamp_ns for p in ps], ps)
    status.sort(key=lambda s: s.stamp_ns)
    # drop status messages before every vehicle has a pose
    first_pose = max(tables[v][0][0] for v in ids)
    status = [s for s in status if s.stamp_ns >= first_pose and len(s.lyapunov) == s.n_subsystems]
    if not status:
        raise AnalysisError(f"{path}: no controller tick with every pose known")
    n, m1 = len(ids), status[0].n_subsystems
    K = len(status)
    t = np.empty(K)
    poses = np.empty((K, n, 3))
    v = np.zeros((K, n))
    w = np.zeros((K, n))
    av = np.zeros((K, n))
    aw = np.zeros((K, n))
    lyap = np.empty((K, m1))
    p = np.empty(K, dtype=np.int64)
    for k, s in enumerate(status):
        t[k] = (s.stamp_ns - mission.stamp_ns) * 1e-9
        group = cmds.get(s.tick, {})
        for i, vid in enumerate(ids):
            stamps, ps = tables[vid]
            j = max(bisect.bisect_right(stamps, s.stamp_ns) - 1, 0)
            pose = ps[j]
            poses[k, i] = (pose.x_m, pose.y_m, pose.theta_rad)
            av[k, i], aw[k, i] = pose.v_m_s, pose.w_rad_s
            cmd = group.get(vid)
            if cmd is not None:
                v[k, i], w[k, i] = cmd.v_m_s, cmd.w_rad_s
            else:  # no command recorded for this tick: the speed the plant applied
                v[k, i], w[k, i] = pose.v_m_s, pose.w_rad_s
        lyap[k] = s.lyapunov
        p[k] = s.subsystem
    centroid = poses[:, :, :2].mean(axis=1)
    log = SimLog(t=t, poses=poses, v=v, w=w, lyapunov=lyap, p=p, centroid=centroid)
    starts = recording_start(scenario, {vid: tables[vid][1][0] for vid in ids}, mission)
    extras = {"status": status, "impair": impair, "mstatus": mstatus, "meta": meta, "start": starts,
              "arrival_radius_m": arrival_radius(scenario, changes, outcomes),
              "span_s": 0.0 if t_first is None or t_last is None else (t_last - t_first) * 1e-9,
              "applied_v": av, "applied_w": aw}
    markers = change_markers(impair, [c for c in changes if c.mission_id in ("", mission.mission_id)],
                             mission.stamp_ns)
    return Loaded(log, scenario, summarize(log, scenario, extras), av, aw, starts, markers)


def _main_mission(missions: dict[str, Any], status: list) -> Any:
    """The mission a recording is of: the one its controller ticked for (a replay or another run
    on the same prefix may have put its own Mission there too, which is named and left out)."""
    if len(missions) <= 1:
        return next(iter(missions.values()), None)
    ticks = {mid: sum(s.mission_id == mid for s in status) for mid in missions}
    main = max(missions, key=lambda mid: ticks[mid])
    others = ", ".join(f"{mid} ({ticks[mid]} ticks)" for mid in missions if mid != main)
    print(f"warning: several missions recorded; summarising {main} ({ticks[main]} controller ticks), not "
          f"{others}", file=sys.stderr)
    return missions[main]


# A vehicle first recorded this far (m) from its initial pose had moved before the recording began.
MOVED_M = 0.5


def recording_start(scenario, first_poses: Mapping[str, Any], mission) -> dict[str, Any]:
    """Whether a recording holds the whole mission: ``partial`` when a vehicle's first recorded
    pose is away from the scenario's initial pose (the recording began mid-mission), and the
    mission time of the first recorded pose."""
    import numpy as np

    init = {vid: scenario.poses[i, :2] for i, vid in enumerate(scenario.vehicle_ids)}
    moved = {vid: float(np.hypot(p.x_m - init[vid][0], p.y_m - init[vid][1]))
             for vid, p in first_poses.items() if vid in init}
    worst = max(moved, key=lambda v: moved[v]) if moved else None
    t0 = min(p.stamp_ns for p in first_poses.values()) if first_poses else mission.stamp_ns
    return {"partial": worst is not None and moved[worst] > MOVED_M,
            "recording_starts_s": max(t0 - mission.stamp_ns, 0) * 1e-9,
            "moved_vehicle": worst, "moved_m": moved.get(worst, 0.0) if worst else 0.0}


def partial_warning(start: Mapping[str, Any]) -> str:
    """The warning a summary or a re-run of a partial recording prints ('' for a whole one)."""
    if not start.get("partial"):
        return ""
    return (f"warning: the recording starts {start['recording_starts_s']:.1f} s into the mission "
            f"({start['moved_vehicle']} already {start['moved_m']:.1f} m from its initial pose): a partial "
            f"run; every figure covers the recorded part only")


def arrival_radius(scenario, changes: list, outcomes: list) -> float:
    """The arrival radius the mission judged with: its outcome's, carried; else the scenario's
    after the controller's recorded run-time changes, computed as the mission computes it."""
    from sim_plant.analysis.arrival import scenario_arrival_radius_m
    from services.core.live_params import scenario_after

    final = [o for o in outcomes if o.state != "aborted"] or outcomes
    if final:
        return float(final[-1].arrival_radius_m)
    changed = scenario_after(scenario, [(c.name, c.value_json) for c in sorted(changes, key=lambda c: c.from_tick)])
    return scenario_arrival_radius_m(changed)


def change_markers(impairments: list, params: list, t0_ns: int) -> list:
    """The run-time changes of a recording as figure markers (mission time): every applied
    parameter change at the tick it acts from, every change of the impairment levels."""
    from services.launch.progress import impairment_text
    from sim_plant.analysis.plots import Marker

    out = []
    for c in params:
        if c.applied:
            at = c.from_stamp_ns if c.from_stamp_ns >= 0 else c.stamp_ns
            out.append(Marker((at - t0_ns) * 1e-9, "param", f"{c.name.removeprefix('controller.')} = {c.value_json}"))
    levels = ("xi", "pos_sigma_m", "heading_sigma_rad", "delay_ms", "jitter_ms", "drop_prob")
    last = None
    for imp in sorted(impairments, key=lambda i: i.stamp_ns):
        now = tuple(getattr(imp, f) for f in levels)
        if last is not None and now != last:
            out.append(Marker((imp.stamp_ns - t0_ns) * 1e-9, "impairment", impairment_text(imp) or "impairments off"))
        last = now
    return sorted(out, key=lambda m: m.t_s)


def summarize(log, scenario, extras: dict[str, Any]) -> "RecordedRunSummary":
    """The lbcs sim summary, from a rebuilt log and the recorded statuses, plus what only a
    recording has (applied speeds, controller timing)."""
    from sim_plant.analysis.summary import RecordedRunSummary, run_summary_fields

    speed_eps = 1e-3 * scenario.geometry.v_max
    metrics = _metrics(log, scenario, speed_eps)
    # Arrival is judged as the mission and `lbcs sim` judge it: from where the vehicles were.
    fields = run_summary_fields(scenario, metrics, log.poses[-1], log.centroid[-1],
                                _outcome(log, scenario, extras), arrival_radius_m=extras.get("arrival_radius_m"))
    start = extras.get("start") or {"partial": False, "recording_starts_s": 0.0}
    return RecordedRunSummary(**fields, applied_speeds=_applied_speeds(log, scenario, extras, speed_eps),
                              controller_timing=_controller_timing(extras), partial=bool(start["partial"]),
                              recording_starts_s=float(start["recording_starts_s"]))


def _metrics(log, scenario, speed_eps: float):
    """The summary figures accumulated over the ticks, as the simulator does over its steps."""
    import numpy as np

    from sim_plant.analysis.metrics import RunningMetrics

    geo = scenario.geometry
    metrics = RunningMetrics(n_landmarks=log.lyapunov.shape[1] - 1)
    prev_l, prev_p = math.nan, 0
    obstacles = np.ascontiguousarray(scenario.obstacles, dtype=float)
    for k in range(len(log.t)):
        xy = np.ascontiguousarray(log.poses[k, :, :2])
        metrics.add_state(xy, obstacles, log.centroid[k], scenario.waypoints)
        metrics.add_commands(np.ascontiguousarray(log.v[k]), np.ascontiguousarray(log.w[k]), geo.eta,
                             speed_eps, geo.phi_max)
        pk = int(log.p[k])
        lk = float(log.lyapunov[k, pk - 1])
        if pk == prev_p:
            metrics.add_lyapunov_step(prev_l, lk)
        prev_l, prev_p = lk, pk
    return metrics


def _outcome(log, scenario, extras: dict[str, Any]):
    """How the recorded run ended: convergence from the statuses, the mission's own state."""
    from sim_plant.analysis.summary import RunOutcome

    status = extras["status"]
    last = status[-1]
    t_conv = None
    conv = [s.converged for s in status]
    if conv[-1]:
        j = len(conv) - 1
        while j > 0 and conv[j - 1]:
            j -= 1
        t_conv = float(log.t[j])
    xi = extras["impair"][-1].xi if extras["impair"] else scenario.noise.xi
    mst = extras["mstatus"][-1] if extras["mstatus"] else None
    if t_conv is not None:
        stop_reason = "converged"
    elif last.stalled:
        stop_reason = "stalled"
    elif mst is not None and mst.state != "running":
        stop_reason = f"mission {mst.state}" + (f": {mst.reason}" if mst.reason else "")
    else:
        stop_reason = "end of recording"
    switch_times = [float(x) for x in last.switch_times_s]
    reasons = _recorded_switch_reasons(extras["meta"])
    if not (isinstance(reasons, list) and len(reasons) == len(switch_times)):
        reasons = ["recorded"] * len(switch_times)
    return RunOutcome(
        form=scenario.controller.form, switching=scenario.controller.switching, xi=float(xi),
        t_converged=t_conv, stop_reason=stop_reason, stalled=bool(last.stalled),
        final_subsystem=int(last.subsystem), switch_times=switch_times, switch_reasons=reasons,
        t_end=float(log.t[-1]), steps=int(len(log.t)), wall_time_s=float(extras["span_s"]),
        **_recorded_safety(status, scenario.n))


def _recorded_safety(status: list, n: int) -> dict[str, Any]:
    """Whether the controller ran the safety layer and its interventions per vehicle, from the
    recorded statuses (counts per controller instance: a restart starts again from 0)."""
    modes = {s.safety_filter for s in status}
    if modes != {True}:
        return {"safety_filter": None if len(modes) > 1 else False, "interventions": None}
    total = [0] * n
    last = [0] * n
    for s in status:
        now = list(s.interventions) if len(s.interventions) == n else last
        if any(a < b for a, b in zip(now, last)):  # a restarted controller
            total = [t + b for t, b in zip(total, last)]
        last = now
    return {"safety_filter": True, "interventions": [t + b for t, b in zip(total, last)]}


def _recorded_switch_reasons(meta: dict[str, Any]) -> Any:
    """The switch reasons an offline export keeps in its metadata (a live recording has none)."""
    sim_meta = meta.get("lbcs.recording", {}).get("sim_summary")
    if not sim_meta:
        return None
    try:
        return json.loads(sim_meta).get("switch_reasons")
    except ValueError:
        return None


def _applied_speeds(log, scenario, extras: dict[str, Any], speed_eps: float) -> dict[str, Any] | None:
    """How the applied speeds (plant poses) compare with the commanded ones."""
    import numpy as np

    av = extras.get("applied_v")
    if av is None or not av.size:
        return None
    ids = scenario.vehicle_ids or tuple(f"v{i}" for i in range(av.shape[1]))
    moving_cmd = np.abs(log.v) > speed_eps
    held = (np.abs(av) <= speed_eps) & moving_cmd
    frac = {vid: float(held[:, i].mean()) for i, vid in enumerate(ids)}
    worst: str | None = max(frac, key=lambda k: frac[k])
    if frac[worst] == 0.0:
        worst = None  # no vehicle was held: none is "most held"
    return {
        "source": "Pose.v_m_s / w_rad_s of the plant poses (what each vehicle applied or measured)",
        "mean_abs_v_applied": float(np.abs(av).mean()), "mean_abs_v_commanded": float(np.abs(log.v).mean()),
        "max_abs_v_applied": float(np.abs(av).max()),
        "held_fraction": frac, "most_held_vehicle": worst, "most_held_fraction": frac[worst] if worst else 0.0,
    }


def _controller_timing(extras: dict[str, Any]) -> dict[str, Any]:
    """Median, p99 and max of the recorded lateness, compute time and pose age (ms)."""
    import numpy as np

    status = extras["status"]
    recorded_meta = extras["meta"].get("lbcs.recording", {})
    not_measured = set(filter(None, recorded_meta.get("not_measured", "").split(",")))
    timing: dict[str, Any] = {}
    for name, values in (("lateness_ms", [s.lateness_ns * 1e-6 for s in status]),
                         ("compute_ms", [s.compute_ns * 1e-6 for s in status]),
                         ("pose_age_ms", [a * 1e-6 for s in status for a in s.pose_age_ns if a >= 0])):
        field_name = "ControllerStatus." + name.replace("_ms", "_ns")
        if field_name in not_measured or not values:
            timing[name] = NOT_MEASURED
        else:
            arr = np.asarray(values)
            timing[name] = {"median": float(np.median(arr)), "p99": float(np.percentile(arr, 99)),
                            "max": float(arr.max())}
    return timing


def format_recorded(summary: Mapping[str, Any]) -> str:
    """The lines only a recording has: applied against commanded speeds, controller timing."""
    lines = []
    a = summary.get("applied_speeds")
    if a:
        held = (f"most held: {a['most_held_vehicle']}, at v = 0 while commanded to move for "
                f"{100 * a['most_held_fraction']:.0f} % of the ticks" if a.get("most_held_vehicle")
                else "no vehicle held at v = 0 while commanded to move")
        lines.append(f"applied speeds (from the plant poses): mean |v| {a['mean_abs_v_applied']:.3f} m/s "
                     f"against {a['mean_abs_v_commanded']:.3f} m/s commanded; {held}")
    t = summary.get("controller_timing") or {}
    parts = []
    for name, label in (("lateness_ms", "tick lateness"), ("compute_ms", "compute time"), ("pose_age_ms", "pose age")):
        x = t.get(name)
        if x is None:
            continue
        parts.append(f"{label} {x}" if isinstance(x, str) else
                     f"{label} median {x['median']:.2f} ms, p99 {x['p99']:.2f} ms")
    if parts:
        lines.append("controller timing: " + "; ".join(parts))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from interfaces.recording import RecordingError

    from services.core.out_paths import check_outputs
    from services.tools.sim import format_summary

    command = getattr(args, "command", "report")
    out = (args.out, "--out", True) if command == "plot" else (args.json, "--json", False)
    if not check_outputs(command, out):
        return EXIT_USAGE
    try:
        loaded = load_recording(args.file, args.prefix)
        log, scenario, summary = loaded.log, loaded.scenario, loaded.summary
    except (RecordingError, AnalysisError, ValueError) as exc:
        print(f"lbcs {getattr(args, 'command', 'report')}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if warning := partial_warning(loaded.start):
        print(warning, file=sys.stderr)
    if getattr(args, "command", "report") == "plot":
        from sim_plant.analysis.plots import write_figures

        paths = write_figures(log, scenario, args.out, applied=(loaded.applied_v, loaded.applied_w),
                              markers=loaded.markers)
        print("figures written: " + ", ".join(str(p) for p in paths))
        return EXIT_OK
    if not args.quiet:
        print(format_summary(summary, scenario.geometry.v_max))
        print(format_recorded(summary))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary.to_json(), indent=2, allow_nan=False) + "\n", encoding="utf-8")
        if not args.quiet:
            print(f"summary written to {args.json}")
    return EXIT_OK if summary["converged"] else EXIT_FAILED
