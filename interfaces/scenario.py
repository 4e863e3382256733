"""Scenario files: typed, validated configuration of a mission.

A scenario is a TOML file (documented in ``docs/scenarios.md``). It is parsed into frozen
dataclasses here, at the boundary; everything downstream trusts the values. Every rejection
raises :class:`ScenarioError` naming the offending field and value.

The same structure travels on the wire inside the mission message (:func:`scenario_to_dict`,
:func:`scenario_from_dict`), so a late-joining process sees exactly what the mission loaded.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from interfaces.ids import id_problem

FORMS = ("paper", "exact")
SWITCHING_RULES = ("paper", "distance", "arrival")  # paper: (18) as printed, nothing added


class ScenarioError(ValueError):
    """A scenario value is invalid. ``field`` is the dotted path of the offending key."""

    def __init__(self, field_name: str, value: Any, reason: str) -> None:
        self.field = field_name
        self.value = value
        self.reason = reason
        shown = repr(value) if field_name == "<file>" else _short(value)  # a path is shown whole: its name is at the end
        super().__init__(f"scenario field '{field_name}' = {shown}: {reason}")


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def protective_radius(eps1: float, eps2: float, eta: float, l: float) -> float:
    """r_V = sqrt((2 eps1 + eta)^2 + (2 eps2 + l)^2) / 2: the disc that covers the car and clearances."""
    return math.hypot(2.0 * eps1 + eta, 2.0 * eps2 + l) / 2.0


@dataclass(frozen=True)
class VehicleGeometry:
    eps1: float = 0.1
    eps2: float = 0.1
    l: float = 1.0
    eta: float = 2.0
    v_max: float = 1.0
    phi_max: float = math.atan(2.0)
    chi: float = 1.0

    @property
    def r_v(self) -> float:
        return protective_radius(self.eps1, self.eps2, self.eta, self.l)

    @property
    def w_max(self) -> float:
        """Turn-rate bound guaranteed by (26)-(27): |w| <= 2 v_max / eta."""
        return 2.0 * self.v_max / self.eta


@dataclass(frozen=True)
class ControllerConfig:
    alpha: float = 1e-6
    delta: tuple[float, ...] | float = 0.2
    gamma: tuple[float, ...] | float = 0.1
    beta: tuple[tuple[float, ...], ...] | float = 10.0
    lam: tuple[tuple[float, ...], ...] | float = 10.0
    zeta: float = 1.0
    form: str = "exact"
    switching: str = "arrival"
    rest_capture: bool = True
    pass_capture: bool = True
    capture_margin_m: float = 5.0
    rest_speed_m_s: float = 0.01
    rest_time_s: float = 5.0
    stall_time_s: float = 30.0


@dataclass(frozen=True)
class NoiseConfig:
    xi: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class ImpairmentConfig:
    """Impairments of the live pose path (plant -> controller); the plant itself is untouched."""

    pos_sigma_m: float = 0.0
    heading_sigma_rad: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    drop_prob: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class SimulationConfig:
    dt: float = 0.01
    t_end: float = 600.0
    log_every: int = 10
    stop_on_convergence: bool = False


@dataclass(frozen=True)
class LiveConfig:
    controller_rate_hz: float = 20.0
    plant_rate_hz: float = 50.0
    pose_timeout_s: float = 0.5
    command_timeout_s: float = 0.5
    physics_rate_hz: float = 100.0
    settle_speed_m_s: float = 0.01
    settle_time_s: float = 2.0
    fail_on_collision: bool = True
    t_limit_s: float = 0.0  # 0: simulation.t_end


@dataclass(frozen=True)
class SafetyConfig:
    """What the safety layer (lbcs_control.safety) assumes of the vehicles; the blind time is
    ``live.command_timeout_s``. Defaults: ArduPilot Rover's (ATC_ACCEL_MAX 1 m/s/s,
    ATC_DECEL_MAX = ATC_ACCEL_MAX, ATC_STR_ACC_MAX 120 deg/s/s) and 0.1 s of lag."""

    margin_m: float = 0.1  # added to 2 r_V (pairs) and r_V (obstacles)
    accel_m_s2: float = 1.0  # the fastest a vehicle speeds up
    decel_m_s2: float = 1.0  # the deceleration a braking vehicle is sure to achieve
    turn_accel_rad_s2: float = math.radians(120.0)  # how fast the turn rate changes
    lag_s: float = 0.1  # tick to actuator: link latency + actuator dead time


@dataclass(frozen=True)
class Scenario:
    name: str
    poses: np.ndarray  # (n, 3): x_m, y_m, theta_rad
    geometry: VehicleGeometry
    controller: ControllerConfig
    landmarks: np.ndarray  # (m, 3): x_m, y_m, r_m, in the order visited
    target: np.ndarray  # (3,): x_m, y_m, r_m
    obstacles: np.ndarray  # (q, 3): x_m, y_m, r_m
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    impairment: ImpairmentConfig = field(default_factory=ImpairmentConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    live: LiveConfig = field(default_factory=LiveConfig)
    description: str = ""
    vehicle_ids: tuple[str, ...] = ()
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    @property
    def n(self) -> int:
        return int(self.poses.shape[0])

    @property
    def waypoints(self) -> np.ndarray:
        """Landmarks then the target, shape (m + 1, 3): subsystem p (1-based) steers to row p - 1."""
        return np.vstack([self.landmarks.reshape(-1, 3), self.target.reshape(1, 3)])

    def with_overrides(self, **changes: Any) -> "Scenario":
        """A copy with sections replaced (``controller=``, ``noise=`` ...), validated again."""
        data = scenario_to_dict(self)
        for section, value in changes.items():
            data[section] = value
        return scenario_from_dict(data)


# ----------------------------------------------------------------------------------------------
# Parsing


SECTION_KEYS: dict[str, set[str]] = {
    "meta": {"name", "description"},
    "vehicles": {"n", "poses", "random", "ids"},
    "vehicle": {"eps1", "eps2", "l", "eta", "v_max", "phi_max", "chi"},
    "controller": {
        "alpha", "delta", "gamma", "beta", "lambda", "zeta", "form", "switching", "rest_capture", "pass_capture",
        "capture_margin_m", "rest_speed_m_s", "rest_time_s", "stall_time_s",
    },
    "landmarks": set(),
    "target": {"x", "y", "r"},
    "obstacles": set(),
    "noise": {"xi", "seed"},
    "impairment": {"pos_sigma_m", "heading_sigma_rad", "delay_ms", "jitter_ms", "drop_prob", "seed"},
    "simulation": {"dt", "t_end", "log_every", "stop_on_convergence"},
    "live": {"controller_rate_hz", "plant_rate_hz", "pose_timeout_s", "command_timeout_s",
             "physics_rate_hz", "settle_speed_m_s", "settle_time_s", "fail_on_collision", "t_limit_s"},
    "safety": {"margin_m", "accel_m_s2", "decel_m_s2", "turn_accel_rad_s2", "lag_s"},
}
_RANDOM_KEYS = {"seed", "center", "spread_m", "min_gap_m"}
_DISC_KEYS = {"x", "y", "r"}


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError("<file>", str(path), f"cannot read: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<file>", str(path), f"not valid TOML: {exc}") from None
    if not data:
        raise ScenarioError("<file>", str(path), "empty file (nothing but blanks or comments): a scenario "
                            "needs at least [vehicles] and [target] (docs/scenarios.md)")
    data.setdefault("meta", {}).setdefault("name", path.stem)
    return scenario_from_dict(data)


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Validate a parsed scenario mapping (TOML or the mission message) into a :class:`Scenario`."""
    if not isinstance(data, Mapping):
        raise ScenarioError("<root>", data, "must be a table")
    if not data:
        raise ScenarioError("<root>", data, "empty scenario: it needs at least [vehicles] and [target]")
    for key in data:
        if key not in SECTION_KEYS:
            raise ScenarioError(str(key), data[key], f"unknown section (known: {', '.join(sorted(SECTION_KEYS))})")
    for section in ("meta", "vehicles", "vehicle", "controller", "target", "noise", "impairment", "simulation",
                    "live", "safety"):
        value = data.get(section, {})
        if not isinstance(value, Mapping):
            raise ScenarioError(section, value, "must be a table")
        for key in value:
            if key not in SECTION_KEYS[section]:
                known = ", ".join(sorted(SECTION_KEYS[section]))
                raise ScenarioError(f"{section}.{key}", value[key], f"unknown key (known: {known})")
    if "vehicles" not in data:
        raise ScenarioError("vehicles", None, "missing section")
    if "target" not in data:
        raise ScenarioError("target", None, "missing section")

    meta = data.get("meta", {})
    name = _string(meta.get("name", "scenario"), "meta.name")
    description = _string(meta.get("description", ""), "meta.description")
    geometry = _geometry(data.get("vehicle", {}))
    landmarks = _discs(data.get("landmarks", []), "landmarks")
    target = _disc(data["target"], "target")
    obstacles = _discs(data.get("obstacles", []), "obstacles")
    poses, ids = _vehicles(data["vehicles"], geometry, obstacles)
    n, m, q = poses.shape[0], landmarks.shape[0], obstacles.shape[0]
    controller = _controller(data.get("controller", {}), n, m, q)
    noise = NoiseConfig(
        xi=_number(data.get("noise", {}).get("xi", 0.0), "noise.xi", lo=0.0, hi=1.0),
        seed=_integer(data.get("noise", {}).get("seed", 0), "noise.seed", lo=0),
    )
    impairment = _impairment(data.get("impairment", {}))
    simulation = _simulation(data.get("simulation", {}))
    live = _live(data.get("live", {}))
    safety = _safety(data.get("safety", {}))
    scenario = Scenario(
        name=name, poses=poses, geometry=geometry, controller=controller, landmarks=landmarks,
        target=target, obstacles=obstacles, noise=noise, impairment=impairment,
        simulation=simulation, live=live, description=description, vehicle_ids=ids, safety=safety,
    )
    _check_feasible(scenario)
    return scenario


def _string(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise ScenarioError(name, value, "must be a string")
    return value


def _number(value: Any, name: str, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(name, value, "must be a number")
    x = float(value)
    if not math.isfinite(x):
        raise ScenarioError(name, value, "must be finite (no NaN or inf)")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise ScenarioError(name, value, f"must be {'>' if lo_open else '>='} {lo}")
    if hi is not None and x > hi:
        raise ScenarioError(name, value, f"must be <= {hi}")
    return x


def _integer(value: Any, name: str, *, lo: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(name, value, "must be an integer")
    if lo is not None and value < lo:
        raise ScenarioError(name, value, f"must be >= {lo}")
    return int(value)


def _boolean(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise ScenarioError(name, value, "must be true or false")
    return value


def _choice(value: Any, name: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ScenarioError(name, value, f"must be one of {', '.join(choices)}")
    return str(value)


def _disc(value: Any, name: str) -> np.ndarray:
    if not isinstance(value, Mapping):
        raise ScenarioError(name, value, "must be a table with x, y, r")
    for key in value:
        if key not in _DISC_KEYS:
            raise ScenarioError(f"{name}.{key}", value[key], "unknown key (known: r, x, y)")
    for key in ("x", "y", "r"):
        if key not in value:
            raise ScenarioError(f"{name}.{key}", None, "missing")
    x = _number(value["x"], f"{name}.x")
    y = _number(value["y"], f"{name}.y")
    r = _number(value["r"], f"{name}.r", lo=0.0, lo_open=True)
    return np.array([x, y, r], dtype=float)


def _discs(value: Any, name: str) -> np.ndarray:
    if not isinstance(value, list):
        raise ScenarioError(name, value, "must be an array of tables with x, y, r")
    rows = [_disc(item, f"{name}[{k}]") for k, item in enumerate(value)]
    return np.array(rows, dtype=float).reshape(-1, 3)


def _geometry(section: Mapping[str, Any]) -> VehicleGeometry:
    d = VehicleGeometry()
    phi_max = _number(section.get("phi_max", d.phi_max), "vehicle.phi_max", lo=0.0, lo_open=True)
    if phi_max >= math.pi / 2:
        raise ScenarioError("vehicle.phi_max", phi_max, "must be below pi/2")
    return VehicleGeometry(
        eps1=_number(section.get("eps1", d.eps1), "vehicle.eps1", lo=0.0),
        eps2=_number(section.get("eps2", d.eps2), "vehicle.eps2", lo=0.0),
        l=_number(section.get("l", d.l), "vehicle.l", lo=0.0, lo_open=True),
        eta=_number(section.get("eta", d.eta), "vehicle.eta", lo=0.0, lo_open=True),
        v_max=_number(section.get("v_max", d.v_max), "vehicle.v_max", lo=0.0, lo_open=True),
        phi_max=phi_max,
        chi=_number(section.get("chi", d.chi), "vehicle.chi", lo=0.0, lo_open=True),
    )


def _vehicles(section: Mapping[str, Any], geometry: VehicleGeometry,
              obstacles: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    has_poses, has_random = "poses" in section, "random" in section
    if has_poses == has_random:
        raise ScenarioError("vehicles", dict(section), "give exactly one of 'poses' or 'random'")
    if has_poses:
        raw = section["poses"]
        if not isinstance(raw, list) or not raw:
            raise ScenarioError("vehicles.poses", raw, "must be a non-empty array of [x, y, theta]")
        rows = []
        for i, pose in enumerate(raw):
            if not isinstance(pose, list) or len(pose) != 3:
                raise ScenarioError(f"vehicles.poses[{i}]", pose, "must be [x_m, y_m, theta_rad]")
            rows.append([_number(v, f"vehicles.poses[{i}]") for v in pose])
        poses = np.array(rows, dtype=float)
        if "n" in section and _integer(section["n"], "vehicles.n", lo=1) != len(rows):
            raise ScenarioError("vehicles.n", section["n"], f"does not match the {len(rows)} poses given")
    else:
        if "n" not in section:
            raise ScenarioError("vehicles.n", None, "missing (required with 'random')")
        n = _integer(section["n"], "vehicles.n", lo=1)
        poses = _random_poses(section["random"], n, geometry.r_v, obstacles)
    n = poses.shape[0]
    ids_raw = section.get("ids", [f"v{i}" for i in range(n)])
    if not isinstance(ids_raw, list) or len(ids_raw) != n:
        raise ScenarioError("vehicles.ids", ids_raw, f"must be a list of {n} names")
    ids = tuple(_string(v, f"vehicles.ids[{i}]") for i, v in enumerate(ids_raw))
    for i, vid in enumerate(ids):
        problem = id_problem(vid)
        if problem:  # an id is a key chunk: the services build keys from it
            raise ScenarioError(f"vehicles.ids[{i}]", vid, problem)
    if len(set(ids)) != n:
        raise ScenarioError("vehicles.ids", ids_raw, "names must be unique")
    return poses, ids


def _random_poses(spec: Any, n: int, r_v: float, obstacles: np.ndarray) -> np.ndarray:
    if not isinstance(spec, Mapping):
        raise ScenarioError("vehicles.random", spec, "must be a table (seed, center, spread_m, min_gap_m)")
    for key in spec:
        if key not in _RANDOM_KEYS:
            raise ScenarioError(f"vehicles.random.{key}", spec[key], f"unknown key (known: {', '.join(sorted(_RANDOM_KEYS))})")
    seed = _integer(spec.get("seed", 0), "vehicles.random.seed", lo=0)
    center = spec.get("center", [0.0, 0.0])
    if not isinstance(center, list) or len(center) != 2:
        raise ScenarioError("vehicles.random.center", center, "must be [x_m, y_m]")
    cx, cy = (_number(v, "vehicles.random.center") for v in center)
    spread = _number(spec.get("spread_m", 10.0), "vehicles.random.spread_m", lo=0.0, lo_open=True)
    gap = _number(spec.get("min_gap_m", 0.5), "vehicles.random.min_gap_m", lo=0.0)
    min_dist = 2.0 * r_v + gap
    _check_packing(n, spread, min_dist)
    rng = np.random.default_rng(seed)
    placed, tries = _place_discs(rng, n, (cx, cy), spread, min_dist, obstacles, r_v, gap)
    if len(placed) < n:
        cover = n * math.pi * min_dist ** 2 / 4.0 / (spread + min_dist) ** 2
        raise ScenarioError(
            "vehicles.random.spread_m", spread,
            f"placed only {len(placed)} of {n} vehicles {min_dist:.2f} m apart (2 r_V + min_gap_m) in "
            f"{tries:,} random draws: {n} discs would cover {100 * cover:.0f} % of the area, and random "
            f"placement jams near {100 * RANDOM_JAMMING_COVERAGE:.0f} % (less with obstacles); enlarge "
            f"spread_m to about {_spread_for_cover(n, min_dist, 0.4):.0f} m or give vehicles.poses")
    theta = rng.uniform(-math.pi, math.pi, size=n)
    return np.column_stack([np.array(placed).reshape(-1, 2), theta])


# Random placement is random sequential adsorption: discs of diameter d = 2 r_V + min_gap_m
# dropped one by one, each kept if it is d from every kept one. It can never exceed the
# densest packing, and in practice jams near 55 % of the area (the RSA jamming coverage of
# discs, 0.547); past that no number of draws places the rest. Both are checked up front so
# that an impossible request fails at once, and the draws are capped so a hopeless one stops.
RANDOM_JAMMING_COVERAGE = 0.547
MAX_PLACEMENT_DRAWS = 2_000_000
JAMMING_CHECK_MIN_N = 100  # below, edge effects dominate and the capped draws are cheap anyway


def max_discs_in_square(side_m: float, min_dist_m: float) -> int:
    """Most points that fit in a square of ``side_m`` at least ``min_dist_m`` apart: Oler's bound
    n <= 2 A / (sqrt(3) d^2) + P / (2 d) + 1 for a convex region of area A and perimeter P."""
    if min_dist_m <= 0.0:
        return math.inf  # type: ignore[return-value]
    ratio = side_m / min_dist_m
    return int(math.floor(2.0 * ratio * ratio / math.sqrt(3.0) + 2.0 * ratio + 1.0 + 1e-9))


def _spread_for_cover(n: int, min_dist: float, cover: float) -> float:
    """The square side s for which n discs of diameter ``min_dist`` cover ``cover`` of (s + d)^2."""
    return math.sqrt(n * math.pi * min_dist ** 2 / 4.0 / cover) - min_dist


def _check_packing(n: int, spread: float, min_dist: float) -> None:
    """Fail fast, with the reason, when ``n`` vehicles cannot fit ``min_dist`` apart at all."""
    if min_dist <= 0.0 or n <= 1:
        return
    limit = max_discs_in_square(spread, min_dist)
    if n > limit:
        # the smallest side whose bound admits n: solve 2 r^2 / sqrt 3 + 2 r + 1 = n for r = s / d
        a, b, c = 2.0 / math.sqrt(3.0), 2.0, 1.0 - n
        need = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a) * min_dist
        raise ScenarioError(
            "vehicles.random.spread_m", spread,
            f"cannot place {n} vehicles {min_dist:.2f} m apart (2 r_V + min_gap_m) in a {spread:g} m square: "
            f"at most {limit} fit even packed perfectly (Oler's packing bound); random placement needs "
            f"spread_m of about {_spread_for_cover(n, min_dist, 0.4):.0f} m (the bound alone: {need:.0f} m)")
    cover = n * math.pi * min_dist ** 2 / 4.0 / (spread + min_dist) ** 2
    if n >= JAMMING_CHECK_MIN_N and cover > RANDOM_JAMMING_COVERAGE:
        raise ScenarioError(
            "vehicles.random.spread_m", spread,
            f"cannot place {n} vehicles {min_dist:.2f} m apart at random in a {spread:g} m square: they would "
            f"cover {100 * cover:.0f} % of it and random placement jams near "
            f"{100 * RANDOM_JAMMING_COVERAGE:.0f} %; enlarge spread_m to about "
            f"{_spread_for_cover(n, min_dist, 0.4):.0f} m or give vehicles.poses")


def _place_discs(rng: np.random.Generator, n: int, center: tuple[float, float], spread: float,
                 min_dist: float, obstacles: np.ndarray, r_v: float,
                 gap: float) -> tuple[list[tuple[float, float]], int]:
    """Draw centres uniformly in the square until ``n`` are ``min_dist`` apart and clear of the
    obstacles by ``r_v + gap``; at most ``200 n + 1000`` (and MAX_PLACEMENT_DRAWS) draws.

    A grid of cells ``min_dist`` wide makes each draw cost O(1): a centre closer than
    ``min_dist`` can only be in the 3 x 3 cells around. The draws and the decisions are those of
    the plain pairwise check, so a seed places the vehicles where it always did."""
    cx, cy = center
    half = spread / 2.0
    cell = min_dist if min_dist > 0.0 else 1.0
    grid: dict[tuple[int, int], list[tuple[float, float]]] = {}
    placed: list[tuple[float, float]] = []
    obs = [(float(ox), float(oy), float(r) + r_v + gap) for ox, oy, r in obstacles]
    uniform, sqrt, floor = rng.uniform, math.sqrt, math.floor
    limit = min(200 * n + 1000, MAX_PLACEMENT_DRAWS)
    tries = 0
    get = grid.get
    while len(placed) < n and tries < limit:
        tries += 1
        dx, dy = uniform(-half, half, size=2)
        x, y = cx + float(dx), cy + float(dy)
        i, j = floor(x / cell), floor(y / cell)
        if _any_within(get, i, j, x, y, min_dist, sqrt):
            continue
        if obs and any(sqrt((ox - x) * (ox - x) + (oy - y) * (oy - y)) < rr for ox, oy, rr in obs):
            continue
        placed.append((x, y))
        grid.setdefault((i, j), []).append((x, y))
    return placed, tries


def _any_within(get: Callable[..., Any], i: int, j: int, x: float, y: float, min_dist: float,
                sqrt: Callable[[float], float]) -> bool:
    """True when a centre in the 3 x 3 cells around (i, j) is closer than ``min_dist`` to (x, y)."""
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for px, py in get((i + di, j + dj), ()):
                ex, ey = px - x, py - y
                if sqrt(ex * ex + ey * ey) < min_dist:
                    return True
    return False


def _per_index(value: Any, name: str, length: int, *, lo: float = 0.0) -> tuple[float, ...] | float:
    """A scalar, or one value per index (vehicle or subsystem)."""
    if isinstance(value, list):
        if len(value) != length:
            raise ScenarioError(name, value, f"must be a number or a list of {length} numbers")
        return tuple(_number(v, f"{name}[{k}]", lo=lo) for k, v in enumerate(value))
    return _number(value, name, lo=lo)


def _matrix(value: Any, name: str, rows: int, cols: int) -> tuple[tuple[float, ...], ...] | float:
    if isinstance(value, list):
        if len(value) != rows or not all(isinstance(r, list) and len(r) == cols for r in value):
            raise ScenarioError(name, value, f"must be a number or a {rows} x {cols} array")
        return tuple(tuple(_number(v, f"{name}[{i}][{j}]", lo=0.0) for j, v in enumerate(r))
                     for i, r in enumerate(value))
    return _number(value, name, lo=0.0)


def _controller(section: Mapping[str, Any], n: int, m: int, q: int) -> ControllerConfig:
    d = ControllerConfig()
    beta = _matrix(section.get("beta", d.beta), "controller.beta", n, n)
    if not isinstance(beta, float):
        b = np.array(beta)
        if not np.allclose(b, b.T):
            raise ScenarioError("controller.beta", beta, "must be symmetric (beta_ij = beta_ji)")
    switching = _choice(section.get("switching", d.switching), "controller.switching", SWITCHING_RULES)
    # "paper" is (18) with nothing added: the captures are off whatever the file says, so
    # what is printed and sent on the wire is what runs.
    additions = switching != "paper"
    return ControllerConfig(
        alpha=_number(section.get("alpha", d.alpha), "controller.alpha", lo=0.0, lo_open=True),
        delta=_per_index(section.get("delta", d.delta), "controller.delta", m + 1),
        gamma=_per_index(section.get("gamma", d.gamma), "controller.gamma", n),
        beta=beta,
        lam=_matrix(section.get("lambda", d.lam), "controller.lambda", n, q),
        zeta=_number(section.get("zeta", d.zeta), "controller.zeta", lo=0.0, lo_open=True),
        form=_choice(section.get("form", d.form), "controller.form", FORMS),
        switching=switching,
        rest_capture=_boolean(section.get("rest_capture", d.rest_capture), "controller.rest_capture") and additions,
        pass_capture=_boolean(section.get("pass_capture", d.pass_capture), "controller.pass_capture") and additions,
        capture_margin_m=_number(section.get("capture_margin_m", d.capture_margin_m), "controller.capture_margin_m", lo=0.0),
        rest_speed_m_s=_number(section.get("rest_speed_m_s", d.rest_speed_m_s), "controller.rest_speed_m_s", lo=0.0, lo_open=True),
        # A window of the law's commanded motion (lbcs_control.switching): 0 is no window.
        rest_time_s=_number(section.get("rest_time_s", d.rest_time_s), "controller.rest_time_s", lo=0.0, lo_open=True),
        stall_time_s=_number(section.get("stall_time_s", d.stall_time_s), "controller.stall_time_s", lo=0.0, lo_open=True),
    )


def _impairment(section: Mapping[str, Any]) -> ImpairmentConfig:
    return ImpairmentConfig(
        pos_sigma_m=_number(section.get("pos_sigma_m", 0.0), "impairment.pos_sigma_m", lo=0.0),
        heading_sigma_rad=_number(section.get("heading_sigma_rad", 0.0), "impairment.heading_sigma_rad", lo=0.0),
        delay_ms=_number(section.get("delay_ms", 0.0), "impairment.delay_ms", lo=0.0, hi=10_000.0),
        jitter_ms=_number(section.get("jitter_ms", 0.0), "impairment.jitter_ms", lo=0.0, hi=10_000.0),
        drop_prob=_number(section.get("drop_prob", 0.0), "impairment.drop_prob", lo=0.0, hi=1.0),
        seed=_integer(section.get("seed", 0), "impairment.seed", lo=0),
    )


def _simulation(section: Mapping[str, Any]) -> SimulationConfig:
    d = SimulationConfig()
    dt = _number(section.get("dt", d.dt), "simulation.dt", lo=0.0, lo_open=True)
    t_end = _number(section.get("t_end", d.t_end), "simulation.t_end", lo=0.0, lo_open=True)
    if dt > t_end:
        raise ScenarioError("simulation.dt", dt, f"must not exceed simulation.t_end = {t_end}")
    return SimulationConfig(
        dt=dt, t_end=t_end,
        log_every=_integer(section.get("log_every", d.log_every), "simulation.log_every", lo=1),
        stop_on_convergence=_boolean(section.get("stop_on_convergence", d.stop_on_convergence),
                                     "simulation.stop_on_convergence"),
    )


def _live(section: Mapping[str, Any]) -> LiveConfig:
    d = LiveConfig()
    return LiveConfig(
        controller_rate_hz=_number(section.get("controller_rate_hz", d.controller_rate_hz), "live.controller_rate_hz", lo=0.1, hi=1000.0),
        plant_rate_hz=_number(section.get("plant_rate_hz", d.plant_rate_hz), "live.plant_rate_hz", lo=0.1, hi=1000.0),
        pose_timeout_s=_number(section.get("pose_timeout_s", d.pose_timeout_s), "live.pose_timeout_s", lo=0.0, lo_open=True),
        command_timeout_s=_number(section.get("command_timeout_s", d.command_timeout_s), "live.command_timeout_s", lo=0.0, lo_open=True),
        physics_rate_hz=_number(section.get("physics_rate_hz", d.physics_rate_hz), "live.physics_rate_hz", lo=1.0, hi=10000.0),
        settle_speed_m_s=_number(section.get("settle_speed_m_s", d.settle_speed_m_s), "live.settle_speed_m_s", lo=0.0, lo_open=True),
        settle_time_s=_number(section.get("settle_time_s", d.settle_time_s), "live.settle_time_s", lo=0.0),
        fail_on_collision=_boolean(section.get("fail_on_collision", d.fail_on_collision), "live.fail_on_collision"),
        t_limit_s=_number(section.get("t_limit_s", d.t_limit_s), "live.t_limit_s", lo=0.0),
    )


SAFETY_RATE_MAX = 1e6  # m/s/s or rad/s/s: "instantaneous" (an ideal plant), still a number


def _safety(section: Mapping[str, Any]) -> SafetyConfig:
    d = SafetyConfig()

    def rate(key: str, default: float) -> float:
        return _number(section.get(key, default), f"safety.{key}", lo=0.0, lo_open=True, hi=SAFETY_RATE_MAX)

    return SafetyConfig(
        margin_m=_number(section.get("margin_m", d.margin_m), "safety.margin_m", lo=0.0, hi=100.0),
        accel_m_s2=rate("accel_m_s2", d.accel_m_s2),
        decel_m_s2=rate("decel_m_s2", d.decel_m_s2),
        turn_accel_rad_s2=rate("turn_accel_rad_s2", d.turn_accel_rad_s2),
        lag_s=_number(section.get("lag_s", d.lag_s), "safety.lag_s", lo=0.0, hi=10.0),
    )


def _check_feasible(s: Scenario) -> None:
    """Initial state inside the domain D(L_p) of (17), landmarks ordered as (11) asks."""
    r_v, xy = s.geometry.r_v, s.poses[:, :2]
    pair = _closest_pair_within(xy, 2.0 * r_v)
    if pair is not None:
        i, j, d = pair
        raise ScenarioError(
            f"vehicles.poses[{j}]", xy[j].tolist(),
            f"overlaps vehicle {i}: centres {d:.3f} m apart, need > 2 r_V = {2 * r_v:.3f} m "
            "(initial Q_ij must be > 0)")
    for k, (ox, oy, orad) in enumerate(s.obstacles):
        gap = np.hypot(xy[:, 0] - ox, xy[:, 1] - oy) - (orad + r_v)
        if np.any(gap <= 0.0):
            i = int(np.argmin(gap))
            raise ScenarioError(
                f"obstacles[{k}]", [float(ox), float(oy), float(orad)],
                f"vehicle {i} starts {gap[i] + r_v:.3f} m from the obstacle edge, need > r_V = {r_v:.3f} m "
                "(initial W_ik must be > 0)")
    _check_waypoints(s)
    if s.controller.switching in ("paper", "distance"):
        c0 = xy.mean(axis=0)
        d_lm = np.hypot(*(s.waypoints[:, :2] - c0).T)
        bad = np.nonzero(np.diff(d_lm) <= 0.0)[0]
        if bad.size:
            k = int(bad[0]) + 1
            where = f"landmarks[{k}]" if k < s.landmarks.shape[0] else "target"
            raise ScenarioError(
                where, s.waypoints[k].tolist(),
                f"violates ordering (11) of the distance rule: d_LM = {d_lm[k]:.3f} m is not greater than "
                f"the previous {d_lm[k - 1]:.3f} m from the initial centroid (use switching = \"arrival\")")


_PAIRWISE_MAX_N = 2000  # up to here one n x n distance matrix; beyond, a grid of cells


def _closest_pair_within(xy: np.ndarray, limit: float) -> tuple[int, int, float] | None:
    """The closest pair (i < j, distance) of the points if it is ``<= limit``, else None. Of equal
    distances the first (i, then j) is taken. O(n) with a grid of cells ``limit`` wide."""
    n = xy.shape[0]
    if n < 2:
        return None
    if n <= _PAIRWISE_MAX_N:
        diff = xy[:, None, :] - xy[None, :, :]
        dist = np.sqrt((diff ** 2).sum(-1)) + np.eye(n) * 1e9
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        return (int(i), int(j), float(dist[i, j])) if dist[i, j] <= limit else None
    cell = limit if limit > 0.0 else 1.0
    cells = np.floor(xy / cell).astype(np.int64)
    grid: dict[tuple[int, int], list[int]] = {}
    for k, (ci, cj) in enumerate(cells.tolist()):
        grid.setdefault((ci, cj), []).append(k)
    cand_i: list[int] = []
    cand_j: list[int] = []
    for (ci, cj), members in grid.items():
        for di, dj in ((0, 0), (1, -1), (1, 0), (1, 1), (0, 1)):  # each neighbouring cell pair once
            others = members if (di, dj) == (0, 0) else grid.get((ci + di, cj + dj))
            if not others:
                continue
            for a_pos, a in enumerate(members):
                for b in (others[a_pos + 1:] if (di, dj) == (0, 0) else others):
                    cand_i.append(min(a, b))
                    cand_j.append(max(a, b))
    if not cand_i:
        return None
    ii, jj = np.array(cand_i), np.array(cand_j)
    dist = np.sqrt(((xy[ii] - xy[jj]) ** 2).sum(-1))
    close = dist <= limit
    if not close.any():
        return None
    ii, jj, dist = ii[close], jj[close], dist[close]
    best = np.lexsort((jj, ii, dist))[0]
    return int(ii[best]), int(jj[best]), float(dist[best])


def _check_waypoints(s: Scenario) -> None:
    """A landmark or the target whose centre is inside an obstacle steers the swarm into it; a
    waypoint at the centre of the one before it is no route (the target repeating the last
    landmark adds a subsystem with nothing to do)."""
    names = [f"landmarks[{k}]" for k in range(s.landmarks.shape[0])] + ["target"]
    for name, (wx, wy, wr) in zip(names, s.waypoints):
        for k, (ox, oy, orad) in enumerate(s.obstacles):
            d = math.hypot(wx - ox, wy - oy)
            if d < orad:
                raise ScenarioError(
                    name, [float(wx), float(wy), float(wr)],
                    f"centre lies inside obstacles[{k}] (centre ({ox:g}, {oy:g}), r = {orad:g} m: "
                    f"{d:.3f} m from its centre); the swarm would be steered into the obstacle")
    for k in range(1, len(names)):
        (px, py, _), (wx, wy, wr) = s.waypoints[k - 1], s.waypoints[k]
        if px == wx and py == wy:
            raise ScenarioError(
                names[k], [float(wx), float(wy), float(wr)],
                f"same centre as {names[k - 1]} ({px:g}, {py:g}): consecutive waypoints must differ"
                + (" (drop the last landmark, or move the target)" if names[k] == "target" else ""))


# ----------------------------------------------------------------------------------------------
# Round trip (mission message payload)


def mission_id_for(scenario: Scenario) -> str:
    """The mission id `lbcs mission` gives a scenario by default: its name and a hash of its
    content (the launcher derives the same id without starting a mission)."""
    digest = hashlib.sha256(json.dumps(scenario_to_dict(scenario), sort_keys=True).encode()).hexdigest()
    return f"{scenario.name}-{digest[:8]}"


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """The scenario as plain TOML-able data; :func:`scenario_from_dict` gives it back unchanged."""
    c = s.controller

    def listify(v: Any) -> Any:
        return [listify(x) for x in v] if isinstance(v, tuple) else v

    return {
        "meta": {"name": s.name, "description": s.description},
        "vehicles": {"poses": s.poses.tolist(), "ids": list(s.vehicle_ids)},
        "vehicle": dict(vars(s.geometry)),
        "controller": {
            "alpha": c.alpha, "delta": listify(c.delta), "gamma": listify(c.gamma),
            "beta": listify(c.beta), "lambda": listify(c.lam), "zeta": c.zeta, "form": c.form,
            "switching": c.switching, "rest_capture": c.rest_capture, "pass_capture": c.pass_capture,
            "capture_margin_m": c.capture_margin_m, "rest_speed_m_s": c.rest_speed_m_s,
            "rest_time_s": c.rest_time_s, "stall_time_s": c.stall_time_s,
        },
        "landmarks": [dict(zip("xyr", map(float, row))) for row in s.landmarks],
        "target": dict(zip("xyr", map(float, s.target))),
        "obstacles": [dict(zip("xyr", map(float, row))) for row in s.obstacles],
        "noise": dict(vars(s.noise)),
        "impairment": dict(vars(s.impairment)),
        "simulation": dict(vars(s.simulation)),
        "live": dict(vars(s.live)),
        "safety": dict(vars(s.safety)),
    }
