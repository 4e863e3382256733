"""One sweep run, offline (``simulate`` in a worker) or live (``lbcs up``), and its record."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Mapping

import tomli_w

from sim_plant.analysis.summary import LiveRunSummary, RunSummary

from services.core.ports import free_port

from .build import RunTask
from .spec import SweepSpec, flatten

# live: scenario paths that ``lbcs up`` also takes as command-line flags
LIVE_FLAGS = {
    "noise.xi": "--xi", "impairment.pos_sigma_m": "--pos-sigma", "impairment.delay_ms": "--delay-ms",
    "impairment.jitter_ms": "--jitter-ms", "impairment.drop_prob": "--drop",
}


def classify_offline(summary: RunSummary) -> tuple[bool, str]:
    """(success, reason) of an offline run, judged as a live one is: a collision fails a run even
    if it converged, and so does a vehicle outside the arrival radius (sim_plant.analysis.arrival)."""
    if not summary.collision_free:
        return False, "collision"
    if summary.converged and summary.arrived:
        return True, "converged"
    if summary.converged:
        return False, "not arrived"
    if summary.stalled:
        return False, "stalled"
    return False, "not converged"


def run_offline(task: RunTask) -> dict:
    """One offline run (executed in a worker process). Never raises: errors are recorded."""
    wall0 = time.perf_counter()
    record = {"run_id": task.run_id, "cell_index": task.cell_index, "cell": task.cell, "seed": task.seed,
              "mode": "offline"}
    try:
        from interfaces.scenario import scenario_from_dict

        scenario = scenario_from_dict(task.scenario)
        if task.plant == "sampled":
            record.update(sampled_record(scenario, task))
        else:
            from sim_plant.simulate import simulate

            summary = simulate(scenario, safety_filter=task.safety_filter).summary
            record.update(offline_record(summary))
        record.update(scenario=scenario.name, noise_seed=scenario.noise.seed)
    except Exception as exc:  # a broken run is a result, not a crash of the sweep
        record.update(success=False, reason="error", error=f"{type(exc).__name__}: {exc}")
    record["wall_s"] = time.perf_counter() - wall0
    return record


def sampled_record(scenario, task: RunTask) -> dict[str, Any]:
    """A run on the sampled simulator: the summary's fields, the parameter change's outcome and
    the poses the link lost."""
    from . import sampled

    conditions = sampled.conditions_from(task.conditions, scenario)
    result, change = sampled.run(scenario, conditions, task.safety_filter)
    return dict(offline_record(result.summary), plant="sampled", param_change=change,
                poses_dropped=result.poses_dropped)


def stopped_short(s: RunSummary) -> list[str]:
    """The vehicles that did not reach the target: outside the arrival radius at the end (all of
    them when only the centroid is out of the target disc); none if the run arrived."""
    if s.arrived:
        return []
    far = [vid for vid, d in s.vehicle_distance_to_target_m.items() if not d <= s.arrival_radius_m]
    return far or list(s.vehicle_distance_to_target_m)


def offline_record(s: RunSummary) -> dict[str, Any]:
    """The sweep's per-run fields (docs/sweeps.md) from the run's summary."""
    ok, reason = classify_offline(s)
    lca = list(s.landmark_closest_approach)
    return dict(
        success=ok, reason=reason, collided=not s.collision_free, stopped_short=stopped_short(s), time_to_target_s=s.t_converged if ok else None,
        min_separation_m=s.min_separation, protective_radius_m=s.protective_radius,
        min_obstacle_clearance_m=s.min_obstacle_clearance,
        landmark_closest_max_m=max(lca) if lca else None, landmark_closest_approach_m=lca,
        final_centroid_error_m=s.final_centroid_error, final_subsystem=s.final_subsystem,
        stop_reason=s.stop_reason, t_end_s=s.t_end, steps=s.steps, sim_wall_s=s.wall_time_s,
        wall_ms_per_step=1e3 * s.wall_time_s / max(s.steps, 1),
        max_steering_angle_rad=s.max_steering_angle,
        steering_limit_exceeded_fraction=s.steering_limit_exceeded_fraction,
        lyapunov_violations=s.lyapunov_violations, n=s.n, xi=s.xi,
        safety_filter=s.safety_filter,
        safety_interventions=sum(s.safety_interventions.values()) if s.safety_interventions else 0,
        safety_braking=sum(s.safety_braking.values()) if s.safety_braking else 0,
        interventions_per_vehicle=s.safety_interventions,
    )


def classify_live(state: str | None, reason_text: str) -> tuple[bool, str]:
    text = reason_text.lower()
    if state == "succeeded":
        return True, "converged"
    if "collision" in text:
        return False, "collision"
    if "stalled" in text:
        return False, "stalled"
    if "time limit" in text or "no outcome within" in text or "stood still" in text:
        return False, "time limit"
    return False, "error"


def run_live(task: RunTask, spec: SweepSpec, runs_dir: Path, prefix_stem: str) -> dict:
    """One live mission: ``lbcs up`` on the run's scenario file, impairments as flags."""
    wall0 = time.perf_counter()
    run_dir = runs_dir / task.run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    scn_path = run_dir / "scenario.toml"
    scn_path.write_text(to_toml(task.scenario), encoding="utf-8")
    prefix = f"{prefix_stem}-{task.run_id}"
    summary_path = run_dir / "summary.json"
    # Each run on a port of its own: never the default one a user's own lbcs up listens on, and
    # runs in parallel never race for one.
    cmd = [sys.executable, "-m", "services.cli", "up", str(scn_path), "--speedup", str(spec.live.speedup),
           "--prefix", prefix, "--log-dir", str(run_dir / "logs"), "--json", str(summary_path),
           "--listen", f"tcp/127.0.0.1:{free_port()}"]
    if spec.live.lockstep:
        cmd.append("--lockstep")
    if not task.safety_filter:
        cmd.append("--no-safety-filter")
    flat = dict(flatten(task.scenario))
    for path, flag in LIVE_FLAGS.items():
        value = flat.get(path)
        if value is not None:
            cmd += [flag, repr(float(value))]
    if spec.live.timeout_s is not None:
        cmd += ["--timeout", str(spec.live.timeout_s)]
    record = {"run_id": task.run_id, "cell_index": task.cell_index, "cell": task.cell, "seed": task.seed,
              "mode": "live", "prefix": prefix, "command": cmd[2:]}
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL,
                              timeout=(spec.live.timeout_s or 3600.0) + 120.0)
        out, err, rc = proc.stdout, proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout if isinstance(exc.stdout, str) else (exc.stdout or b"").decode(errors="replace")
        err, rc = "lbcs up: did not exit in time (killed by the sweep)", -1
    (run_dir / "up.log").write_text(out + "\n--- stderr ---\n" + err, encoding="utf-8")
    try:  # lbcs up's typed summary, never its printed lines
        summary = LiveRunSummary.from_json(json.loads(summary_path.read_text(encoding="utf-8")))
    except (OSError, ValueError, TypeError, AttributeError):
        summary = None
    record.update(live_record(summary, rc, task, spec))
    record["wall_s"] = time.perf_counter() - wall0
    return record


def live_record(summary: LiveRunSummary | None, rc: int, task: RunTask, spec: SweepSpec) -> dict[str, Any]:
    """The sweep's per-run fields of a live run from ``lbcs up``'s summary (None: it wrote none)."""
    reason_text = (summary.reason if summary else "") or f"lbcs up exited with code {rc}, no summary"
    t_end = summary.mission_time_s if summary else None
    min_sep = summary.min_separation_m if summary else None
    ok, reason = classify_live(summary.state if summary else None, reason_text)
    if ok and rc != 0:
        ok, reason = False, "error"
    return dict(
        success=ok, reason=reason, detail=reason_text, exit_code=rc,
        time_to_target_s=t_end if ok else None, t_end_s=t_end,
        min_separation_m=None if min_sep is None or min_sep < 0 else min_sep,  # < 0: none measured
        protective_radius_m=_r_v(task.scenario), collisions=(summary.collisions if summary else None) or 0,
        min_obstacle_clearance_m=None, landmark_closest_max_m=None, n=len(task.scenario["vehicles"]["poses"]),
        speedup=spec.live.speedup, speedup_achieved=summary.speedup_achieved if summary else None,
        restarts=len(summary.restarts) if summary else 0,
        safety_filter=summary.safety_filter if summary else None,
        safety_interventions=sum((summary.safety_interventions or {}).values()) if summary else None,
    )


def _r_v(scn: Mapping[str, Any]) -> float:
    from interfaces.scenario import protective_radius

    g = scn["vehicle"]
    return protective_radius(g["eps1"], g["eps2"], g["eta"], g["l"])


def to_toml(data: Mapping[str, Any]) -> str:
    """A scenario mapping as TOML; None values (absent keys in TOML) are left out."""
    return tomli_w.dumps(_without_none(data))


def _without_none(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_without_none(v) for v in value]
    return value
