"""The sweep spec: its TOML, validated into a :class:`SweepSpec` (format in ``docs/sweeps.md``)."""

from __future__ import annotations

import copy
import itertools
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

MODES = ("offline", "live")
PLANTS = ("rk4", "sampled")  # offline: sim_plant.simulate, or sim_plant.sampled (actuators, link)
GRID_RULES = ("product", "star")
_SPEC_SECTIONS = {"sweep", "grid", "set", "placement", "live", "cell"}
_SWEEP_KEYS = {"name", "scenario", "mode", "seeds", "description", "safety_filter", "plant", "grid_rule"}
# The conditions of a sampled run that are not in a scenario file (docs/sweeps.md): the
# vehicles' actuators, the command path, radio cuts and a run-time parameter change.
SAMPLED_KEYS = {"accel_m_s2", "decel_m_s2", "turn_accel_rad_s2", "lag_s", "command_latency_ms", "cut_s",
                "cut_at_s", "cut_vehicles", "param_set", "param_at_s", "declare"}
LAYER_KEY = "safety_filter"  # the pseudo grid key of safety_filter = "both"
_PLACEMENT_KEYS = {"rule", "jitter_m", "jitter_heading_rad", "spread_per_sqrt_n_m", "center",
                   "min_gap_m", "max_tries"}
_PLACEMENT_RULES = ("auto", "fixed")
_LIVE_KEYS = {"speedup", "parallel", "timeout_s", "lockstep"}


class SpecError(ValueError):
    """The sweep spec is invalid; ``key`` is the dotted key of the spec that is wrong."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        super().__init__(f"sweep spec key '{key}': {message}")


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
    safety_filter: bool | str | None = None  # None: the default of the mode; "both": a grid axis
    plant: str = "rk4"
    grid_rule: str = "product"
    extra_cells: tuple[dict[str, Any], ...] = ()  # [[cell]]: values of grid keys, the rest baseline

    @property
    def runs_safety_filter(self) -> bool:
        """Whether each run has the safety layer: as asked, else lbcs sim's / lbcs up's default
        (with "both", the cell's ``safety_filter`` says)."""
        if self.safety_filter is None:
            return self.mode == "live"
        return self.safety_filter is True

    @property
    def keys(self) -> list[str]:
        return [k for k, _ in self.grid] + ([LAYER_KEY] if self.safety_filter == "both" else [])

    @property
    def baseline(self) -> dict[str, Any]:
        """The first value of every grid key (the star's centre)."""
        return {k: v[0] for k, v in self.grid}

    def cells(self) -> list[dict[str, Any]]:
        """Every parameter combination: with ``grid_rule = "product"`` the cartesian product in
        grid order (first key slowest); with ``"star"`` the baseline, then each key's other
        values with every other key at the baseline; then the ``[[cell]]`` tables. With
        ``safety_filter = "both"`` each of them without and with the layer."""
        base: list[dict[str, Any]]
        if not self.grid:
            base = [{}]
        elif self.grid_rule == "star":
            base = [self.baseline] + [dict(self.baseline, **{k: x}) for k, vals in self.grid for x in vals[1:]]
        else:
            base = [dict(zip([k for k, _ in self.grid], combo))
                    for combo in itertools.product(*(v for _, v in self.grid))]
        base += [dict(self.baseline, **c) for c in self.extra_cells]
        if self.safety_filter != "both":
            return base
        return [dict(c, **{LAYER_KEY: layer}) for c in base for layer in (False, True)]


def flatten(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Nested TOML tables to (dotted path, leaf) pairs; ``noise.xi = [...]`` and ``"noise.xi"`` agree."""
    out: list[tuple[str, Any]] = []
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.extend(flatten(value, path + "."))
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


def read_spec(path: str | Path, seeds_override: int | None = None) -> SweepSpec:
    """Read and validate a sweep spec file (its cells' scenarios are checked by
    :func:`services.sweep.build.load_spec`)."""
    path = Path(path)
    data = _read_toml(path, "<file>")
    for key in data:
        if key not in _SPEC_SECTIONS:
            raise SpecError(key, f"unknown section (known: {', '.join(sorted(_SPEC_SECTIONS))})")
    sweep = data.get("sweep")
    if not isinstance(sweep, Mapping):
        raise SpecError("sweep", "missing [sweep] table (name, scenario, mode, seeds)")
    _check_keys(sweep, "sweep", _SWEEP_KEYS)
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
    seeds = _read_seeds(sweep.get("seeds", 1) if seeds_override is None else seeds_override)
    safety_filter = sweep.get("safety_filter")
    if safety_filter is not None and not isinstance(safety_filter, bool) and safety_filter != "both":
        raise SpecError("sweep.safety_filter", f"{safety_filter!r} must be true or false, or \"both\" "
                        "(default: offline runs the pure law, live runs the controller's safety layer)")
    plant = sweep.get("plant", "rk4")
    if plant not in PLANTS:
        raise SpecError("sweep.plant", f"{plant!r} must be one of {', '.join(PLANTS)}")
    if plant == "sampled" and mode != "offline":
        raise SpecError("sweep.plant", "'sampled' is an offline simulator; live runs use lbcs up's plant")
    grid_rule = sweep.get("grid_rule", "product")
    if grid_rule not in GRID_RULES:
        raise SpecError("sweep.grid_rule", f"{grid_rule!r} must be one of {', '.join(GRID_RULES)}")
    grid = _read_grid(data.get("grid", {}), plant)
    fixed = _read_set(data.get("set", {}), dict(grid), plant)
    extra = _read_cells(data.get("cell", []), dict(grid), plant)
    return SweepSpec(name=name, path=path.resolve(), scenario_path=scenario_path, base=base, mode=mode,
                     seeds=seeds, grid=grid, fixed=fixed, placement=_read_placement(data.get("placement", {})),
                     live=_read_live(data.get("live", {})), description=str(sweep.get("description", "")),
                     safety_filter=safety_filter, plant=plant, grid_rule=grid_rule, extra_cells=extra)


def _check_keys(table: Mapping[str, Any], section: str, known: set[str]) -> None:
    for key in table:
        if key not in known:
            raise SpecError(f"{section}.{key}", f"unknown key (known: {', '.join(sorted(known))})")


def _read_seeds(raw: Any) -> tuple[int, ...]:
    """A count N (seeds 0..N-1) or a list of distinct seeds >= 0."""
    if not isinstance(raw, list):
        return tuple(range(int(_number(raw, "sweep.seeds", lo=1, integer=True))))
    if not raw:
        raise SpecError("sweep.seeds", "empty list")
    seeds = tuple(int(_number(s, "sweep.seeds", lo=0, integer=True)) for s in raw)
    if len(set(seeds)) != len(seeds):
        raise SpecError("sweep.seeds", f"{raw!r} has repeated seeds")
    return seeds


def _read_grid(raw: Any, plant: str = "rk4") -> tuple[tuple[str, tuple[Any, ...]], ...]:
    if not isinstance(raw, Mapping):
        raise SpecError("grid", "must be a table of dotted scenario paths to lists of values")
    grid = []
    for key, values in flatten(raw):
        if not isinstance(values, list) or not values:
            raise SpecError(f"grid.{key}", f"{values!r} must be a non-empty list of values")
        _check_path(key, f"grid.{key}", plant)
        grid.append((key, tuple(values)))
    return tuple(grid)


def _read_cells(raw: Any, grid: Mapping[str, Any], plant: str = "rk4") -> tuple[dict[str, Any], ...]:
    """``[[cell]]`` tables: extra cells, each setting some keys (grid keys or any other path);
    the grid keys it does not set are at the baseline."""
    if not isinstance(raw, list) or not all(isinstance(c, Mapping) for c in raw):
        raise SpecError("cell", "must be an array of tables ([[cell]]) of dotted paths to values")
    cells = []
    for i, table in enumerate(raw):
        cell = dict(flatten(table))
        if not cell:
            raise SpecError(f"cell[{i}]", "empty: give the values this cell changes")
        for key in cell:
            _check_path(key, f"cell[{i}].{key}", plant)
        cells.append(cell)
    return tuple(cells)


def _read_set(raw: Any, grid: Mapping[str, Any], plant: str = "rk4") -> tuple[tuple[str, Any], ...]:
    if not isinstance(raw, Mapping):
        raise SpecError("set", "must be a table of dotted scenario paths to values")
    fixed = []
    for key, value in flatten(raw):
        _check_path(key, f"set.{key}", plant)
        if key in grid:
            raise SpecError(f"set.{key}", "also in [grid]; give it in one place")
        fixed.append((key, value))
    return tuple(fixed)


def _read_placement(raw: Mapping[str, Any]) -> Placement:
    _check_keys(raw, "placement", _PLACEMENT_KEYS)
    rule = raw.get("rule", "auto")
    if rule not in _PLACEMENT_RULES:
        raise SpecError("placement.rule", f"{rule!r} must be one of {', '.join(_PLACEMENT_RULES)}")
    center = raw.get("center")
    if center is not None:
        if not isinstance(center, list) or len(center) != 2:
            raise SpecError("placement.center", f"{center!r} must be [x_m, y_m]")
        center = tuple(float(_number(c, "placement.center")) for c in center)
    spn, gap = raw.get("spread_per_sqrt_n_m"), raw.get("min_gap_m")
    return Placement(
        rule=rule,
        jitter_m=float(_number(raw.get("jitter_m", 0.5), "placement.jitter_m", lo=0)),
        jitter_heading_rad=float(_number(raw.get("jitter_heading_rad", 0.3), "placement.jitter_heading_rad", lo=0)),
        spread_per_sqrt_n_m=None if spn is None else float(_number(spn, "placement.spread_per_sqrt_n_m", lo=0)),
        center=center,
        min_gap_m=None if gap is None else float(_number(gap, "placement.min_gap_m", lo=0)),
        max_tries=int(_number(raw.get("max_tries", 50), "placement.max_tries", lo=1, integer=True)),
    )


def _read_live(raw: Mapping[str, Any]) -> LiveOptions:
    _check_keys(raw, "live", _LIVE_KEYS)
    timeout = raw.get("timeout_s")
    live = LiveOptions(
        speedup=float(_number(raw.get("speedup", 10.0), "live.speedup", lo=0)),
        parallel=int(_number(raw.get("parallel", 1), "live.parallel", lo=1, integer=True)),
        timeout_s=None if timeout is None else float(_number(timeout, "live.timeout_s", lo=0)),
        lockstep=bool(raw.get("lockstep", False)),
    )
    if live.parallel > 4:
        raise SpecError("live.parallel", f"{live.parallel} live missions at a time will starve the CPU (max 4)")
    return live


def _check_path(path: str, spec_key: str, plant: str = "rk4") -> None:
    """A dotted path must name a scenario section or key (``landmarks[0].x`` indexes arrays),
    or with ``plant = "sampled"`` a condition of the sampled run (``sampled.lag_s``)."""
    from interfaces.scenario import SECTION_KEYS  # the scenario's own list of keys

    parts = path.split(".")
    if parts[0] == "sampled":
        if plant != "sampled":
            raise SpecError(spec_key, "sampled.* keys need [sweep] plant = \"sampled\"")
        if len(parts) != 2 or parts[1] not in SAMPLED_KEYS:
            raise SpecError(spec_key, f"unknown key '{path}' (known: "
                                      f"{', '.join('sampled.' + k for k in sorted(SAMPLED_KEYS))})")
        return
    m = re.fullmatch(r"(landmarks|obstacles)(?:\[(\d+)\])?", parts[0])
    if m:
        if m.group(2) is None and len(parts) > 1:
            raise SpecError(spec_key, f"index the array: {parts[0]}[k].{'.'.join(parts[1:])}")
        if len(parts) > 2 or (len(parts) == 2 and parts[1] not in ("x", "y", "r")):
            raise SpecError(spec_key, f"unknown scenario path '{path}' (disc keys: x, y, r)")
        return
    section = parts[0]
    if section not in SECTION_KEYS:
        raise SpecError(spec_key, f"unknown scenario section '{section}' "
                                  f"(known: {', '.join(sorted(SECTION_KEYS))})")
    if len(parts) == 1:
        return
    if parts[1] not in SECTION_KEYS[section]:
        raise SpecError(spec_key, f"unknown scenario key '{section}.{parts[1]}' "
                                  f"(known in [{section}]: {', '.join(sorted(SECTION_KEYS[section]))})")
    if len(parts) > 2 and not (section == "vehicles" and parts[1] == "random" and len(parts) == 3
                               or section == "target"):
        raise SpecError(spec_key, f"unknown scenario path '{path}'")


def set_path(data: dict, path: str, value: Any) -> None:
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
