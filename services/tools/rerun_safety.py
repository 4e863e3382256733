"""``lbcs rerun`` with the safety layer: what the recording says the controller ran, the same layer
re-run tick by tick (:mod:`sim_plant.live_tick`, the controller's own steps), and the
interventions side by side.

Which layer: the recorded ``ControllerStatus.safety_filter`` (v2; a v1 status was written
before the layer existed: off), unless ``--safety-filter on|off`` says otherwise. No status
recorded: the pure law, with a warning. Without the layer, a recorded command the layer changed
is not the law's: counted, not compared (``services.tools.rerun``). A controller restarted with the other setting
(``mixed``) is re-run with its first setting, with a warning (the re-run covers one controller
from its first tick anyway).

Its limits: the recorded scenario's ``[safety]`` section (``--set safety.lag_s=...`` changes
them), with the link delay each recorded tick says its layer added to the lag
(``ControllerStatus.safety_lag_s``, v3, above the least recorded one: the controller starts at
its scenario's); the blind time ``live.command_timeout_s`` or ``--command-timeout S`` (what the live
controller was given, if anything: a recording does not hold command-line options), raised, as
the controller raises it, by every recorded LinkHealth whose ``guid_timeout_s`` is longer, before
the first tick recorded after it; the controller rate of the recorded ticks (their instants).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from interfaces.scenario import Scenario
from lbcs_control.loop import TickResult
from lbcs_control.safety import SafetyFilter, SafetyResult
from sim_plant.live_tick import layer_ages_s, live_safety_filter, pose_ages_ns, with_layer_commands

CHOICES = ("recorded", "on", "off")


@dataclass
class RecordedSafety:
    """What the recorded ControllerStatus messages say of the layer."""

    state: str = "unknown"                  # on, off, mixed, unknown (no status recorded)
    first: bool | None = None               # the first status's setting
    # tick -> (modified ids, braking ids), for the ticks at which the layer changed a command
    changed: dict[int, tuple[frozenset[str], frozenset[str]]] = field(default_factory=dict)
    # tick -> the lag the layer assumed (v3 statuses: raised live for a rover link's delay)
    lag_s: dict[int, float] = field(default_factory=dict)
    base_lag_s: float = 0.0  # the least of them: the scenario's, before any link was learnt


def recorded_safety(statuses: list[Any], mission_id: str) -> RecordedSafety:
    """From the recorded ControllerStatus messages of this mission (any order)."""
    mine = sorted((s for s in statuses if not s.mission_id or s.mission_id == mission_id),
                  key=lambda s: s.stamp_ns)
    out = RecordedSafety()
    if not mine:
        return out
    seen = {bool(s.safety_filter) for s in mine}
    out.first = bool(mine[0].safety_filter)
    out.state = "mixed" if len(seen) > 1 else ("on" if out.first else "off")
    for s in mine:
        if s.safety_modified or s.safety_braking:
            out.changed[int(s.tick)] = (frozenset(s.safety_modified), frozenset(s.safety_braking))
        if s.safety_lag_s >= 0.0:
            out.lag_s[int(s.tick)] = float(s.safety_lag_s)
    out.base_lag_s = min(out.lag_s.values(), default=0.0)
    return out


def choose(recorded: RecordedSafety, asked: str) -> tuple[bool, str]:
    """(layer on?, why) for ``--safety-filter asked``."""
    if asked not in CHOICES:
        raise ValueError(f"--safety-filter {asked!r}: one of {', '.join(CHOICES)}")
    if asked != "recorded":
        return asked == "on", f"--safety-filter {asked} (the recording says {recorded.state})"
    if recorded.state in ("on", "off"):
        return recorded.state == "on", "as recorded (ControllerStatus.safety_filter)"
    if recorded.state == "mixed":
        print("warning: the recorded controller ran with and without the safety layer (a restart); "
              f"re-running with its first setting ({'on' if recorded.first else 'off'})", file=sys.stderr)
        return bool(recorded.first), "as the first recorded ControllerStatus (mixed: a restart)"
    print("warning: no ControllerStatus in the recording: whether the controller ran the safety "
          "layer is not known; re-running the pure law (--safety-filter on re-runs the layer)", file=sys.stderr)
    return False, "no ControllerStatus recorded: the pure law"


def tick_rate_hz(ticks: list[tuple[int, int, dict[str, Any]]], default: float) -> float:
    """The controller's rate from the recorded ticks (tick k is the instant k / rate)."""
    stamps = [(t, next(iter(g.values())).stamp_ns) for t, _, g in ticks[:2000]]
    if len(stamps) >= 2 and stamps[-1][1] > stamps[0][1]:
        (k0, s0), (k1, s1) = stamps[0], stamps[-1]
        rate = (k1 - k0) * 1e9 / (s1 - s0)
        if math.isfinite(rate) and rate > 0:
            return rate
    return default


class LayerRerun:
    """The live controller's layer, re-run tick by tick, and its interventions beside the
    recorded ones."""

    def __init__(self, scenario: Scenario, recorded: RecordedSafety, *, rate_hz: float,
                 command_timeout_s: float | None, links: list[tuple[int, Any]], why: str) -> None:
        self.ids = scenario.vehicle_ids
        self.eta = scenario.geometry.eta
        self.layer: SafetyFilter = live_safety_filter(
            scenario, rate_hz=rate_hz, pose_timeout_s=scenario.live.pose_timeout_s,
            command_timeout_s=command_timeout_s)
        self.initial = self.layer.limits
        self.recorded = recorded
        self.why = why
        self._links = sorted(((t, m) for t, m in links if m.vehicle_id in set(self.ids)), key=lambda x: x[0])
        self._k_link = 0
        self.blind_changes: list[str] = []
        self.lag_changes: list[str] = []
        self.rec_counts = np.zeros(len(self.ids), dtype=np.int64)
        self.differ_ticks = 0
        self.first_difference: dict[str, Any] | None = None

    def before_tick(self, log_ns: int, tick: int) -> None:
        """LinkHealth reports recorded before this tick: a longer GUID_TIMEOUT raises the blind time;
        the lag the recorded tick says its layer assumed (a rover link's delay, learnt live from
        receipt times a recording does not hold) is taken as it is."""
        while self._k_link < len(self._links) and self._links[self._k_link][0] < log_ns:
            msg = self._links[self._k_link][1]
            self._k_link += 1
            if msg.guid_timeout_s > self.layer.limits.blind_s:
                self.layer.limits = replace(self.layer.limits, blind_s=float(msg.guid_timeout_s))
                self.blind_changes.append(f"{msg.guid_timeout_s:g} s ({msg.vehicle_id})@{tick}")
        recorded = self.recorded.lag_s.get(tick)
        if recorded is None:
            return
        # the link's part on top of this re-run's own lag (a --set safety.lag_s=... still counts);
        # the controller starts at its scenario's lag, the least one recorded
        lag = self.initial.lag_s + recorded - self.recorded.base_lag_s
        if abs(lag - self.layer.limits.lag_s) > 1e-12:
            self.layer.limits = replace(self.layer.limits, lag_s=lag)
            self.lag_changes.append(f"{lag:g} s@{tick}")

    def apply(self, tick: int, now_ns: int, res: TickResult, xy: np.ndarray, theta: np.ndarray,
              stamp_ns: np.ndarray, v_app: np.ndarray, w_app: np.ndarray) -> TickResult:
        """The tick's result through the layer, as the controller computed it; the tick's
        interventions compared with the recorded ones."""
        age = pose_ages_ns(stamp_ns, now_ns)
        safe = self.layer.apply(now_ns * 1e-9, xy, theta, res.v, res.w, res.hold, v_app, w_app,
                                layer_ages_s(age))
        self._compare(tick, safe)
        return with_layer_commands(res, safe, theta, self.eta)

    def _compare(self, tick: int, safe: SafetyResult) -> None:
        ids = self.ids
        rec_mod, rec_brk = self.recorded.changed.get(tick, (frozenset(), frozenset()))
        for i, vid in enumerate(ids):
            self.rec_counts[i] += vid in rec_mod or vid in rec_brk
        mod = frozenset(ids[i] for i in np.flatnonzero(safe.modified))
        brk = frozenset(ids[i] for i in np.flatnonzero(safe.braking))
        if (mod, brk) != (rec_mod, rec_brk):
            self.differ_ticks += 1
            if self.first_difference is None:
                self.first_difference = {
                    "tick": tick, "recorded": {"modified": sorted(rec_mod), "braking": sorted(rec_brk)},
                    "rerun": {"modified": sorted(mod), "braking": sorted(brk)}}

    def report(self) -> dict[str, Any]:
        lim = self.initial
        rerun = self.layer.interventions
        return {
            "limits": {"separation_m": lim.separation_m, "margin_m": lim.margin_m,
                       "accel_m_s2": lim.accel_m_s2, "decel_m_s2": lim.decel_m_s2,
                       "turn_accel_rad_s2": lim.turn_accel_rad_s2, "lag_s": lim.lag_s,
                       "blind_s": lim.blind_s},
            "blind_time_raised": self.blind_changes,
            "lag_as_recorded": self.lag_changes[:50],
            "interventions": {vid: {"recorded": int(self.rec_counts[i]), "rerun": int(rerun[i])}
                              for i, vid in enumerate(self.ids)},
            "interventions_recorded": int(self.rec_counts.sum()),
            "interventions_rerun": int(rerun.sum()),
            "braking_rerun": int(self.layer.braking_ticks.sum()),
            "ticks_interventions_differ": self.differ_ticks,
            "first_intervention_difference": self.first_difference,
        }


def recorded_only(recorded: RecordedSafety, ids: tuple[str, ...], compared: set[int]) -> dict[str, Any]:
    """The recorded interventions over the compared ticks when the re-run runs the pure law."""
    counts = {vid: 0 for vid in ids}
    for tick, (mod, brk) in recorded.changed.items():
        if tick in compared:
            for vid in mod | brk:
                if vid in counts:
                    counts[vid] += 1
    return {"interventions": {vid: {"recorded": n, "rerun": 0} for vid, n in counts.items()},
            "interventions_recorded": sum(counts.values()), "interventions_rerun": 0}


def format_safety(r: dict[str, Any]) -> str:
    """The report's safety line(s)."""
    s = r["safety"]
    state = "ON" if r["safety_filter"] == "on" else "OFF (the pure law)"
    line = f"  safety layer {state}, {r['safety_filter_source']}"
    if r["safety_filter"] == "on":
        lim = s["limits"]
        line += (f"; limits: {lim['separation_m']:.3f} m apart, decel {lim['decel_m_s2']:g} m/s/s, "
                 f"lag {lim['lag_s']:g} s, blind {lim['blind_s']:g} s")
        if s["blind_time_raised"]:
            line += f" (raised to {', '.join(s['blind_time_raised'])})"
    per = ", ".join(f"{vid} {c['recorded']}/{c['rerun']}" for vid, c in s["interventions"].items()
                    if c["recorded"] or c["rerun"])
    line += (f"\n  interventions (ticks the layer changed a command) recorded / re-run: "
             f"{s['interventions_recorded']} / {s['interventions_rerun']}" + (f" ({per})" if per else ""))
    first = s.get("first_intervention_difference")
    if first:
        line += (f"\n  interventions differ at {s['ticks_interventions_differ']} ticks; first tick "
                 f"{first['tick']}: recorded {_ids(first['recorded'])}, re-run {_ids(first['rerun'])}")
    return line


def _ids(d: dict[str, list[str]]) -> str:
    parts = [f"{k} {','.join(v)}" for k, v in d.items() if v]
    return "; ".join(parts) if parts else "none"
