"""``lbcs sweep SPEC``: parameter sweeps over scenarios, offline (process pool) or live (``lbcs up``).

    lbcs sweep SPEC [--out DIR] [--workers N] [--engine local|dask|ray] [--scheduler ADDR]
                    [--seeds N] [--quiet]

SPEC is a TOML file (format in ``docs/sweeps.md``)::

    [sweep]
    name = "xi_obstacles"
    scenario = "../scenarios/ex8_3_obstacles.toml"   # relative to the spec file
    mode = "offline"                                  # or "live"
    seeds = 20                                        # a count (0..N-1) or a list of seeds

    [grid]                 # cartesian product of every key; dotted scenario paths
    noise.xi = [0.0, 0.25, 0.5, 0.75, 1.0]

    [set]                  # fixed overrides applied to every run
    simulation.stop_on_convergence = true

    [placement]            # how seeds and vehicles.n change the initial poses
    jitter_m = 0.5                     # explicit poses: seeded uniform jitter +- jitter_m
    jitter_heading_rad = 0.3           # ... and +- this on the heading
    spread_per_sqrt_n_m = 7.6          # vehicles.n: random placement, spread = k sqrt(n)

    [live]                 # mode = "live" only
    speedup = 10.0
    parallel = 1           # missions at a time (1-2: they need the CPU)

Seeds. Seed s (an integer >= 0) of a run sets ``noise.seed = base + s``, ``impairment.seed =
base + s`` and the initial placement: with random placement ``vehicles.random.seed = base + s``
(so seed 0 is exactly the scenario file); with explicit poses, seed 0 keeps them and seed
s > 0 adds a seeded uniform perturbation (``placement.jitter_m``, ``placement.jitter_heading_rad``;
re-drawn until the start is feasible). ``placement.rule = "fixed"`` keeps the poses for every
seed (only the noise seeds change).

Outputs in ``--out`` (default ``out/sweeps/<name>``): ``runs.jsonl`` (one JSON object per run,
written as runs finish), ``cells.csv`` and ``cells.md`` (one row per parameter combination),
``limits.md`` (where the controller fails) and one PNG per metric against the swept parameter.

Exit codes: 0 the sweep ran (whatever the missions did: failures are results), 1 some runs
could not be executed (errors, recorded in runs.jsonl), 2 bad spec or option
(``error: sweep spec ...`` on stderr, never a traceback).

Live runs keep, per run, the generated scenario file, the output of ``lbcs up`` and the service
logs in ``--runs-dir`` (default ``OUT/live_runs``); the run's ``detail`` field quotes the
mission's own reason.
"""

from __future__ import annotations

import argparse
import copy
import csv
import itertools
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

EXIT_OK, EXIT_RUN_ERRORS, EXIT_BAD_INPUT = 0, 1, 2
MODES = ("offline", "live")
ENGINES = ("local", "dask", "ray")
FAILURE_REASONS = ("stalled", "collision", "not converged", "not arrived", "time limit", "error")
_SPEC_SECTIONS = {"sweep", "grid", "set", "placement", "live"}
_SWEEP_KEYS = {"name", "scenario", "mode", "seeds", "description"}
_PLACEMENT_KEYS = {"rule", "jitter_m", "jitter_heading_rad", "spread_per_sqrt_n_m", "center",
                   "min_gap_m", "max_tries"}
_PLACEMENT_RULES = ("auto", "fixed")
_LIVE_KEYS = {"speedup", "parallel", "timeout_s", "lockstep"}
# live: scenario paths that ``lbcs up`` also takes as command-line flags
_LIVE_FLAGS = {
    "noise.xi": "--xi", "impairment.pos_sigma_m": "--pos-sigma", "impairment.delay_ms": "--delay-ms",
    "impairment.jitter_ms": "--jitter-ms", "impairment.drop_prob": "--drop",
}


class SpecError(ValueError):
    """The sweep spec is invalid; ``key`` is the dotted key of the spec that is wrong."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"sweep spec key '{key}': {message}")


# ----------------------------------------------------------------------------------------------
# Spec


@dataclass(frozen=True)
class Placement:
    rule: str = "auto"
    jitter_m: float = 0.5
    jitter_heading_rad: float = 0.3
    spread_per_sqrt_n_m: float | None = None
    center: tuple[float, float] | None = None
    min_gap_m: float | None = None
    max_tries: int = 50


@dataclass(frozen=True)
class LiveOptions:
    speedup: float = 10.0
    parallel: int = 1
    timeout_s: float | None = None
    lockstep: bool = False


@dataclass(frozen=True)
class SweepSpec:
    name: str
    path: Path
    scenario_path: Path
    base: dict  # the raw TOML of the base scenario
    mode: str
    seeds: tuple[int, ...]
    grid: tuple[tuple[str, tuple[Any, ...]], ...]  # (dotted path, values) in spec order
    fixed: tuple[tuple[str, Any], ...]
    placement: Placement = Placement()
    live: LiveOptions = LiveOptions()
    description: str = ""

    @property
    def keys(self) -> list[str]:
        return [k for k, _ in self.grid]

    def cells(self) -> list[dict[str, Any]]:
        """Every parameter combination, in grid order (first key slowest)."""
        if not self.grid:
            return [{}]
        return [dict(zip(self.keys, combo)) for combo in itertools.product(*(v for _, v in self.grid))]


def _flatten(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Nested TOML tables to (dotted path, leaf) pairs; ``noise.xi = [...]`` and ``"noise.xi"`` agree."""
    out: list[tuple[str, Any]] = []
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.extend(_flatten(value, path + "."))
        else:
            out.append((path, value))
    return out



def _number(value: Any, key: str, *, lo: float | None = None, integer: bool = False) -> float:
    ok = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok or (isinstance(value, float) and not math.isfinite(value)):
        raise SpecError(key, f"{value!r} must be {'an integer' if integer else 'a finite number'}")
    if lo is not None and value < lo:
        raise SpecError(key, f"{value!r} must be >= {lo}")
    return value


def _read_toml(path: Path, field: str) -> dict:
    """A TOML file as a dict; unreadable or invalid files raise SpecError naming ``field``."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SpecError(field, f"cannot read {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(field, f"{path} is not valid TOML: {exc}") from None


def load_spec(path: str | Path, seeds_override: int | None = None) -> SweepSpec:
    """Read and validate a sweep spec, including every cell's scenario (nothing runs on a bad spec)."""
    path = Path(path)
    data = _read_toml(path, "<file>")
    for key in data:
        if key not in _SPEC_SECTIONS:
            raise SpecError(key, f"unknown section (known: {', '.join(sorted(_SPEC_SECTIONS))})")
    sweep = data.get("sweep")
    if not isinstance(sweep, Mapping):
        raise SpecError("sweep", "missing [sweep] table (name, scenario, mode, seeds)")
    for key in sweep:
        if key not in _SWEEP_KEYS:
            raise SpecError(f"sweep.{key}", f"unknown key (known: {', '.join(sorted(_SWEEP_KEYS))})")
    name = sweep.get("name", path.stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise SpecError("sweep.name", f"{name!r} must be letters, digits, '_', '-' or '.'")
    if "scenario" not in sweep or not isinstance(sweep["scenario"], str):
        raise SpecError("sweep.scenario", "missing: the base scenario file (relative to the spec)")
    scenario_path = Path(sweep["scenario"])
    if not scenario_path.is_absolute():
        scenario_path = (path.parent / scenario_path).resolve()
    base = _read_toml(scenario_path, "sweep.scenario")
    base.setdefault("meta", {}).setdefault("name", scenario_path.stem)
    mode = sweep.get("mode", "offline")
    if mode not in MODES:
        raise SpecError("sweep.mode", f"{mode!r} must be one of {', '.join(MODES)}")
    seeds_raw = sweep.get("seeds", 1) if seeds_override is None else seeds_override
    if isinstance(seeds_raw, list):
        if not seeds_raw:
            raise SpecError("sweep.seeds", "empty list")
        seeds = tuple(int(_number(s, "sweep.seeds", lo=0, integer=True)) for s in seeds_raw)
        if len(set(seeds)) != len(seeds):
            raise SpecError("sweep.seeds", f"{seeds_raw!r} has repeated seeds")
    else:
        count = int(_number(seeds_raw, "sweep.seeds", lo=1, integer=True))
        seeds = tuple(range(count))

    grid_raw = data.get("grid", {})
    if not isinstance(grid_raw, Mapping):
        raise SpecError("grid", "must be a table of dotted scenario paths to lists of values")
    grid = []
    for key, values in _flatten(grid_raw):
        if not isinstance(values, list) or not values:
            raise SpecError(f"grid.{key}", f"{values!r} must be a non-empty list of values")
        _check_path(key, f"grid.{key}")
        grid.append((key, tuple(values)))
    set_raw = data.get("set", {})
    if not isinstance(set_raw, Mapping):
        raise SpecError("set", "must be a table of dotted scenario paths to values")
    fixed = []
    for key, value in _flatten(set_raw):
        _check_path(key, f"set.{key}")
        if key in dict(grid):
            raise SpecError(f"set.{key}", "also in [grid]; give it in one place")
        fixed.append((key, value))

    pl_raw = data.get("placement", {})
    for key in pl_raw:
        if key not in _PLACEMENT_KEYS:
            raise SpecError(f"placement.{key}", f"unknown key (known: {', '.join(sorted(_PLACEMENT_KEYS))})")
    rule = pl_raw.get("rule", "auto")
    if rule not in _PLACEMENT_RULES:
        raise SpecError("placement.rule", f"{rule!r} must be one of {', '.join(_PLACEMENT_RULES)}")
    center = pl_raw.get("center")
    if center is not None:
        if not isinstance(center, list) or len(center) != 2:
            raise SpecError("placement.center", f"{center!r} must be [x_m, y_m]")
        center = tuple(float(_number(c, "placement.center")) for c in center)
    spn = pl_raw.get("spread_per_sqrt_n_m")
    placement = Placement(
        rule=rule,
        jitter_m=float(_number(pl_raw.get("jitter_m", 0.5), "placement.jitter_m", lo=0)),
        jitter_heading_rad=float(_number(pl_raw.get("jitter_heading_rad", 0.3), "placement.jitter_heading_rad", lo=0)),
        spread_per_sqrt_n_m=None if spn is None else float(_number(spn, "placement.spread_per_sqrt_n_m", lo=0)),
        center=center,
        min_gap_m=(None if pl_raw.get("min_gap_m") is None
                   else float(_number(pl_raw["min_gap_m"], "placement.min_gap_m", lo=0))),
        max_tries=int(_number(pl_raw.get("max_tries", 50), "placement.max_tries", lo=1, integer=True)),
    )
    lv_raw = data.get("live", {})
    for key in lv_raw:
        if key not in _LIVE_KEYS:
            raise SpecError(f"live.{key}", f"unknown key (known: {', '.join(sorted(_LIVE_KEYS))})")
    timeout = lv_raw.get("timeout_s")
    live = LiveOptions(
        speedup=float(_number(lv_raw.get("speedup", 10.0), "live.speedup", lo=0)),
        parallel=int(_number(lv_raw.get("parallel", 1), "live.parallel", lo=1, integer=True)),
        timeout_s=None if timeout is None else float(_number(timeout, "live.timeout_s", lo=0)),
        lockstep=bool(lv_raw.get("lockstep", False)),
    )
    if live.parallel > 4:
        raise SpecError("live.parallel", f"{live.parallel} live missions at a time will starve the CPU (max 4)")
    spec = SweepSpec(name=name, path=path.resolve(), scenario_path=scenario_path, base=base, mode=mode,
                     seeds=seeds, grid=tuple(grid), fixed=tuple(fixed), placement=placement, live=live,
                     description=str(sweep.get("description", "")))
    # validate every cell with the first seed (and every seed for the placement of one cell)
    for cell in spec.cells():
        build_scenario(spec, cell, spec.seeds[0])
    for s in spec.seeds[1:]:
        build_scenario(spec, spec.cells()[0], s)
    return spec


_SCENARIO_SECTIONS: dict[str, set[str]] | None = None


def _check_path(path: str, spec_key: str) -> None:
    """A dotted path must name a scenario section or key (``landmarks[0].x`` indexes arrays)."""
    from interfaces.scenario import _SECTION_KEYS  # the scenario's own list of keys

    parts = path.split(".")
    m = re.fullmatch(r"(landmarks|obstacles)(?:\[(\d+)\])?", parts[0])
    if m:
        if m.group(2) is None and len(parts) > 1:
            raise SpecError(spec_key, f"index the array: {parts[0]}[k].{'.'.join(parts[1:])}")
        if len(parts) > 2 or (len(parts) == 2 and parts[1] not in ("x", "y", "r")):
            raise SpecError(spec_key, f"unknown scenario path '{path}' (disc keys: x, y, r)")
        return
    section = parts[0]
    if section not in _SECTION_KEYS:
        raise SpecError(spec_key, f"unknown scenario section '{section}' "
                                  f"(known: {', '.join(sorted(_SECTION_KEYS))})")
    if len(parts) == 1:
        return
    if parts[1] not in _SECTION_KEYS[section]:
        raise SpecError(spec_key, f"unknown scenario key '{section}.{parts[1]}' "
                                  f"(known in [{section}]: {', '.join(sorted(_SECTION_KEYS[section]))})")
    if len(parts) > 2 and not (section == "vehicles" and parts[1] == "random" and len(parts) == 3
                               or section == "target"):
        raise SpecError(spec_key, f"unknown scenario path '{path}'")


def _set_path(data: dict, path: str, value: Any) -> None:
    node: Any = data
    parts = path.split(".")
    for i, part in enumerate(parts):
        m = re.fullmatch(r"(\w+)\[(\d+)\]", part)
        last = i == len(parts) - 1
        if m:
            arr = node.setdefault(m.group(1), [])
            k = int(m.group(2))
            if k >= len(arr):
                raise KeyError(f"{m.group(1)} has {len(arr)} entries, no index {k}")
            if last:
                arr[k] = copy.deepcopy(value)
            else:
                node = arr[k]
        elif last:
            node[part] = copy.deepcopy(value)
        else:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise KeyError(f"'{part}' is not a table")
            node = nxt


# ----------------------------------------------------------------------------------------------
# Building one run's scenario


def scenario_data(spec: SweepSpec, cell: Mapping[str, Any], seed: int) -> dict:
    """The raw scenario mapping of one run: base, [set], the cell's values, then seed and placement."""
    data = copy.deepcopy(spec.base)
    base_n = _base_n(spec.base)
    for key, value in list(spec.fixed) + list(cell.items()):
        try:
            _set_path(data, key, value)
        except KeyError as exc:
            raise SpecError(_spec_key(spec, key), str(exc.args[0])) from None
    veh = data.setdefault("vehicles", {})
    n_new = veh.get("n")
    if "vehicles.n" in cell or "vehicles.n" in dict(spec.fixed):
        _place_random_for_n(spec, data, base_n)
    elif "random" in veh:
        pass
    elif n_new is not None and "poses" in veh and isinstance(veh["poses"], list) and n_new != len(veh["poses"]):
        raise SpecError(_spec_key(spec, "vehicles.n"), "changes n of explicit poses")
    for section in ("noise", "impairment"):
        sec = data.setdefault(section, {})
        if isinstance(sec, dict):
            base_seed = sec.get("seed", 0)
            if isinstance(base_seed, int) and not isinstance(base_seed, bool):
                sec["seed"] = base_seed + seed
    if spec.placement.rule != "fixed" and seed:
        if "random" in veh and isinstance(veh["random"], dict):
            rs = veh["random"].get("seed", 0)
            veh["random"]["seed"] = (rs if isinstance(rs, int) else 0) + seed
    return data


def _base_n(base: Mapping[str, Any]) -> int:
    veh = base.get("vehicles", {})
    if isinstance(veh.get("poses"), list):
        return len(veh["poses"])
    return int(veh.get("n", 1))


def _spec_key(spec: SweepSpec, path: str) -> str:
    return f"grid.{path}" if path in dict(spec.grid) else f"set.{path}"


def _place_random_for_n(spec: SweepSpec, data: dict, base_n: int) -> None:
    """vehicles.n changes: random placement, same centre, spread growing with sqrt(n)."""
    import numpy as np

    veh = data["vehicles"]
    n = veh["n"]
    key = _spec_key(spec, "vehicles.n")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise SpecError(key, f"{n!r} must be an integer >= 1")
    rnd = dict(veh.get("random") or {})
    if "poses" in veh:
        poses = np.array(veh["poses"], dtype=float).reshape(-1, 3)
        rnd.setdefault("center", poses[:, :2].mean(axis=0).tolist())
        half = float(np.max(np.abs(poses[:, :2] - poses[:, :2].mean(axis=0)))) if len(poses) > 1 else 5.0
        rnd.setdefault("spread_m", max(2.0 * half, 5.0))
        rnd.setdefault("seed", 0)
    base_spread = float(rnd.get("spread_m", 10.0))
    pl = spec.placement
    if pl.spread_per_sqrt_n_m is not None:
        rnd["spread_m"] = pl.spread_per_sqrt_n_m * math.sqrt(n)
    else:
        rnd["spread_m"] = base_spread * math.sqrt(n / max(base_n, 1))
    if pl.center is not None:
        rnd["center"] = list(pl.center)
    if pl.min_gap_m is not None:
        rnd["min_gap_m"] = pl.min_gap_m
    veh.pop("poses", None)
    veh.pop("ids", None)
    veh["random"] = rnd
    for k in ("gamma",):  # per-vehicle lists no longer fit
        if isinstance(data.get("controller", {}).get(k), list):
            raise SpecError(key, f"controller.{k} is a per-vehicle list; give a scalar to sweep n")
    for k in ("beta", "lambda"):
        if isinstance(data.get("controller", {}).get(k), list):
            raise SpecError(key, f"controller.{k} is a per-vehicle matrix; give a scalar to sweep n")


def build_scenario(spec: SweepSpec, cell: Mapping[str, Any], seed: int):
    """The validated Scenario of one run (explicit poses jittered for seed > 0)."""
    from interfaces.scenario import ScenarioError, scenario_from_dict

    data = scenario_data(spec, cell, seed)
    try:
        scenario = scenario_from_dict(data)
    except ScenarioError as exc:
        raise SpecError(_blame(spec, cell, exc.field), f"gives an invalid scenario: {exc}") from None
    veh = data.get("vehicles", {})
    if seed and spec.placement.rule != "fixed" and "poses" in veh:
        scenario = _jitter(spec, scenario, seed)
    return scenario


def _blame(spec: SweepSpec, cell: Mapping[str, Any], field_name: str) -> str:
    """The spec key most likely responsible for a scenario error on ``field_name``."""
    for key in list(cell) + [k for k, _ in spec.fixed]:
        if field_name == key or field_name.startswith(key + ".") or key.startswith(field_name + ".") \
                or field_name.startswith(key + "["):
            return _spec_key(spec, key) if key in cell or key in dict(spec.fixed) else key
    return f"sweep.scenario ({field_name})"


def _jitter(spec: SweepSpec, scenario, seed: int):
    """Explicit poses: seeded uniform perturbation, re-drawn until the start is feasible."""
    import numpy as np

    from interfaces.scenario import ScenarioError, scenario_to_dict

    pl = spec.placement
    rng = np.random.default_rng([seed, 0x5EED])
    base_poses = scenario.poses
    last: Exception | None = None
    for _ in range(pl.max_tries):
        poses = base_poses.copy()
        poses[:, :2] += rng.uniform(-pl.jitter_m, pl.jitter_m, size=(len(poses), 2))
        poses[:, 2] += rng.uniform(-pl.jitter_heading_rad, pl.jitter_heading_rad, size=len(poses))
        data = scenario_to_dict(scenario)
        data["vehicles"] = dict(data["vehicles"], poses=poses.tolist())
        try:
            return scenario.with_overrides(vehicles=data["vehicles"])
        except ScenarioError as exc:
            last = exc
    raise SpecError("placement.jitter_m", f"seed {seed}: no feasible perturbed start in "
                                          f"{pl.max_tries} tries ({last})")


# ----------------------------------------------------------------------------------------------
# Running


@dataclass
class RunTask:
    run_id: str
    cell_index: int
    cell: dict
    seed: int
    scenario: dict  # scenario_to_dict of the built scenario (picklable, exact poses)


def make_tasks(spec: SweepSpec) -> list[RunTask]:
    from interfaces.scenario import scenario_to_dict

    tasks = []
    for ci, cell in enumerate(spec.cells()):
        for seed in spec.seeds:
            scn = build_scenario(spec, cell, seed)
            tasks.append(RunTask(f"c{ci:03d}-s{seed:03d}", ci, dict(cell), seed, scenario_to_dict(scn)))
    return tasks


def classify_offline(summary: Mapping[str, Any]) -> tuple[bool, str]:
    """(success, reason) of an offline run, judged as a live one is: a collision fails a run even
    if it converged, and so does a vehicle outside the arrival radius (sim_plant.arrival)."""
    if not summary.get("collision_free", True):
        return False, "collision"
    if summary.get("converged") and summary.get("arrived", True):
        return True, "converged"
    if summary.get("converged"):
        return False, "not arrived"
    if summary.get("stalled"):
        return False, "stalled"
    return False, "not converged"


def run_offline(task: RunTask) -> dict:
    """One offline run (executed in a worker process). Never raises: errors are recorded."""
    wall0 = time.perf_counter()
    record = {"run_id": task.run_id, "cell_index": task.cell_index, "cell": task.cell, "seed": task.seed,
              "mode": "offline"}
    try:
        from interfaces.scenario import scenario_from_dict
        from sim_plant.simulate import simulate

        scenario = scenario_from_dict(task.scenario)
        s = simulate(scenario).summary
        ok, reason = classify_offline(s)
        lca = s.get("landmark_closest_approach") or []
        record.update(
            success=ok, reason=reason,
            time_to_target_s=s["t_converged"] if ok else None,
            min_separation_m=s["min_separation"], protective_radius_m=s["protective_radius"],
            min_obstacle_clearance_m=s["min_obstacle_clearance"],
            landmark_closest_max_m=max(lca) if lca else None,
            landmark_closest_approach_m=list(lca),
            final_centroid_error_m=s["final_centroid_error"], final_subsystem=s["final_subsystem"],
            stop_reason=s["stop_reason"], t_end_s=s["t_end"], steps=s["steps"],
            sim_wall_s=s["wall_time_s"],
            wall_ms_per_step=1e3 * s["wall_time_s"] / max(s["steps"], 1),
            max_steering_angle_rad=s["max_steering_angle"],
            steering_limit_exceeded_fraction=s["steering_limit_exceeded_fraction"],
            lyapunov_violations=s["lyapunov_violations"], n=s["n"], xi=s["xi"],
            noise_seed=scenario.noise.seed,
        )
    except Exception as exc:  # a broken run is a result, not a crash of the sweep
        record.update(success=False, reason="error", error=f"{type(exc).__name__}: {exc}")
    record["wall_s"] = time.perf_counter() - wall0
    return record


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
    cmd = [sys.executable, "-m", "services.cli", "up", str(scn_path), "--speedup", str(spec.live.speedup),
           "--prefix", prefix, "--log-dir", str(run_dir / "logs"), "--json", str(summary_path)]
    if spec.live.lockstep:
        cmd.append("--lockstep")
    flat = dict(_flatten(task.scenario))
    for path, flag in _LIVE_FLAGS.items():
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
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        summary = {}
    state = summary.get("state")
    reason_text = summary.get("reason") or f"lbcs up exited with code {rc}, no summary"
    t_end = summary.get("mission_time_s")
    min_sep = summary.get("min_separation_m")
    min_sep = None if min_sep is None or min_sep < 0 else min_sep
    collisions = summary.get("collisions") or 0
    ok, reason = classify_live(state, reason_text)
    if ok and rc != 0:
        ok, reason = False, "error"
    r_v = _r_v(task.scenario)
    record.update(
        success=ok, reason=reason, detail=reason_text, exit_code=rc,
        time_to_target_s=t_end if ok else None, t_end_s=t_end,
        min_separation_m=min_sep, protective_radius_m=r_v, collisions=collisions,
        min_obstacle_clearance_m=None, landmark_closest_max_m=None, n=len(task.scenario["vehicles"]["poses"]),
        speedup=spec.live.speedup, speedup_achieved=summary.get("speedup_achieved"),
        restarts=len(summary.get("restarts") or []),
    )
    record["wall_s"] = time.perf_counter() - wall0
    return record


def _r_v(scn: Mapping[str, Any]) -> float:
    from interfaces.scenario import protective_radius

    g = scn["vehicle"]
    return protective_radius(g["eps1"], g["eps2"], g["eta"], g["l"])


DASK_CONNECT_TIMEOUT_S = 20.0


class EngineError(RuntimeError):
    """The engine cannot run (scheduler unreachable): one line for the user, exit 2."""


class Engine:
    """Runs offline tasks; yields records as they finish."""

    def __init__(self, kind: str, workers: int, scheduler: str | None) -> None:
        self.kind, self.workers, self.scheduler = kind, workers, scheduler

    def map(self, fn: Callable[[RunTask], dict], tasks: list[RunTask]) -> Iterable[dict]:
        if self.kind == "dask":
            yield from self._dask(fn, tasks)
        elif self.kind == "ray":
            yield from self._ray(fn, tasks)
        elif self.workers <= 1 or len(tasks) <= 1:
            for t in tasks:
                yield fn(t)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            ctx = mp.get_context("spawn")  # no fork of a process holding numba / zenoh / threads
            with ProcessPoolExecutor(max_workers=min(self.workers, len(tasks)), mp_context=ctx) as pool:
                futures = [pool.submit(fn, t) for t in tasks]
                for f in as_completed(futures):
                    yield f.result()

    def _dask(self, fn, tasks):
        """On the scheduler ``--scheduler tcp://host:8786`` (its workers need the same lbcs-swarm
        installed), else on a cluster of ``workers`` processes of this machine, bound to loopback."""
        import logging

        from dask.distributed import Client, LocalCluster, as_completed

        for name in ("distributed", "dask"):  # their INFO lines would drown the sweep's own output
            logger = logging.getLogger(name)
            logger.setLevel(max(logger.getEffectiveLevel(), logging.WARNING))
        if self.scheduler:
            try:
                client = Client(self.scheduler, timeout=DASK_CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError, ValueError) as exc:
                raise EngineError(f"--scheduler {self.scheduler}: cannot reach the dask scheduler "
                                  f"({type(exc).__name__}: {exc})") from None
            cluster = None
        else:
            cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
        try:
            futures = client.map(fn, tasks, pure=False)
            for f in as_completed(futures):
                yield f.result()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

    def _ray(self, fn, tasks):
        import ray

        ray.init(address=self.scheduler or None, num_cpus=None if self.scheduler else self.workers,
                 ignore_reinit_error=True, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(t) for t in tasks]
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                yield ray.get(done[0])
        finally:
            ray.shutdown()


def check_engine(kind: str) -> None:
    """A clear error when the optional framework is missing."""
    if kind == "dask":
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise SpecError("--engine", "dask is not installed: pip install 'lbcs-swarm[sweep]' "
                                        "(or pip install 'dask[distributed]')") from None
    elif kind == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise SpecError("--engine", "ray is not installed: pip install 'ray'") from None


# ----------------------------------------------------------------------------------------------
# Aggregation


METRICS = (  # (record key, label, unit, how to aggregate per run)
    ("success", "success rate", "", None),
    ("time_to_target_s", "time to target (successful runs)", "s", None),
    ("min_separation_m", "min separation", "m", None),
    ("min_obstacle_clearance_m", "min obstacle clearance", "m", None),
    ("landmark_closest_max_m", "landmark closest approach (max over landmarks)", "m", None),
    ("wall_ms_per_step", "wall time per RK4 step", "ms", None),
)


def _vals(records: list[dict], key: str) -> list[float]:
    return [float(r[key]) for r in records if r.get(key) is not None and math.isfinite(float(r[key]))]


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    import numpy as np

    return float(np.percentile(values, q))


def aggregate(spec: SweepSpec, records: list[dict]) -> list[dict]:
    """One row per cell, in grid order."""
    rows = []
    by_cell: dict[int, list[dict]] = {}
    for r in records:
        by_cell.setdefault(r["cell_index"], []).append(r)
    for ci, cell in enumerate(spec.cells()):
        rs = by_cell.get(ci, [])
        ok = [r for r in rs if r.get("success")]
        tt = _vals(ok, "time_to_target_s")
        sep = _vals(rs, "min_separation_m")
        clr = _vals(rs, "min_obstacle_clearance_m")
        lca = _vals(rs, "landmark_closest_max_m")
        wps = _vals(rs, "wall_ms_per_step")
        row: dict[str, Any] = dict(cell)
        row.update({
            "runs": len(rs), "successes": len(ok),
            "success_rate": len(ok) / len(rs) if rs else None,
        })
        for reason in FAILURE_REASONS:
            row[f"fail_{reason.replace(' ', '_')}"] = sum(1 for r in rs if r.get("reason") == reason)
        row.update({
            "t_target_mean_s": sum(tt) / len(tt) if tt else None,
            "t_target_p50_s": _pct(tt, 50), "t_target_p90_s": _pct(tt, 90),
            "min_sep_min_m": min(sep) if sep else None, "min_sep_mean_m": sum(sep) / len(sep) if sep else None,
            "min_sep_p10_m": _pct(sep, 10),
            "obstacle_clear_min_m": min(clr) if clr else None,
            "obstacle_clear_mean_m": sum(clr) / len(clr) if clr else None,
            "landmark_approach_mean_m": sum(lca) / len(lca) if lca else None,
            "landmark_approach_p90_m": _pct(lca, 90),
            "wall_ms_per_step_mean": sum(wps) / len(wps) if wps else None,
            "wall_s_mean": sum(r.get("wall_s", 0.0) for r in rs) / len(rs) if rs else None,
        })
        rows.append(row)
    return rows


def _cell_text(cell: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} = {v}" for k, v in cell.items()) or "(base scenario)"


def limits_text(spec: SweepSpec, rows: list[dict], r_v: float | None) -> str:
    """Where the controller fails, in words."""
    lines = [f"# Limits found by sweep `{spec.name}`", ""]
    failing = [r for r in rows if r["success_rate"] is not None and r["success_rate"] < 1.0]
    keys = spec.keys
    if not failing:
        lines.append(f"No failures: every run of every cell succeeded ({sum(r['runs'] for r in rows)} runs).")
    else:
        lines.append(f"{len(failing)} of {len(rows)} cells have failing runs:")
        lines.append("")
        for r in failing:
            cell = {k: r[k] for k in keys}
            reasons = ", ".join(f"{reason} {r['fail_' + reason.replace(' ', '_')]}" for reason in FAILURE_REASONS
                                if r["fail_" + reason.replace(' ', '_')])
            lines.append(f"- FAILS at {_cell_text(cell)}: {r['runs'] - r['successes']}/{r['runs']} runs "
                         f"fail ({reasons})")
    if len(keys) >= 1:
        lines.append("")
        first = keys[0]
        others = keys[1:]
        groups: dict[tuple, list[dict]] = {}
        for r in rows:
            groups.setdefault(tuple(r[k] for k in others), []).append(r)
        for g, rs in groups.items():
            label = f" (with {_cell_text(dict(zip(others, g)))})" if others else ""
            ok_vals = [r[first] for r in rs if r["success_rate"] == 1.0]
            bad = [r for r in rs if r["success_rate"] is not None and r["success_rate"] < 1.0]
            if not bad:
                lines.append(f"- along {first}{label}: succeeds everywhere tested "
                             f"({', '.join(map(str, [r[first] for r in rs]))}).")
            else:
                b = bad[0]
                lines.append(f"- along {first}{label}: first failure at {first} = {b[first]} "
                             f"(success {100 * b['success_rate']:.0f}%)"
                             + (f"; all runs succeed at {', '.join(map(str, ok_vals))}" if ok_vals else "")
                             + ".")
    if r_v is not None:
        near = [r for r in rows if r["min_sep_min_m"] is not None and r["min_sep_min_m"] < 2 * r_v]
        for r in near:
            lines.append(f"- separation below 2 r_V = {2 * r_v:.3f} m at {_cell_text({k: r[k] for k in keys})}: "
                         f"min {r['min_sep_min_m']:.3f} m")
    return "\n".join(lines) + "\n"


_COLUMNS = [  # (key, header, format)
    ("runs", "runs", "d"), ("success_rate", "success", ".0%"),
    ("fail_stalled", "stalled", "d"), ("fail_collision", "collision", "d"),
    ("fail_not_converged", "not conv.", "d"), ("fail_not_arrived", "not arrived", "d"),
    ("fail_time_limit", "time limit", "d"), ("fail_error", "error", "d"),
    ("t_target_mean_s", "t mean s", ".1f"), ("t_target_p50_s", "t p50 s", ".1f"), ("t_target_p90_s", "t p90 s", ".1f"),
    ("min_sep_min_m", "sep min m", ".3f"), ("min_sep_mean_m", "sep mean m", ".3f"),
    ("obstacle_clear_min_m", "obst. clear min m", ".3f"),
    ("landmark_approach_mean_m", "LM approach m", ".2f"),
    ("wall_ms_per_step_mean", "ms/step", ".3f"),
]


def _fmt(value: Any, spec: str) -> str:
    if value is None:
        return "-"
    if spec == "d":
        return str(int(value))
    return format(value, spec)


def write_tables(spec: SweepSpec, rows: list[dict], out: Path) -> tuple[Path, Path]:
    csv_path, md_path = out / "cells.csv", out / "cells.md"
    fields = spec.keys + [k for k in rows[0] if k not in spec.keys] if rows else spec.keys
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r[k]) for k in fields})
    cols = [c for c in _COLUMNS if spec.mode == "offline" or c[0] not in
            ("obstacle_clear_min_m", "landmark_approach_mean_m", "wall_ms_per_step_mean")]
    head = spec.keys + [h for _, h, _ in cols]
    lines = [f"| {' | '.join(head)} |", "|" + "---|" * len(head)]
    for r in rows:
        vals = [str(r[k]) for k in spec.keys] + [_fmt(r.get(k), f) for k, _, f in cols]
        lines.append(f"| {' | '.join(vals)} |")
    title = f"# Sweep `{spec.name}` ({spec.mode}, base `{spec.scenario_path.name}`, {len(spec.seeds)} seeds per cell)"
    md_path.write_text(title + "\n\n" + "\n".join(lines) + "\n", encoding="utf-8")
    return csv_path, md_path


def write_plots(spec: SweepSpec, records: list[dict], rows: list[dict], out: Path) -> list[Path]:
    """One PNG per metric against the first swept parameter; median with p10-p90 band, min/max marks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    if not spec.keys:
        return []
    x_key, others = spec.keys[0], spec.keys[1:]
    cells = spec.cells()
    numeric = all(isinstance(c[x_key], (int, float)) and not isinstance(c[x_key], bool) for c in cells)
    xs_all = list(dict.fromkeys(c[x_key] for c in cells))
    pos = {v: (float(v) if numeric else i) for i, v in enumerate(xs_all)}
    groups: dict[tuple, list[int]] = {}
    for ci, c in enumerate(cells):
        groups.setdefault(tuple(c[k] for k in others), []).append(ci)
    by_cell: dict[int, list[dict]] = {}
    for r in records:
        by_cell.setdefault(r["cell_index"], []).append(r)
    r_v = next((r["protective_radius_m"] for r in records if r.get("protective_radius_m")), None)
    paths = []
    use_log = numeric and x_key == "vehicles.n"
    for key, label, unit, _ in METRICS:
        if key != "success" and not any(r.get(key) is not None for r in records):
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for gi, (g, cis) in enumerate(groups.items()):
            lab = _cell_text(dict(zip(others, g))) if others else None
            xs, med, lo, hi, mn = [], [], [], [], []
            for ci in cis:
                rs = by_cell.get(ci, [])
                if key == "success":
                    if not rs:
                        continue
                    k = sum(1 for r in rs if r.get("success"))
                    p = k / len(rs)
                    half = 1.96 * math.sqrt(max(p * (1 - p), 0.25 / len(rs)) / len(rs))  # Wald, floored
                    xs.append(pos[cells[ci][x_key]]); med.append(100 * p)
                    lo.append(100 * max(p - half, 0)); hi.append(100 * min(p + half, 1)); mn.append(math.nan)
                    continue
                v = _vals(rs if key != "time_to_target_s" else [r for r in rs if r.get("success")], key)
                if not v:
                    continue
                xs.append(pos[cells[ci][x_key]]); med.append(float(np.median(v)))
                lo.append(float(np.percentile(v, 10))); hi.append(float(np.percentile(v, 90)))
                mn.append(min(v) if key != "time_to_target_s" else max(v))
            if not xs:
                continue
            color = f"C{gi}"
            ax.plot(xs, med, "o-", color=color, label=(lab + " " if lab else "") + ("median" if key != "success" else ""))
            if key == "success":
                ax.fill_between(xs, lo, hi, color=color, alpha=0.2, label="95% interval" if gi == 0 else None)
            else:
                ax.fill_between(xs, lo, hi, color=color, alpha=0.2, label="p10-p90" if gi == 0 else None)
                ax.plot(xs, mn, "v" if key != "time_to_target_s" else "^", color=color, ls="none", ms=5,
                        label=("min" if key != "time_to_target_s" else "max") if gi == 0 else None)
        if key == "min_separation_m" and r_v:
            ax.axhline(2 * r_v, color="red", ls="--", lw=1, label=f"2 r_V = {2 * r_v:.2f} m")
        if key == "min_obstacle_clearance_m" and r_v:
            ax.axhline(r_v, color="red", ls="--", lw=1, label=f"r_V = {r_v:.2f} m")
        if key == "success":
            ax.set_ylim(-5, 105)
        if use_log:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks(range(len(xs_all)), [str(v) for v in xs_all])
        ax.set_xlabel(x_key)
        ax.set_ylabel(f"{label}" + (f" [{unit}]" if unit else " [%]" if key == "success" else ""))
        ax.set_title(f"{spec.name}: {label}", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"{key.removesuffix('_m').removesuffix('_s')}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    # failure reasons, stacked
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    labels = [_cell_text(c) for c in cells]
    bottom = np.zeros(len(cells))
    for k, reason in enumerate(FAILURE_REASONS):
        counts = np.array([r["fail_" + reason.replace(" ", "_")] for r in rows], dtype=float)
        if counts.any():
            ax.bar(range(len(cells)), counts, bottom=bottom, label=reason, color=f"C{k + 3}")
            bottom += counts
    ax.bar(range(len(cells)), [r["successes"] for r in rows], bottom=bottom, color="C2", alpha=0.35,
           label="success")
    ax.set_xticks(range(len(cells)), labels, rotation=30 if len(cells) > 4 else 0, ha="right", fontsize=7)
    ax.set_ylabel("runs")
    ax.set_title(f"{spec.name}: outcomes per cell", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "outcomes.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    return paths


# ----------------------------------------------------------------------------------------------
# TOML writer (live runs hand ``lbcs up`` a scenario file)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if hasattr(v, "tolist"):
        return _toml_value(v.tolist())
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def to_toml(data: Mapping[str, Any]) -> str:
    """A scenario mapping as TOML (tables, arrays of tables, inline values)."""
    lines: list[str] = []
    for section, value in data.items():
        if isinstance(value, list) and value and all(isinstance(x, Mapping) for x in value):
            for item in value:
                lines.append(f"[[{section}]]")
                lines += [f"{_toml_key(k)} = {_toml_value(x)}" for k, x in item.items()]
                lines.append("")
        elif isinstance(value, list):  # empty array of tables
            continue
        elif isinstance(value, Mapping):
            lines.append(f"[{section}]")
            lines += [f"{_toml_key(k)} = {_toml_value(x)}" for k, x in value.items() if x is not None]
            lines.append("")
        else:
            raise TypeError(f"top-level {section!r} must be a table")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", metavar="SPEC", help="sweep spec TOML (docs/sweeps.md)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output directory (default out/sweeps/<name>)")
    parser.add_argument("--workers", type=int, default=None,
                        help="offline worker processes (default: CPU cores); live: missions at a time")
    parser.add_argument("--engine", choices=ENGINES, default="local",
                        help="offline executor: local process pool, dask.distributed or ray")
    parser.add_argument("--scheduler", default=None, metavar="ADDR",
                        help="dask scheduler (tcp://host:8786) or ray address; default a local cluster")
    parser.add_argument("--seeds", type=int, default=None, metavar="N",
                        help="override the spec's seeds with 0..N-1 (quick look)")
    parser.add_argument("--runs-dir", type=Path, default=None, metavar="DIR",
                        help="live: per-run scenario file, lbcs up output and service logs "
                             "(default OUT/live_runs)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no summary")


def run(args: argparse.Namespace) -> int:
    try:
        if args.workers is not None and args.workers < 1:
            raise SpecError("--workers", f"{args.workers} must be >= 1")
        if args.seeds is not None and args.seeds < 1:
            raise SpecError("--seeds", f"{args.seeds} must be >= 1")
        spec = load_spec(args.spec, seeds_override=args.seeds)
        if spec.mode == "offline":
            check_engine(args.engine)
        elif args.engine != "local":
            raise SpecError("--engine", f"{args.engine}: live runs start `lbcs up` on this machine; use local")
        tasks = make_tasks(spec)
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = args.out or Path("out") / "sweeps" / spec.name
    out.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(spec.path, out / "spec.toml")
    try:
        records = execute(spec, tasks, out, workers=args.workers, engine=args.engine, scheduler=args.scheduler,
                          quiet=args.quiet, runs_dir=args.runs_dir)
    except EngineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    rows = aggregate(spec, records)
    write_tables(spec, rows, out)
    r_v = next((r["protective_radius_m"] for r in records if r.get("protective_radius_m")), None)
    limits = limits_text(spec, rows, r_v)
    (out / "limits.md").write_text(limits, encoding="utf-8")
    plots = write_plots(spec, records, rows, out)
    if not args.quiet:
        print((out / "cells.md").read_text(encoding="utf-8"))
        print(limits)
        print(f"sweep {spec.name}: {len(records)} runs in {out} (runs.jsonl, cells.csv, cells.md, limits.md, "
              f"{len(plots)} PNGs)")
    return EXIT_RUN_ERRORS if any(r.get("reason") == "error" for r in records) else EXIT_OK


def execute(spec: SweepSpec, tasks: list[RunTask], out: Path, *, workers: int | None = None,
            engine: str = "local", scheduler: str | None = None, quiet: bool = True,
            runs_dir: Path | None = None) -> list[dict]:
    """Run every task, appending each record to ``out/runs.jsonl`` as it finishes."""
    from tqdm import tqdm

    from .sim_cmd import json_safe

    jsonl = out / "runs.jsonl"
    records: list[dict] = []
    bar = tqdm(total=len(tasks), desc=f"sweep {spec.name}", unit="run", file=sys.stderr, disable=quiet,
               dynamic_ncols=True)
    with jsonl.open("w", encoding="utf-8") as fh:
        def emit(rec: dict) -> None:
            rec = json_safe(rec)
            records.append(rec)
            fh.write(json.dumps(rec, allow_nan=False) + "\n")
            fh.flush()
            bar.update(1)
            fails = sum(1 for r in records if not r.get("success"))
            bar.set_postfix_str(f"fail {fails}", refresh=False)

        if spec.mode == "offline":
            n_workers = workers or os.cpu_count() or 1
            for rec in Engine(engine, n_workers, scheduler).map(run_offline, tasks):
                emit(rec)
        else:
            stem = f"sweep{os.getpid()}-{int(time.time()) % 100000}"
            runs_dir = runs_dir or out / "live_runs"
            n_par = workers or spec.live.parallel
            if n_par <= 1:
                for t in tasks:
                    emit(run_live(t, spec, runs_dir, stem))
            else:
                from concurrent.futures import ThreadPoolExecutor, as_completed

                with ThreadPoolExecutor(max_workers=n_par) as pool:
                    futures = [pool.submit(run_live, t, spec, runs_dir, stem) for t in tasks]
                    for f in as_completed(futures):
                        emit(f.result())
    bar.close()
    records.sort(key=lambda r: (r["cell_index"], r["seed"]))
    return records
