"""One run's scenario: base, ``[set]``, the cell's values, then seed and placement."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .spec import LAYER_KEY, SpecError, SweepSpec, read_spec, set_path


def _run_key(key: str) -> bool:
    """A key that sets how the run is made, not the scenario (sampled.*, the layer axis)."""
    return key == LAYER_KEY or key.startswith("sampled.")


def run_conditions(spec: SweepSpec, cell: Mapping[str, Any]) -> dict[str, Any]:
    """The ``sampled.*`` values of a run ([set], then the cell), without the prefix."""
    return {k.split(".", 1)[1]: v for k, v in list(spec.fixed) + list(cell.items())
            if k.startswith("sampled.")}


def scenario_data(spec: SweepSpec, cell: Mapping[str, Any], seed: int) -> dict:
    """The raw scenario mapping of one run: base, [set], the cell's values, then seed and placement."""
    data = copy.deepcopy(spec.base)
    base_n = _base_n(spec.base)
    for key, value in list(spec.fixed) + list(cell.items()):
        if _run_key(key):
            continue
        try:
            set_path(data, key, value)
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



@dataclass
class RunTask:
    run_id: str
    cell_index: int
    cell: dict
    seed: int
    scenario: dict  # scenario_to_dict of the built scenario (picklable, exact poses)
    safety_filter: bool = False  # the run has the safety layer
    plant: str = "rk4"  # offline: "rk4" (sim_plant.simulate) or "sampled" (sim_plant.sampled)
    conditions: dict = field(default_factory=dict)  # sampled.* values (services.sweep.sampled)


def make_tasks(spec: SweepSpec) -> list[RunTask]:
    from interfaces.scenario import scenario_to_dict

    tasks = []
    for ci, cell in enumerate(spec.cells()):
        layer = cell.get(LAYER_KEY, spec.runs_safety_filter)
        for seed in spec.seeds:
            scn = build_scenario(spec, cell, seed)
            tasks.append(RunTask(f"c{ci:03d}-s{seed:03d}", ci, dict(cell), seed, scenario_to_dict(scn),
                                 bool(layer), spec.plant, run_conditions(spec, cell)))
    return tasks


def load_spec(path: str | Path, seeds_override: int | None = None) -> SweepSpec:
    """Read and validate a sweep spec, including every cell's scenario (nothing runs on a bad spec)."""
    from .sampled import conditions_from

    spec = read_spec(path, seeds_override)
    # every cell with the first seed, and every seed for the placement of the first cell
    for cell in spec.cells():
        scenario = build_scenario(spec, cell, spec.seeds[0])
        if spec.plant == "sampled":
            conditions_from(run_conditions(spec, cell), scenario, spec_key=lambda k: _spec_key(spec, k))
    for s in spec.seeds[1:]:
        build_scenario(spec, spec.cells()[0], s)
    return spec
