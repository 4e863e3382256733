"""Run-time parameters at the desk: names, values and their checks, the law they make, the acknowledgement at the tick (no process: the controller's desk with a fake clock)."""

from __future__ import annotations

import numpy as np
import pytest
from interfaces.codec import encode, try_decode
from interfaces.messages import ParamChange
from interfaces.scenario import load_scenario
from livebus import ROOT
from services.core.live_params import NAMES, LiveParams, ParamDesk, ParamError, encode_value, parse_value
from sim_plant.from_scenario import make_controller


SHORT = ROOT / "scenarios" / "short_mission.toml"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SHORT)


def request(name: str, value_json: str, mission_id: str = "") -> bytes:
    return encode(ParamChange(0, 1, mission_id, name, value_json, False, "", -1, -1))


def _controller(scenario) -> dict:
    from interfaces.scenario import scenario_to_dict
    return scenario_to_dict(scenario)["controller"]


# ---------------------------------------------------------------------------------------------
# the logic
def test_every_name_is_a_controller_key_of_the_scenario(scenario):
    assert set(LiveParams(scenario).values()) == set(NAMES)
    assert LiveParams(scenario).values()["controller.beta"] == scenario.controller.beta


@pytest.mark.parametrize("name, value, field, shown", [
    ("controller.beta", -1, "controller.beta", "-1"),
    ("controller.gamma", "fast", "controller.gamma", "'fast'"),
    ("controller.form", "papr", "controller.form", "'papr'"),
    ("controller.switching", 3, "controller.switching", "3"),
    ("controller.rest_capture", 1, "controller.rest_capture", "1"),
    ("controller.delta", [0.1], "controller.delta", "[0.1]"),
])
def test_a_bad_value_is_refused_naming_the_field_and_the_value(scenario, name, value, field, shown):
    live = LiveParams(scenario)
    with pytest.raises(ParamError) as err:
        live.check(name, value)
    assert f"'{field}'" in str(err.value) and f"= {shown}" in str(err.value)
    assert live.changes == 0 and live.scenario is scenario


def test_an_unknown_name_is_refused_listing_the_known_ones(scenario):
    with pytest.raises(ParamError, match=r"unknown parameter 'vehicle.v_max' \(known: controller.alpha"):
        LiveParams(scenario).check("vehicle.v_max", 2.0)


def test_values_parse_as_json_else_as_text():
    assert parse_value("12") == 12 and parse_value("true") is True and parse_value("[1, 2]") == [1, 2]
    assert parse_value("paper") == "paper"
    with pytest.raises(ParamError, match="finite"):
        encode_value(parse_value("NaN"))


def test_a_change_acts_on_the_law_and_keeps_the_switching_state(scenario):
    """beta = 12 applied mid-run gives what a controller built with beta = 12 gives on the same
    state, with p and the switch history carried over."""
    ctrl = make_controller(scenario)
    xy, theta = scenario.poses[:, :2].copy(), scenario.poses[:, 2].copy()
    fresh = np.ones(scenario.n, dtype=bool)
    for k in range(5):
        ctrl.tick(0.05 * k, xy, theta, fresh)
    ctrl.switching.p = 2
    before = ctrl.tick(0.3, xy, theta, fresh)
    LiveParams(scenario).apply(ctrl, "controller.beta", 12)
    after = ctrl.tick(0.35, xy, theta, fresh)
    assert ctrl.switching.p == 2 and not np.allclose(before.v, after.v)
    ref = make_controller(scenario.with_overrides(controller={**_controller(scenario), "beta": 12}))
    ref.switching.p = 2
    np.testing.assert_allclose(after.v, ref.tick(0.35, xy, theta, fresh).v, rtol=0, atol=1e-12)


def test_switching_options_and_form_change_too(scenario):
    ctrl = make_controller(scenario, form="paper")
    live = LiveParams(scenario, form="paper")
    live.apply(ctrl, "controller.switching", "distance")
    live.apply(ctrl, "controller.rest_time_s", 2.5)
    assert ctrl.switching.config.rule == "distance" and ctrl.switching.config.rest_time_s == 2.5
    assert ctrl.params.form == "paper"  # --form still holds ...
    live.apply(ctrl, "controller.form", "exact")
    assert ctrl.params.form == "exact" and live.values()["controller.form"] == "exact"  # ... until set
    assert live.changes == 3


def test_the_desk_answers_rejections_at_once_and_acknowledges_at_the_tick(scenario):
    ctrl = make_controller(scenario)
    desk = ParamDesk(LiveParams(scenario), "m1")
    bad = desk.offer(request("controller.beta", "-3"), "q0", 5)
    assert bad is not None and not bad.applied and "'controller.beta' = -3" in bad.reason
    assert desk.offer(b"\x93garbage", "q1", 5).reason.startswith("not a ParamChange")
    other = desk.offer(request("controller.beta", "12", mission_id="m2"), "q2", 5)
    assert "mission_id 'm2'" in other.reason
    queued = desk.offer(request("controller.beta", "12"), "q3", 5)
    assert not queued.applied and queued.reason == "" and queued.from_tick == -1  # "queued"
    assert desk.offer(request("controller.zeta", "2.5", mission_id="m1"), "q4", 5).reason == ""
    acks = desk.apply_due(ctrl, tick=40, stamp_ns=2_000_000_000)
    assert [(a.name, a.applied, a.from_tick, a.from_stamp_ns, t) for a, t in acks] == [
        ("controller.beta", True, 40, 2_000_000_000, "q3"), ("controller.zeta", True, 40, 2_000_000_000, "q4")]
    assert all(try_decode(ParamChange, encode(a)).msg == a for a, _ in acks)  # valid on the wire
    assert desk.apply_due(ctrl, tick=41, stamp_ns=1) == []
    values = desk.values(41, 3)
    assert values.values["controller.beta"] == 12 and values.values["controller.zeta"] == 2.5
    assert values.changes == 2
    desk.offer(request("controller.alpha", "0.001"), "q5", 5)
    assert desk.drain() == ["q5"] and desk.apply_due(ctrl, 42, 1) == []
