"""ENU <-> NED conversions and ArduPilot Rover constants in interfaces.mavlink."""

from __future__ import annotations

import math

import numpy as np
import pytest

from interfaces import mavlink as mv


def world_enu_to_body(v_e: float, v_n: float, theta: float) -> tuple[float, float]:
    """ENU world (east, north) velocity -> body (forward, left) at heading theta: the inverse
    of ``body_to_world_enu`` (nothing but these tests needs it)."""
    c, s = math.cos(theta), math.sin(theta)
    return v_e * c + v_n * s, -v_e * s + v_n * c

PI = math.pi


@pytest.mark.parametrize("enu, ned", [
    ((1.0, 0.0, 0.0), (0.0, 1.0, -0.0)),     # east
    ((0.0, 1.0, 0.0), (1.0, 0.0, -0.0)),     # north
    ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),     # up -> down negative
    ((3.0, -2.0, 5.0), (-2.0, 3.0, -5.0)),
])
def test_position_velocity_enu_ned(enu, ned):
    assert mv.enu_to_ned(*enu) == pytest.approx(ned)
    assert mv.ned_to_enu(*ned) == pytest.approx(enu)


def test_position_arrays_round_trip():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(3, 50))
    back = mv.ned_to_enu(*mv.enu_to_ned(*p))
    np.testing.assert_allclose(np.array(back), p)


@pytest.mark.parametrize("theta, yaw", [
    (0.0, PI / 2),          # facing east: yaw 90 deg
    (PI / 2, 0.0),          # facing north: yaw 0
    (PI, -PI / 2),          # facing west: yaw -90 deg
    (-PI / 2, PI),          # facing south: yaw 180 deg (wrapped to +pi)
    (PI / 4, PI / 4),       # north-east
    (3 * PI / 4, -PI / 4),  # north-west
])
def test_heading_known_vectors(theta, yaw):
    assert mv.theta_to_yaw(theta) == pytest.approx(yaw)
    assert mv.wrap_pi(mv.yaw_to_theta(yaw) - theta) == pytest.approx(0.0, abs=1e-12)


def test_heading_round_trip_and_range():
    th = np.linspace(-10.0, 10.0, 2001)
    yaw = mv.theta_to_yaw(th)
    assert np.all(yaw > -PI) and np.all(yaw <= PI)
    back = mv.yaw_to_theta(yaw)
    np.testing.assert_allclose(mv.wrap_pi(back - th), 0.0, atol=1e-9)


def test_wrap_pi_interval():
    assert mv.wrap_pi(PI) == pytest.approx(PI)
    assert mv.wrap_pi(-PI) == pytest.approx(PI)
    assert mv.wrap_pi(3 * PI) == pytest.approx(PI)
    assert mv.wrap_pi(0.1 + 2 * PI) == pytest.approx(0.1)
    arr = mv.wrap_pi(np.array([-PI, PI, 7.0]))
    np.testing.assert_allclose(arr, [PI, PI, 7.0 - 2 * PI])


def test_turn_rate_sign():
    # CCW (left) turn in ENU is a negative, anticlockwise, NED yaw rate
    assert mv.w_to_yaw_rate(0.3) == pytest.approx(-0.3)
    assert mv.yaw_rate_to_w(-0.3) == pytest.approx(0.3)


def test_heading_and_velocity_consistent():
    """A vehicle at heading theta moving forward has NED velocity along its NED yaw."""
    for theta in np.linspace(-PI, PI, 13):
        ve, vn = mv.body_to_world_enu(1.0, 0.0, theta)
        vx_n, vy_e, _ = mv.enu_to_ned(ve, vn, 0.0)
        yaw = mv.theta_to_yaw(theta)
        assert vx_n == pytest.approx(math.cos(yaw), abs=1e-12)
        assert vy_e == pytest.approx(math.sin(yaw), abs=1e-12)


def test_body_frames():
    # facing north (theta = pi/2, yaw = 0): forward = north, left = west
    assert mv.body_to_world_enu(1.0, 0.0, PI / 2) == pytest.approx((0.0, 1.0))
    assert mv.body_to_world_enu(0.0, 1.0, PI / 2) == pytest.approx((-1.0, 0.0))
    assert world_enu_to_body(-1.0, 0.0, PI / 2) == pytest.approx((0.0, 1.0))
    assert mv.body_to_world_enu(*world_enu_to_body(0.3, -0.8, 0.7), 0.7) == pytest.approx((0.3, -0.8))
    # NED body: facing east (yaw = pi/2): forward = east, right = south
    assert mv.body_ned_to_local_ned(1.0, 0.0, PI / 2) == pytest.approx((0.0, 1.0))
    assert mv.body_ned_to_local_ned(0.0, 1.0, PI / 2) == pytest.approx((-1.0, 0.0))
    assert mv.local_ned_to_body_ned(-1.0, 0.0, PI / 2) == pytest.approx((0.0, 1.0))
    # the same physical "left" velocity in both conventions
    theta = 0.7
    ve, vn = mv.body_to_world_enu(0.0, 1.0, theta)          # 1 m/s to the left
    vn2, ve2 = mv.body_ned_to_local_ned(0.0, -1.0, mv.theta_to_yaw(theta))  # -1 m/s right
    assert (ve, vn) == pytest.approx((ve2, vn2))


def test_centre_lateral_mapping():
    lat = 0.5 * 2.0 * 0.5  # the centre of (3) moves left at (eta / 2) w: eta = 2, w = 0.5
    assert mv.lateral_to_w(lat, eta=2.0) == pytest.approx(0.5)
    assert mv.lateral_to_w(0.5 * 3.0 * -0.2, eta=3.0) == pytest.approx(-0.2)


def test_rover_base_mode_numbers():
    assert mv.rover_base_mode(mv.GUIDED, True) == 137
    assert mv.rover_base_mode(mv.GUIDED, False) == 9
    assert mv.rover_base_mode(mv.MANUAL, False) == 65
    assert mv.rover_base_mode(mv.MANUAL, True) == 193
    assert mv.rover_base_mode(mv.HOLD, False) == 1
    assert mv.rover_base_mode(mv.INITIALISING, True) == 1
    assert mv.is_armed(137) and not mv.is_armed(9)


def test_mode_names_and_numbers():
    expected = {"MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5, "AUTO": 10,
                "RTL": 11, "SMART_RTL": 12, "GUIDED": 15, "INITIALISING": 16}
    for name, num in expected.items():
        assert mv.mode_number(name) == num
        assert mv.mode_name(num) == name
    assert mv.mode_number("guided") == 15
    assert mv.mode_name(99) == "MODE(99)"
    assert mv.rover_system_status(mv.HOLD) == mv.mavlink.MAV_STATE_STANDBY
    assert mv.rover_system_status(mv.GUIDED) == mv.mavlink.MAV_STATE_ACTIVE


def test_type_masks():
    m = mv.TYPE_MASK_VELOCITY
    assert m == 0x0DE7
    assert m & mv.ROVER_POS_IGNORE and m & mv.ROVER_ACC_IGNORE
    assert not m & mv.ROVER_VEL_IGNORE
    assert m & mv.TM_YAW_IGNORE and m & mv.TM_YAW_RATE_IGNORE
    m = mv.TYPE_MASK_VELOCITY_YAW_RATE
    assert m == 0x05E7
    assert not m & mv.ROVER_VEL_IGNORE and not m & mv.TM_YAW_RATE_IGNORE and m & mv.TM_YAW_IGNORE


def test_guided_timeout_text():
    assert mv.guided_timeout_text(3.0) == "target not received last 3.0 secs, stopping"
    assert mv.guided_timeout_text(0.01) == "target not received last 0.1 secs, stopping"


def test_latlon_round_trip():
    lat0, lon0 = -35.363261, 149.165230
    lat, lon = mv.ned_to_latlon(100.0, -50.0, lat0, lon0)
    assert lat > lat0 and lon < lon0
    assert mv.latlon_to_ned(lat, lon, lat0, lon0) == pytest.approx((100.0, -50.0), abs=1e-6)


def test_parse_key():
    k = bytes(range(32))
    assert mv.parse_key(k.hex()) == k
    assert mv.parse_key("0x" + k.hex()) == k
    assert len(mv.parse_key("a passphrase")) == 32
    assert mv.parse_key(None) is None
