"""``lbcs rerun FILE``: re-run the controller against a recording and compare its commands.

    lbcs rerun FILE [--form paper|exact] [--set section.key=VALUE ...] [--prefix P] [--json OUT]

From the recording: the Mission (scenario, stamp), the Impairment messages (xi, xi_seed), the
poses the controller saw (``{prefix}/plant/*/pose``, or ``{prefix}/vehicle/*/pose`` while the
Impairment in force impairs the pose path; indexed by vehicle and seq) and the
Commands (``{prefix}/vehicle/*/cmd``). Commands are grouped by tick index; for each tick, in
order, the exact controller input is rebuilt (for every vehicle the pose whose seq is the
command's ``pose_seq``, NaN when -1; fresh = not hold; t_s = command stamp - mission stamp) and
a fresh ``make_controller(scenario)`` computes v, w, compared with the recorded ones.
Impairment changes are applied, as the controller does, when (xi, xi_seed) changes, before the
first tick whose commands were received after the Impairment. Parameter changes made at run time
(``lbcs param set``; the ParamChange records on ``{prefix}/controller/param``) are applied before
the tick they name (``from_tick``), as the controller applied them.

The safety layer: when the recorded controller ran it (``ControllerStatus.safety_filter``), so
does the re-run, the controller's own steps (:mod:`sim_plant.live_tick`: the check of the law's
output, the layer with the scenario's ``[safety]`` limits and the blind time the controller had,
the layer's commands), and the interventions recorded and re-run are reported side by side;
``--safety-filter on|off`` chooses otherwise (off: the pure law). Every report says which
(:mod:`services.tools.rerun_safety`). The layer is fed each vehicle's pose the command names:
its position, heading, the (v, w) it says is applied, and its age at the tick's instant.

Limits: the recording must cover the controller from its first tick (the switching state and
the noise generator start from scratch); the stop-time hold commands the controller publishes
when it shuts down (pose_seq -1, hold, out-of-order tick) are recognised and skipped.

A cut or damaged recording (``lbcs recover``'s input) is checked up to the first tick whose
inputs are missing (a command, or the pose a command used): every tick before it is compared
and the report says where and why it stopped (the controller's state depends on every tick,
so later ticks cannot be checked). On an intact recording a missing input is an error (exit 2).
An offline export (``lbcs sim --out F.mcap``) is refused at once: its commands come from the
offline simulator's integration loop, not from a live controller's ticks.

Exit codes: 0 identical (max |difference| <= 1e-12), 1 diverged, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.core.args import finite, non_negative
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE
TOLERANCE = 1e-12


class InputError(Exception):
    pass


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="MCAP recording of a live run")
    parser.add_argument("--form", choices=["paper", "exact"], default=None,
                        help="controller form (default: the mission scenario's)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a scenario value, e.g. controller.beta=12 (VALUE as JSON; repeatable; "
                             "default: none, the recorded mission as it ran)")
    parser.add_argument("--prefix", default=None, help="key prefix (default: the recording's, else lbcs/default)")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE",
                        help="also write the comparison to this JSON file (default: none)")
    parser.epilog = ("examples:  lbcs rerun session.mcap   |   lbcs rerun session.mcap --set controller.beta=12 "
                     "--json diff.json")
    parser.add_argument("--safety-filter", dest="safety_filter", choices=["recorded", "on", "off"],
                        default="recorded",
                        help="re-run through the safety layer: as the recorded controller did (default, "
                             "from its ControllerStatus), on, or off (the pure law)")
    parser.add_argument("--command-timeout", dest="command_timeout_s", type=finite(0.0, 3600.0, lo_open=True),
                        default=None, metavar="S",
                        help="the live controller's --command-timeout, if it was given one (the layer's "
                             "blind time; default: the scenario's live.command_timeout_s)")
    parser.add_argument("--tolerance", type=non_negative, default=TOLERANCE,
                        help=f"largest |difference| counted as identical (default {TOLERANCE:g})")


@dataclass
class Divergence:
    tick: int
    vehicle: str
    recorded_v: float
    computed_v: float
    recorded_w: float
    computed_w: float


def apply_sets(scenario_dict: dict[str, Any], sets: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` overrides (value parsed as JSON, else taken as a string)."""
    data = json.loads(json.dumps(scenario_dict))
    for item in sets:
        path, sep, raw = item.partition("=")
        parts = path.strip().split(".")
        if not sep or len(parts) < 2 or not all(parts):
            raise InputError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. controller.beta=12")
        try:
            value = json.loads(raw)
        except ValueError:
            value = raw
        if parts[0] == "controller" and parts[1] == "lam":
            parts[1] = "lambda"
        node = data
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                node[p] = {}
            node = node[p]
        node[parts[-1]] = value
    return data


def is_offline_export(meta: dict[str, dict[str, str]]) -> bool:
    """True for a file written by ``lbcs sim --out`` (services.tools.sim_export), not by ``lbcs record``."""
    rec = meta.get("lbcs.recording", {})
    return rec.get("source") == "lbcs sim" or "sim_summary" in rec or "lbcs.sim" in meta


def load_inputs(path: str | Path, prefix: str | None, stats=None, params: list | None = None,
                safety: dict[int, set[str]] | None = None, statuses: list | None = None,
                links: list | None = None):
    """(mission, impairments [(log_ns, Impairment)], poses {(vid, seq): [Pose]}, commands [(log_ns, Command)],
    rejected); ``stats``: a :class:`interfaces.recording.reader.ReadStats` filled with what the read lost;
    ``params``: a list that receives the recorded ParamChange messages (run-time parameter changes);
    ``safety``: a dict that receives, per tick, the vehicles whose command the safety layer changed;
    ``statuses``: the ControllerStatus messages; ``links``: [(log_ns, LinkHealth)]."""
    from interfaces.codec import try_decode
    from interfaces.keys import DEFAULT_PREFIX, Keys
    from interfaces.recording import read_messages, read_metadata
    from interfaces.batches import commands_of, poses_of
    from interfaces.messages import (
        Command, CommandBatch, ControllerStatus, Impairment, LinkHealth, Mission, ParamChange, Pose, PoseBatch,
    )

    meta = read_metadata(path)
    if is_offline_export(meta):
        raise InputError(f"{path} is an offline simulation export (lbcs sim --out): lbcs rerun is meant for "
                         "live recordings (lbcs record); compare an export with lbcs report instead")
    if prefix is None:
        prefix = meta.get("lbcs.recording", {}).get("prefix") or DEFAULT_PREFIX
    keys = Keys(prefix)
    exprs = [keys.mission, keys.impairment, keys.pose_all, keys.plant_pose_all, keys.command_all,
             keys.poses, keys.plant_poses, keys.commands, keys.param]
    exprs += [keys.controller_status] if statuses is not None or safety is not None else []
    exprs += [keys.link_all] if links is not None else []
    mission = None
    impairments: list[Any] = []
    commands: list[Any] = []
    batch_commands: list[Any] = []
    poses: dict[tuple[str, int], list] = {}
    rejected = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for m in read_messages(path, exprs, stats=stats):
            cls = keys.message_type_for_key(m.key)
            if cls is None:
                continue
            res = try_decode(cls, m.payload)
            if res.msg is None:
                rejected += 1
                continue
            msg = res.msg
            if cls is Mission:
                if mission is None:
                    mission = msg
                elif msg.mission_id != mission.mission_id:
                    print(f"warning: several missions recorded; using the first, {mission.mission_id}",
                          file=sys.stderr)
            elif cls is Impairment:
                impairments.append((m.log_time_ns, msg))
            elif cls in (Pose, PoseBatch):  # the controller reads plant poses, or relayed ones while impaired
                source = "relayed" if m.key.startswith(keys.prefix + "/vehicle/") else "plant"
                for pose in (poses_of(msg) if cls is PoseBatch else (msg,)):
                    poses.setdefault((pose.vehicle_id, pose.seq), []).append((source, pose))
            elif cls is Command:
                commands.append((m.log_time_ns, msg))
            elif cls is ParamChange and params is not None and m.key == keys.param:
                params.append(msg)
            elif cls is CommandBatch:
                batch_commands.extend((m.log_time_ns, c) for c in commands_of(msg))
            elif cls is ControllerStatus:
                if statuses is not None:
                    statuses.append(msg)
                if safety is not None and (msg.safety_modified or msg.safety_braking):
                    safety.setdefault(msg.tick, set()).update(msg.safety_modified, msg.safety_braking)
            elif cls is LinkHealth and links is not None:
                links.append((m.log_time_ns, msg))
    for w in caught[-1:]:
        print(f"warning: {w.message}", file=sys.stderr)
    # A vehicle on per-vehicle keys gets its tick's command in both forms: one is a duplicate.
    direct = {(c.tick, c.vehicle_id) for _, c in commands}
    commands = sorted(commands + [(t, c) for t, c in batch_commands if (c.tick, c.vehicle_id) not in direct],
                      key=lambda item: item[0])
    if mission is None:
        raise InputError(f"{path}: no Mission message on {keys.mission} in the recording")
    if not commands:
        raise InputError(f"{path}: no Command messages on {keys.command_all} in the recording")
    return mission, impairments, poses, commands, rejected


def group_ticks(commands, ids: tuple[str, ...]):
    """[(tick, first_log_ns, {vid: Command})] in tick order; skips stop-time hold commands."""
    last_tick: dict[str, int] = {}
    groups: dict[int, dict[str, Any]] = {}
    first_log: dict[int, int] = {}
    skipped = duplicates = 0
    for log_ns, c in commands:
        prev = last_tick.get(c.vehicle_id)
        if prev is not None and c.tick <= prev and c.pose_seq == -1 and c.hold:
            skipped += 1  # the controller's stop-time hold (tick = ticks done, not a timer index)
            continue
        g = groups.setdefault(c.tick, {})
        if c.vehicle_id in g:
            duplicates += 1
            continue
        g[c.vehicle_id] = c
        first_log[c.tick] = min(first_log.get(c.tick, log_ns), log_ns)
        last_tick[c.vehicle_id] = max(prev if prev is not None else c.tick, c.tick)
    out = [(t, first_log[t], groups[t]) for t in sorted(groups)]
    # Partial ticks at the very end (recording stopped mid-tick) are dropped; elsewhere they are errors.
    while out and len(out[-1][2]) < len(ids):
        out.pop()
    return out, skipped, duplicates


def compare(mission, impairments, poses, commands, *, form: str | None, sets: list[str],
            tolerance: float = TOLERANCE, partial_ok: bool = False,
            lost_from_ns: int | None = None, param_changes: list | None = None,
            skip_leading: bool = False, statuses: list | None = None, links: list | None = None,
            safety: str = "recorded", command_timeout_s: float | None = None,
            safety_changed: dict[int, set[str]] | None = None) -> dict[str, Any]:
    """Re-run every tick and compare. ``partial_ok`` (a cut or damaged file): stop at the first
    tick whose inputs are missing, or that was recorded after ``lost_from_ns`` (the start of a
    damaged part: whole ticks may be gone), and report the ticks before it, instead of raising.
    ``param_changes``: the recorded ParamChange messages, applied before the tick each names.
    ``statuses`` (ControllerStatus), ``links`` ([(log_ns, LinkHealth)]), ``safety`` and
    ``command_timeout_s``: the safety layer (:mod:`services.tools.rerun_safety`). Without it (the
    pure law), a recorded command the layer changed at its tick (``safety_changed``: per tick, the
    vehicles; default from ``statuses``) is not the law's: counted, not compared."""
    import numpy as np

    from interfaces.scenario import ScenarioError, scenario_from_dict
    from sim_plant.from_scenario import make_controller
    from sim_plant.live_tick import sanitise

    from services.tools.rerun_safety import LayerRerun, choose, recorded_only, recorded_safety, tick_rate_hz

    from services.core.live_params import LiveParams, ParamError, decode_value

    try:
        scenario = scenario_from_dict(apply_sets(mission.scenario, sets))
    except ScenarioError as exc:
        raise InputError(str(exc)) from None
    ids = scenario.vehicle_ids
    index = {vid: i for i, vid in enumerate(ids)}
    ticks, skipped, duplicates = group_ticks(commands, ids)
    if not ticks:
        raise InputError("no complete controller tick in the recording")
    stopped: dict[str, Any] | None = None
    compared = 0
    ctrl = make_controller(scenario, form=form)
    rec_safety = recorded_safety(statuses or [], mission.mission_id)
    try:
        layer_on, layer_why = choose(rec_safety, safety)
        layer = None
        if layer_on:
            layer = LayerRerun(scenario, rec_safety, rate_hz=tick_rate_hz(ticks, scenario.live.controller_rate_hz),
                               command_timeout_s=command_timeout_s, links=links or [], why=layer_why)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    g = scenario.geometry
    compared_ticks: set[int] = set()
    if safety_changed is None:
        safety_changed = {t: set(m | b) for t, (m, b) in rec_safety.changed.items()}
    by_layer = 0
    changes = _param_schedule(param_changes or [], mission.mission_id)
    live, k_param, applied = LiveParams(scenario, form), 0, []
    n = len(ids)
    imp = sorted(impairments, key=lambda x: x[0])
    k_imp, xi_seed, relayed = 0, None, False
    max_dv = max_dw = 0.0
    first: Divergence | None = None
    diverged_ticks = 0
    missing_poses = 0
    skipped_leading = 0
    for tick, log_ns, group in ticks:
        if lost_from_ns is not None and log_ns >= lost_from_ns:
            stopped = {"tick": tick, "reason": f"tick {tick}: recorded after the start of a damaged part of the file"}
            break
        while k_imp < len(imp) and imp[k_imp][0] < log_ns:
            msg = imp[k_imp][1]
            if xi_seed != (msg.xi, msg.xi_seed):
                ctrl.set_noise(msg.xi, msg.xi_seed)
                xi_seed = (msg.xi, msg.xi_seed)
            relayed = msg.pose_path_impaired
            k_imp += 1
        while k_param < len(changes) and changes[k_param].from_tick <= tick:
            change = changes[k_param]
            try:
                live.apply(ctrl, change.name, decode_value(change.name, change.value_json))
            except ParamError as exc:
                raise InputError(f"recorded parameter change before tick {change.from_tick}: {exc}") from None
            applied.append(f"{change.name}={change.value_json}@{change.from_tick}")
            k_param += 1
        missing = [v for v in ids if v not in group]
        if missing:
            why = f"tick {tick}: no command recorded for vehicle(s) {', '.join(missing)}"
            if not partial_ok:
                raise InputError(why + " (the recording lost messages, or another controller ran)")
            stopped = {"tick": tick, "reason": why}
            break
        xy = np.full((n, 2), math.nan)
        theta = np.full(n, math.nan)
        v_app, w_app = np.zeros(n), np.zeros(n)
        pose_stamp = np.full(n, -1, dtype=np.int64)
        fresh = np.zeros(n, dtype=bool)
        stamp = next(iter(group.values())).stamp_ns
        absent = None
        for vid, c in group.items():
            i = index.get(vid)
            if i is None:
                raise InputError(f"tick {tick}: command for {vid!r}, which is not in the mission")
            fresh[i] = not c.hold
            if c.pose_seq >= 0:
                cands = [p for src, p in sorted(poses.get((vid, c.pose_seq), []),
                                                key=lambda sp: sp[0] != ("relayed" if relayed else "plant"))]
                pose = next((p for p in cands if p.stamp_ns == c.pose_stamp_ns), cands[0] if cands else None)
                if pose is None:
                    missing_poses += 1
                    absent = f"tick {tick}: pose seq {c.pose_seq} of {vid} used by the controller is not in the recording"
                    break
                xy[i] = (pose.x_m, pose.y_m)
                theta[i] = pose.theta_rad
                v_app[i], w_app[i] = pose.v_m_s, pose.w_rad_s
                pose_stamp[i] = c.pose_stamp_ns
        if absent is not None:
            if skip_leading and compared == 0:  # a recording begun mid-mission: from its first whole tick
                skipped_leading += 1
                continue
            if not partial_ok:
                raise InputError(absent)
            stopped = {"tick": tick, "reason": absent}
            break
        t_s = max(stamp - mission.stamp_ns, 0) * 1e-9
        if layer is not None:
            layer.before_tick(log_ns, tick)
        res, _ = sanitise(ctrl.tick(t_s, xy, theta, fresh), g.v_max, g.w_max)
        if layer is not None:
            res = layer.apply(tick, stamp, res, xy, theta, pose_stamp, v_app, w_app)
        compared_ticks.add(tick)
        bad = False
        not_law = safety_changed.get(tick, ()) if layer is None else ()
        for vid, c in group.items():
            i = index[vid]
            if vid in not_law:  # the safety layer's command, not the law's: the layer is not re-run
                by_layer += 1
                continue
            dv, dw = abs(float(res.v[i]) - c.v_m_s), abs(float(res.w[i]) - c.w_rad_s)
            if not (math.isfinite(dv) and math.isfinite(dw)):
                dv = dw = math.inf
            max_dv, max_dw = max(max_dv, dv), max(max_dw, dw)
            if dv > tolerance or dw > tolerance:
                bad = True
                if first is None:
                    first = Divergence(tick, vid, c.v_m_s, float(res.v[i]), c.w_rad_s, float(res.w[i]))
        diverged_ticks += bad
        compared += 1
    if compared == 0:
        raise InputError(f"no tick can be checked: {stopped['reason'] if stopped else 'no complete tick'}")
    return {
        "mission_id": mission.mission_id,
        "ticks": compared,
        "ticks_recorded": len(ticks),
        "stopped_early": stopped,
        "skipped_leading_ticks": skipped_leading,
        "vehicles": n,
        "commands_compared": compared * n - by_layer,
        "safety_changed_commands": by_layer,
        "identical": first is None,
        "tolerance": tolerance,
        "max_abs_diff_v": max_dv,
        "max_abs_diff_w": max_dw,
        "diverged_ticks": diverged_ticks,
        "first_divergence": None if first is None else vars(first),
        "stop_holds_skipped": skipped,
        "duplicate_commands": duplicates,
        "overrides": sets,
        "param_changes": applied,
        "form": live.form or live.scenario.controller.form,
        "safety_filter": "on" if layer is not None else "off",
        "safety_filter_source": layer_why,
        "safety_filter_recorded": rec_safety.state,
        "safety": layer.report() if layer is not None else recorded_only(rec_safety, ids, compared_ticks),
    }


def _param_schedule(changes: list, mission_id: str) -> list:
    """The applied changes of this mission in the order the controller applied them."""
    mine = [c for c in changes if c.applied and c.mission_id == mission_id and c.from_tick >= 0]
    unique = {(c.from_tick, c.seq, c.name): c for c in mine}  # a recorder restart may record one twice
    return [unique[k] for k in sorted(unique)]


def run(args: argparse.Namespace) -> int:
    from interfaces.recording import RecordingError

    from interfaces.recording.reader import ReadStats

    from services.core.out_paths import check_outputs

    if not check_outputs("rerun", (args.json, "--json", False)):
        return EXIT_USAGE
    stats = ReadStats()
    params: list = []
    statuses: list = []
    links: list = []
    try:
        mission, imps, poses, cmds, rejected = load_inputs(args.file, args.prefix, stats, params,
                                                           statuses=statuses, links=links)
        partial = _warn_if_partial(mission, poses)
        report = compare(mission, imps, poses, cmds, form=args.form, sets=args.overrides,
                         tolerance=args.tolerance, partial_ok=not stats.intact,
                         lost_from_ns=stats.lost_from_ns, param_changes=params, skip_leading=partial,
                         statuses=statuses, links=links, safety=args.safety_filter,
                         command_timeout_s=args.command_timeout_s)
    except (RecordingError, InputError, ValueError) as exc:
        print(f"lbcs rerun: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    report["rejected_payloads"] = rejected
    report["partial"] = partial
    report["recording_damage"] = None if stats.intact else stats.describe(args.file)
    print(format_report(report))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2, default=str) + "\n", encoding="utf-8")
    return EXIT_OK if report["identical"] else EXIT_FAILED


def _warn_if_partial(mission, poses) -> bool:
    """A recording that began mid-mission is re-run from its first tick as if the controller
    started there (its subsystem, windows and noise state before it are not recorded): say so."""
    from interfaces.scenario import scenario_from_dict
    from services.tools.analysis import partial_warning, recording_start

    first: dict[str, Any] = {}
    for (vid, _), seen in poses.items():
        for source, pose in seen:
            if source == "plant" and (vid not in first or pose.stamp_ns < first[vid].stamp_ns):
                first[vid] = pose
    if not first:
        return False
    start = recording_start(scenario_from_dict(mission.scenario), first, mission)
    if start["partial"]:
        print(partial_warning(start) + " (the re-run starts from the first recorded tick)", file=sys.stderr)
    return bool(start["partial"])


def format_report(r: dict[str, Any]) -> str:
    from services.tools.rerun_safety import format_safety

    head = (f"mission {r['mission_id']}: {r['ticks']} ticks x {r['vehicles']} vehicles re-run"
            + (f" with {', '.join(r['overrides'])}" if r["overrides"] else "") + f" (form {r['form']})")
    if "safety" in r:
        head += "\n" + format_safety(r)
    diff = f"max |dv| = {r['max_abs_diff_v']:.3g} m/s, max |dw| = {r['max_abs_diff_w']:.3g} rad/s"
    if r.get("safety_changed_commands"):
        head += (f"\n  {r['safety_changed_commands']} commands changed by the safety layer at their tick: "
                 "not compared (the law is re-run, not the layer)")
    if r.get("param_changes"):
        head += f"\n  run-time parameter changes applied (name=value@tick): {', '.join(r['param_changes'])}"
    stop = r.get("stopped_early")
    if stop:
        head += (f"\n  PARTIAL: {r['ticks']} of {r['ticks_recorded']} recorded ticks checked; stopped at "
                 f"{stop['reason']} (cut or damaged recording)")
    if r["identical"]:
        return f"{head}\n  IDENTICAL within {r['tolerance']:g}: {diff}"
    f = r["first_divergence"]
    return (f"{head}\n  DIVERGED in {r['diverged_ticks']} of {r['ticks']} ticks: {diff}\n"
            f"  first divergence: tick {f['tick']}, vehicle {f['vehicle']}: recorded v = {f['recorded_v']:.12g}, "
            f"w = {f['recorded_w']:.12g}; computed v = {f['computed_v']:.12g}, w = {f['computed_w']:.12g}")
