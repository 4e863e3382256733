"""MAVLink conventions shared by the MAVLink simulator (``sim_plant.mavsim``) and the bridge.

Frames
------
Our world frame is ENU: x east, y north, theta counter-clockwise from +x (east), turn rate ``w``
counter-clockwise positive. MAVLink ``LOCAL_NED`` is x north, y east, z down, yaw clockwise from
north, yaw rate clockwise positive. So::

    x_ned = y_enu        y_ned = x_enu        z_ned = -z_enu
    yaw = pi/2 - theta   theta = pi/2 - yaw   (both wrapped to (-pi, pi])
    yaw_rate = -w

MAVLink body frames (``BODY_NED`` / ``BODY_OFFSET_NED``) are x forward, y right, z down; our body
frame (FLU) is x forward, y left: ``vy_right = -vy_left``.

ArduPilot Rover
---------------
Mode numbers (``custom_mode``), ``base_mode`` as ``GCS_MAVLINK_Rover::base_mode()`` builds it
(custom-mode flag always; MANUAL_INPUT for MANUAL/ACRO/STEERING; GUIDED flag for the autopilot
modes AUTO/GUIDED/RTL/SMART_RTL/LOITER; SAFETY_ARMED when armed), ``system_status`` as
``vehicle_system_status()`` (STANDBY in HOLD, CALIBRATING while INITIALISING, ACTIVE otherwise),
and the ``SET_POSITION_TARGET_LOCAL_NED`` type masks Rover reads (Rover only looks at the x/y bits
of the position, velocity and acceleration groups).

This module imports only the standard library, numpy and pymavlink. ``MAVLINK20=1`` is put in the
environment before ``pymavlink.mavutil`` is imported (otherwise the first MAVLink 2 packet makes
mavutil rebuild its parser and drop a signing key).
"""

from __future__ import annotations

import math
import os
import time
from typing import Any, Callable

os.environ["MAVLINK20"] = "1"
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink  # the MAVLink 2 ardupilotmega dialect module

# ---------------------------------------------------------------------------------------------
# ArduPilot Rover modes
# ---------------------------------------------------------------------------------------------
MANUAL = 0
ACRO = 1
STEERING = 3
HOLD = 4
LOITER = 5
FOLLOW = 6
SIMPLE = 7
AUTO = 10
RTL = 11
SMART_RTL = 12
GUIDED = 15
INITIALISING = 16

ROVER_MODES: dict[int, str] = {
    MANUAL: "MANUAL", ACRO: "ACRO", STEERING: "STEERING", HOLD: "HOLD", LOITER: "LOITER",
    FOLLOW: "FOLLOW", SIMPLE: "SIMPLE", AUTO: "AUTO", RTL: "RTL", SMART_RTL: "SMART_RTL",
    GUIDED: "GUIDED", INITIALISING: "INITIALISING",
}
ROVER_MODE_NUMBERS: dict[str, int] = {name: num for num, name in ROVER_MODES.items()}

# Modes whose has_manual_input() is true in Rover (RC sticks drive the vehicle).
MANUAL_INPUT_MODES = frozenset({MANUAL, ACRO, STEERING})
# Modes whose is_autopilot_mode() is true in Rover.
AUTOPILOT_MODES = frozenset({AUTO, GUIDED, RTL, SMART_RTL, LOITER, FOLLOW})

# MAV_MODE_FLAG bits
MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_TEST_ENABLED = 2
MODE_FLAG_AUTO_ENABLED = 4
MODE_FLAG_GUIDED_ENABLED = 8
MODE_FLAG_STABILIZE_ENABLED = 16
MODE_FLAG_HIL_ENABLED = 32
MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MODE_FLAG_SAFETY_ARMED = 128

MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_ARDUPILOTMEGA = 3


def mode_name(custom_mode: int) -> str:
    """Rover mode name for a custom_mode number (``MODE(n)`` when unknown)."""
    return ROVER_MODES.get(int(custom_mode), f"MODE({int(custom_mode)})")


def mode_number(name: str) -> int:
    """Rover mode number for a name (case-insensitive); KeyError when unknown."""
    return ROVER_MODE_NUMBERS[name.upper()]


def rover_base_mode(custom_mode: int, armed: bool) -> int:
    """HEARTBEAT base_mode as ArduPilot Rover builds it (stick mixing off).

    GUIDED armed -> 137, GUIDED disarmed -> 9, MANUAL disarmed -> 65, MANUAL armed -> 193,
    HOLD disarmed -> 1.
    """
    base = MODE_FLAG_CUSTOM_MODE_ENABLED
    if custom_mode in MANUAL_INPUT_MODES:
        base |= MODE_FLAG_MANUAL_INPUT_ENABLED
    if custom_mode in AUTOPILOT_MODES:
        base |= MODE_FLAG_GUIDED_ENABLED
    if armed and custom_mode != INITIALISING:
        base |= MODE_FLAG_SAFETY_ARMED
    return base


def rover_system_status(custom_mode: int) -> int:
    """HEARTBEAT system_status as Rover reports it (no failsafe): STANDBY in HOLD,
    CALIBRATING while INITIALISING, ACTIVE otherwise."""
    if custom_mode == INITIALISING:
        return mavlink.MAV_STATE_CALIBRATING
    if custom_mode == HOLD:
        return mavlink.MAV_STATE_STANDBY
    return mavlink.MAV_STATE_ACTIVE


def is_armed(base_mode: int) -> bool:
    return bool(int(base_mode) & MODE_FLAG_SAFETY_ARMED)


# ---------------------------------------------------------------------------------------------
# SET_POSITION_TARGET_LOCAL_NED type_mask
# ---------------------------------------------------------------------------------------------
# POSITION_TARGET_TYPEMASK bits (common.xml)
TM_X_IGNORE = 1
TM_Y_IGNORE = 2
TM_Z_IGNORE = 4
TM_VX_IGNORE = 8
TM_VY_IGNORE = 16
TM_VZ_IGNORE = 32
TM_AX_IGNORE = 64
TM_AY_IGNORE = 128
TM_AZ_IGNORE = 256
TM_FORCE_SET = 512
TM_YAW_IGNORE = 1024
TM_YAW_RATE_IGNORE = 2048

# What Rover tests (Rover/defines.h): x/y bits only.
ROVER_POS_IGNORE = TM_X_IGNORE | TM_Y_IGNORE
ROVER_VEL_IGNORE = TM_VX_IGNORE | TM_VY_IGNORE
ROVER_ACC_IGNORE = TM_AX_IGNORE | TM_AY_IGNORE

TYPE_MASK_VELOCITY = 0x0DE7            # vx, vy used: drive at |v| towards the vector's direction
TYPE_MASK_VELOCITY_YAW_RATE = 0x05E7   # vx, vy, yaw_rate used: speed sign(vx)|v|, turn rate

SUPPORTED_TARGET_FRAMES = (
    mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED,
)
BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)


def guided_timeout_text(timeout_s: float) -> str:
    """The STATUSTEXT Rover sends when a GUIDED velocity/turn-rate target is not renewed."""
    return f"target not received last {max(timeout_s, 0.1):.1f} secs, stopping"


# ---------------------------------------------------------------------------------------------
# Frame conversions (scalars or numpy arrays)
# ---------------------------------------------------------------------------------------------
def wrap_pi(a: Any) -> Any:
    """Wrap angle(s) to (-pi, pi]."""
    if np.ndim(a) == 0:
        a = float(a)  # numpy 0-d arrays too
        r = math.fmod(a + math.pi, 2.0 * math.pi)
        if r <= 0.0:
            r += 2.0 * math.pi
        return r - math.pi
    a = np.asarray(a, dtype=float)
    r = np.fmod(a + math.pi, 2.0 * math.pi)
    r = np.where(r <= 0.0, r + 2.0 * math.pi, r)
    return r - math.pi


def enu_to_ned(x_e: Any, y_n: Any, z_u: Any = 0.0) -> tuple[Any, Any, Any]:
    """ENU position or velocity -> NED (north, east, down)."""
    return y_n, x_e, -z_u


def ned_to_enu(x_n: Any, y_e: Any, z_d: Any = 0.0) -> tuple[Any, Any, Any]:
    """NED position or velocity -> ENU (east, north, up)."""
    return y_e, x_n, -z_d


def theta_to_yaw(theta: Any) -> Any:
    """ENU heading (CCW from east) -> NED yaw (CW from north), wrapped to (-pi, pi]."""
    return wrap_pi(math.pi / 2 - np.asarray(theta, dtype=float))


def yaw_to_theta(yaw: Any) -> Any:
    """NED yaw (CW from north) -> ENU heading (CCW from east), wrapped to (-pi, pi]."""
    return wrap_pi(math.pi / 2 - np.asarray(yaw, dtype=float))


def w_to_yaw_rate(w: Any) -> Any:
    """ENU turn rate (CCW positive) -> NED yaw rate (CW positive)."""
    return -w


def yaw_rate_to_w(yaw_rate: Any) -> Any:
    """NED yaw rate (CW positive) -> ENU turn rate (CCW positive)."""
    return -yaw_rate


def body_to_world_enu(vx_fwd: Any, vy_left: Any, theta: Any) -> tuple[Any, Any]:
    """Body (forward, left) velocity -> ENU world (east, north) at heading theta."""
    c, s = np.cos(theta), np.sin(theta)
    return vx_fwd * c - vy_left * s, vx_fwd * s + vy_left * c


def body_ned_to_local_ned(vx_fwd: Any, vy_right: Any, yaw: Any) -> tuple[Any, Any]:
    """MAVLink body (forward, right) vector -> LOCAL_NED (north, east) at yaw (CW from north)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return vx_fwd * c - vy_right * s, vx_fwd * s + vy_right * c


def local_ned_to_body_ned(v_n: Any, v_e: Any, yaw: Any) -> tuple[Any, Any]:
    """LOCAL_NED (north, east) vector -> MAVLink body (forward, right) at yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    return v_n * c + v_e * s, -v_n * s + v_e * c


def forward_speed(v_n: Any, v_e: Any, yaw: Any) -> Any:
    """Forward speed (m/s, negative in reverse) from a NED ground velocity at yaw, as Rover's
    speed controller measures it (``AR_AttitudeControl::get_forward_speed``: the EKF velocity
    projected on the heading). The centre's lateral velocity ((eta / 2) w) is left out."""
    return v_n * np.cos(yaw) + v_e * np.sin(yaw)


def measured_motion(v_n: float, v_e: float, yaw: float, yawspeed: float) -> tuple[float, float] | None:
    """(v, w) a rover is executing, from its telemetry: v = the ground velocity of
    LOCAL_POSITION_NED / GLOBAL_POSITION_INT (NED, m/s) projected on the ATTITUDE yaw, w = the
    ATTITUDE yawspeed in ENU (CCW positive). None when a value is not finite (not a measurement)."""
    if not all(math.isfinite(x) for x in (v_n, v_e, yaw, yawspeed)):
        return None
    return float(forward_speed(v_n, v_e, yaw)), float(yaw_rate_to_w(yawspeed))


def boot_ms_after(later_ms: int, earlier_ms: int) -> int:
    """``later_ms - earlier_ms`` for two time_boot_ms values (uint32, wrapping every 49.7 days),
    signed: negative when ``later_ms`` is in fact the earlier one."""
    d = (int(later_ms) - int(earlier_ms)) & 0xFFFFFFFF
    return d - (1 << 32) if d >= 1 << 31 else d


def lateral_to_w(vy_left: Any, eta: float) -> Any:
    """Turn rate that gives the vehicle centre the lateral (left) body velocity vy_left in (3)."""
    return 2.0 * vy_left / eta


# ---------------------------------------------------------------------------------------------
# Geodesy: flat-earth offsets around an origin (what ArduPilot's Location::offset does)
# ---------------------------------------------------------------------------------------------
EARTH_RADIUS_M = 6378137.0


def ned_to_latlon(x_n: float, y_e: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    lat = lat0_deg + math.degrees(x_n / EARTH_RADIUS_M)
    lon = lon0_deg + math.degrees(y_e / (EARTH_RADIUS_M * max(math.cos(math.radians(lat0_deg)), 1e-9)))
    return lat, lon


def latlon_to_ned(lat_deg: float, lon_deg: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    x_n = math.radians(lat_deg - lat0_deg) * EARTH_RADIUS_M
    y_e = math.radians(lon_deg - lon0_deg) * EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))
    return x_n, y_e


# ---------------------------------------------------------------------------------------------
# Connections and signing
# ---------------------------------------------------------------------------------------------
_SIGNING_EPOCH = 1420070400  # 2015-01-01, MAVLink signing timestamps count 10 us from here


def signing_timestamp_now(now: float | None = None) -> int:
    """Current MAVLink signing timestamp (10 us units since 2015-01-01)."""
    t = time.time() if now is None else now
    return int(max(t - _SIGNING_EPOCH, 0.0) * 100_000)


def refresh_signing_timestamp(mav: Any) -> None:
    """Keep a signing MAVLink object's outgoing timestamp at least at wall time.

    pymavlink only adds 1 per packet sent, so a long-lived link falls behind real time and a
    peer that (re)connects later rejects it as older than one minute.
    """
    signing = mav.signing
    if signing.secret_key is not None:
        signing.timestamp = max(signing.timestamp, signing_timestamp_now())


def parse_key(key: str | bytes | None) -> bytes | None:
    """A signing key from hex (64 hex digits = 32 bytes) or raw bytes; None passes through.

    Other strings are hashed with SHA-256 (as MAVProxy's ``signing setup`` passphrase does).
    """
    if key is None or key == "":
        return None
    if isinstance(key, bytes):
        if len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        return key
    k = key.strip()
    if k.lower().startswith("0x"):
        k = k[2:]
    try:
        raw = bytes.fromhex(k)
    except ValueError:
        raw = b""
    if len(raw) == 32:
        return raw
    import hashlib
    return hashlib.sha256(key.encode()).digest()


def unsigned_allowed_default(mav: Any, msg_id: int) -> bool:
    """Accept unsigned RADIO_STATUS only (what ArduPilot accepts while signing)."""
    return msg_id in (mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO)


def mavlink_connection(url: str, *, source_system: int = 255, source_component: int = 190,
                       signing_key: str | bytes | None = None, link_id: int | None = None,
                       allow_unsigned: Callable[[Any, int], bool] | None = None,
                       **kwargs: Any) -> Any:
    """``pymavlink.mavutil.mavlink_connection`` with MAVLink 2 forced and optional signing.

    ``url`` is any mavutil device string (``udpout:127.0.0.1:14550``, ``udpin:...``,
    ``tcp:127.0.0.1:5760``, ``/dev/ttyUSB0``...). With ``signing_key`` every outgoing packet is
    signed and incoming packets must carry a valid signature (``allow_unsigned`` may admit some).
    Default ids are a GCS-like companion (255/190).
    """
    conn = mavutil.mavlink_connection(url, source_system=source_system,
                                      source_component=source_component, **kwargs)
    key = parse_key(signing_key)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=allow_unsigned,
                           link_id=link_id)
    return conn


def command_long(conn: Any, target_system: int, command: int, *params: float,
                 target_component: int = 1, confirmation: int = 0) -> None:
    """Send a COMMAND_LONG (params padded to 7 with zeros)."""
    p = list(params) + [0.0] * (7 - len(params))
    refresh_signing_timestamp(conn.mav)
    conn.mav.command_long_send(target_system, target_component, command, confirmation, *p[:7])


def set_mode_command(conn: Any, target_system: int, custom_mode: int) -> None:
    """MAV_CMD_DO_SET_MODE with the custom-mode flag (how MAVProxy and Mission Planner ask)."""
    command_long(conn, target_system, mavlink.MAV_CMD_DO_SET_MODE,
                 MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)


def arm_command(conn: Any, target_system: int, arm: bool, force: bool = False) -> None:
    """MAV_CMD_COMPONENT_ARM_DISARM (param2 21196 forces)."""
    command_long(conn, target_system, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                 1.0 if arm else 0.0, 21196.0 if force else 0.0)


def send_velocity_target(conn: Any, target_system: int, vx: float, vy: float, yaw_rate: float | None,
                         *, frame: int = mavlink.MAV_FRAME_BODY_OFFSET_NED, time_boot_ms: int = 0,
                         target_component: int = 1) -> None:
    """SET_POSITION_TARGET_LOCAL_NED carrying a velocity (and a yaw rate unless None)."""
    mask = TYPE_MASK_VELOCITY if yaw_rate is None else TYPE_MASK_VELOCITY_YAW_RATE
    refresh_signing_timestamp(conn.mav)
    conn.mav.set_position_target_local_ned_send(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component, frame, mask,
        0.0, 0.0, 0.0, float(vx), float(vy), 0.0, 0.0, 0.0, 0.0, 0.0, float(yaw_rate or 0.0))


def set_message_interval(conn: Any, target_system: int, msg_id: int, rate_hz: float) -> None:
    """MAV_CMD_SET_MESSAGE_INTERVAL (rate <= 0 disables the message)."""
    interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
    command_long(conn, target_system, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us)


def param_set(conn: Any, target_system: int, name: str, value: float, *, target_component: int = 1,
              param_type: int = mavlink.MAV_PARAM_TYPE_REAL32) -> None:
    """PARAM_SET (the vehicle answers with PARAM_VALUE, which confirms the value it took)."""
    refresh_signing_timestamp(conn.mav)
    conn.mav.param_set_send(target_system, target_component, name.encode()[:16], float(value), param_type)


def param_request_read(conn: Any, target_system: int, name: str, *, target_component: int = 1) -> None:
    """PARAM_REQUEST_READ by name (param_index -1); the vehicle answers with PARAM_VALUE."""
    refresh_signing_timestamp(conn.mav)
    conn.mav.param_request_read_send(target_system, target_component, name.encode()[:16], -1)


def send_gcs_heartbeat(conn: Any) -> None:
    """A GCS/companion heartbeat (type GCS, autopilot INVALID)."""
    refresh_signing_timestamp(conn.mav)
    conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                            mavlink.MAV_STATE_ACTIVE)
