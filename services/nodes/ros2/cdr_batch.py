"""CDR of many Odometry or TwistStamped messages at once, byte for byte what rosbags writes.

Per vehicle only the stamp and the numbers change; the frame ids (the only variable-length
parts, hence the only source of padding differences) are fixed per vehicle. So rosbags
serialises one template per vehicle, and each publish writes the stamp (body bytes 0..8: int32
sec, uint32 nanosec) and the trailing block of float64 (Odometry: pose, covariance, twist,
covariance = 85 numbers; TwistStamped: 6) into it with numpy for all the vehicles due. Every
template is checked at build against rosbags with distinct values in every field, so a layout
this module gets wrong fails at start, not on the wire (and tests compare random messages).

Measured (benchmarks/bench_ros2.py): rosbags fills and serialises an Odometry in 14-50 us on
this loaded 2-core machine; this writes one in about 2 us.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np

from services.nodes.ros2.convert import ODOMETRY, TWIST_STAMPED, RosCodec

ENCAPSULATION = 4
_STAMP = np.dtype([("sec", "<i4"), ("nanosec", "<u4")])
# Where each value sits in the float64 block (the fields after the header and the frame ids).
ODOM_FLOATS, ODOM_X, ODOM_Y, ODOM_QZ, ODOM_QW, ODOM_V, ODOM_W = 85, 0, 1, 5, 6, 43, 48
TWIST_FLOATS, TWIST_V, TWIST_W = 6, 0, 5


class FixedLayout:
    """Templates for one message type, one per vehicle (index = mission order)."""

    def __init__(self, codec: RosCodec, ros_type: str, n_floats: int, templates: Sequence[Any],
                 fill: Callable[[Any, np.ndarray], None]) -> None:
        self.n_floats = n_floats
        self.heads: list[bytes] = []
        for msg in templates:
            data = codec.serialize(msg, ros_type)
            tail = len(data) - 8 * n_floats
            if tail < ENCAPSULATION + 8 or (tail - ENCAPSULATION) % 8:
                raise RuntimeError(f"{ros_type}: unexpected layout ({len(data)} bytes, float block at {tail})")
            self.heads.append(data[:tail])
            self._check(codec, ros_type, msg, fill)

    def _check(self, codec: RosCodec, ros_type: str, msg: Any, fill: Callable[[Any, np.ndarray], None]) -> None:
        """Every number distinct: a value written to the wrong place cannot go unnoticed."""
        i = len(self.heads) - 1
        values = np.arange(1, self.n_floats + 1, dtype=float) * 1.25
        fill(msg, values)
        msg.header.stamp.sec, msg.header.stamp.nanosec = 123456789, 987654321
        want = codec.serialize(msg, ros_type)
        got = self.payloads(np.array([i]), np.array([123456789]), np.array([987654321]), values[None, :])[0]
        if got != want:
            raise RuntimeError(f"{ros_type}: the batch layout differs from rosbags' CDR for template {i}")
        fill(msg, np.zeros(self.n_floats))
        msg.header.stamp.sec = msg.header.stamp.nanosec = 0

    def payloads(self, idx: np.ndarray, sec: np.ndarray, nanosec: np.ndarray, floats: np.ndarray) -> list[bytes]:
        """The CDR of vehicles ``idx`` with these stamps and (len(idx), n_floats) numbers."""
        stamps = np.empty(len(idx), dtype=_STAMP)
        stamps["sec"], stamps["nanosec"] = sec, nanosec
        sbytes = stamps.tobytes()
        fbytes = np.ascontiguousarray(floats, dtype="<f8").tobytes()
        width = 8 * self.n_floats
        heads = self.heads
        out = []
        for j, i in enumerate(idx.tolist()):
            head = heads[i]
            out.append(b"".join((head[:ENCAPSULATION], sbytes[8 * j:8 * j + 8], head[ENCAPSULATION + 8:],
                                 fbytes[width * j:width * (j + 1)])))
        return out


def _fill_odometry(msg: Any, v: np.ndarray) -> None:
    p, t = msg.pose, msg.twist
    p.pose.position.x, p.pose.position.y, p.pose.position.z = v[0:3]
    o = p.pose.orientation
    o.x, o.y, o.z, o.w = v[3:7]
    p.covariance[:] = v[7:43]
    t.twist.linear.x, t.twist.linear.y, t.twist.linear.z = v[43:46]
    t.twist.angular.x, t.twist.angular.y, t.twist.angular.z = v[46:49]
    t.covariance[:] = v[49:85]


def _fill_twist(msg: Any, v: np.ndarray) -> None:
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = v[0:3]
    msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = v[3:6]


class OdometryBatch:
    def __init__(self, codec: RosCodec, world_frame: str, child_frames: Sequence[str]) -> None:
        self.layout = FixedLayout(codec, ODOMETRY, ODOM_FLOATS,
                                  [codec.odometry(world_frame, c) for c in child_frames], _fill_odometry)

    def payloads(self, idx: np.ndarray, sec: np.ndarray, nanosec: np.ndarray, x_m: np.ndarray, y_m: np.ndarray,
                 qz: np.ndarray, qw: np.ndarray, v_m_s: np.ndarray, w_rad_s: np.ndarray) -> list[bytes]:
        floats = np.zeros((len(idx), ODOM_FLOATS))
        floats[:, ODOM_X], floats[:, ODOM_Y], floats[:, ODOM_QZ], floats[:, ODOM_QW] = x_m, y_m, qz, qw
        floats[:, ODOM_V], floats[:, ODOM_W] = v_m_s, w_rad_s
        return self.layout.payloads(idx, sec, nanosec, floats)


class TwistBatch:
    def __init__(self, codec: RosCodec, frames: Sequence[str]) -> None:
        self.layout = FixedLayout(codec, TWIST_STAMPED, TWIST_FLOATS, [codec.twist_stamped(f) for f in frames],
                                  _fill_twist)

    def payloads(self, idx: np.ndarray, sec: np.ndarray, nanosec: np.ndarray, v_m_s: np.ndarray,
                 w_rad_s: np.ndarray) -> list[bytes]:
        floats = np.zeros((len(idx), TWIST_FLOATS))
        floats[:, TWIST_V], floats[:, TWIST_W] = v_m_s, w_rad_s
        return self.layout.payloads(idx, sec, nanosec, floats)
