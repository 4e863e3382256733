"""Run-time changes of the controller's parameters (``lbcs param set``), as pure logic.

A change names a scenario key (``controller.beta``) and a value as a scenario file would give
it. It is checked the way a scenario is, by validating the whole scenario with the change in
(:func:`interfaces.scenario.scenario_from_dict`), so a rejection names the field and the value
exactly as ``lbcs check`` would, and a value that would be refused in a file is refused here.
The controller service checks and prepares a change when it arrives and swaps it in at the
start of its next tick (:class:`ParamDesk`); ``lbcs rerun`` applies the recorded ones at the
same ticks (:meth:`LiveParams.apply`). No clock,
no I/O.

A change is also tried on the swarm as it is now (:func:`law_problem`, through the
controller): one with which the law gives non-finite commands there is refused with the reason.
A change that only makes the law worse at avoidance (``controller.beta = 0``) is not refused:
the safety layer then costs progress, never a collision. ``safety.*`` cannot change at run time.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from interfaces.codec import try_decode
from interfaces.messages import ParamChange, ParamValues
from interfaces.scenario import Scenario, ScenarioError, scenario_from_dict, scenario_to_dict
from lbcs_control import ControlParams, SwitchConfig, evaluate
from lbcs_control.loop import SwitchedController
from sim_plant.from_scenario import control_params, switch_config

# The controller keys of a scenario file (docs/scenarios.md); all of them act on the next tick.
NAMES: tuple[str, ...] = tuple(f"controller.{k}" for k in (
    "alpha", "delta", "gamma", "beta", "lambda", "zeta", "form", "switching", "rest_capture",
    "pass_capture", "capture_margin_m", "rest_speed_m_s", "rest_time_s", "stall_time_s"))


REASON_MAX_LEN = 4096  # ParamChange.reason


class ParamError(ValueError):
    """A change that cannot be applied; the message names the parameter and the value."""


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot change at run time, or None."""
    if name.startswith("safety."):
        return (f"{name}: the safety layer's limits are fixed at start (the scenario's [safety] "
                "section); no run-time parameter changes or turns off the layer")
    if name not in NAMES:
        return f"unknown parameter {name!r} (known: {', '.join(NAMES)})"
    return None


def parse_value(text: str) -> Any:
    """A command-line VALUE: JSON if it parses (12, true, [1, 2]), else the text itself (paper)."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def decode_value(name: str, value_json: str) -> Any:
    """The value of a ParamChange; ParamError if ``value_json`` is not JSON."""
    try:
        return json.loads(value_json)
    except ValueError:
        raise ParamError(f"{name} = {value_json[:80]!r}: the value is not JSON text") from None


def encode_value(value: Any) -> str:
    """JSON text of a value; NaN and infinities are refused here, not silently sent as NaN."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ParamError(f"value {value!r}: must be finite (no NaN or inf)")
    try:
        return json.dumps(value, allow_nan=False)
    except ValueError:
        raise ParamError(f"value {value!r}: must be finite (no NaN or inf)") from None


@dataclass(frozen=True)
class Prepared:
    """A checked change with everything the law needs built, so that applying it at a tick is
    only a swap (validating and building cost 50 ms at n = 1000: not inside a tick)."""

    name: str
    value: Any
    scenario: Scenario
    form: str | None
    params: ControlParams
    switching: SwitchConfig


class LiveParams:
    """The scenario the controller runs now, and the changes to it.

    ``form`` is the controller's ``--form`` (None: the scenario's); setting ``controller.form``
    at run time replaces it.
    """

    def __init__(self, scenario: Scenario, form: str | None = None) -> None:
        self.scenario = scenario
        self.form = form
        self.changes = 0

    def values(self) -> dict[str, Any]:
        """Every parameter that can change, SECTION.KEY -> value in force."""
        section = scenario_to_dict(self.scenario)["controller"]
        out = {f"controller.{k}": v for k, v in section.items()}
        if self.form is not None:
            out["controller.form"] = self.form
        return out

    def check(self, name: str, value: Any, base: Prepared | None = None) -> Scenario:
        """The scenario (now, or after ``base``) with the change in, validated; ParamError
        naming the field and the value."""
        problem = name_problem(name)
        if problem is not None:
            raise ParamError(problem)
        data = scenario_to_dict(self.scenario if base is None else base.scenario)
        data["controller"][name.split(".", 1)[1]] = value
        try:
            return scenario_from_dict(data)
        except ScenarioError as exc:
            raise ParamError(str(exc)) from None

    def prepare(self, name: str, value: Any, base: Prepared | None = None) -> Prepared:
        """Check a change (on top of ``base``, a change not applied yet) and build the law's
        parameters for it; any thread."""
        new = self.check(name, value, base)
        form = None if name == "controller.form" else (self.form if base is None else base.form)
        return Prepared(name, value, new, form, control_params(new, form), switch_config(new))

    def commit(self, ctrl: SwitchedController, change: Prepared) -> None:
        """Apply a prepared change to ``ctrl`` (between ticks). The latched subsystem p, the
        rest and stall windows and the noise generator carry on; only the law changes."""
        ctrl.params = change.params
        ctrl.switching.config = change.switching
        self.scenario, self.form = change.scenario, change.form
        self.changes += 1

    def apply(self, ctrl: SwitchedController, name: str, value: Any) -> None:
        """Check and apply a change now (``lbcs rerun``)."""
        self.commit(ctrl, self.prepare(name, value))


@dataclass(frozen=True)
class SwarmNow:
    """What the controller knows of the swarm at the time of a check (mission order)."""

    xy: np.ndarray  # (n, 2), NaN where never seen
    theta: np.ndarray
    p: int  # the active subsystem


def law_problem(params: ControlParams, now: SwarmNow, ids: tuple[str, ...]) -> str | None:
    """Why the law with ``params`` is unusable on the swarm as it is now, or None: its commands
    there are not finite (e.g. a gain so large that the sums overflow). Nothing known yet:
    nothing to check. (Leaving a vehicle no safe command is not a matter of the law: the safety
    layer always keeps braking within each vehicle's share, so only the state can do that.)"""
    if not (np.all(np.isfinite(now.xy)) and np.all(np.isfinite(now.theta))):
        return None
    out = evaluate(now.xy, now.theta, now.p, params)
    bad = ~(np.isfinite(out.v) & np.isfinite(out.w))
    if bad.any():
        return (f"the law gives non-finite commands on the swarm as it is now ({int(bad.sum())} "
                f"vehicle(s), first {ids[int(np.argmax(bad))]})")
    return None


LawCheck = Callable[[Prepared], "str | None"]


class ParamDesk:
    """The controller's side of ``lbcs param``: requests checked as they come (any thread),
    accepted ones queued until the next tick boundary, where :meth:`apply_due` applies them and
    returns the acknowledgements. ``token`` is whatever the caller answers through (a query).
    ``law_check`` tries a prepared change on the swarm as it is now (a reason refuses it)."""

    def __init__(self, live: LiveParams, mission_id: str, law_check: LawCheck | None = None) -> None:
        self.live = live
        self.mission_id = mission_id
        self.law_check = law_check
        self._lock = threading.Lock()
        self._offer_lock = threading.Lock()
        self._due: list[tuple[Prepared, str, Any]] = []

    def offer(self, payload: bytes, token: Any, stamp_ns: int) -> ParamChange:
        """Queue a request; the answer to give at once: the rejection (a reason), or "queued"
        (not applied, no reason; the tick that applies it answers again)."""
        got = try_decode(ParamChange, payload)
        if got.msg is None:
            return self._rejection("unknown", "", stamp_ns, f"not a ParamChange: {got.reason}")
        req = got.msg
        try:
            if req.mission_id and req.mission_id != self.mission_id:
                raise ParamError(f"mission_id {req.mission_id!r}: this controller runs mission "
                                 f"{self.mission_id!r}")
            value = decode_value(req.name, req.value_json)
            # One request at a time, each on top of those still queued; the tick's lock is held
            # only to read and append, not while validating (tens of ms at n = 1000).
            with self._offer_lock:
                with self._lock:
                    base = self._due[-1][0] if self._due else None
                change = self.live.prepare(req.name, value, base)
                why = self.law_check(change) if self.law_check is not None else None
                if why is not None:
                    raise ParamError(f"{req.name} = {req.value_json[:80]}: refused: {why}")
                with self._lock:
                    self._due.append((change, req.value_json, token))
        except ParamError as exc:
            return self._rejection(req.name, req.value_json, stamp_ns, str(exc))
        return self._rejection(req.name, req.value_json, stamp_ns, "")

    def apply_due(self, ctrl: SwitchedController, tick: int, stamp_ns: int) -> list[tuple[ParamChange, Any]]:
        """Apply every queued change before tick ``tick`` is computed (in arrival order; each was
        checked on top of the ones before it, so none can fail here); returns (acknowledgement,
        token) per change."""
        with self._lock:
            due, self._due = self._due, []
            for change, _, _ in due:
                self.live.commit(ctrl, change)
        return [(ParamChange(0, stamp_ns, self.mission_id, change.name, value_json, True, "", tick, stamp_ns), token)
                for change, value_json, token in due]

    def drain(self) -> list[Any]:
        """The tokens of changes still queued (the controller is stopping)."""
        with self._lock:
            due, self._due = self._due, []
        return [token for _, _, token in due]

    def values(self, tick: int, stamp_ns: int) -> ParamValues:
        return ParamValues(0, stamp_ns, self.mission_id, tick, self.live.values(), self.live.changes)

    def _rejection(self, name: str, value_json: str, stamp_ns: int, reason: str) -> ParamChange:
        """Not applied: why (a rejection), or an empty reason (queued for the next tick)."""
        return ParamChange(0, stamp_ns, self.mission_id, name, value_json, False, reason[:REASON_MAX_LEN], -1, -1)


def scenario_after(scenario: Scenario, changes: "list[tuple[str, str]]") -> Scenario:
    """``scenario`` with the run-time changes (name, value as JSON text) applied in order, as the
    controller applied them; one that does not check is skipped (the controller refused it too).
    The mission and ``lbcs report`` judge arrival from this one scenario."""
    live = LiveParams(scenario)
    for name, value_json in changes:
        try:
            live.scenario = live.check(name, decode_value(name, value_json))
        except ParamError:
            continue
    return live.scenario
