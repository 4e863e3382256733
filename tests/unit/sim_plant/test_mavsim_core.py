"""The simulated ArduPilot Rover's core (sim_plant/mavsim.py), pure: kinematics, limits, modes, timeouts, telemetry rates, answers as Rover gives them."""

from __future__ import annotations

import math
from typing import Any
import numpy as np
import pytest
from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from sim_plant.mavsim import MavSwarm


# ---------------------------------------------------------------------------------------------
# core, no sockets, simulated time driven by the test
# ---------------------------------------------------------------------------------------------
def _cmd(mav: Any, command: int, *p: float) -> Any:
    p = list(p) + [0.0] * (7 - len(p))
    m = mavlink.MAVLink_command_long_message(1, 1, command, 0, *p)
    m._header = mavlink.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
    return m


def _target(vx: float, vy: float, yaw_rate: float | None, frame: int = mavlink.MAV_FRAME_BODY_OFFSET_NED) -> Any:
    mask = mv.TYPE_MASK_VELOCITY if yaw_rate is None else mv.TYPE_MASK_VELOCITY_YAW_RATE
    m = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, 0, 0, 0, vx, vy, 0,
                                                              0, 0, 0, 0, yaw_rate or 0.0)
    m._header = mavlink.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
    return m


def _core(**kw: Any) -> MavSwarm:
    """One rover, GUIDED and armed; instant speed and turn-rate changes (ATC_ACCEL_MAX=0,
    ATC_STR_ACC_MAX=0) unless params say."""
    kw["params"] = {"ATC_ACCEL_MAX": 0.0, "ATC_STR_ACC_MAX": 0.0, **kw.get("params", {})}
    sim = MavSwarm(1, **kw)
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_DO_SET_MODE, 1, mv.GUIDED))
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    sim.drain()
    return sim


def _drive(sim: MavSwarm, target: Any, seconds: float, every: float = 0.1) -> None:
    t = sim.t
    while sim.t < t + seconds - 1e-9:
        sim.handle(0, target)
        sim.advance(sim.t + every)


def _result(sim: MavSwarm, command: int) -> int:
    acks = [o.msg.result for o in sim.drain() if o.msg.get_type() == "COMMAND_ACK" and o.msg.command == command]
    assert len(acks) == 1
    return acks[0]


def test_core_turn_rate_and_speed_is_exact_kinematics():
    sim = _core(poses=[[0.0, 0.0, 0.0]])
    # forward 1 m/s, yaw rate -0.5 rad/s in NED = CCW 0.5 rad/s in ENU: a left circle
    _drive(sim, _target(1.0, 0.0, -0.5), 2.0)
    x, y, th = sim.state[0]
    # exact solution of (3) for constant v, w from the centre: th = w t,
    # x = (v/w) sin(th) + (eta/2)(cos(th) - 1), y = (v/w)(1 - cos(th)) + (eta/2) sin(th)
    w, v, eta = 0.5, 1.0, 2.0
    tt = 2.0
    assert th == pytest.approx(w * tt, abs=1e-6)
    assert x == pytest.approx(v / w * math.sin(w * tt) + eta / 2 * (math.cos(w * tt) - 1), abs=1e-6)
    assert y == pytest.approx(v / w * (1 - math.cos(w * tt)) + eta / 2 * math.sin(w * tt), abs=1e-6)


def test_core_speed_clamped_to_wp_speed_and_reverse():
    sim = _core(poses=[[0.0, 0.0, 0.0]], params={"WP_SPEED": 1.5})
    _drive(sim, _target(5.0, 0.0, 0.0), 1.0)
    assert sim.v[0] == pytest.approx(1.5)
    assert sim.state[0, 0] == pytest.approx(1.5, abs=1e-6)
    _drive(sim, _target(-1.0, 0.0, 0.0), 1.0)      # yaw rate given: vx sign sets direction
    assert sim.v[0] == pytest.approx(-1.0)
    assert sim.state[0, 0] == pytest.approx(0.5, abs=1e-6)


def test_core_lateral_mapping_ardupilot_vs_centre():
    # ArduPilot: vy only adds to the speed magnitude
    sim = _core(poses=[[0.0, 0.0, 0.0]])
    _drive(sim, _target(0.6, 0.8, 0.0), 0.2)
    assert (sim.v[0], sim.w[0]) == pytest.approx((1.0, 0.0))
    # centre model: body-right -0.5 m/s (= 0.5 left) -> w = 2 * 0.5 / eta = 0.5 rad/s (CCW)
    sim = _core(poses=[[0.0, 0.0, 0.0]], lateral="centre", eta=2.0)
    _drive(sim, _target(1.0, -0.5, 0.0), 0.2)
    assert (sim.v[0], sim.w[0]) == pytest.approx((1.0, 0.5))


def test_core_velocity_only_turns_to_the_vector():
    sim = _core(poses=[[0.0, 0.0, 0.0]])          # facing east
    north = _target(1.0, 0.0, None, frame=mavlink.MAV_FRAME_LOCAL_NED)
    _drive(sim, north, 6.0)
    assert mv.theta_to_yaw(sim.state[0, 2]) == pytest.approx(0.0, abs=0.02)   # now facing north
    y0 = sim.state[0, 1]
    _drive(sim, north, 1.0)
    assert sim.state[0, 1] - y0 == pytest.approx(1.0, abs=0.02)


def test_core_steering_limit_no_turn_in_place():
    sim = _core(poses=[[0.0, 0.0, 0.0]], steering_limit=True, v_turn_min=0.05)
    _drive(sim, _target(0.0, 0.0, -1.0), 1.0)      # pure turn-rate request
    # creeps at v_turn_min, |w| <= v tan(phi_max) / eta = 0.05 * 2 / 2
    assert sim.v[0] == pytest.approx(0.05)
    assert sim.w[0] == pytest.approx(0.05)
    assert sim.state[0, 2] == pytest.approx(0.05, abs=1e-6)


def test_core_timeout_stops_with_statustext():
    sim = _core(poses=[[0.0, 0.0, 0.0]], params={"GUID_TIMEOUT": 0.5})
    sim.handle(0, _target(1.0, 0.0, 0.0))
    sim.advance(0.45)
    assert sim.v[0] == pytest.approx(1.0)
    sim.advance(0.6)
    texts = [o.msg.text for o in sim.drain() if o.msg.get_type() == "STATUSTEXT"]
    assert texts == ["target not received last 0.5 secs, stopping"]
    assert sim.v[0] == 0.0
    x = sim.state[0, 0]
    assert x == pytest.approx(0.5, abs=0.02)
    sim.advance(2.0)
    assert sim.state[0, 0] == x


def test_core_targets_ignored_unless_guided_no_motion_while_disarmed():
    sim = MavSwarm(1, poses=[[0.0, 0.0, 0.0]])
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))   # armed in MANUAL
    sim.handle(0, _target(1.0, 0.0, 0.0))
    sim.advance(1.0)
    assert sim.state[0, 0] == 0.0
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_DO_SET_MODE, 1, mv.GUIDED))
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0))   # disarmed in GUIDED
    sim.handle(0, _target(1.0, 0.0, 0.0))
    sim.advance(2.0)
    assert sim.state[0, 0] == 0.0
    # GUIDED takes the target while disarmed (Rover does not check arming) but the throttle is
    # zero; armed while the target is still fresh (GUID_TIMEOUT 3 s), it drives
    sim.handle(0, _target(1.0, 0.0, 0.0))
    assert sim.kind[0] != 0
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    sim.advance(sim.t + 1.0)
    assert sim.state[0, 0] > 0.3


def test_core_matches_rover_answers():
    sim = MavSwarm(1)
    for arg in (2.0, float("nan")):  # arm/disarm with neither 1 nor 0: UNSUPPORTED (GCS_Common)
        sim.handle(0, _cmd(None, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, arg))
        assert _result(sim, mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavlink.MAV_RESULT_UNSUPPORTED
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_DO_SET_MODE, 0, mv.GUIDED))   # no custom-mode flag
    assert _result(sim, mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_UNSUPPORTED
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_DO_SET_MODE, 1, float("nan")))
    assert _result(sim, mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_FAILED
    assert sim.rovers[0].mode == mv.MANUAL
    # SET_MESSAGE_INTERVAL: SYS_STATUS streamed, VFR_HUD accepted (not simulated), unknown or
    # non-finite ids FAILED
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 200000))
    assert _result(sim, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == mavlink.MAV_RESULT_ACCEPTED
    sim.advance(1.0)
    assert sum(o.msg.get_type() == "SYS_STATUS" for o in sim.drain()) in (5, 6)
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_VFR_HUD, 100000))
    assert _result(sim, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == mavlink.MAV_RESULT_ACCEPTED
    for mid, us in ((9999, 1e5), (float("inf"), 1e5), (float("nan"), 1e5), (mavlink.MAVLINK_MSG_ID_ATTITUDE, float("nan"))):
        sim.handle(0, _cmd(None, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, us))
        assert _result(sim, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == mavlink.MAV_RESULT_FAILED
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_REQUEST_MESSAGE, float("nan")))
    assert _result(sim, mavlink.MAV_CMD_REQUEST_MESSAGE) == mavlink.MAV_RESULT_FAILED
    assert sim.bad_values >= 5
    # addressed to another component of our system: not for the autopilot
    m = mavlink.MAVLink_command_long_message(1, 5, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    m._header = mavlink.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
    sim.handle(0, m)
    assert sim.drain() == [] and not sim.rovers[0].armed


def test_core_guided_again_is_a_no_op_and_yaw_rate_is_capped():
    sim = _core(poses=[[0.0, 0.0, 0.0]])
    _drive(sim, _target(1.0, 0.0, -10.0), 1.0)    # 10 rad/s asked: ATC_STR_RAT_MAX 120 deg/s
    assert sim.w[0] == pytest.approx(math.radians(120.0))
    sim.handle(0, _cmd(None, mavlink.MAV_CMD_DO_SET_MODE, 1, mv.GUIDED))  # GUIDED while GUIDED
    assert _result(sim, mavlink.MAV_CMD_DO_SET_MODE) == mavlink.MAV_RESULT_ACCEPTED
    sim.advance(sim.t + 0.1)
    assert sim.v[0] == pytest.approx(1.0)       # still driving: Rover::set_mode returned at once


def test_core_nan_fields_are_sanitised_like_rover():
    sim = _core(poses=[[0.0, 0.0, 0.0]])
    _drive(sim, _target(1.0, 0.0, 0.0), 0.5)
    nan = float("nan")
    sim.handle(0, _target(nan, 0.0, 0.0))       # safe_sqrt(NaN) = 0: speed 0
    sim.advance(sim.t + 0.2)
    assert sim.v[0] == 0.0
    sim.handle(0, _target(1.0, 0.0, nan))       # constrain_float(NaN): no turn
    sim.advance(sim.t + 0.2)
    assert (sim.v[0], sim.w[0]) == (1.0, 0.0)
    sim.handle(0, _target(float("inf"), 0.0, float("-inf")))  # saturate
    sim.advance(sim.t + 0.2)
    assert (sim.v[0], sim.w[0]) == pytest.approx((2.0, math.radians(120.0)))
    vel_only = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mv.TYPE_MASK_VELOCITY, 0, 0, 0, nan, nan, 0, 0, 0, 0, 0, 0)
    vel_only._header = mavlink.MAVLink_header(vel_only.id, srcSystem=255, srcComponent=190)
    sim.handle(0, vel_only)
    sim.advance(sim.t + 1.0)
    assert np.isfinite(sim.state).all() and sim.bad_values == 4   # NaN, NaN, inf, NaN


def test_core_speed_changes_are_limited_by_atc_accel_max():
    sim = _core(poses=[[0.0, 0.0, 0.0]], params={"ATC_ACCEL_MAX": 1.0, "GUID_TIMEOUT": 1.0})
    _drive(sim, _target(2.0, 0.0, 0.0), 0.5)
    assert sim.v[0] == pytest.approx(0.5, abs=0.011)   # 1 m/s/s from rest
    _drive(sim, _target(2.0, 0.0, 0.0), 2.0)
    assert sim.v[0] == pytest.approx(2.0)
    x0 = sim.state[0, 0]
    sim.advance(sim.t + 1.05)                           # guided timeout: decelerate, not stop dead
    assert 0.0 < sim.v[0] < 2.0
    sim.advance(sim.t + 3.0)
    assert sim.v[0] == 0.0
    # 2 m/s to rest at 1 m/s/s: 2 m, on top of ~1 s at 2 m/s until the timeout (last target <= 0.1 s before)
    assert sim.state[0, 0] - x0 == pytest.approx(2.0 + 1.9, abs=0.15)


def test_core_telemetry_rates():
    sim = MavSwarm(2, telemetry_hz=10.0)
    sim.advance(10.0)
    out = sim.drain()
    count = {}
    for o in out:
        count[(o.rover, o.msg.get_type())] = count.get((o.rover, o.msg.get_type()), 0) + 1
    for i in (0, 1):
        assert count[(i, "HEARTBEAT")] in (10, 11)
        assert count[(i, "LOCAL_POSITION_NED")] in (100, 101)
        assert count[(i, "ATTITUDE")] in (100, 101)
        assert count[(i, "GLOBAL_POSITION_INT")] in (100, 101)
