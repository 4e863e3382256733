"""From a validated scenario to what runs it: the law (parameters, switching state, the
controller), the safety layer's limits, the simulated physics and the plant's command rules, as
every simulator and service builds them."""

from __future__ import annotations

import numpy as np

from interfaces.scenario import Scenario
from lbcs_control import ControlParams, SwitchConfig, SwitchingState
from lbcs_control.loop import SwitchedController
from lbcs_control.safety import SafetyLimits

from .command_hold import CommandHold
from .plant import SwarmPlant


def control_params(scenario: Scenario, form: str | None = None) -> ControlParams:
    c, g = scenario.controller, scenario.geometry
    return ControlParams.create(
        n=scenario.n, waypoints=scenario.waypoints[:, :2], obstacles=scenario.obstacles,
        alpha=c.alpha, delta=np.asarray(c.delta), gamma=np.asarray(c.gamma),
        beta=np.asarray(c.beta), lam=np.asarray(c.lam), zeta=c.zeta, r_v=g.r_v, eta=g.eta,
        v_max=g.v_max, chi=g.chi, phi_max=g.phi_max, form=form or c.form,
    )


def switch_config(scenario: Scenario, rule: str | None = None) -> SwitchConfig:
    c = scenario.controller
    return SwitchConfig(rule=rule or c.switching, rest_capture=c.rest_capture, pass_capture=c.pass_capture,
                        capture_margin_m=c.capture_margin_m, rest_speed_m_s=c.rest_speed_m_s,
                        rest_time_s=c.rest_time_s, stall_time_s=c.stall_time_s)


def switching_state(scenario: Scenario, c0: np.ndarray, rule: str | None = None) -> SwitchingState:
    return SwitchingState(waypoints=scenario.waypoints.copy(), c0=np.asarray(c0, dtype=float).copy(),
                          config=switch_config(scenario, rule))


def make_controller(scenario: Scenario, xi: float | None = None, seed: int | None = None,
                    form: str | None = None) -> SwitchedController:
    """The controller as both the service and this simulator build it from a scenario."""
    params = control_params(scenario, form)
    sw = switching_state(scenario, scenario.poses[:, :2].mean(axis=0))
    return SwitchedController(params, sw, xi=scenario.noise.xi if xi is None else xi,
                              seed=scenario.noise.seed if seed is None else seed)


def make_plant(scenario: Scenario, steering_limit: bool = False, rows: list[int] | None = None,
               compiled: bool = True) -> SwarmPlant:
    """The scenario's vehicles (or those at ``rows``) as simulated physics (``compiled``: see
    :class:`SwarmPlant`)."""
    g = scenario.geometry
    poses = scenario.poses if rows is None else scenario.poses[rows]
    return SwarmPlant(poses, g.eta, phi_max=g.phi_max if steering_limit else None, compiled=compiled)


def make_command_hold(scenario: Scenario, n: int | None = None, command_timeout_s: float | None = None) -> CommandHold:
    """The command rules of the scenario's vehicles: its limits and ``live.command_timeout_s``."""
    g = scenario.geometry
    timeout = scenario.live.command_timeout_s if command_timeout_s is None else command_timeout_s
    return CommandHold(scenario.n if n is None else n, v_max_m_s=g.v_max, w_max_rad_s=g.w_max,
                       timeout_ns=round(timeout * 1e9))


def safety_limits(scenario: Scenario, *, ideal_step_s: float | None = None,
                  blind_s: float | None = None) -> SafetyLimits:
    """What the safety layer assumes: the scenario's ``[safety]`` section with the blind time
    ``live.command_timeout_s`` (or ``blind_s``: the timeout the plant or bridge really applies,
    e.g. a rover's GUID_TIMEOUT); with ``ideal_step_s``, an ideal plant re-commanded every step
    (the offline RK4 loop) with the scenario's margin."""
    g, s = scenario.geometry, scenario.safety
    if ideal_step_s is not None:
        return SafetyLimits.ideal(r_v=g.r_v, eta=g.eta, v_max=g.v_max, w_max=g.w_max,
                                  step_s=ideal_step_s, margin_m=s.margin_m,
                                  obstacles=scenario.obstacles)
    return SafetyLimits(r_v=g.r_v, eta=g.eta, v_max=g.v_max, w_max=g.w_max, margin_m=s.margin_m,
                        accel_m_s2=s.accel_m_s2, decel_m_s2=s.decel_m_s2,
                        turn_accel_rad_s2=s.turn_accel_rad_s2, lag_s=s.lag_s,
                        blind_s=scenario.live.command_timeout_s if blind_s is None else blind_s,
                        obstacles=scenario.obstacles)
