"""The simulated ArduPilot Rover autopilot behind ``lbcs mavsim``: N rovers, messages in,
messages and state out (no sockets, no clock).

This stands in for ArduPilot SITL (not available here). Each rover has its own system id
(``sysid_base + i``); :mod:`services.mavlink.mavsim_server` gives each its own link on ``base_port +
port_step * i`` (SITL's layout) and :mod:`services.mavlink.mavsim` is the ``lbcs mavsim`` command.

What is simulated (matching Rover/GCS_MAVLink_Rover.cpp and Rover/mode_guided.cpp)
------------------------------------------------------------------------------------
* HEARTBEAT at 1 Hz: type GROUND_ROVER (10), autopilot ARDUPILOTMEGA (3), base_mode and
  system_status as Rover builds them (:func:`interfaces.mavlink.rover_base_mode`), custom_mode =
  Rover mode number. The rover boots disarmed in INITIAL_MODE (MANUAL).
* Modes via COMMAND_LONG/COMMAND_INT MAV_CMD_DO_SET_MODE and the SET_MODE message (acked with
  COMMAND_ACK, command 11 for SET_MODE as ArduPilot does). MANUAL, ACRO, STEERING, HOLD, LOITER
  and GUIDED are accepted; with no RC input every mode but GUIDED holds the vehicle still.
  AUTO/RTL/SMART_RTL are refused (FAILED) because they are not simulated.
* MAV_CMD_COMPONENT_ARM_DISARM, acked; "Throttle armed"/"Throttle disarmed" STATUSTEXT.
* SET_POSITION_TARGET_LOCAL_NED only in GUIDED (armed or not: a disarmed rover takes and times
  the target but its throttle is zero, as AP_MotorsUGV does), frames LOCAL_NED, LOCAL_OFFSET_NED,
  BODY_NED, BODY_OFFSET_NED, decoded with Rover's type_mask rules (Rover reads only the x/y bits
  of each group). Accelerations must be masked out (otherwise the STATUSTEXT Rover sends and
  the target is dropped); position targets are not simulated (dropped, with a STATUSTEXT once).

  - velocity only (e.g. 0x0DE7): heading-and-speed. Target yaw = atan2(vy, vx) (+ vehicle yaw
    in body frames), speed = min(|(vx, vy)|, WP_SPEED), always forward. The heading is tracked
    with w_ned = clamp(ATC_STR_ANG_P * yaw_error, +-ATC_STR_RAT_MAX).
  - velocity + yaw rate (e.g. 0x05E7): turn-rate-and-speed. ``--lateral ardupilot`` (default,
    what Rover does): v = sign(vx) * min(|(vx, vy)|, WP_SPEED), w = -yaw_rate.
    ``--lateral centre`` (the car-like centre model (3), where the centre's body-left velocity
    is (eta/2) w): the velocity is taken into the body frame (forward vx_b, right vy_b),
    v = clamp(vx_b, +-WP_SPEED), w = -yaw_rate + 2 * (-vy_b) / eta.
    Both agree when vy = 0, which is what ``services.mavlink.bridge`` sends.
  - velocity + yaw: heading-and-speed with the given yaw, speed signed by vx; yaw only /
    yaw rate only: heading / turn rate with zero speed.

  A velocity/heading/turn-rate target not renewed for more than GUID_TIMEOUT seconds stops the
  vehicle with the STATUSTEXT "target not received last %.1f secs, stopping". Speed and turn
  rate go through Rover's attitude-controller limits (:mod:`sim_plant.rover_limits`): speed
  ramped at ATC_ACCEL_MAX / ATC_DECEL_MAX (default 1 m/s/s; 0 = instant), turn rate slewed at
  ATC_STR_ACC_MAX (120 deg/s/s) and capped at ATC_STR_RAT_MAX and TURN_MAX_G, each from the
  limiter's own last output. Setting the mode the rover is in is a no-op.
* TIMESYNC (message 111) answered as ``GCS_MAVLINK::handle_timesync`` does: tc1 = the boot-clock
  time the request arrived, ns, ts1 echoed; ``time_boot_ms`` and tc1 are simulated time since
  the rover booted.
* Reboots: MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN param1 = 1 (refused armed, as Rover does), or a
  scheduled power glitch (:meth:`MavSwarm.schedule_reboot`, ``lbcs mavsim --reboot-at``): the
  rover is silent for REBOOT_S, then boots disarmed in INITIAL_MODE with its boot clock at zero,
  parameters kept.
* Bad input never stops the loop: NaN/inf fields are sanitised as Rover's arithmetic does (NaN
  speed -> 0, NaN turn rate -> 0, +-inf saturates) and counted; non-finite command parameters
  are answered FAILED/UNSUPPORTED; any exception in a handler is caught, counted and logged.
  The table in docs/mavlink.md lists each behaviour with its ArduPilot source.
* LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT at ``--telemetry-hz`` (default 10 Hz), set
  per message by MAV_CMD_SET_MESSAGE_INTERVAL (and read by MAV_CMD_GET_MESSAGE_INTERVAL), per
  stream by REQUEST_DATA_STREAM (POSITION: LOCAL_POSITION_NED + GLOBAL_POSITION_INT, EXTRA1:
  ATTITUDE, ALL: both); MAV_CMD_REQUEST_MESSAGE sends one now.
* PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET over a small table (:data:`PARAM_TABLE`).
* Other commands: COMMAND_ACK MAV_RESULT_UNSUPPORTED. Other messages (GCS heartbeats...) are
  ignored. Messages addressed to another system id, or to another component than 0/1, are
  ignored. SET_MESSAGE_INTERVAL is ACCEPTED for the messages Rover streams (SYS_STATUS is
  sent at 1 Hz; others such as VFR_HUD are accepted but not produced).
* MAVLink 2 signing with ``--signing-key``: outgoing packets are signed; incoming packets that
  are unsigned (except RADIO_STATUS, as ArduPilot) or carry a wrong signature are dropped.

Vehicle model: the simulated plant's own physics, :func:`sim_plant.kinematics.vehicle_step` (the
car-like model (3), RK4 with (v, w) held), for all rovers at once every 1/physics_hz simulated
seconds; (v, w) as the limits above shape them (no other actuator lag).
``--steering-limit`` applies its front-steered limits (eta, phi_max = atan 2, v_turn_min) so the
car cannot turn in place. Reported velocities are the
centre-point velocity of (3). Simulated time runs ``--speedup`` times wall time; every period
(heartbeat, telemetry, GUID_TIMEOUT) is in simulated time, as with SITL's speedup.

The simulator core (:class:`MavSwarm`) has no sockets and no clock: the caller passes the
simulated time; :class:`services.mavlink.mavsim_server.MavSimServer` is the socket layer (and checks
signatures).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from sim_plant.kinematics import car_derivative, vehicle_step
from sim_plant.rover_limits import GRAVITY_M_S2, heading_turn_rate, speed_accel_limited, turn_rate_limited

# ---------------------------------------------------------------------------------------------
# Core
# ---------------------------------------------------------------------------------------------
MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
STREAMED = (MSG_HEARTBEAT, MSG_LOCAL_POSITION_NED, MSG_ATTITUDE, MSG_GLOBAL_POSITION_INT, MSG_SYS_STATUS)
_COL = {mid: k for k, mid in enumerate(STREAMED)}
# Messages ArduPilot Rover streams (GCS_MAVLink_Rover.cpp, STREAM_* tables) that mavsim does not
# produce: SET_MESSAGE_INTERVAL for them is ACCEPTED (as ArduPilot does) but nothing is sent.
ARDUPILOT_STREAMED_NOT_SIMULATED = frozenset(getattr(mavlink, f"MAVLINK_MSG_ID_{n}") for n in (
    "POWER_STATUS", "MEMINFO", "GPS_RAW_INT", "GPS_RTK", "NAV_CONTROLLER_OUTPUT", "SYSTEM_TIME",
    "RC_CHANNELS", "RC_CHANNELS_RAW", "SERVO_OUTPUT_RAW", "VFR_HUD", "RAW_IMU", "SCALED_IMU2",
    "SCALED_PRESSURE", "SENSOR_OFFSETS", "MISSION_CURRENT", "BATTERY_STATUS", "EKF_STATUS_REPORT",
    "VIBRATION", "AHRS", "AHRS2", "HWSTATUS", "RANGEFINDER", "DISTANCE_SENSOR", "WIND",
    "POSITION_TARGET_GLOBAL_INT", "RPM", "ESC_TELEMETRY_1_TO_4", "GPS_GLOBAL_ORIGIN", "HOME_POSITION",
    "EXTENDED_SYS_STATE", "AUTOPILOT_VERSION", "FENCE_STATUS", "SIMSTATE",
) if hasattr(mavlink, f"MAVLINK_MSG_ID_{n}"))
SYS_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
               | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
SYS_FENCE = mavlink.MAV_SYS_STATUS_GEOFENCE
# A finite float that int() can take: a NaN or inf command parameter must not raise.
_INT_LIMIT = 2.0 ** 31
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_ALL: (MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT, MSG_ATTITUDE),
    mavlink.MAV_DATA_STREAM_POSITION: (MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT),
    mavlink.MAV_DATA_STREAM_EXTRA1: (MSG_ATTITUDE,),
}

R32 = mavlink.MAV_PARAM_TYPE_REAL32
I8 = mavlink.MAV_PARAM_TYPE_INT8
I16 = mavlink.MAV_PARAM_TYPE_INT16

# name, MAV_PARAM_TYPE, default (SYSID_THISMAV's default is replaced by the rover's id)
PARAM_TABLE: tuple[tuple[str, int, float], ...] = (
    ("SYSID_THISMAV", I16, 1.0),
    ("SYSID_MYGCS", I16, 255.0),
    ("INITIAL_MODE", I8, float(mv.MANUAL)),
    ("WP_SPEED", R32, 2.0),
    ("CRUISE_SPEED", R32, 2.0),
    ("GUID_TIMEOUT", R32, 3.0),
    ("ATC_STR_ANG_P", R32, 2.0),
    ("ATC_STR_RAT_MAX", R32, 120.0),
    ("ATC_ACCEL_MAX", R32, 1.0),     # AR_ATTCONTROL_THR_ACCEL_MAX (AR_AttitudeControl.cpp)
    ("ATC_DECEL_MAX", R32, 0.0),     # 0: use ATC_ACCEL_MAX, as Rover does
    ("ATC_STR_ACC_MAX", R32, 120.0),  # AR_ATTCONTROL_STEER_ACCEL_MAX, deg/s/s (0: off)
    ("TURN_MAX_G", R32, 0.6),        # lateral acceleration limit, g (0: off)
)
PARAM_NAMES = tuple(p[0] for p in PARAM_TABLE)

ACCEPTED_MODES = frozenset({mv.MANUAL, mv.ACRO, mv.STEERING, mv.HOLD, mv.LOITER, mv.GUIDED})

# target kinds
T_NONE, T_TURN_RATE, T_HEADING = 0, 1, 2

ACC_TEXT = "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask"

# Simulated seconds a rebooting rover is silent (bootloader, sensor start) before its first heartbeat.
REBOOT_S = 1.5

# Mission Planner / SITL default location (CMAC, Canberra)
DEFAULT_ORIGIN = (-35.363261, 149.165230, 584.0)


class Outgoing(NamedTuple):
    rover: int          # rover index
    msg: Any            # pymavlink message object
    reply_only: bool    # True: only to the peer the request came from


@dataclass
class _Rover:
    sysid: int
    mode: int
    armed: bool
    params: dict[str, float]
    pos_text_sent: bool = False


def _as_int(x: Any) -> int | None:
    """int(x) for a finite value within int32 (command params are floats); None otherwise."""
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f) or abs(f) >= _INT_LIMIT:
        return None
    return int(f)


def _finite_or(x: float, default: float) -> float:
    return float(x) if math.isfinite(x) else default


def _ack(cmd: int, result: int, msg: Any) -> Any:
    return mavlink.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent())


def _text(severity: int, text: str) -> Any:
    return mavlink.MAVLink_statustext_message(severity, text.encode()[:50])


class MavSwarm:
    """N simulated Rovers: MAVLink message handling and physics, without sockets or clock.

    Drive it with :meth:`advance` (to a simulated time, s) and :meth:`handle` (one decoded
    message for rover i, at the current simulated time); collect what the rovers send with
    :meth:`drain`. :meth:`next_event_time` is when the next periodic message or timeout is due.
    """

    def __init__(self, n: int, *, sysid_base: int = 1, poses: np.ndarray | None = None,
                 eta: float = 2.0, steering_limit: bool = False, phi_max: float = math.atan(2.0),
                 v_turn_min: float = 0.05, physics_hz: float = 100.0, telemetry_hz: float = 10.0,
                 origin: tuple[float, float, float] = DEFAULT_ORIGIN, lateral: str = "ardupilot",
                 params: dict[str, float] | None = None) -> None:
        if n < 1:
            raise ValueError("need at least one vehicle")
        if lateral not in ("ardupilot", "centre"):
            raise ValueError("lateral must be 'ardupilot' or 'centre'")
        self.n = n
        self.eta = float(eta)
        self.steering_limit = bool(steering_limit)
        self.phi_max = float(phi_max)
        self.v_turn_min = float(v_turn_min)
        self.dt = 1.0 / physics_hz
        self.origin = origin
        self.lateral = lateral
        self.k = 0  # physics steps done; simulated time = k * dt
        if poses is None:
            poses = np.column_stack([3.0 * np.arange(n), np.zeros(n), np.zeros(n)])
        poses = np.asarray(poses, dtype=float).reshape(-1, 3)
        if poses.shape[0] != n:
            raise ValueError(f"{poses.shape[0]} poses for {n} vehicles")
        self.state = poses.copy()
        self.v = np.zeros(n)       # applied forward speed, m/s
        self.w = np.zeros(n)       # applied turn rate, rad/s CCW
        # the attitude controller's own outputs, which its limiters ramp from (rover_limits)
        self.v_des = np.zeros(n)
        self.w_des = np.zeros(n)
        # GUIDED targets (ENU): speed, turn rate, heading
        self.kind = np.zeros(n, dtype=np.int8)
        self.t_speed = np.zeros(n)
        self.t_w = np.zeros(n)
        self.t_theta = np.zeros(n)
        self.t_time = np.zeros(n)
        self.timeout = np.zeros(n)
        self.hdg_p = np.zeros(n)
        self.rate_max = np.zeros(n)   # rad/s, inf: no limit
        self.accel_max = np.zeros(n)  # m/s/s, 0: no limit (ATC_ACCEL_MAX)
        self.decel_max = np.zeros(n)  # m/s/s, 0: accel_max (ATC_DECEL_MAX)
        self.str_acc = np.zeros(n)    # rad/s/s, 0: no limit (ATC_STR_ACC_MAX)
        self.lat_acc = np.zeros(n)    # m/s/s, 0: no limit (TURN_MAX_G)
        # boot clock: time_boot_ms counts from boot_t0; a rebooting rover is silent until down_until
        self.boot_t0 = np.zeros(n)
        self.down_until = np.zeros(n)
        self.reboots = np.zeros(n, dtype=np.int64)
        self._reboot_at: list[tuple[float, int]] = []  # scheduled power glitches (t, rover)
        self.bad_values = 0  # targets/commands with NaN/inf fields (sanitised as Rover does)
        table_defaults = {name: val for name, _, val in PARAM_TABLE}
        for key in (params or {}):
            if key not in table_defaults:
                raise ValueError(f"unknown parameter {key}")
        self.rovers: list[_Rover] = []
        for i in range(n):
            p = dict(table_defaults)
            p["SYSID_THISMAV"] = float(sysid_base + i)
            p.update({k: float(v) for k, v in (params or {}).items()})
            mode = int(p["INITIAL_MODE"])
            self.rovers.append(_Rover(sysid=sysid_base + i, mode=mode if mode in ACCEPTED_MODES else mv.MANUAL,
                                      armed=False, params=p))
            self._param_changed(i)
        self.interval = np.full((n, len(STREAMED)), 1.0 / telemetry_hz if telemetry_hz > 0 else np.inf)
        self.interval[:, _COL[MSG_HEARTBEAT]] = 1.0
        self.interval[:, _COL[MSG_SYS_STATUS]] = 1.0
        self.other_interval: list[dict[int, float]] = [{} for _ in range(n)]
        self.default_interval = self.interval[0].copy()
        self.due = np.zeros((n, len(STREAMED)))
        self.outbox: list[Outgoing] = []

    # ---- time --------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.k * self.dt

    def time_boot_ms(self, i: int = 0, t: float | None = None) -> int:
        """Rover i's AP_HAL::millis(): simulated ms since it booted (uint32, wraps)."""
        now = self.t if t is None else t
        return int((now - self.boot_t0[i]) * 1000.0) & 0xFFFFFFFF

    def boot_time_ns(self, i: int, t: float | None = None) -> int:
        """Rover i's AP_HAL::micros64() * 1000: simulated ns since it booted (TIMESYNC's clock)."""
        now = self.t if t is None else t
        return max(int(round((now - self.boot_t0[i]) * 1e9)), 0)

    def is_down(self, i: int) -> bool:
        """True while rover i is rebooting (it neither sends nor hears anything)."""
        return bool(self.t < self.down_until[i] - 1e-9)

    def schedule_reboot(self, i: int, t: float) -> None:
        """A power glitch: rover i reboots at simulated time t, armed or not (a test hook; the
        MAVLink way, MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, is refused while armed, as by Rover)."""
        if not 0 <= i < self.n:
            raise ValueError(f"no rover {i} (0..{self.n - 1})")
        self._reboot_at.append((float(t), int(i)))
        self._reboot_at.sort()

    def next_event_time(self) -> float:
        """Earliest simulated time at which something is sent (telemetry or a timeout text)."""
        t = float(self.due.min())
        active = self.kind != T_NONE
        if active.any():
            t = min(t, float((self.t_time[active] + self.timeout[active]).min()) + self.dt)
        if self._reboot_at:
            t = min(t, self._reboot_at[0][0])
        return t

    def advance(self, t_end: float) -> None:
        """Run physics in fixed steps up to t_end (simulated s), emitting what falls due."""
        k_end = int(math.floor(t_end / self.dt + 1e-9))
        while self.k < k_end:
            if not (self.kind != T_NONE).any() and not self.v_des.any() and not self.w_des.any() \
                    and not self.v.any() and not self.w.any() and not self._reboot_at:
                # nothing moves: jump to the next emission (or the end) in whole steps
                t_due = float(self.due.min())
                k_due = int(math.ceil(t_due / self.dt - 1e-9)) if math.isfinite(t_due) else k_end
                self.k = max(self.k + 1, min(k_end, k_due))
            else:
                self._physics_step()
                self.k += 1
            self._check_reboots()
            self._check_timeouts()
            self._emit_due()

    def _physics_step(self) -> None:
        v, w = self._commanded()
        # Rover's attitude controller ramps speed (ATC_ACCEL_MAX / ATC_DECEL_MAX) and turn rate
        # (ATC_STR_ACC_MAX, ATC_STR_RAT_MAX, TURN_MAX_G) from its own last outputs (rover_limits);
        # the front-steered limits act on the vehicle afterwards and never feed back into them
        self.v_des = speed_accel_limited(self.v_des, v, self.accel_max, self.decel_max, self.dt)
        self.w_des = turn_rate_limited(self.w_des, w, self.str_acc, self.rate_max, self.v, self.lat_acc, self.dt)
        self.state, self.v, self.w = vehicle_step(self.state, self.v_des, self.w_des, self.eta, self.dt,
                                                  self.phi_max if self.steering_limit else None,
                                                  self.v_turn_min)

    def _commanded(self) -> tuple[np.ndarray, np.ndarray]:
        kind = self.kind
        v = np.where(kind != T_NONE, self.t_speed, 0.0)
        err = mv.wrap_pi(self.t_theta - self.state[:, 2])
        w_hdg = heading_turn_rate(err, self.hdg_p, self.rate_max, self.str_acc)
        w = np.where(kind == T_TURN_RATE, self.t_w, np.where(kind == T_HEADING, w_hdg, 0.0))
        # disarmed: AP_MotorsUGV::output() zeroes the throttle (no motion) while the GUIDED
        # target is still taken and timed (the mode does not check arming)
        armed = np.array([r.armed for r in self.rovers])
        return np.where(armed, v, 0.0), np.where(armed, w, 0.0)

    def _check_timeouts(self) -> None:
        active = self.kind != T_NONE
        if not active.any():
            return
        expired = active & (self.t - self.t_time > self.timeout + 1e-9)
        for i in np.flatnonzero(expired):
            self._stop(int(i))
            self.outbox.append(Outgoing(int(i), _text(mavlink.MAV_SEVERITY_WARNING,
                                                      mv.guided_timeout_text(self.timeout[i])), False))

    def _stop(self, i: int) -> None:
        """Drop the GUIDED target: the rover decelerates (ATC_DECEL_MAX) to a stop and stops
        turning (Mode::stop_vehicle)."""
        self.kind[i] = T_NONE
        if self.accel_max[i] <= 0.0:
            self.v[i] = self.v_des[i] = 0.0
        self.w[i] = self.w_des[i] = 0.0

    def _check_reboots(self) -> None:
        while self._reboot_at and self._reboot_at[0][0] <= self.t + 1e-9:
            _, i = self._reboot_at.pop(0)
            self.reboot(i)

    def reboot(self, i: int) -> None:
        """Rover i restarts now: silent for REBOOT_S, then it boots as from power-on: its boot
        clock (time_boot_ms, TIMESYNC) from zero, disarmed in INITIAL_MODE, no target, default
        stream rates; parameters are kept (ArduPilot stores them in EEPROM)."""
        r = self.rovers[i]
        r.armed = False
        mode = int(r.params["INITIAL_MODE"])
        r.mode = mode if mode in ACCEPTED_MODES else mv.MANUAL
        r.pos_text_sent = False
        self.kind[i] = T_NONE
        self.v[i] = self.w[i] = self.v_des[i] = self.w_des[i] = 0.0
        self.boot_t0[i] = self.t
        self.down_until[i] = self.t + REBOOT_S
        self.reboots[i] += 1
        self.interval[i] = self.default_interval
        self.other_interval[i] = {}
        self.due[i] = self.down_until[i]

    def _emit_due(self) -> None:
        t = self.t + 1e-9
        if self.due.min() > t:
            return
        for i, col in zip(*np.nonzero(self.due <= t)):
            self.outbox.append(Outgoing(int(i), self._make(int(i), STREAMED[col]), False))
            nxt = self.due[i, col] + self.interval[i, col]
            self.due[i, col] = nxt if nxt > self.t else self.t + self.interval[i, col]

    # ---- messages the rover sends ------------------------------------------------------------
    def _make(self, i: int, msg_id: int) -> Any:
        r = self.rovers[i]
        if msg_id == MSG_HEARTBEAT:
            return mavlink.MAVLink_heartbeat_message(
                mv.MAV_TYPE_GROUND_ROVER, mv.MAV_AUTOPILOT_ARDUPILOTMEGA,
                mv.rover_base_mode(r.mode, r.armed), r.mode, mv.rover_system_status(r.mode), 3)
        if msg_id == MSG_SYS_STATUS:
            # the sensors a rover reports, all healthy; GEOFENCE healthy (not breached) although
            # not present, as GCS_MAVLINK::update_sensor_status_flags does; no battery monitor
            return mavlink.MAVLink_sys_status_message(SYS_SENSORS, SYS_SENSORS, SYS_SENSORS | SYS_FENCE,
                                                      0, 0, -1, -1, 0, 0, 0, 0, 0, 0)
        x_e, y_n, theta = (float(c) for c in self.state[i])
        d = car_derivative(self.state[i:i + 1], self.v[i:i + 1], self.w[i:i + 1], self.eta)[0]
        vn, ve = float(d[1]), float(d[0])
        yaw = float(mv.theta_to_yaw(theta))
        if msg_id == MSG_LOCAL_POSITION_NED:
            return mavlink.MAVLink_local_position_ned_message(self.time_boot_ms(i), y_n, x_e, 0.0, vn, ve, 0.0)
        if msg_id == MSG_ATTITUDE:
            return mavlink.MAVLink_attitude_message(self.time_boot_ms(i), 0.0, 0.0, yaw, 0.0, 0.0,
                                                    float(mv.w_to_yaw_rate(self.w[i])))
        if msg_id == MSG_GLOBAL_POSITION_INT:
            lat0, lon0, alt0 = self.origin
            lat, lon = mv.ned_to_latlon(y_n, x_e, lat0, lon0)
            hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
            return mavlink.MAVLink_global_position_int_message(
                self.time_boot_ms(i), int(round(lat * 1e7)), int(round(lon * 1e7)),
                int(round(alt0 * 1000.0)), 0, int(round(vn * 100)), int(round(ve * 100)), 0, hdg)
        raise ValueError(f"cannot make message {msg_id}")

    def _param_value(self, i: int, name: str) -> Any:
        idx = PARAM_NAMES.index(name)
        return mavlink.MAVLink_param_value_message(name.encode(), float(self.rovers[i].params[name]),
                                                   PARAM_TABLE[idx][1], len(PARAM_TABLE), idx)

    def _param_changed(self, i: int) -> None:
        p = self.rovers[i].params
        self.timeout[i] = max(p["GUID_TIMEOUT"], 0.1)
        self.hdg_p[i] = p["ATC_STR_ANG_P"]
        self.rate_max[i] = math.radians(p["ATC_STR_RAT_MAX"]) if p["ATC_STR_RAT_MAX"] > 0 else np.inf
        self.accel_max[i] = max(p["ATC_ACCEL_MAX"], 0.0)
        self.decel_max[i] = max(p["ATC_DECEL_MAX"], 0.0)
        self.str_acc[i] = math.radians(max(p["ATC_STR_ACC_MAX"], 0.0))
        self.lat_acc[i] = max(p["TURN_MAX_G"], 0.0) * GRAVITY_M_S2

    def speed_max(self, i: int) -> float:
        p = self.rovers[i].params
        return p["WP_SPEED"] if p["WP_SPEED"] > 0 else p["CRUISE_SPEED"]

    # ---- messages the rover receives ---------------------------------------------------------
    def handle(self, i: int, msg: Any, t_rx: float | None = None) -> None:
        """Process one decoded message received on rover i's link at the current time (``t_rx``:
        the exact simulated receive time, within the current physics step, for TIMESYNC)."""
        if self.is_down(i):
            return  # rebooting: nobody is listening
        r = self.rovers[i]
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, r.sysid):
            return
        # MAVLink_routing::check_and_forward: our system id but another component -> not ours
        comp = getattr(msg, "target_component", None)
        if comp is not None and comp not in (0, 1):
            return
        mtype = msg.get_type()
        if mtype == "COMMAND_LONG":
            self._command(i, msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                msg.param5, msg.param6, msg.param7))
        elif mtype == "COMMAND_INT":
            self._command(i, msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                float(msg.x), float(msg.y), msg.z))
        elif mtype == "SET_MODE":
            self.outbox.append(Outgoing(i, _ack(mavlink.MAVLINK_MSG_ID_SET_MODE,
                                                self._set_mode(i, msg.base_mode, msg.custom_mode), msg), True))
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target(i, msg)
        elif mtype == "PARAM_REQUEST_LIST":
            for name in PARAM_NAMES:
                self.outbox.append(Outgoing(i, self._param_value(i, name), True))
        elif mtype == "PARAM_REQUEST_READ":
            wanted: str | None = msg.param_id if msg.param_index < 0 else (
                PARAM_NAMES[msg.param_index] if msg.param_index < len(PARAM_NAMES) else None)
            if wanted in r.params:
                self.outbox.append(Outgoing(i, self._param_value(i, wanted), True))
        elif mtype == "PARAM_SET":
            name = msg.param_id
            if name in r.params and not math.isfinite(msg.param_value):
                self.bad_values += 1  # GCS_Param: NaN/inf PARAM_SET is ignored
            elif name in r.params:
                ptype = PARAM_TABLE[PARAM_NAMES.index(name)][1]
                value = float(msg.param_value) if ptype == R32 else float(round(msg.param_value))
                if name == "SYSID_THISMAV":
                    value = min(max(value, 1.0), 255.0)
                r.params[name] = value
                self._param_changed(i)
                self.outbox.append(Outgoing(i, self._param_value(i, name), False))
        elif mtype == "REQUEST_DATA_STREAM":
            ids = DATA_STREAMS.get(msg.req_stream_id, ())
            rate = msg.req_message_rate if msg.start_stop == 1 else 0
            for mid in ids:
                self._set_interval(i, mid, 1.0 / rate if rate > 0 else np.inf)
        elif mtype == "TIMESYNC":
            # GCS_MAVLINK::handle_timesync: a request (tc1 == 0) is answered with tc1 = the time
            # it was received, ns since boot, and ts1 as sent; a reply to a request we never
            # made (mavsim makes none) is ignored
            if msg.tc1 == 0:
                self.outbox.append(Outgoing(i, mavlink.MAVLink_timesync_message(
                    self.boot_time_ns(i, t_rx), msg.ts1), True))
        elif mtype == "SET_POSITION_TARGET_GLOBAL_INT":
            pass  # not simulated (Rover handles it in GUIDED); dropped like an unsupported frame
        # anything else (HEARTBEAT from a GCS, SYSTEM_TIME, RADIO_STATUS...) is ignored

    def _command(self, i: int, msg: Any, cmd: int, p: Sequence[float]) -> None:
        result = mavlink.MAV_RESULT_UNSUPPORTED
        r = self.rovers[i]
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            base, custom = _as_int(p[0]), _as_int(p[1])
            if base is None or custom is None:
                self.bad_values += 1
                # a NaN base mode has no custom-mode flag -> UNSUPPORTED; a NaN mode number is
                # no mode Rover knows -> FAILED (GCS_MAVLINK::_set_mode_common)
                result = mavlink.MAV_RESULT_UNSUPPORTED if base is None else mavlink.MAV_RESULT_FAILED
            else:
                result = self._set_mode(i, base, custom)
        elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                self.bad_values += 1
            if p[0] == 1.0:
                if r.armed:
                    result = mavlink.MAV_RESULT_ACCEPTED
                elif r.mode == mv.INITIALISING:
                    result = mavlink.MAV_RESULT_FAILED
                else:
                    r.armed = True
                    result = mavlink.MAV_RESULT_ACCEPTED
                    self.outbox.append(Outgoing(i, _text(mavlink.MAV_SEVERITY_INFO, "Throttle armed"), False))
            elif p[0] == 0.0:
                if r.armed:
                    r.armed = False  # the throttle goes to zero; a GUIDED target stays (and times out)
                    self.v[i] = self.w[i] = self.v_des[i] = self.w_des[i] = 0.0
                    self.outbox.append(Outgoing(i, _text(mavlink.MAV_SEVERITY_INFO, "Throttle disarmed"), False))
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED  # neither 1 nor 0 (GCS_Common.cpp)
        elif cmd == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            # GCS_MAVLINK::handle_preflight_reboot: refused while armed; param1 1 reboots (3,
            # reboot to the bootloader, is not simulated: UNSUPPORTED); the ack goes out first
            if r.armed:
                result = mavlink.MAV_RESULT_FAILED
            elif p[0] == 1.0:
                self.outbox.append(Outgoing(i, _ack(cmd, mavlink.MAV_RESULT_ACCEPTED, msg), True))
                self.reboot(i)
                return
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, us = _as_int(p[0]), _as_int(p[1])
            if mid is None or us is None:
                self.bad_values += 1
                result = mavlink.MAV_RESULT_FAILED
            elif mid in _COL:
                # GCS_MAVLINK::set_message_interval: -1 stop, 0 default, < 1 ms -> 1 ms, <= 60 s
                if us == 0:
                    interval = self.default_interval[_COL[mid]]
                elif us < 0:
                    interval = np.inf
                else:
                    interval = min(max(us, 1000), 60_000_000) * 1e-6
                self._set_interval(i, mid, interval)
                result = mavlink.MAV_RESULT_ACCEPTED
            elif mid in ARDUPILOT_STREAMED_NOT_SIMULATED:
                self.other_interval[i][mid] = us * 1e-6 if us > 0 else (np.inf if us < 0 else 1.0)
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_FAILED
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = _as_int(p[0])
            if mid is None:
                self.bad_values += 1
            if mid in _COL:
                iv = self.interval[i, _COL[mid]]
                us = -1 if not np.isfinite(iv) else int(round(iv * 1e6))
                self.outbox.append(Outgoing(i, mavlink.MAVLink_message_interval_message(mid, us), True))
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_FAILED
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = _as_int(p[0])
            if mid is None:
                self.bad_values += 1
            if mid is not None and mid in _COL:
                self.outbox.append(Outgoing(i, self._make(i, mid), True))
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_FAILED
        self.outbox.append(Outgoing(i, _ack(cmd, result, msg), True))

    def _set_interval(self, i: int, msg_id: int, interval: float) -> None:
        col = _COL[msg_id]
        self.interval[i, col] = interval
        self.due[i, col] = self.t if np.isfinite(interval) else np.inf  # first one at once

    def _set_mode(self, i: int, base_mode: int, custom_mode: int) -> int:
        if not base_mode & mv.MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED  # GCS_MAVLINK::_set_mode_common
        if custom_mode not in ACCEPTED_MODES:
            if custom_mode in mv.ROVER_MODES:
                self.outbox.append(Outgoing(i, _text(mavlink.MAV_SEVERITY_WARNING,
                                                     f"mavsim: mode {mv.mode_name(custom_mode)} not simulated"), False))
            return mavlink.MAV_RESULT_FAILED
        r = self.rovers[i]
        if custom_mode != r.mode:  # Rover::set_mode: the mode it is in already is a no-op
            self._stop(i)  # entering another mode (GUIDED too: ModeGuided::_enter) starts stopped
        r.mode = custom_mode
        return mavlink.MAV_RESULT_ACCEPTED

    def _position_target(self, i: int, msg: Any) -> None:
        r = self.rovers[i]
        if r.mode != mv.GUIDED:  # in_guided_mode() only: arming is not checked
            return
        frame = msg.coordinate_frame
        if frame not in mv.SUPPORTED_TARGET_FRAMES:
            return
        mask = msg.type_mask
        pos_ignore = bool(mask & mv.ROVER_POS_IGNORE)
        vel_ignore = bool(mask & mv.ROVER_VEL_IGNORE)
        acc_ignore = bool(mask & mv.ROVER_ACC_IGNORE)
        yaw_ignore = bool(mask & mv.TM_YAW_IGNORE)
        rate_ignore = bool(mask & mv.TM_YAW_RATE_IGNORE)
        if not acc_ignore:
            self.outbox.append(Outgoing(i, _text(mavlink.MAV_SEVERITY_INFO, ACC_TEXT), False))
            return
        if not pos_ignore:
            if not r.pos_text_sent:
                r.pos_text_sent = True
                self.outbox.append(Outgoing(i, _text(mavlink.MAV_SEVERITY_WARNING,
                                                     "mavsim: position targets not simulated"), False))
            return
        body = frame in mv.BODY_FRAMES
        theta = float(self.state[i, 2])
        yaw_now = float(mv.theta_to_yaw(theta))
        vmax = self.speed_max(i)
        used = ([msg.vx, msg.vy] if not vel_ignore else []) + ([msg.yaw] if not yaw_ignore else []) \
            + ([msg.yaw_rate] if not rate_ignore else [])
        if not all(math.isfinite(x) for x in used):
            self.bad_values += 1
        # NaN handling as Rover's arithmetic does it: safe_sqrt(NaN) = 0 (no speed), a NaN
        # heading holds the current one, constrain_float(NaN) = 0 for the turn rate; +-inf
        # saturates at WP_SPEED / ATC_STR_RAT_MAX
        speed = math.hypot(msg.vx, msg.vy)
        speed = min(speed, vmax) if not math.isnan(speed) else 0.0
        vel_dir = math.atan2(msg.vy, msg.vx)
        yaw_t = (_finite_or(vel_dir, 0.0) + yaw_now) if body else _finite_or(vel_dir, yaw_now)
        if not yaw_ignore:
            yaw_t = (_finite_or(msg.yaw, 0.0) + yaw_now) if body else _finite_or(msg.yaw, yaw_now)
        direction = -1.0 if (not vel_ignore and (not yaw_ignore or not rate_ignore) and msg.vx < 0) else 1.0
        rate = msg.yaw_rate if not math.isnan(msg.yaw_rate) else 0.0
        # AR_AttitudeControl::get_steering_out_rate caps the desired rate at ATC_STR_RAT_MAX
        rate = min(max(rate, -self.rate_max[i]), self.rate_max[i])
        w_rate = float(mv.yaw_rate_to_w(rate))
        if not vel_ignore and yaw_ignore and not rate_ignore and self.lateral == "centre":
            fwd, right = (msg.vx, msg.vy) if body else mv.local_ned_to_body_ned(msg.vx, msg.vy, yaw_now)
            fwd, right = _finite_or(float(fwd), 0.0), _finite_or(float(right), 0.0)
            w_c = w_rate + float(mv.lateral_to_w(-right, self.eta))
            self._set_target(i, T_TURN_RATE, min(max(fwd, -vmax), vmax),
                             min(max(w_c, -self.rate_max[i]), self.rate_max[i]), 0.0)
        elif not vel_ignore and yaw_ignore and rate_ignore:
            self._set_target(i, T_HEADING, speed, 0.0, yaw_t)
        elif not vel_ignore and yaw_ignore and not rate_ignore:
            self._set_target(i, T_TURN_RATE, direction * speed, w_rate, 0.0)
        elif not vel_ignore and not yaw_ignore and rate_ignore:
            self._set_target(i, T_HEADING, direction * speed, 0.0, yaw_t)
        elif vel_ignore and not yaw_ignore and rate_ignore:
            self._set_target(i, T_HEADING, 0.0, 0.0, yaw_t)
        elif vel_ignore and yaw_ignore and not rate_ignore:
            self._set_target(i, T_TURN_RATE, 0.0, w_rate, 0.0)

    def _set_target(self, i: int, kind: int, speed: float, w: float, yaw: float) -> None:
        self.kind[i] = kind
        self.t_speed[i] = speed
        self.t_w[i] = w
        self.t_theta[i] = float(mv.yaw_to_theta(yaw))
        self.t_time[i] = self.t

    def drain(self) -> list[Outgoing]:
        out, self.outbox = self.outbox, []
        return out
