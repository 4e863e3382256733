"""Sweep runs on the sampled simulator (``[sweep] plant = "sampled"``, :mod:`sim_plant.sampled`):
the live system's timing offline, with the vehicles' actuators, the link and a run-time
parameter change, set by the ``sampled.*`` keys (docs/sweeps.md).

* ``accel_m_s2``, ``decel_m_s2``, ``turn_accel_rad_s2``, ``lag_s``: the vehicles' actuators
  (:mod:`sim_plant.actuators`; default: exactly what the scenario's ``[safety]`` declares; inf
  is instantaneous). ``decel_m_s2`` defaults to ``accel_m_s2`` when that is given.
* ``command_latency_ms``: every command arrives this late.
* ``cut_s``, ``cut_at_s``, ``cut_vehicles``: a radio cut of that length from that time (default
  15 s) of those vehicles (ids; default every vehicle): nothing gets through either way, the
  vehicles drive on their last command until ``live.command_timeout_s``, then brake.
* ``param_set``, ``param_at_s``: ``"controller.beta=0"`` applied at that time (default 15 s) as
  ``lbcs param set controller.beta 0`` is, with the same checks (a refusal is recorded).
* ``declare`` (default true): the safety layer is told the truth, its ``[safety]`` limits the
  vehicles' (and its lag the actuators' plus the command latency); false: it keeps the
  scenario's ``[safety]``, whatever the vehicles do.

The poses are impaired by the scenario's ``[impairment]`` (delay, jitter, noise, drops, as the
live relay does), the law's noise is ``noise.xi``. A run stops at convergence, a stall or its
first collision (closer than 2 r_V, or r_V to an obstacle: the verdict is in, and a pure law
that collided would only drive on through the other vehicle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping

import numpy as np

from .spec import SpecError

DEFAULT_AT_S = 15.0


@dataclass(frozen=True)
class Conditions:
    accel_m_s2: float
    decel_m_s2: float
    turn_accel_rad_s2: float
    lag_s: float
    command_latency_s: float = 0.0
    cut_s: float = 0.0
    cut_at_s: float = DEFAULT_AT_S
    cut_vehicles: tuple[int, ...] | None = None
    param_set: tuple[str, Any] | None = None  # (name, value)
    param_at_s: float = DEFAULT_AT_S
    declare: bool = True


def _num(raw: Mapping[str, Any], key: str, default: float, spec_key: Callable[[str], str], *,
         positive: bool = False, allow_inf: bool = False) -> float:
    value = raw.get(key, default)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isnan(value)
    if ok and math.isinf(value):
        ok = allow_inf and value > 0
    if ok:
        ok = value > 0 if positive else value >= 0
    if not ok:
        bound = "> 0" if positive else ">= 0"
        raise SpecError(spec_key(f"sampled.{key}"), f"{value!r} must be a number {bound}"
                        + (" (inf: instantaneous)" if allow_inf else ""))
    return float(value)


def conditions_from(raw: Mapping[str, Any], scenario, spec_key: Callable[[str], str] = lambda k: k) -> Conditions:
    """The validated conditions of one run of ``scenario``; SpecError naming the spec key."""
    s = scenario.safety
    accel = _num(raw, "accel_m_s2", s.accel_m_s2, spec_key, positive=True, allow_inf=True)
    decel = _num(raw, "decel_m_s2", accel if "accel_m_s2" in raw else s.decel_m_s2, spec_key,
                 positive=True, allow_inf=True)
    cut_ids = raw.get("cut_vehicles", "all")
    cut_idx: tuple[int, ...] | None = None
    if cut_ids != "all":
        ids = scenario.vehicle_ids
        if not isinstance(cut_ids, list) or not cut_ids or any(i not in ids for i in cut_ids):
            raise SpecError(spec_key("sampled.cut_vehicles"), f"{cut_ids!r} must be \"all\" or a list of "
                                                               f"vehicle ids (known: {', '.join(ids)})")
        cut_idx = tuple(ids.index(i) for i in cut_ids)
    declare = raw.get("declare", True)
    if not isinstance(declare, bool):
        raise SpecError(spec_key("sampled.declare"), f"{declare!r} must be true or false")
    return Conditions(
        accel_m_s2=accel, decel_m_s2=decel,
        turn_accel_rad_s2=_num(raw, "turn_accel_rad_s2", s.turn_accel_rad_s2, spec_key, positive=True,
                               allow_inf=True),
        lag_s=_num(raw, "lag_s", s.lag_s, spec_key),
        command_latency_s=1e-3 * _num(raw, "command_latency_ms", 0.0, spec_key),
        cut_s=_num(raw, "cut_s", 0.0, spec_key), cut_at_s=_num(raw, "cut_at_s", DEFAULT_AT_S, spec_key),
        cut_vehicles=cut_idx, param_set=_param_set(raw.get("param_set", ""), scenario, spec_key),
        param_at_s=_num(raw, "param_at_s", DEFAULT_AT_S, spec_key), declare=declare)


def _param_set(text: Any, scenario, spec_key: Callable[[str], str]) -> tuple[str, Any] | None:
    """``"controller.beta=0"`` -> (name, value); "" or "none": no change. The name is checked
    here (the value on the swarm, at the time, as the controller checks it)."""
    from services.core.live_params import name_problem, parse_value

    if text in ("", "none"):
        return None
    if not isinstance(text, str) or "=" not in text:
        raise SpecError(spec_key("sampled.param_set"), f"{text!r} must be \"NAME=VALUE\" "
                                                        "(e.g. \"controller.beta=0\") or \"none\"")
    name, value = (part.strip() for part in text.split("=", 1))
    problem = name_problem(name)
    if problem is not None:
        raise SpecError(spec_key("sampled.param_set"), problem)
    return name, parse_value(value)


def _finite_rate(x: float) -> float:
    from lbcs_control.safety_bound import RATE_CAP

    return min(x, RATE_CAP)


def layer_limits(c: Conditions, scenario):
    """What the layer assumes: the vehicles' truth with ``declare``, else the scenario's."""
    from sim_plant.from_scenario import safety_limits

    lim = safety_limits(scenario)
    if not c.declare:
        return lim
    return replace(lim, accel_m_s2=_finite_rate(c.accel_m_s2), decel_m_s2=_finite_rate(c.decel_m_s2),
                   turn_accel_rad_s2=_finite_rate(c.turn_accel_rad_s2), lag_s=c.lag_s + c.command_latency_s)


class ParamAt:
    """The run-time change of a run, applied at the first tick from ``at_s`` on, with the
    controller's checks (:mod:`services.core.live_params`); ``result`` says what happened."""

    def __init__(self, scenario, name: str, value: Any, at_s: float) -> None:
        from services.core.live_params import LiveParams

        self.live = LiveParams(scenario)
        self.name, self.value, self.at_s = name, value, at_s
        self.result: dict[str, Any] = {"name": name, "value": value, "at_s": at_s, "applied": False,
                                       "reason": "not reached (the run ended before)"}
        self._done = False

    def __call__(self, t_s: float, ctrl, xy: np.ndarray, theta: np.ndarray) -> None:
        from services.core.live_params import ParamError, SwarmNow, law_problem

        if self._done or t_s < self.at_s:
            return
        self._done = True
        try:
            change = self.live.prepare(self.name, self.value)
            why = law_problem(change.params, SwarmNow(xy, theta, ctrl.switching.p), self.live.scenario.vehicle_ids)
            if why is not None:
                raise ParamError(f"{self.name} = {self.value!r}: refused: {why}")
        except ParamError as exc:
            self.result.update(reason=str(exc), t_s=t_s)
            return
        self.live.commit(ctrl, change)
        self.result.update(applied=True, reason="", t_s=t_s)


def run(scenario, conditions: Conditions, safety_filter: bool):
    """One sampled run: (SampledRun, the parameter change's result or None)."""
    from sim_plant.actuators import ActuatorLimits
    from sim_plant.link import Cut, LinkModel
    from sim_plant.sampled import run_sampled

    c = conditions
    acts = ActuatorLimits(accel_m_s2=c.accel_m_s2, decel_m_s2=c.decel_m_s2,
                          turn_accel_rad_s2=c.turn_accel_rad_s2, lag_s=c.lag_s,
                          timeout_s=scenario.live.command_timeout_s)
    cuts = (Cut(c.cut_at_s, c.cut_s, c.cut_vehicles),) if c.cut_s > 0 else ()
    link = LinkModel.from_impairment(scenario.impairment, command_latency_s=c.command_latency_s, cuts=cuts)
    hook = ParamAt(scenario, *c.param_set, c.param_at_s) if c.param_set is not None else None
    result = run_sampled(scenario, stop_on_convergence=True,
                         safety_filter=safety_filter, safety=layer_limits(c, scenario) if safety_filter else None,
                         actuators=acts, link=link, on_tick=hook, stop_on_collision=True)
    return result, (hook.result if hook is not None else None)
