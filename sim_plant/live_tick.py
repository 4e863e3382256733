"""What the live controller does to the law's output before it sends it, as pure functions: the
check of the law's commands (:func:`sanitise`), the safety layer it runs (:func:`live_safety_filter`,
:func:`pose_ages_ns`, :func:`layer_ages_s`) and the result with the layer's commands (:func:`with_layer_commands`).

One computation for the controller (``services.nodes.controller``) and for ``lbcs rerun``, which
re-runs a recording through the same steps: a tick that the layer changed live is changed the
same way on the re-run, to the bit.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from interfaces.scenario import Scenario
from lbcs_control.loop import TickResult
from lbcs_control.safety import SafetyFilter, SafetyResult

from .from_scenario import safety_limits


def sanitise(res: TickResult, v_max: float, w_max: float) -> tuple[TickResult, np.ndarray]:
    """Hold every vehicle whose command is not finite or beyond the limits (|v| <= v_max,
    |w| <= w_max): such a command is never sent. Returns the result and the (n,) mask held."""
    slack = 1.0 + 1e-9
    bad = ~(np.isfinite(res.v) & np.isfinite(res.w) & np.all(np.isfinite(res.velocity), axis=1)
            & (np.abs(res.v) <= v_max * slack) & (np.abs(res.w) <= w_max * slack))
    if not bad.any():
        return res, bad
    return replace(res, v=np.where(bad, 0.0, res.v), w=np.where(bad, 0.0, res.w),
                   velocity=np.where(bad[:, None], 0.0, res.velocity), hold=res.hold | bad), bad


def live_safety_filter(scenario: Scenario, *, rate_hz: float, pose_timeout_s: float,
                       command_timeout_s: float | None = None) -> SafetyFilter:
    """The layer the live controller runs: the scenario's ``[safety]`` limits; the blind time the
    later of the plant's or bridge's command timeout (``live.command_timeout_s``) and the
    controller's own ``--command-timeout``; a memory of the commands sent that reaches back over
    the lag (as raised live for a link's delay) and the oldest pose still used."""
    blind = max(command_timeout_s or 0.0, scenario.live.command_timeout_s)
    limits = safety_limits(scenario, blind_s=blind)
    # room for a lag raised live by a rover link's delay (at most the pose timeout: a link slower
    # than that holds the swarm anyway)
    history = math.ceil((limits.lag_s + 2.0 * pose_timeout_s) * rate_hz) + 4
    return SafetyFilter(limits, len(scenario.vehicle_ids), history=min(max(history, 8), 4096))


def pose_ages_ns(stamp_ns: np.ndarray, now_ns: int) -> np.ndarray:
    """Each latest pose's age at the tick's instant ``now_ns`` (what ControllerStatus reports): a
    pose stamped after the tick (the plant ran ahead) is age 0; -1 for a vehicle never seen."""
    return np.where(stamp_ns >= 0, np.maximum(now_ns - stamp_ns, 0), -1)


def layer_ages_s(age_ns: np.ndarray) -> np.ndarray:
    """The ages the layer takes (s): a vehicle never seen counts as age 0 (its position is NaN)."""
    return np.where(age_ns >= 0, age_ns * 1e-9, 0.0)


def with_layer_commands(res: TickResult, safe: SafetyResult, theta: np.ndarray, eta: float) -> TickResult:
    """The tick's result with the layer's commands (and the centre velocity they give)."""
    changed = safe.intervened
    if not changed.any():
        return res
    half = 0.5 * eta * safe.w
    c, s = np.cos(theta), np.sin(theta)
    vel = np.where(changed[:, None], np.column_stack([safe.v * c - half * s, safe.v * s + half * c]),
                   res.velocity)
    return replace(res, v=safe.v, w=safe.w, velocity=np.where(np.isfinite(vel), vel, 0.0))
