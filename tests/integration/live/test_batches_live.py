"""Swarm-wide messages in the live system, real processes on loopback Zenoh: a batched run with
the pose path impaired per vehicle inside the batches, and a mixed swarm in which one vehicle
is a per-vehicle "robot" (this test process, on its own keys) and the others a batched plant."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from interfaces.codec import RejectCounter
from interfaces.messages import Clock, Command, CommandBatch, ControllerStatus, MissionStatus, Pose, PoseBatch
from interfaces.scenario import load_scenario
from interfaces.session import subscribe_typed
from livebus import ROOT, Latest, wait_for

pytestmark = pytest.mark.integration

SHORT = str(ROOT / "scenarios" / "short_mission.toml")
SCN = load_scenario(SHORT)


def raw(bus, key: str, cls: type, handler) -> None:
    """A plain subscription (no expansion of batches: each form is seen as it travels)."""
    bus._subs.append(subscribe_typed(bus.session, key, cls, handler, RejectCounter()))


def wait_outcome(bus, status: Latest, timeout_s: float = 150.0) -> MissionStatus:
    key = bus.keys.mission_status
    wait_for(lambda: (s := status.last(key)) is not None and s.state != "running", timeout_s, "the outcome")
    return status.last(key)


def test_batched_run_with_impairments_per_vehicle_inside_the_batches(bus):
    plant_b, relayed_b, cmd_b, per_vehicle, status = Latest(), Latest(), Latest(), Latest(), Latest()
    raw(bus, bus.keys.plant_poses, PoseBatch, plant_b)
    raw(bus, bus.keys.poses, PoseBatch, relayed_b)
    raw(bus, bus.keys.commands, CommandBatch, cmd_b)
    for key, cls in ((bus.keys.plant_pose_all, Pose), (bus.keys.pose_all, Pose), (bus.keys.command_all, Command)):
        raw(bus, key, cls, per_vehicle)
    raw(bus, bus.keys.mission_status, MissionStatus, status)
    common = [*bus.args(), "--sim-time"]
    # (levels a 4-vehicle swarm still settles under; 0.01 m of noise with this jitter keeps it
    # chattering past the time limit in either pose form)
    bus.spawn("mission", "mission", SHORT, *common, "--drop", "0.1", "--pos-sigma", "0.001",
              "--delay-ms", "20", "--jitter-ms", "10")
    bus.spawn("plant", "plant", *common, "--speedup", "5", "--start-paused")
    bus.spawn("controller", "controller", *common)
    outcome = wait_outcome(bus, status)
    assert outcome.state == "succeeded", outcome.reason
    assert per_vehicle.snapshot() == [], "per-vehicle keys used although every vehicle is batched"
    plant = [m for _, m, _ in plant_b.snapshot()]
    relayed = [m for _, m, _ in relayed_b.snapshot()]
    assert plant and all(m.vehicle_ids == SCN.vehicle_ids for m in plant)
    # drops per vehicle: relayed batches hold fewer entries in all than the plant published
    sent = sum(len(m.vehicle_ids) for m in plant)
    got = sum(len(m.vehicle_ids) for m in relayed)
    assert 0.75 * sent < got < 0.97 * sent, (got, sent)
    # jitter per vehicle: some plant batches were released in more than one part
    parts: dict[int, int] = {}
    for m in relayed:
        for s in set(m.pose_stamp_ns.tolist()):
            parts[s] = parts.get(s, 0) + 1
    assert max(parts.values()) >= 2
    # relayed entries keep the plant's seq and stamp; noise moved the positions
    # (a paused plant repeats stamp 0 with new seqs: the pair names a pose)
    by_key = {(vid, int(m.pose_stamp_ns[i]), int(m.pose_seq[i])): m.x_m[i]
              for m in plant for i, vid in enumerate(m.vehicle_ids)}
    moved = []
    for m in relayed[:200]:
        for i, vid in enumerate(m.vehicle_ids):
            x = by_key.get((vid, int(m.pose_stamp_ns[i]), int(m.pose_seq[i])))
            assert x is not None, f"relayed {vid} pose never published by the plant"
            moved.append(abs(m.x_m[i] - x))
    assert 0.0 < float(np.median(moved)) < 0.005
    cmds = [m for _, m, _ in cmd_b.snapshot()]
    assert cmds and all(m.vehicle_ids == SCN.vehicle_ids for m in cmds)
    assert any(not m.hold.any() for m in cmds)


class Robot:
    """One per-vehicle vehicle in this process: steps the kinematics (3) on each simulated clock
    step with its latest Command (from its own key), publishes its Pose on its own key at the
    plant's pose rate, stamped with the clock."""

    def __init__(self, bus, vid: str, pose0, eta: float) -> None:
        self.bus, self.vid, self.eta = bus, vid, eta
        self.state = np.array(pose0, dtype=float)
        self.v = self.w = 0.0
        self.last_ns = None
        self.commands: list[Command] = []
        self.pub = bus.publisher(bus.keys.plant_pose(vid), Pose)
        self.pose_ns = round(1e9 / SCN.live.plant_rate_hz)
        self._lock = threading.Lock()
        bus.subscribe(bus.keys.command(vid), Command, self.on_command)
        bus.subscribe(bus.keys.clock, Clock, self.on_clock)

    def on_command(self, cmd: Command, key: str, rx_ns: int) -> None:
        with self._lock:
            self.commands.append(cmd)
            self.v, self.w = cmd.v_m_s, cmd.w_rad_s

    def on_clock(self, clock: Clock, key: str, rx_ns: int) -> None:
        with self._lock:
            if self.last_ns is not None and clock.stamp_ns > self.last_ns:
                dt = (clock.stamp_ns - self.last_ns) * 1e-9
                x, y, th = self.state
                self.state = np.array([x + dt * (self.v * math.cos(th) - 0.5 * self.eta * self.w * math.sin(th)),
                                       y + dt * (self.v * math.sin(th) + 0.5 * self.eta * self.w * math.cos(th)),
                                       th + dt * self.w])
            self.last_ns = clock.stamp_ns
            x, y, th = self.state.tolist()
            v, w = self.v, self.w
        if clock.stamp_ns % self.pose_ns == 0:
            self.pub.put(Pose(vehicle_id=self.vid, seq=self.pub.next_seq(), stamp_ns=clock.stamp_ns, x_m=x, y_m=y,
                              theta_rad=th, v_m_s=v, w_rad_s=w))


def test_mixed_swarm_per_vehicle_and_batched_vehicles_at_once(bus):
    """ugv3 is left out of the plant's batches and driven by a per-vehicle robot instead: the
    controller takes both forms at once, sends ugv3 its Commands on its own key (and every vehicle
    in the CommandBatch), and the mission succeeds judging ugv3 from its per-vehicle poses."""
    robot_vid = SCN.vehicle_ids[-1]
    plant_b, cmd_b, per_vehicle_cmds, status, ctrl = Latest(), Latest(), Latest(), Latest(), Latest()
    raw(bus, bus.keys.plant_poses, PoseBatch, plant_b)
    raw(bus, bus.keys.commands, CommandBatch, cmd_b)
    raw(bus, bus.keys.command_all, Command, per_vehicle_cmds)
    raw(bus, bus.keys.mission_status, MissionStatus, status)
    raw(bus, bus.keys.controller_status, ControllerStatus, ctrl)
    robot = Robot(bus, robot_vid, SCN.poses[-1], SCN.geometry.eta)
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", SHORT, *common)
    # In lockstep: the controller waits for every pose of a tick, the robot's too, so simulated
    # time never runs ahead of a robot starved in this busy test process (free-running at 4x, a
    # 1.25 s stall of this process was ugv3 "silent for 5 s" to the mission).
    bus.spawn("plant", "plant", *common, "--speedup", "4", "--lockstep", "--start-paused",
              "--silence", f"{robot_vid}@0")
    bus.spawn("controller", "controller", *common, "--lockstep")
    outcome = wait_outcome(bus, status)
    assert outcome.state == "succeeded", outcome.reason
    assert all(robot_vid not in m.vehicle_ids and len(m.vehicle_ids) == SCN.n - 1
               for _, m, _ in plant_b.snapshot())
    assert {m.vehicle_id for _, m, _ in per_vehicle_cmds.snapshot()} == {robot_vid}
    moving = [c for c in robot.commands if not c.hold]
    assert len(moving) > 100, "the robot was not driven on its own key"
    assert all(m.vehicle_ids == SCN.vehicle_ids for _, m, _ in cmd_b.snapshot())
    # the robot's commands were computed from the robot's own poses
    assert all(c.pose_stamp_ns % robot.pose_ns == 0 for c in moving)
    assert math.hypot(*(robot.state[:2] - SCN.target[:2])) < 15.0
    assert robot_vid not in ctrl.last(bus.keys.controller_status).stale
