"""The swarm as a viewer sees it, and its ``foxglove.SceneUpdate`` (JSON form).

:class:`SwarmView` keeps the latest state from decoded bus messages (wire maps, as
``msgpack.unpackb`` gives them): poses (the plant's, else the controller's view), commands,
the scenario, the controller's status (active subsystem, held vehicles, safety
interventions) and the mission's. :meth:`SwarmView.scene` draws it in frame ``world``
(x east, y north, z up):

* ``vehicles``: per vehicle a cube of its footprint (l x eta), an arrow along the heading and
  its id; blue when driven by the law, grey while held (stale pose), orange while the safety
  layer modifies its command, red while it brakes because no safe command exists;
* ``map``: landmarks as flat green discs of their radius (the active one bright and labelled
  "active", passed ones faint), the target yellow, obstacles red, each labelled;
* ``trails``: each vehicle's recent path (line strips, at most ``trail_points`` points);
  ``centroid_path``: the whole centroid path, decimated to at most 1000 points.

The recorder's ``/scene`` channel and ``lbcs foxglove``'s live ``/scene`` are both drawn
here, so one layout opens both. A field that is missing or not finite is skipped, never
drawn as NaN. Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, TypeGuard

import numpy as np

from interfaces.keys import Keys

MAX_PATH_POINTS = 1000
ENTITY_ARRAYS = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
FIELDS = ("x_m", "y_m", "theta_rad", "v_m_s", "w_rad_s")
# vehicle state -> colour of its footprint
STATE_COLORS = {"law": (0.2, 0.4, 0.9, 0.85), "held": (0.55, 0.55, 0.55, 0.85),
                "modified": (1.0, 0.55, 0.0, 0.95), "braking": (0.95, 0.1, 0.1, 0.95)}


def finite(x: Any) -> TypeGuard[float]:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def time_of(ns: int) -> dict[str, int]:
    ns = max(int(ns), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * yaw), "w": math.cos(0.5 * yaw)}}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _text(x: float, y: float, z: float, text: str, size: float = 12.0) -> dict[str, Any]:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": size, "scale_invariant": True,
            "color": _color(1, 1, 1), "text": text}


def _entity(stamp_ns: int, eid: str, metadata: Iterable[tuple[str, str]] = (), **prims: list[Any]) -> dict[str, Any]:
    ent: dict[str, Any] = {"timestamp": time_of(stamp_ns), "frame_id": "world", "id": eid,
                           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                           "metadata": [{"key": k, "value": v} for k, v in metadata]}
    for name in ENTITY_ARRAYS:
        ent[name] = prims.get(name, [])
    return ent


def safety_marks(status: dict[str, Any] | None, vehicle_ids: list[str]) -> dict[str, str]:
    """Vehicles the safety layer acts on at this tick: id -> "modified" or "braking".

    Read from the ControllerStatus fields whose name says ``safety`` or ``intervention``
    (none of them: an empty result): a list of vehicle ids (the field name says whether they
    brake), or one code per vehicle in mission order (0 inactive, 1 modified, 2 or more
    braking). Unknown shapes are ignored: the scene never fails on a status it does not know.
    """
    out: dict[str, str] = {}
    if not isinstance(status, dict):
        return out
    for name, value in status.items():
        lname = name.lower()
        if not isinstance(name, str) or not ("safety" in lname or "intervention" in lname):
            continue
        # ControllerStatus v2: `interventions` is cumulative per vehicle and `safety_exposed` names
        # vehicles certified against all but a partner's partial link loss: neither is an action
        if lname == "interventions" or "exposed" in lname:
            continue
        if not isinstance(value, list) or not value:
            continue
        kind = "braking" if "brak" in lname or "stop" in lname else "modified"
        if all(isinstance(v, str) for v in value):
            for vid in value:
                if out.get(vid) != "braking":
                    out[vid] = kind
        elif len(value) == len(vehicle_ids) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            if "count" in lname or "total" in lname:  # cumulative counts say nothing about this tick
                continue
            for vid, code in zip(vehicle_ids, value):
                if code >= 2 or (code == 1 and kind == "braking"):
                    out[vid] = "braking"
                elif code == 1 and out.get(vid) != "braking":
                    out[vid] = "modified"
    return out


class SwarmView:
    """Latest swarm state from decoded bus messages, and the scene and plots drawn from it."""

    def __init__(self, keys: Keys, trail_points: int = 300, trail_step_m: float = 0.2) -> None:
        self.keys = keys
        self.plant: dict[str, dict[str, Any]] = {}
        self.seen: dict[str, dict[str, Any]] = {}
        self.commanded: dict[str, dict[str, Any]] = {}
        self.scenario: dict[str, Any] | None = None
        self.mission_stamp_ns: int | None = None
        self.status: dict[str, Any] | None = None
        self.mission_status: dict[str, Any] | None = None
        self.trail_points = trail_points
        self.trail_step_m = trail_step_m
        self.trails: dict[str, list[tuple[float, float]]] = {}
        self.path: list[tuple[float, float]] = []
        self.path_stride = 1
        self.path_count = 0
        self._plant_prefix = keys.prefix + "/plant/"
        self._vehicle_prefix = keys.prefix + "/vehicle/"
        # Swarm-wide messages since the last scene, expanded per vehicle only when one is drawn.
        self._batches: list[tuple[dict[str, dict[str, Any]], dict[str, Any]]] = []
        self._batch_keys = {keys.plant_poses: self.plant, keys.poses: self.seen, keys.commands: self.commanded}

    # -- input ---------------------------------------------------------------------------------
    def feed(self, key: str, obj: Any) -> str | None:
        """Take one decoded bus message; what it was for the view ("pose", "command",
        "status", "mission", "mission_status") or None when the view does not use it."""
        if not isinstance(obj, dict):
            return None
        table = self._batch_keys.get(key)
        if table is not None:
            self._batches.append((table, obj))
            return "command" if table is self.commanded else "pose"
        if key.startswith(self._plant_prefix) or key.startswith(self._vehicle_prefix):
            vid = obj.get("vehicle_id")
            if not isinstance(vid, str):
                return None
            if key.endswith("/pose"):
                (self.plant if key.startswith(self._plant_prefix) else self.seen)[vid] = obj
                return "pose"
            if key.endswith("/cmd"):
                self.commanded[vid] = obj
                return "command"
            return None
        if key == self.keys.controller_status:
            self.status = obj
            return "status"
        if key == self.keys.mission_status:
            self.mission_status = obj
            return "mission_status"
        if key == self.keys.mission and isinstance(obj.get("scenario"), dict):
            self.scenario = obj["scenario"]
            if finite(obj.get("stamp_ns")):
                self.mission_stamp_ns = int(obj["stamp_ns"])
            return "mission"
        return None

    @property
    def has_poses(self) -> bool:
        return bool(self.plant or self.seen or any(t is not self.commanded for t, _ in self._batches))

    def _expand_batches(self) -> None:
        """The latest entry of each vehicle from the batches since the last scene, as the
        per-vehicle dicts the scene reads (newest batch first; a malformed batch is skipped)."""
        done: set[tuple[int, str]] = set()
        for table, obj in reversed(self._batches):
            ids = obj.get("vehicle_ids")
            try:
                cols = {f: np.frombuffer(obj[f], dtype="<f8") for f in FIELDS
                        if isinstance(obj.get(f), bytes) and len(obj[f]) % 8 == 0}
                if not isinstance(ids, list) or any(len(c) != len(ids) for c in cols.values()):
                    continue
                stamps = obj.get("pose_stamp_ns")
                stamp = np.frombuffer(stamps, dtype="<i8") if isinstance(stamps, bytes) else None
            except (ValueError, TypeError):
                continue
            for i, vid in enumerate(ids):
                if not isinstance(vid, str) or (id(table), vid) in done:
                    continue
                done.add((id(table), vid))
                entry: dict[str, Any] = {f: float(c[i]) for f, c in cols.items()}
                entry["stamp_ns"] = (int(stamp[i]) if stamp is not None and len(stamp) == len(ids)
                                     else obj.get("stamp_ns"))
                table[vid] = entry
        self._batches.clear()

    # -- state ---------------------------------------------------------------------------------
    def poses(self) -> dict[str, dict[str, Any]]:
        """The latest pose per vehicle: the plant's (the truth), else the controller's view."""
        if self._batches:
            self._expand_batches()
        return self.plant or self.seen

    def vehicle_ids(self) -> list[str]:
        """Mission order when the scenario is known, else sorted; vehicles outside it last."""
        sc = self.scenario or {}
        order = sc.get("vehicles", {}).get("ids") if isinstance(sc.get("vehicles"), dict) else None
        listed = [v for v in order if isinstance(v, str)] if isinstance(order, list) else []
        known = set(listed)
        return listed + sorted(v for v in self.poses() if v not in known)

    def active_subsystem(self) -> int | None:
        """The active p (1-based): the controller's, else the mission's landmark index."""
        for src, field in ((self.status, "subsystem"), (self.mission_status, "landmark_index")):
            if isinstance(src, dict) and isinstance(src.get(field), int) and not isinstance(src.get(field), bool):
                return int(src[field])
        return None

    def vehicle_states(self) -> dict[str, str]:
        """id -> "law", "held", "modified" or "braking" (the colour of its footprint)."""
        ids = self.vehicle_ids()
        held = set(self.status.get("stale") or []) if isinstance(self.status, dict) else set()
        marks = safety_marks(self.status, ids)
        return {v: marks.get(v) or ("held" if v in held else "law") for v in ids}

    def mission_time_s(self, stamp_ns: int) -> float:
        if self.mission_stamp_ns is None:
            self.mission_stamp_ns = stamp_ns
        return (stamp_ns - self.mission_stamp_ns) * 1e-9

    # -- drawing -------------------------------------------------------------------------------
    def scene(self, fallback_ns: int) -> tuple[int, dict[str, Any]]:
        """(stamp, SceneUpdate JSON) of the current state; the stamp is the newest pose's."""
        poses = self.poses()
        stamp = max((int(p["stamp_ns"]) for p in poses.values() if finite(p.get("stamp_ns"))),
                    default=fallback_ns)
        ok = [v for v in self.vehicle_ids() if v in poses and all(finite(poses[v].get(f)) for f in FIELDS[:3])]
        entities = [self._vehicles(stamp, poses, ok)]
        world = self._map(stamp)
        if world is not None:
            entities.append(world)
        if ok:
            self._advance_trails(poses, ok)
            entities.append(self._trails(stamp))
            entities.append(self._centroid(stamp, poses, ok))
        return stamp, {"deletions": [], "entities": entities}

    def _vehicles(self, stamp: int, poses: dict[str, dict[str, Any]], ok: list[str]) -> dict[str, Any]:
        sc = self.scenario or {}
        geo = sc.get("vehicle", {}) if isinstance(sc.get("vehicle"), dict) else {}
        eta = float(geo["eta"]) if finite(geo.get("eta")) else 2.0
        length = float(geo["l"]) if finite(geo.get("l")) else 1.0
        states = self.vehicle_states()
        arrows, cubes, texts = [], [], []
        for v in ok:
            p = poses[v]
            x, y, th = float(p["x_m"]), float(p["y_m"]), float(p["theta_rad"])
            state = states.get(v, "law")
            cubes.append({"pose": _pose(x, y, 0.15, th), "size": {"x": length, "y": eta, "z": 0.3},
                          "color": _color(*STATE_COLORS[state])})
            arrows.append({"pose": _pose(x, y, 0.35, th), "shaft_length": 0.8 * length, "shaft_diameter": 0.12,
                           "head_length": 0.4, "head_diameter": 0.3, "color": _color(1.0, 0.6, 0.0)})
            texts.append(_text(x, y, 0.9, v if state == "law" else f"{v} [{state}]"))
        counts = {s: sum(1 for v in ok if states.get(v) == s) for s in ("held", "modified", "braking")}
        return _entity(stamp, "vehicles", [(k, str(n)) for k, n in counts.items()],
                       arrows=arrows, cubes=cubes, texts=texts)

    def _map(self, stamp: int) -> dict[str, Any] | None:
        sc = self.scenario or {}
        landmarks = [d for d in sc.get("landmarks") or [] if _disc_ok(d)]
        target = sc.get("target") if _disc_ok(sc.get("target")) else None
        obstacles = [d for d in sc.get("obstacles") or [] if _disc_ok(d)]
        if not (landmarks or target or obstacles):
            return None
        p = self.active_subsystem()
        cyl, texts = [], []
        for k, d in enumerate(landmarks, start=1):
            state = "active" if p == k else ("passed" if p is not None and k < p else "ahead")
            alpha = {"active": 0.7, "passed": 0.12, "ahead": 0.35}[state]
            cyl.append(_cylinder(d, _color(0.1, 0.85, 0.2, alpha), 0.3 if state == "active" else 0.1))
            texts.append(_text(float(d["x"]), float(d["y"]), 0.6, f"L{k}" + (" active" if state == "active" else "")))
        if target is not None:
            active = p is not None and p == len(landmarks) + 1
            cyl.append(_cylinder(target, _color(0.95, 0.8, 0.1, 0.7 if active else 0.4), 0.3 if active else 0.1))
            texts.append(_text(float(target["x"]), float(target["y"]), 0.6, "target" + (" active" if active else "")))
        for d in obstacles:
            cyl.append(_cylinder(d, _color(0.9, 0.1, 0.1, 0.6), 1.0))
        meta = [("active_subsystem", str(p) if p is not None else "")]
        return _entity(stamp, "map", meta, cylinders=cyl, texts=texts)

    def _advance_trails(self, poses: dict[str, dict[str, Any]], ok: list[str]) -> None:
        step2 = self.trail_step_m ** 2
        for v in ok:
            x, y = float(poses[v]["x_m"]), float(poses[v]["y_m"])
            trail = self.trails.setdefault(v, [])
            if not trail or (x - trail[-1][0]) ** 2 + (y - trail[-1][1]) ** 2 >= step2:
                trail.append((x, y))
                if len(trail) > self.trail_points:
                    del trail[: len(trail) - self.trail_points]

    def _trails(self, stamp: int) -> dict[str, Any]:
        lines = [{"type": 0, "pose": _pose(0.0, 0.0), "thickness": 0.06, "scale_invariant": False,
                  "points": [{"x": a, "y": b, "z": 0.03} for a, b in pts], "color": _color(0.4, 0.7, 1.0, 0.6),
                  "colors": [], "indices": []}
                 for v, pts in sorted(self.trails.items()) if len(pts) >= 2]
        return _entity(stamp, "trails", lines=lines)

    def _centroid(self, stamp: int, poses: dict[str, dict[str, Any]], ok: list[str]) -> dict[str, Any]:
        cx = sum(float(poses[v]["x_m"]) for v in ok) / len(ok)
        cy = sum(float(poses[v]["y_m"]) for v in ok) / len(ok)
        self.path_count += 1
        if self.path_count % self.path_stride == 0:
            self.path.append((cx, cy))
            if len(self.path) > MAX_PATH_POINTS:  # decimate: keep every other point
                self.path = self.path[::2]
                self.path_stride *= 2
        pts = [{"x": a, "y": b, "z": 0.05} for a, b in (*self.path, (cx, cy))]
        return _entity(stamp, "centroid_path", lines=[{
            "type": 0, "pose": _pose(0.0, 0.0), "thickness": 0.15, "scale_invariant": False,
            "points": pts, "color": _color(0.8, 0.2, 0.8), "colors": [], "indices": []}])

    def speeds(self, stamp: int) -> dict[str, Any]:
        """Applied (from the poses) and last commanded speeds by vehicle (``lbcs.plot.Speeds``)."""
        poses = self.poses()

        def by_id(table: dict[str, dict[str, Any]], field: str) -> dict[str, float]:
            return {v: float(table[v][field]) for v in sorted(table) if finite(table[v].get(field))}

        vs = by_id(poses, "v_m_s")
        return {"timestamp": time_of(stamp), "t_s": self.mission_time_s(stamp), "v": vs,
                "w": by_id(poses, "w_rad_s"), "v_cmd": by_id(self.commanded, "v_m_s"),
                "w_cmd": by_id(self.commanded, "w_rad_s"), "max_abs_v": max((abs(x) for x in vs.values()), default=0.0)}

    def lyapunov(self, obj: dict[str, Any], fallback_ns: int) -> dict[str, Any]:
        """Every L_p of one ControllerStatus by name (``lbcs.plot.Lyapunov``)."""
        stamp = int(obj["stamp_ns"]) if finite(obj.get("stamp_ns")) else fallback_ns
        lyap = [float(x) for x in obj.get("lyapunov") or [] if finite(x)]
        p = obj.get("subsystem")
        p = int(p) if finite(p) else 1
        msg: dict[str, Any] = {"timestamp": time_of(stamp), "t_s": self.mission_time_s(stamp),
                               "tick": int(obj["tick"]) if finite(obj.get("tick")) else 0, "subsystem": p}
        if 0 < p <= len(lyap):
            msg["active"] = lyap[p - 1]
        msg["L"] = {f"L{i + 1}": x for i, x in enumerate(lyap)}
        msg["log10"] = {f"L{i + 1}": math.log10(x) for i, x in enumerate(lyap) if x > 0}
        dist = obj.get("distance_to_target_m")
        msg["distance_to_target_m"] = float(dist) if finite(dist) else 0.0
        return msg


def _disc_ok(disc: Any) -> bool:
    return isinstance(disc, dict) and all(finite(disc.get(k)) for k in "xyr")


def _cylinder(disc: dict[str, Any], color: dict[str, float], height_m: float) -> dict[str, Any]:
    d = 2.0 * float(disc["r"])
    return {"pose": _pose(float(disc["x"]), float(disc["y"]), 0.5 * height_m), "size": {"x": d, "y": d, "z": height_m},
            "bottom_scale": 1.0, "top_scale": 1.0, "color": color}
