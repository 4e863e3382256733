"""The (v, w) a bridged rover's Pose carries is what the rover measures (its telemetry), not the
command sent: interfaces.mavlink.measured_motion, cross-checked against sim_plant.mavsim's own
state, and services.mavlink.link's pose building (no sockets: a fake service, messages handed
to the link as its receive thread would)."""

from __future__ import annotations

import logging
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from interfaces import mavlink as mv
from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.mavlink import mavlink
from services.mavlink.link import VehicleLink, VehicleSpec, attitude_skew_max_ms
from sim_plant.mavsim import MavSwarm


def _from(m, sysid: int = 255, compid: int = 190):
    m._header = mavlink.MAVLink_header(m.id, srcSystem=sysid, srcComponent=compid)
    return m


def _command(cmd: int, *p: float):
    p = list(p) + [0.0] * (7 - len(p))
    return _from(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))


def _target(v: float, w: float):
    return _from(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_OFFSET_NED, mv.TYPE_MASK_VELOCITY_YAW_RATE,
        0, 0, 0, v, 0, 0, 0, 0, 0, 0, float(mv.w_to_yaw_rate(w))))


def test_forward_speed_is_the_velocity_on_the_heading_signed():
    # facing north (yaw 0) driving north; facing east (yaw pi/2) backing west; facing south-west
    assert mv.forward_speed(1.0, 0.0, 0.0) == pytest.approx(1.0)
    assert mv.forward_speed(0.0, -0.5, math.pi / 2) == pytest.approx(-0.5)
    s = math.sqrt(0.5)
    assert mv.forward_speed(-0.3 * s, -0.3 * s, -3 * math.pi / 4) == pytest.approx(0.3)
    # a sideways velocity (the centre's lateral part, (eta / 2) w) is not speed
    assert mv.forward_speed(0.0, 0.7, 0.0) == pytest.approx(0.0, abs=1e-12)
    assert mv.measured_motion(1.0, 0.0, 0.0, 0.25) == pytest.approx((1.0, -0.25))
    assert mv.measured_motion(math.nan, 0.0, 0.0, 0.0) is None
    assert mv.measured_motion(0.0, 0.0, 0.0, math.inf) is None


def test_boot_ms_differences_wrap_with_the_uint32_clock():
    assert mv.boot_ms_after(1500, 1000) == 500
    assert mv.boot_ms_after(1000, 1500) == -500
    assert mv.boot_ms_after(20, 0xFFFFFFFF - 9) == 30      # across the 49.7-day wrap
    assert attitude_skew_max_ms(20.0) == 500 and attitude_skew_max_ms(1.0) == 2000
    assert attitude_skew_max_ms(0.0) == 1000


def test_mavsim_telemetry_gives_back_its_state_reverse_and_turning():
    """Drive a simulated rover in reverse while turning (its limiters ramping), then forward:
    at every LOCAL_POSITION_NED + ATTITUDE pair, the conversion equals the (v, w) mavsim applies."""
    sim = MavSwarm(1, poses=np.array([[0.0, 0.0, 0.3]]), telemetry_hz=20.0)
    sim.handle(0, _command(mavlink.MAV_CMD_DO_SET_MODE, 1, mv.GUIDED))
    sim.handle(0, _command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    sim.drain()
    checked, signs = 0, set()
    for t_end, (v, w) in ((3.0, (-0.8, 0.4)), (6.0, (0.6, -0.3))):
        while sim.t < t_end - 1e-9:
            sim.handle(0, _target(v, w))
            sim.advance(sim.t + 0.05)
            msgs = {o.msg.get_type(): o.msg for o in sim.drain()}
            pos, att = msgs.get("LOCAL_POSITION_NED"), msgs.get("ATTITUDE")
            if pos is None or att is None:
                continue
            got = mv.measured_motion(pos.vx, pos.vy, att.yaw, att.yawspeed)
            # float32 on the wire
            assert got == pytest.approx((sim.v[0], sim.w[0]), abs=1e-5)
            checked += 1
            signs.add(np.sign(round(got[0], 3)))
    assert checked >= 80 and {-1.0, 1.0} <= signs   # reversed, then forward again


class _Pub:
    def __init__(self) -> None:
        self.sent: list[dict] = []

    def publish(self, **fields) -> None:
        self.sent.append(fields)


def _link(telemetry_hz: float = 20.0) -> VehicleLink:
    clock = SimpleNamespace(now_ns=lambda: 5_000_000_000)
    svc = SimpleNamespace(keys=Keys("lbcs/test"), clock=clock, stop=threading.Event(), instance="t",
                          log=logging.getLogger("test.link"), rejects=RejectCounter(),
                          publisher=lambda key, cls: _Pub())
    opts = {"signing_key": None, "sim_time": False, "telemetry_hz": telemetry_hz, "position": "local",
            "guid_timeout_s": 0.5, "rearm_after_reboot": False, "command_timeout_s": 0.5,
            "source_system": 255, "source_component": 191, "link_timeout_s": 3.0, "rate_hz": 20.0}
    return VehicleLink(VehicleSpec("ugv0", "udpout:127.0.0.1:1", sysid=1), opts, svc)


def _attitude(boot_ms: int, yaw: float, yawspeed: float):
    return _from(mavlink.MAVLink_attitude_message(boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, yawspeed), 1, 1)


def _position(boot_ms: int, x_n: float, y_e: float, vn: float, ve: float):
    return _from(mavlink.MAVLink_local_position_ned_message(boot_ms, x_n, y_e, 0.0, vn, ve, 0.0), 1, 1)


def test_a_bridged_pose_carries_the_measured_motion_not_the_command():
    link = _link()
    link.set_command(1.0, 0.5, "")      # what the controller asks...
    link._handle(_attitude(10_000, math.pi / 2, 0.2))   # ...while the rover, facing east,
    link._handle(_position(10_020, 3.0, 4.0, 0.0, -0.4))  # backs west at 0.4 m/s, turning right
    stamp, x, y, theta, v, w = link.take_pose()
    assert (x, y, theta) == pytest.approx((4.0, 3.0, 0.0))
    assert v == pytest.approx(-0.4) and w == pytest.approx(-0.2)
    assert link.take_pose() is None      # one pose per position


def test_a_position_without_a_fresh_attitude_is_not_a_pose_and_is_counted():
    link = _link()
    link._handle(_position(1_000, 0.0, 0.0, 0.0, 0.0))   # no ATTITUDE yet: no heading, no pose
    assert link.take_pose() is None and link.st.stale_attitude == 0
    link._handle(_attitude(1_000, 0.0, 0.0))
    link._handle(_position(1_600, 0.0, 0.0, 1.0, 0.0))   # the attitude is 600 ms old (> 500)
    assert link.take_pose() is None
    assert link.st.stale_attitude == 1
    assert link.svc.rejects.snapshot() == {"MAVLink: position without a fresh ATTITUDE, no pose": 1}
    assert "stale_attitude=1" in link.detail()
    link._handle(_attitude(1_590, 0.0, 0.0))
    link._handle(_position(1_600, 0.0, 0.0, 1.0, 0.0))
    assert link.take_pose()[4] == pytest.approx(1.0)
    # a slower stream allows more: two telemetry periods at 1 Hz
    slow = _link(telemetry_hz=1.0)
    slow._handle(_attitude(1_000, 0.0, 0.0))
    slow._handle(_position(2_900, 0.0, 0.0, 0.5, 0.0))
    assert slow.take_pose()[4] == pytest.approx(0.5)


def test_non_finite_velocity_or_turn_rate_is_rejected_never_published():
    link = _link()
    link._handle(_attitude(1_000, 0.0, math.nan))
    assert link.st.att_boot_ms is None and link.st.rejected_positions == 1
    link._handle(_attitude(1_000, 0.0, 0.1))
    link._handle(_position(1_010, 0.0, 0.0, math.inf, 0.0))
    assert link.take_pose() is None and link.st.rejected_positions == 2
