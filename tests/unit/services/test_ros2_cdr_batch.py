"""The batch CDR writer gives rosbags' bytes exactly, for every frame-id length (every padding)."""

from __future__ import annotations

import numpy as np

from services.nodes.ros2.cdr_batch import OdometryBatch, TwistBatch
from services.nodes.ros2.convert import ODOMETRY, TWIST_STAMPED, RosCodec, yaw_quaternion


def test_random_messages_equal_rosbags_bytes():
    codec = RosCodec("jazzy")
    frames = [("v" * k) + "/base_link" for k in range(1, 18)]  # 17 lengths: every alignment of the tail
    odom, twist = OdometryBatch(codec, "map", frames), TwistBatch(codec, frames)
    rng = np.random.default_rng(7)
    n = len(frames)
    for _ in range(20):
        idx = np.sort(rng.choice(n, size=rng.integers(1, n + 1), replace=False))
        k = len(idx)
        sec, nsec = rng.integers(0, 2**31 - 1, k), rng.integers(0, 10**9, k)
        x, y, th, v, w = (rng.normal(scale=1e3, size=k) for _ in range(5))
        qz, qw = yaw_quaternion(th)
        got = odom.payloads(idx, sec, nsec, x, y, qz, qw, v, w)
        got_t = twist.payloads(idx, sec, nsec, v, w)
        for j, i in enumerate(idx):
            m = codec.odometry("map", frames[i])
            codec.fill_odometry(m, int(sec[j]), int(nsec[j]), x[j], y[j], qz[j], qw[j], v[j], w[j])
            assert got[j] == codec.serialize(m, ODOMETRY)
            t = codec.twist_stamped(frames[i])
            codec.fill_twist(t, int(sec[j]), int(nsec[j]), v[j], w[j])
            assert got_t[j] == codec.serialize(t, TWIST_STAMPED)
