"""What the ROS 2 bridge puts and when: the sample budget, the spread of vehicles over ticks,
only new data, and the input checks (unknown vehicle, key/payload mismatch, future stamps)."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import Clock, Command, CommandBatch, Pose, PoseBatch
from services.core.vehicle_input import VehicleInput
from services.nodes.ros2.bridge import BridgeState, schedule_for
from services.nodes.ros2.endpoints import RosSide, resolve_ros_side

KEYS = Keys("lbcs/t")


def make_state(ids, rate=10.0, budget=4000.0, now_ns=10**12):
    rejects = RejectCounter()
    inputs = VehicleInput(tuple(ids), KEYS, rejects, lambda: now_ns)
    return BridgeState(tuple(ids), schedule_for(len(ids), rate, budget), inputs), rejects


def pose_batch(ids, stamp_ns, x=None):
    n = len(ids)
    x = np.arange(n, dtype=float) if x is None else np.asarray(x, dtype=float)
    return PoseBatch(seq=0, stamp_ns=stamp_ns, vehicle_ids=tuple(ids), pose_seq=np.arange(n, dtype=np.int64),
                     pose_stamp_ns=np.full(n, stamp_ns, dtype=np.int64), x_m=x, y_m=-x,
                     theta_rad=np.full(n, 0.5), v_m_s=np.full(n, 1.0), w_rad_s=np.full(n, -0.1))


def test_schedule_keeps_within_the_budget():
    s = schedule_for(10, 10.0, 4000.0)
    assert (s.tick_hz, s.every, s.vehicle_hz) == (20.0, 2, 10.0)
    s = schedule_for(1000, 10.0, 4000.0)
    assert s.vehicle_hz == 2.0 and 2 * 1000 * s.vehicle_hz <= 4000
    s = schedule_for(4, 50.0, 4000.0)
    assert (s.tick_hz, s.every) == (50.0, 1)
    with pytest.raises(ValueError):
        schedule_for(4, 0.0, 10.0)


def test_every_vehicle_once_per_period_spread_over_the_ticks():
    ids = [f"v{i}" for i in range(100)]
    state, _ = make_state(ids, rate=2.0)  # 20 Hz ticks, each vehicle every 10th tick
    every = state.schedule.every
    assert every == 10
    seen = np.zeros(100, dtype=int)
    per_tick = []
    for tick in range(every):
        state.on_pose_batch(pose_batch(ids, 10**9 + tick), KEYS.plant_poses)  # always new data
        due = state.due(tick)
        seen[due.pose_idx] += 1
        per_tick.append(len(due.pose_idx))
    assert seen.tolist() == [1] * 100  # each exactly once in a period
    assert max(per_tick) - min(per_tick) <= 1  # evenly spread: no bursts


def test_only_new_data_is_put():
    ids = ["a", "b"]
    state, _ = make_state(ids, rate=20.0)  # every tick
    assert len(state.due(0).pose_idx) == 0  # nothing received yet
    state.on_pose_batch(pose_batch(ids, 5_000), KEYS.plant_poses)
    due = state.due(1)
    assert due.pose_idx.tolist() == [0, 1] and due.pose["x_m"].tolist() == [0.0, 1.0]
    assert due.pose["stamp_ns"].tolist() == [5_000, 5_000]
    assert len(state.due(2).pose_idx) == 0  # nothing arrived since: nothing
    state.on_pose(Pose(vehicle_id="b", seq=1, stamp_ns=6_000, x_m=9.0, y_m=1.0, theta_rad=0.0, v_m_s=0.0,
                       w_rad_s=0.0), KEYS.plant_pose("b"))
    due = state.due(3)
    assert due.pose_idx.tolist() == [1] and due.pose["x_m"].tolist() == [9.0]


def test_commands_in_both_forms():
    ids = ["a", "b", "c"]
    state, _ = make_state(ids, rate=20.0)
    batch = CommandBatch(seq=0, stamp_ns=7_000, tick=3, vehicle_ids=("c", "a"), v_m_s=np.array([1.0, 2.0]),
                         w_rad_s=np.array([0.1, 0.2]), vx_m_s=np.zeros(2), vy_m_s=np.zeros(2),
                         pose_seq=np.zeros(2, dtype=np.int64), pose_stamp_ns=np.zeros(2, dtype=np.int64),
                         hold=np.zeros(2, dtype=bool))
    state.on_command_batch(batch, KEYS.commands)
    due = state.due(0)
    assert due.cmd_idx.tolist() == [0, 2] and due.cmd["v_m_s"].tolist() == [2.0, 1.0]
    state.on_command(Command(vehicle_id="b", seq=0, stamp_ns=8_000, v_m_s=0.5, w_rad_s=0.0, vx_m_s=0.0,
                             vy_m_s=0.0, pose_seq=-1, pose_stamp_ns=-1, tick=4, hold=False), KEYS.command("b"))
    assert state.due(1).cmd_idx.tolist() == [1]
    # a stopping controller's zero command with its last tick's stamp is put too
    state.on_command(Command(vehicle_id="b", seq=1, stamp_ns=8_000, v_m_s=0.0, w_rad_s=0.0, vx_m_s=0.0,
                             vy_m_s=0.0, pose_seq=-1, pose_stamp_ns=-1, tick=4, hold=True), KEYS.command("b"))
    due = state.due(2)
    assert due.cmd_idx.tolist() == [1] and due.cmd["v_m_s"].tolist() == [0.0]


def test_wrong_input_is_counted_and_left_out():
    ids = ["a", "b"]
    state, rejects = make_state(ids, rate=20.0, now_ns=10_000)
    state.on_pose_batch(pose_batch(["a", "zz"], 5_000), KEYS.plant_poses)
    state.on_pose(Pose(vehicle_id="a", seq=1, stamp_ns=6_000, x_m=1.0, y_m=1.0, theta_rad=0.0, v_m_s=0.0,
                       w_rad_s=0.0), KEYS.plant_pose("b"))  # on b's key
    state.on_pose(Pose(vehicle_id="b", seq=1, stamp_ns=10_000 + 5 * 10**9, x_m=1.0, y_m=1.0, theta_rad=0.0,
                       v_m_s=0.0, w_rad_s=0.0), KEYS.plant_pose("b"))  # 5 s ahead
    snap = rejects.snapshot()
    assert snap == {"PoseBatch: unknown vehicle": 1, "Pose: key/payload mismatch": 1,
                    "Pose: stamp from the future": 1}
    due = state.due(0)
    assert due.pose_idx.tolist() == [0] and due.pose["stamp_ns"].tolist() == [5_000]


def test_clock_put_is_the_gated_sim_clock_once_per_new_time():
    """/clock is the service's own SimClock (gated to the live plant that owns it), put once per
    new time: a Clock from no live plant or a jump ahead never reaches the ROS side."""
    from types import SimpleNamespace

    from services.core.clock import SimClock, WallClock
    from services.nodes.ros2.node import Ros2Node

    wall = [100.0]
    clock = SimClock(wall_s=lambda: wall[0])
    node = SimpleNamespace(svc=SimpleNamespace(clock=clock))
    state, _ = make_state(["a"])

    def due(tick):
        return state.due(tick, Ros2Node._sim_now_ns(node)).clock_ns  # type: ignore[arg-type]

    assert due(0) is None  # no Clock yet
    clock.on_clock(Clock(seq=0, stamp_ns=3_000, speedup=1.0, paused=False, instance="p1"))
    assert due(1) is None and clock.rejects.snapshot() == {"Clock: before any plant's token": 1}
    clock.on_token("p1", True)
    clock.on_clock(Clock(seq=1, stamp_ns=3_000, speedup=1.0, paused=False, instance="p1"))
    assert due(2) == 3_000
    assert due(3) is None  # nothing new
    clock.on_clock(Clock(seq=2, stamp_ns=1000 * 10**9, speedup=1.0, paused=False, instance="p1"))
    assert due(4) is None and clock.rejects.snapshot()["Clock: jump ahead"] == 1
    wall[0] += 0.01
    clock.on_clock(Clock(seq=3, stamp_ns=3_000 + 10_000_000, speedup=1.0, paused=False, instance="p1"))
    assert due(5) == 3_000 + 10_000_000
    assert Ros2Node._sim_now_ns(SimpleNamespace(svc=SimpleNamespace(clock=WallClock()))) is None  # type: ignore[arg-type]


def test_ros_side_defaults():
    assert resolve_ros_side((), (), ("tcp/127.0.0.1:17000",)) == RosSide(("tcp/127.0.0.1:7447",), ())
    side = resolve_ros_side((), (), ("tcp/127.0.0.1:7447",))  # lbcs holds rmw_zenohd's port
    assert side.mode == "router" and side.connect == () and len(side.listen) == 1
    assert "ZENOH_CONFIG_OVERRIDE" in side.note and side.listen[0] in side.note
    asked = resolve_ros_side(("tcp/10.0.0.2:7447",), (), ("tcp/127.0.0.1:7447",))
    assert asked == RosSide(("tcp/10.0.0.2:7447",), ()) and asked.mode == "peer"
