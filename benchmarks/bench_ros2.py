"""What the ROS 2 bridge costs (``lbcs ros2``), at n = 10 and n = 1000 vehicles.

1. Per sample, in this process: filling and CDR-serialising an Odometry and a TwistStamped with
   rosbags, and putting them with rmw_zenoh's attachment while a ROS-side subscriber (another
   process, connected through a Zenoh router) receives them.
2. The bridge's publish loop at its default rate and budget (10 Hz per vehicle, at most 4000
   vehicle samples a second) and without the budget: CPU used per wall second, in % of a core.

    python benchmarks/bench_ros2.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import threading
import time
from types import SimpleNamespace

import numpy as np

from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import PoseBatch
from services.core.vehicle_input import VehicleInput
from services.nodes.ros2.bridge import BridgeState, schedule_for
from services.nodes.ros2.convert import ODOMETRY, TWIST_STAMPED, RosCodec, split_stamp, yaw_quaternion
from services.nodes.ros2.endpoints import RosSide
from services.nodes.ros2.node import Ros2Node


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ros_subscriber(endpoint: str, ready, stop, counts) -> None:
    import json

    import zenoh

    c = zenoh.Config()
    for k, v in (("mode", "peer"), ("connect/endpoints", [endpoint]), ("scouting/multicast/enabled", False)):
        c.insert_json5(k, json.dumps(v))
    with zenoh.open(c) as s:
        n = [0]

        def on(sample) -> None:
            n[0] += 1

        sub = s.declare_subscriber("**", on)
        ready.set()
        stop.wait()
        counts.value = n[0]
        sub.undeclare()


class FakeService:
    """Just what Ros2Node needs from a Service, without an lbcs network."""

    def __init__(self, ids: tuple[str, ...]) -> None:
        self.keys = Keys("lbcs/bench")
        self.stop = threading.Event()
        self.rejects = RejectCounter()
        self.args = SimpleNamespace(sim_time=False)
        self.clock = SimpleNamespace(now_ns=time.time_ns)
        self.rate_hz, self.detail = 0.0, ""
        self._close: list = []
        self._ids = ids

    def vehicle_input(self, ids):
        return VehicleInput(ids, self.keys, self.rejects, time.time_ns)

    def subscribe(self, *a, **k) -> None:
        return None

    def on_close(self, fn) -> None:
        self._close.append(fn)

    def close(self) -> None:
        for fn in reversed(self._close):
            fn()


def per_sample(n: int, codec: RosCodec) -> tuple[float, float]:
    """us to fill + serialise one Odometry, one TwistStamped (steady state, best of 3)."""
    odoms = [codec.odometry("map", f"ugv{i}/base_link") for i in range(n)]
    twists = [codec.twist_stamped(f"ugv{i}/base_link") for i in range(n)]
    for m in odoms[:1]:
        codec.serialize(m, ODOMETRY)
    codec.serialize(twists[0], TWIST_STAMPED)
    best_o = best_t = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for i, m in enumerate(odoms):
            codec.fill_odometry(m, 1, 2, float(i), 2.0, 0.1, 0.99, 1.0, 0.1)
            codec.serialize(m, ODOMETRY)
        best_o = min(best_o, (time.perf_counter() - t) / n)
        t = time.perf_counter()
        for m in twists:
            codec.fill_twist(m, 1, 2, 1.0, 0.1)
            codec.serialize(m, TWIST_STAMPED)
        best_t = min(best_t, (time.perf_counter() - t) / n)
    return best_o * 1e6, best_t * 1e6


def per_sample_batch(n: int, codec: RosCodec) -> tuple[float, float]:
    """us per message of the same through services/nodes/ros2/cdr_batch.py (all n at once)."""
    from services.nodes.ros2.cdr_batch import OdometryBatch, TwistBatch

    odom = OdometryBatch(codec, "map", [f"ugv{i}/base_link" for i in range(n)])
    twist = TwistBatch(codec, [f"ugv{i}/base_link" for i in range(n)])
    idx, z = np.arange(n), np.zeros(n)
    best_o = best_t = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        odom.payloads(idx, z, z, z, z, z, z + 1.0, z, z)
        best_o = min(best_o, (time.perf_counter() - t) / n)
        t = time.perf_counter()
        twist.payloads(idx, z, z, z, z)
        best_t = min(best_t, (time.perf_counter() - t) / n)
    return best_o * 1e6, best_t * 1e6


def loop_cpu(n: int, rate: float, budget: float, seconds: float, router_ep: str) -> tuple[float, float, float]:
    """(CPU % of a core, vehicle samples put per s, us per sample) of the publish loop, fed a
    PoseBatch and a CommandBatch at 50 Hz from a feeder thread (as the plant and controller)."""
    ids = tuple(f"ugv{i}" for i in range(n))
    svc = FakeService(ids)
    args = SimpleNamespace(distro="jazzy", rate=rate, budget=budget, ros_namespace=None, ros_domain_id=0,
                           world_frame="map", diag_rate=1.0)
    node = Ros2Node(svc, args, ids, RosSide((router_ep,), ()))
    key = svc.keys.plant_poses

    def feed() -> None:
        k = 0
        while not svc.stop.wait(0.02):
            k += 1
            now = time.time_ns()
            x = np.arange(n, dtype=float) + k * 0.01
            node.state.on_pose_batch(PoseBatch(
                seq=k, stamp_ns=now, vehicle_ids=ids, pose_seq=np.full(n, k, dtype=np.int64),
                pose_stamp_ns=np.full(n, now, dtype=np.int64), x_m=x, y_m=x, theta_rad=np.zeros(n),
                v_m_s=np.ones(n), w_rad_s=np.zeros(n)), key)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    used: list[float] = []

    def timed_run() -> None:
        t = time.thread_time()  # this thread's CPU time: the publish loop only
        node.run()
        used.append(time.thread_time() - t)

    time.sleep(0.5)
    runner = threading.Thread(target=timed_run, daemon=True)
    t0, start_put = time.monotonic(), node.published
    runner.start()
    time.sleep(seconds)
    svc.stop.set()
    runner.join()
    wall = time.monotonic() - t0
    put = node.published - start_put
    svc.close()
    return 100.0 * used[0] / wall, put / wall, (used[0] / put * 1e6 if put else float("nan"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args()
    import json

    import zenoh

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    c = zenoh.Config()
    for k, v in (("mode", "router"), ("listen/endpoints", [ep]), ("scouting/multicast/enabled", False)):
        c.insert_json5(k, json.dumps(v))
    router = zenoh.open(c)  # stands in for rmw_zenohd
    ctx = mp.get_context("spawn")
    ready, stop, counts = ctx.Event(), ctx.Event(), ctx.Value("q", 0)
    sub = ctx.Process(target=ros_subscriber, args=(ep, ready, stop, counts))
    sub.start()
    ready.wait(30)
    codec = RosCodec("jazzy")
    print("| n | rosbags fill + CDR, Odometry / TwistStamped (us) | batch CDR (us) | loop, default (10 Hz, budget 4000/s): rate per vehicle, "
          "samples/s, CPU % of a core, us per sample put | loop, no budget (10 Hz): samples/s, CPU %, us per sample |")
    print("|---:|---|---|---|---|")
    for n in (10, 1000):
        o_us, t_us = per_sample(n, codec)
        bo_us, bt_us = per_sample_batch(n, codec)
        sched = schedule_for(n, 10.0, 4000.0)
        cpu, rate, us = loop_cpu(n, 10.0, 4000.0, a.seconds, ep)
        cpu2, rate2, us2 = loop_cpu(n, 10.0, 1e9, a.seconds, ep)
        print(f"| {n} | {o_us:.1f} / {t_us:.1f} | {bo_us:.1f} / {bt_us:.1f} | {sched.vehicle_hz:g} Hz, {rate:.0f}/s, {cpu:.1f} %, {us:.1f} us "
              f"| {rate2:.0f}/s, {cpu2:.1f} %, {us2:.1f} us |")
    stop.set()
    sub.join(30)
    print(f"(the ROS-side subscriber received {counts.value} samples in all)")
    router.close()


if __name__ == "__main__":
    main()
