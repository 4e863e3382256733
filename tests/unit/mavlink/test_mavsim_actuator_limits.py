"""mavsim's actuator limits against ArduPilot Rover's (AR_AttitudeControl.cpp), issue 19.

Each case drives one simulated rover through MAVLink targets (velocity + yaw rate, 10 Hz):
reverse while turning, then forward while turning, under one limit at a time and all at once,
with and without the front-steered limits. The result is checked against an independent
reference written here from Rover's rules (scalar, 2.5 ms Euler steps): the speed limiter and
the turn-rate limiter ramp from their own last output (``_desired_speed``,
``_desired_turn_rate``), and what a front-steered car cannot follow is applied to the vehicle
afterwards. The bug this guards against: the limiter ramped from the speed the steering creep
rule left, so a turning rover could never cross zero speed and 8 s of "forward 1 m/s" drove it
0.63 m backwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from sim_plant.mavsim import MavSwarm

ETA = 2.0
PHI_MAX = math.atan(2.0)
V_TURN_MIN = 0.05
DEFAULTS = {"ATC_ACCEL_MAX": 1.0, "ATC_DECEL_MAX": 0.0, "ATC_STR_ACC_MAX": 120.0,
            "ATC_STR_RAT_MAX": 120.0, "TURN_MAX_G": 0.6}
# (v m/s, w rad/s CCW, seconds): 3 s reverse while turning, then 8 s forward 1 m/s while turning
PHASES = ((-0.5, 0.6, 3.0), (1.0, 0.3, 8.0))


def _msg(m):
    m._header = mavlink.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
    return m


def _target(v: float, w: float):
    return _msg(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_OFFSET_NED, mv.TYPE_MASK_VELOCITY_YAW_RATE, 0, 0, 0,
        v, 0.0, 0, 0, 0, 0, 0, float(mv.w_to_yaw_rate(w))))


def _command(cmd: int, *p: float):
    p = list(p) + [0.0] * (7 - len(p))
    return _msg(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))


def rover(params: dict[str, float], steering_limit: bool) -> MavSwarm:
    sim = MavSwarm(1, poses=[[0.0, 0.0, 0.0]], eta=ETA, phi_max=PHI_MAX, v_turn_min=V_TURN_MIN,
                   steering_limit=steering_limit, params={**DEFAULTS, **params, "GUID_TIMEOUT": 1.0})
    sim.handle(0, _command(mavlink.MAV_CMD_DO_SET_MODE, 1, mv.GUIDED))
    sim.handle(0, _command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    sim.drain()
    return sim


def drive(sim: MavSwarm, v: float, w: float, seconds: float, every_s: float = 0.1) -> list[float]:
    """Targets at 1/every_s Hz for ``seconds``; returns the applied speed at each target."""
    t0, speeds = sim.t, []
    while sim.t < t0 + seconds - 1e-9:
        sim.handle(0, _target(v, w))
        sim.advance(sim.t + every_s)
        speeds.append(float(sim.v[0]))
    return speeds


# ---------------------------------------------------------------------------------------------
# the independent reference: Rover's rules, written out
# ---------------------------------------------------------------------------------------------
@dataclass
class Reference:
    accel: float
    decel: float
    str_acc_rad: float
    rate_max_rad: float
    lat_accel: float
    steering_limit: bool
    x: float = 0.0
    y: float = 0.0
    th: float = 0.0
    v_des: float = 0.0   # AR_AttitudeControl::_desired_speed
    w_des: float = 0.0   # AR_AttitudeControl::_desired_turn_rate
    v: float = 0.0       # what the vehicle does

    @classmethod
    def of(cls, params: dict[str, float], steering_limit: bool) -> "Reference":
        p = {**DEFAULTS, **params}
        return cls(p["ATC_ACCEL_MAX"], p["ATC_DECEL_MAX"], math.radians(p["ATC_STR_ACC_MAX"]),
                   math.radians(p["ATC_STR_RAT_MAX"]), p["TURN_MAX_G"] * 9.80665, steering_limit)

    def step(self, v_target: float, w_target: float, dt: float) -> None:
        # get_desired_speed_accel_limited: from _desired_speed; decel only when slowing
        if self.accel > 0:
            a = self.decel if (self.decel > 0 and abs(v_target) < abs(self.v_des)) else self.accel
            self.v_des = min(max(v_target, self.v_des - a * dt), self.v_des + a * dt)
        else:
            self.v_des = v_target
        # get_steering_out_rate: slew, rate cap, G cap (speed floor 1 m/s, rate floor 1 deg/s)
        w = w_target
        if self.str_acc_rad > 0:
            w = min(max(w, self.w_des - self.str_acc_rad * dt), self.w_des + self.str_acc_rad * dt)
        if self.rate_max_rad > 0:
            w = min(max(w, -self.rate_max_rad), self.rate_max_rad)
        if self.lat_accel > 0:
            cap = max(self.lat_accel / max(abs(self.v), 1.0), math.radians(1.0))
            w = min(max(w, -cap), cap)
        self.w_des = w
        # the car: no turning in place (creep at V_TURN_MIN to turn), applied to the motion only
        v, w = self.v_des, self.w_des
        if self.steering_limit:
            ratio = math.tan(PHI_MAX) / ETA
            if abs(v) < V_TURN_MIN and abs(w) > abs(v) * ratio:
                v = -V_TURN_MIN if v < 0 else V_TURN_MIN
            w = min(max(w, -abs(v) * ratio), abs(v) * ratio)
        self.v = v
        # model (3), the centre point eta/2 ahead of the rear axle
        self.x += (v * math.cos(self.th) - 0.5 * ETA * w * math.sin(self.th)) * dt
        self.y += (v * math.sin(self.th) + 0.5 * ETA * w * math.cos(self.th)) * dt
        self.th += w * dt

    def run(self, v: float, w: float, seconds: float, dt: float = 2.5e-3) -> None:
        for _ in range(int(round(seconds / dt))):
            self.step(v, w, dt)


CASES = {
    "rover defaults": {},
    "ATC_ACCEL_MAX 0.5": {"ATC_ACCEL_MAX": 0.5},
    "ATC_DECEL_MAX 3": {"ATC_DECEL_MAX": 3.0},
    "ATC_STR_RAT_MAX 20": {"ATC_STR_RAT_MAX": 20.0},
    "ATC_STR_ACC_MAX 30": {"ATC_STR_ACC_MAX": 30.0},
    "TURN_MAX_G 0.02": {"TURN_MAX_G": 0.02},
    "all limits tight": {"ATC_ACCEL_MAX": 0.5, "ATC_DECEL_MAX": 2.0, "ATC_STR_RAT_MAX": 25.0,
                         "ATC_STR_ACC_MAX": 30.0, "TURN_MAX_G": 0.05},
    "no limits": {"ATC_ACCEL_MAX": 0.0, "ATC_STR_ACC_MAX": 0.0, "ATC_STR_RAT_MAX": 0.0, "TURN_MAX_G": 0.0},
}


@pytest.mark.parametrize("steering_limit", [True, False], ids=["steering-limited", "turns in place"])
@pytest.mark.parametrize("name", list(CASES))
def test_reverse_turn_forward_matches_rovers_limits(name, steering_limit):
    params = CASES[name]
    sim, ref = rover(params, steering_limit), Reference.of(params, steering_limit)
    (v1, w1, s1), (v2, w2, s2) = PHASES
    reversing = drive(sim, v1, w1, s1)[-1]
    ref.run(v1, w1, s1)
    start, ref_start = sim.state[0, :2].copy(), (ref.x, ref.y)
    speeds = drive(sim, v2, w2, s2)
    ref.run(v2, w2, s2)
    moved = math.hypot(*(sim.state[0, :2] - start))
    ref_moved = math.hypot(ref.x - ref_start[0], ref.y - ref_start[1])
    print(f"\n{name}, {'steering-limited' if steering_limit else 'turns in place'}: 8 s forward "
          f"moved {moved:.2f} m (reference {ref_moved:.2f} m), final speed {speeds[-1]:.2f} m/s")
    # the speed crosses zero and reaches the target: forward, never locked in reverse
    assert reversing < 0.0 < speeds[-1]
    assert speeds[-1] == pytest.approx(min(v2, 2.0), abs=0.02)
    # where it ends up agrees with the reference (10 ms RK4 steps against 2.5 ms Euler)
    assert sim.state[0, 0] == pytest.approx(ref.x, abs=0.08)
    assert sim.state[0, 1] == pytest.approx(ref.y, abs=0.08)
    assert mv.wrap_pi(sim.state[0, 2] - ref.th) == pytest.approx(0.0, abs=0.03)
    assert moved == pytest.approx(ref_moved, abs=0.08)


def test_the_issue_case_forward_is_forward():
    """Issue 19: --steering-limit, 3 s reverse while turning, then 8 s forward 1 m/s moved the
    rover 0.63 m backwards; it must drive about as far forward as the reference rover does
    (signed distance along its path)."""
    sim = rover({}, steering_limit=True)
    drive(sim, -0.5, 0.6, 3.0)
    speeds = drive(sim, 1.0, 0.3, 8.0, every_s=sim.dt)   # one target per physics step
    odometry = sum(speeds) * sim.dt
    ref = Reference.of({}, True)
    ref.run(-0.5, 0.6, 3.0)
    before = 0.0
    for _ in range(8000):
        ref.step(1.0, 0.3, 1e-3)
        before += ref.v * 1e-3
    print(f"\n8 s forward after 3 s reverse, steering-limited: {odometry:+.2f} m along the path "
          f"(reference {before:+.2f} m)")
    assert before > 6.0
    assert odometry == pytest.approx(before, abs=0.1)


def test_speed_ramps_through_zero_at_accel_even_when_the_car_creeps():
    """From -0.5 to +1 m/s while asked to turn: |target| > |speed| the whole way, so Rover
    ramps at ATC_ACCEL_MAX (never ATC_DECEL_MAX) from its own desired speed: 1.5 s at 1 m/s/s,
    while the car creeps at V_TURN_MIN around zero speed."""
    sim = rover({"ATC_DECEL_MAX": 5.0}, steering_limit=True)
    drive(sim, -0.5, 0.0, 2.0)
    assert sim.v_des[0] == pytest.approx(-0.5)
    speeds = drive(sim, 1.0, 0.5, 2.0, every_s=0.05)
    t_positive = 0.05 * next(k + 1 for k, v in enumerate(speeds) if v > 0)
    assert t_positive == pytest.approx(0.5, abs=0.06)  # -0.5 -> 0 at 1 m/s/s
    t_full = 0.05 * next(k + 1 for k, v in enumerate(speeds) if v >= 1.0 - 1e-9)
    assert t_full == pytest.approx(1.5, abs=0.06)


def test_decel_max_only_when_slowing_and_accel_zero_disables_both():
    sim = rover({"ATC_DECEL_MAX": 4.0}, steering_limit=False)
    drive(sim, 1.0, 0.0, 2.0)
    speeds = drive(sim, 0.2, 0.0, 0.5, every_s=0.05)    # slowing: 4 m/s/s, 0.2 s
    assert speeds[3] == pytest.approx(0.2, abs=1e-6) and speeds[2] > 0.2
    speeds = drive(sim, -1.0, 0.0, 1.5, every_s=0.05)   # |-1| > |0.2|: accel, 1 m/s/s, 1.2 s
    assert speeds[9] > -1.0 and speeds[-1] == pytest.approx(-1.0)
    sim = rover({"ATC_ACCEL_MAX": 0.0, "ATC_DECEL_MAX": 4.0}, steering_limit=False)
    assert drive(sim, 1.0, 0.0, 0.1)[0] == pytest.approx(1.0)
    assert drive(sim, 0.0, 0.0, 0.1)[0] == pytest.approx(0.0)  # Rover: no limiting at all


def test_turn_rate_slew_cap_and_lateral_limit():
    sim = rover({"ATC_ACCEL_MAX": 0.0, "ATC_STR_ACC_MAX": 60.0}, steering_limit=False)
    rates = []
    for _ in range(20):
        sim.handle(0, _target(0.5, 1.0))
        sim.advance(sim.t + 0.05)
        rates.append(float(sim.w[0]))
    acc = math.radians(60.0)
    assert rates[4] == pytest.approx(min(acc * 0.25, 1.0), abs=0.02)   # slewed
    assert rates[-1] == pytest.approx(1.0)
    sim = rover({"ATC_ACCEL_MAX": 0.0, "ATC_STR_RAT_MAX": 30.0}, steering_limit=False)
    drive(sim, 0.5, 1.5, 1.0)
    assert sim.w[0] == pytest.approx(math.radians(30.0))
    sim = rover({"ATC_ACCEL_MAX": 0.0, "TURN_MAX_G": 0.1}, steering_limit=False)
    drive(sim, 2.0, 1.5, 1.0)
    assert sim.w[0] == pytest.approx(0.1 * 9.80665 / 2.0, rel=1e-3)      # a_lat / v at 2 m/s


def test_heading_target_turn_rate_can_stop_at_the_heading():
    """get_turn_rate_from_heading: P x error, capped at sqrt(2 |error| ATC_STR_ACC_MAX)."""
    sim = rover({"ATC_ACCEL_MAX": 0.0, "ATC_STR_ACC_MAX": 10.0, "ATC_STR_ANG_P": 5.0}, steering_limit=False)
    north = _msg(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mv.TYPE_MASK_VELOCITY, 0, 0, 0, 0.5, 0.0, 0, 0, 0, 0, 0, 0))
    rates, errors = [], []
    for _ in range(200):
        sim.handle(0, north)
        sim.advance(sim.t + 0.05)
        rates.append(float(sim.w[0]))
        errors.append(float(mv.wrap_pi(math.pi / 2 - sim.state[0, 2])))   # signed, CCW to north
    acc = math.radians(10.0)
    # while closing in, the rate stays under the stopping cap of the error left (plus one
    # physics step of slew: the turn-rate limiter lags the cap by at most acc * dt per step)
    closing = [k for k in range(1, len(rates)) if errors[k - 1] > 0.05]
    assert all(rates[k] <= math.sqrt(2.0 * errors[k - 1] * acc) + acc * 0.05 for k in closing)
    assert max(rates) > 0.3                    # and it does turn, not creep
    assert min(errors) > -0.01                 # barely overshoots
    assert abs(errors[-1]) < 1e-3              # and settles on the heading


def test_guided_timeout_stop_decelerates_from_the_limiters_speed():
    sim = rover({"ATC_DECEL_MAX": 2.0}, steering_limit=True)
    drive(sim, 1.0, 0.2, 3.0)
    x0 = sim.state[0, :2].copy()
    sim.advance(sim.t + 1.0 + 0.05)          # GUID_TIMEOUT 1 s: the stop begins
    assert 0.0 <= sim.v_des[0] < 1.0
    sim.advance(sim.t + 2.0)
    assert sim.v[0] == 0.0 and sim.v_des[0] == 0.0
    moved = math.hypot(*(sim.state[0, :2] - x0))
    assert moved == pytest.approx(1.0 + 1.0 ** 2 / (2 * 2.0), abs=0.12)   # v GUID_TIMEOUT + v^2 / 2 a
