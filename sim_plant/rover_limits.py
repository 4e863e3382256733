"""ArduPilot Rover's actuator limits, as its attitude controller applies them (vectorised, pure).

Rover does not hand a GUIDED speed and turn rate to the motors as they come: its attitude
controller (``libraries/APM_Control/AR_AttitudeControl.cpp``) shapes each one from its **own**
previous output, never from what the vehicle did with it:

* speed, ``get_desired_speed_accel_limited``: the new desired speed is the target constrained to
  ``_desired_speed +- a dt``, where ``_desired_speed`` is the speed this limiter last output and
  ``a`` is ATC_DECEL_MAX when the target is smaller in magnitude than that speed (and
  ATC_DECEL_MAX > 0), ATC_ACCEL_MAX otherwise. ATC_ACCEL_MAX = 0 turns all limiting off (even
  with ATC_DECEL_MAX set). So a rover going from reverse to forward ramps straight through zero
  at one rate, whatever the wheels did meanwhile;
* turn rate, ``get_steering_out_rate``: the desired rate is slewed by ATC_STR_ACC_MAX (deg/s/s)
  from the rate it last output, then capped at ATC_STR_RAT_MAX (deg/s), then at the lateral
  acceleration TURN_MAX_G (g) allows at the current speed, never below 1 deg/s
  (``get_turn_rate_from_lat_accel`` counts speeds below AR_ATTCONTROL_STEER_SPEED_MIN, 1 m/s, as
  1 m/s). 0 for ATC_STR_ACC_MAX or ATC_STR_RAT_MAX turns that limit off;
* heading targets, ``get_turn_rate_from_heading``: rate = ATC_STR_ANG_P x heading error, capped
  at ATC_STR_RAT_MAX and at sqrt(2 |error| ATC_STR_ACC_MAX) (so it can stop turning in time).

What a front-steered car physically cannot follow (no turning in place) is applied after these,
to what the vehicle does (:func:`sim_plant.kinematics.limit_steering`), and never feeds back into
the limiters' state: that feedback was the bug that locked ``lbcs mavsim --steering-limit`` in
reverse (issue 19).
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY_M_S2 = 9.80665
STEER_SPEED_MIN_M_S = 1.0             # AR_ATTCONTROL_STEER_SPEED_MIN
TURN_RATE_FLOOR_RAD_S = math.radians(1.0)  # "do not limit to less than 1 deg/s"


def speed_accel_limited(prev: np.ndarray, target: np.ndarray, accel_max: np.ndarray,
                        decel_max: np.ndarray, dt: float) -> np.ndarray:
    """The desired speed after one step of ``dt`` s, ramped from ``prev`` (the limiter's last
    output). ``accel_max`` <= 0 means no limit; ``decel_max`` <= 0 means "use accel_max"."""
    prev = np.asarray(prev, dtype=float)
    target = np.asarray(target, dtype=float)
    accel = np.asarray(accel_max, dtype=float)
    decel = np.asarray(decel_max, dtype=float)
    slowing = (np.abs(target) < np.abs(prev)) & (decel > 0.0)
    step = np.where(slowing, decel, accel) * dt
    limited = np.clip(target, prev - step, prev + step)
    return np.where(accel > 0.0, limited, target)


def turn_rate_limited(prev: np.ndarray, target: np.ndarray, accel_max_rad_s2: np.ndarray,
                      rate_max_rad_s: np.ndarray, speed_m_s: np.ndarray, lat_accel_max_m_s2: np.ndarray,
                      dt: float) -> np.ndarray:
    """The desired turn rate after one step: slewed from ``prev`` (the limiter's last output) by
    ``accel_max_rad_s2``, capped at ``rate_max_rad_s`` and at the lateral-acceleration limit at
    ``speed_m_s``. A limit <= 0 is off (a lateral limit <= 0 too)."""
    prev = np.asarray(prev, dtype=float)
    target = np.asarray(target, dtype=float)
    acc = np.asarray(accel_max_rad_s2, dtype=float)
    step = acc * dt
    rate = np.where(acc > 0.0, np.clip(target, prev - step, prev + step), target)
    rmax = np.asarray(rate_max_rad_s, dtype=float)
    rate = np.where(rmax > 0.0, np.clip(rate, -np.abs(rmax), np.abs(rmax)), rate)
    lat = np.asarray(lat_accel_max_m_s2, dtype=float)
    speed = np.maximum(np.abs(np.asarray(speed_m_s, dtype=float)), STEER_SPEED_MIN_M_S)
    g_cap = np.maximum(lat / speed, TURN_RATE_FLOOR_RAD_S)
    return np.where(lat > 0.0, np.clip(rate, -g_cap, g_cap), rate)


def heading_turn_rate(error_rad: np.ndarray, angle_p: np.ndarray, rate_max_rad_s: np.ndarray,
                      accel_max_rad_s2: np.ndarray) -> np.ndarray:
    """Turn rate towards a heading ``error_rad`` away (wrapped): P x error, capped at the rate
    limit and at the rate from which ``accel_max_rad_s2`` can stop the turn at the heading."""
    err = np.asarray(error_rad, dtype=float)
    rate = np.asarray(angle_p, dtype=float) * err
    rmax = np.asarray(rate_max_rad_s, dtype=float)
    rate = np.where(rmax > 0.0, np.clip(rate, -np.abs(rmax), np.abs(rmax)), rate)
    acc = np.asarray(accel_max_rad_s2, dtype=float)
    stop_cap = np.sqrt(2.0 * np.abs(err) * np.maximum(acc, 0.0))
    return np.where(acc > 0.0, np.clip(rate, -stop_cap, stop_cap), rate)
