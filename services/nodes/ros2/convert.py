"""Our messages as ROS 2 messages, and their CDR bytes.

The ROS types and their CDR (de)serialisation come from rosbags (pure Python, the standard
message definitions of each ROS 2 distribution built in; ``Typestore.hash_rihs01`` computes the
REP-2011 type hash from the type description, checked against ROS's generated sources in
tests/unit/services/test_ros2_types.py). Chosen over pycdr2 (IDL classes to write by hand for
every ROS type, no type hashes) and zenoh-ros2-sdk (an alpha that clones the message packages
from git at run time): measured, an Odometry costs 14-20 us to fill and serialise on this
machine (benchmarks/bench_ros2.py), which the bridge's sample budget bounds.

What goes where (REP-103: ENU, metres, radians; our world frame is ENU already):

- ``nav_msgs/msg/Odometry`` per vehicle, from the plant's poses: ``header.frame_id`` the world
  frame, ``child_frame_id`` ``<vehicle>/base_link``; the pose in the world frame (z = 0, yaw as
  a quaternion about +z), the twist in the body frame: ``linear.x`` the forward speed being
  applied, ``angular.z`` the turn rate (CCW positive); covariances unknown (all 0; REP-145 has
  no "unknown" marker other than -1 on the diagonal, which tools misread). Odometry rather than
  PoseStamped: it carries the applied twist too, and it is what a ROS 2 robot base publishes
  (what RViz, Foxglove and PlotJuggler show and plot for a robot).
- ``geometry_msgs/msg/TwistStamped`` per vehicle, the controller's command (``cmd_vel``, stamped as
  Jazzy's nav2 and ros2_control expect): ``linear.x`` = v, ``angular.z`` = w, frame
  ``<vehicle>/base_link``.
- ``diagnostic_msgs/msg/DiagnosticArray`` on ``/diagnostics``: the mission, the controller and
  every service's health as DiagnosticStatus entries (level, message, key/values): ``ros2 topic
  echo`` prints it, rqt_robot_monitor and Foxglove's Diagnostics panel list it, PlotJuggler plots
  every numeric value.
- ``rosgraph_msgs/msg/Clock`` on ``/clock``: our simulated clock, so that ROS 2 nodes run with
  ``use_sim_time:=true`` line up with the stamps.

Stamps: every header stamp is our ``stamp_ns`` (the system clock domain: simulated ns under
``lbcs up`` and ``--sim-time``, wall ns since the Unix epoch otherwise), split into sec and nanosec.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
from rosbags.typesys import Stores, get_typestore

from interfaces.messages import ControllerStatus, Health, MissionStatus

ODOMETRY = "nav_msgs/msg/Odometry"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK = "rosgraph_msgs/msg/Clock"
TYPES = (ODOMETRY, TWIST_STAMPED, DIAGNOSTIC_ARRAY, CLOCK)
DISTROS = {"jazzy": Stores.ROS2_JAZZY, "kilted": Stores.ROS2_KILTED}
INT32_MAX = 2**31 - 1
DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3


def split_stamp(stamp_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sec, nanosec) of int64 ns stamps (builtin_interfaces/Time: int32 sec, uint32 nanosec)."""
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    return stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000


def yaw_quaternion(theta_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(z, w) of the unit quaternion of a rotation by ``theta_rad`` about +z (x = y = 0)."""
    half = 0.5 * np.asarray(theta_rad, dtype=float)
    return np.sin(half), np.cos(half)


@dataclass(frozen=True)
class RosType:
    name: str  # nav_msgs/msg/Odometry
    type_hash: str  # RIHS01_...


class RosCodec:
    """The ROS types of one distribution, message builders and CDR serialisation."""

    def __init__(self, distro: str = "jazzy") -> None:
        if distro not in DISTROS:
            raise ValueError(f"ROS distribution {distro!r}: one of {', '.join(DISTROS)}")
        self.distro = distro
        self.store = get_typestore(DISTROS[distro])
        self.t = self.store.types
        self.types = {name: RosType(name, self.store.hash_rihs01(name)) for name in TYPES}

    def serialize(self, msg: Any, ros_type: str) -> bytes:
        """CDR, little-endian, with its 4-byte encapsulation header (00 01 00 00)."""
        return bytes(self.store.serialize_cdr(msg, ros_type))

    def deserialize(self, data: bytes, ros_type: str) -> Any:
        return self.store.deserialize_cdr(data, ros_type)

    # -- builders ------------------------------------------------------------------------------
    def _time(self, sec: int, nanosec: int) -> Any:
        return self.t["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(nanosec))

    def _header(self, frame_id: str) -> Any:
        return self.t["std_msgs/msg/Header"](stamp=self._time(0, 0), frame_id=frame_id)

    def _vector3(self) -> Any:
        return self.t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)

    def odometry(self, world_frame: str, child_frame: str) -> Any:
        """An Odometry to fill with :meth:`fill_odometry` (one per vehicle, reused)."""
        t = self.t
        zeros = np.zeros(36, dtype=np.float64)
        pose = t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                           orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
        twist = t["geometry_msgs/msg/Twist"](linear=self._vector3(), angular=self._vector3())
        return t[ODOMETRY](header=self._header(world_frame), child_frame_id=child_frame,
                           pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=zeros),
                           twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=zeros.copy()))

    @staticmethod
    def fill_odometry(msg: Any, sec: int, nanosec: int, x_m: float, y_m: float, qz: float, qw: float,
                      v_m_s: float, w_rad_s: float) -> None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        p = msg.pose.pose
        p.position.x, p.position.y = x_m, y_m
        p.orientation.z, p.orientation.w = qz, qw
        tw = msg.twist.twist
        tw.linear.x, tw.angular.z = v_m_s, w_rad_s

    def twist_stamped(self, frame: str) -> Any:
        t = self.t
        return t[TWIST_STAMPED](header=self._header(frame),
                                twist=t["geometry_msgs/msg/Twist"](linear=self._vector3(), angular=self._vector3()))

    @staticmethod
    def fill_twist(msg: Any, sec: int, nanosec: int, v_m_s: float, w_rad_s: float) -> None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
        msg.twist.linear.x, msg.twist.angular.z = v_m_s, w_rad_s

    def clock(self, stamp_ns: int) -> Any:
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return self.t[CLOCK](clock=self._time(sec, nsec))

    def diagnostic_array(self, stamp_ns: int, statuses: Iterable["DiagStatus"]) -> Any:
        t = self.t
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        header = t["std_msgs/msg/Header"](stamp=self._time(min(sec, INT32_MAX), nsec), frame_id="")
        kv = t["diagnostic_msgs/msg/KeyValue"]
        status = [t["diagnostic_msgs/msg/DiagnosticStatus"](
            level=s.level, name=s.name, message=s.message, hardware_id=s.hardware_id,
            values=[kv(key=k, value=v) for k, v in s.values]) for s in statuses]
        return t[DIAGNOSTIC_ARRAY](header=header, status=status)


@dataclass(frozen=True)
class DiagStatus:
    """One diagnostic_msgs/DiagnosticStatus, in plain Python."""

    level: int
    name: str
    message: str
    hardware_id: str
    values: tuple[tuple[str, str], ...]


def _num(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else "nan"


def mission_diag(prefix: str, st: MissionStatus) -> DiagStatus:
    """The mission's state: OK while running or succeeded, WARN when stalled or aborted, ERROR failed."""
    level = {"running": DIAG_WARN if st.stalled else DIAG_OK, "succeeded": DIAG_OK,
             "aborted": DIAG_WARN}.get(st.state, DIAG_ERROR)
    target = st.n_landmarks + 1
    message = f"{st.state}: landmark {st.landmark_index}/{target}, {st.distance_to_target_m:.1f} m to target"
    if st.reason:
        message += f" ({st.reason})"
    values = (("state", st.state), ("reason", st.reason), ("mission_id", st.mission_id),
              ("elapsed_s", _num(st.elapsed_s)), ("landmark_index", str(st.landmark_index)),
              ("n_landmarks", str(st.n_landmarks)), ("distance_to_target_m", _num(st.distance_to_target_m)),
              ("min_separation_m", _num(st.min_separation_m)), ("collisions", str(st.collisions)),
              ("stalled", str(st.stalled).lower()))
    return DiagStatus(level, f"{prefix}: mission", message, st.mission_id, values)


def controller_diag(prefix: str, cs: ControllerStatus) -> DiagStatus:
    """The controller's tick: active subsystem, every L_p (plottable), missed ticks, held vehicles."""
    level = DIAG_WARN if cs.stale or cs.stalled else DIAG_OK
    message = f"subsystem {cs.subsystem}/{cs.n_subsystems}, {len(cs.stale)} held, {cs.missed_ticks} missed ticks"
    values: list[tuple[str, str]] = [
        ("tick", str(cs.tick)), ("subsystem", str(cs.subsystem)), ("n_subsystems", str(cs.n_subsystems)),
        ("distance_to_target_m", _num(cs.distance_to_target_m)), ("centroid_x_m", _num(cs.centroid_x_m)),
        ("centroid_y_m", _num(cs.centroid_y_m)), ("missed_ticks", str(cs.missed_ticks)),
        ("held", str(len(cs.stale))), ("compute_ms", _num(cs.compute_ns / 1e6)),
        ("converged", str(cs.converged).lower()), ("stalled", str(cs.stalled).lower())]
    values += [(f"lyapunov_L{p}", _num(v)) for p, v in enumerate(cs.lyapunov, start=1)]
    return DiagStatus(level, f"{prefix}: controller", message, cs.mission_id, tuple(values))


def health_diag(prefix: str, h: Health, stale: bool) -> DiagStatus:
    """A service's health: STALE when its reports stopped, WARN while it rejects input."""
    level = DIAG_STALE if stale else (DIAG_WARN if h.rejected else DIAG_OK)
    message = "no health report for 3 s" if stale else (h.detail or h.state)
    values: list[tuple[str, str]] = [("state", h.state), ("instance", h.instance), ("received", str(h.received)),
                                     ("rejected", str(h.rejected)), ("rate_hz", _num(h.rate_hz))]
    values += [(f"rejected: {k}", str(v)) for k, v in sorted(h.rejected_by_reason.items())[:16]]
    return DiagStatus(level, f"{prefix}: service {h.service}", message, h.instance, tuple(values))


def type_table(codec: RosCodec) -> Sequence[tuple[str, str]]:
    """(type, RIHS01 hash) of every type the bridge publishes (for docs and ``--print-types``)."""
    return [(t.name, t.type_hash) for t in codec.types.values()]
