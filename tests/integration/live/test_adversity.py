"""Well-formed but wrong input from an outside session during a running mission, vehicles that
say they are not under control, and a controller that believes what it should not: real
processes on loopback Zenoh. Each is rejected and counted, or judged, never obeyed blindly."""

from __future__ import annotations

import math
import signal
import threading
import time

import pytest

from interfaces.messages import (
    Command, ControllerStatus, Health, LinkHealth, MissionOutcome, MissionStatus, Pose,
)
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, wait_for

pytestmark = pytest.mark.integration

SHORT = str(ROOT / "scenarios" / "short_mission.toml")
SCN = load_scenario(SHORT)


def start(bus, speedup: float = 5.0, controller_args: tuple[str, ...] = (), plant_args: tuple[str, ...] = ()) -> list[str]:
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", SHORT, *common)
    bus.spawn("plant", "plant", *common, "--speedup", str(speedup), "--start-paused", *plant_args)
    bus.spawn("controller", "controller", *common, *controller_args)
    return common


def observe(bus):
    poses, status, outcome, health, ctrl = Latest(), Latest(), Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    bus.subscribe(bus.keys.mission_outcome, MissionOutcome, outcome)
    bus.subscribe(bus.keys.health_all, Health, health)
    bus.subscribe(bus.keys.controller_status, ControllerStatus, ctrl)
    return poses, status, outcome, health, ctrl


def now_sim_ns(poses: Latest) -> int:
    snap = poses.snapshot()
    return max(m.stamp_ns for _, m, _ in snap[-8:]) if snap else 0


def wait_outcome(bus, status, timeout_s=150.0) -> MissionStatus:
    key = bus.keys.mission_status
    wait_for(lambda: (s := status.last(key)) is not None and s.state != "running", timeout_s, "the outcome")
    return status.last(key)


class Spammer:
    """Re-sends messages built by ``make()`` from an outside session until stopped."""

    def __init__(self, bus, key: str, cls: type, make, period_s: float) -> None:
        self.pub = bus.publisher(key, cls)
        self.make, self.period_s = make, period_s
        self.stop = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(self.period_s):
            self.pub.put(self.make(self.sent))
            self.sent += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.pub.close()


def test_wrong_but_well_formed_input_is_rejected_counted_and_the_mission_succeeds(bus):
    """A pose 1000 s in the future (re-sent every 0.1 s), a pose of ugv2 on ugv1's key, and a
    command of 1e6 m/s: the controller and the plant reject or clamp them, count them by reason,
    and the mission still succeeds collision-free with no vehicle beyond its speed limit."""
    poses, status, outcome, health, ctrl = observe(bus)
    start(bus)
    wait_for(lambda: now_sim_ns(poses) > 5e9, 60, "5 s of mission time")
    vids = SCN.vehicle_ids

    def future(k):
        return Pose(vehicle_id=vids[1], seq=10**9 + k, stamp_ns=now_sim_ns(poses) + 1000 * 10**9,
                    x_m=-40.0, y_m=0.0, theta_rad=0.0, v_m_s=0.0, w_rad_s=0.0)

    def mismatched(k):
        return Pose(vehicle_id=vids[2], seq=10**9 + k, stamp_ns=now_sim_ns(poses), x_m=60.0, y_m=60.0,
                    theta_rad=0.0, v_m_s=0.0, w_rad_s=0.0)

    def huge(k):
        return Command(vehicle_id=vids[0], seq=10**9 + k, stamp_ns=now_sim_ns(poses), v_m_s=1e6,
                       w_rad_s=-1e6, vx_m_s=0.0, vy_m_s=0.0, pose_seq=-1, pose_stamp_ns=-1, tick=0, hold=False)

    spam = [Spammer(bus, bus.keys.plant_pose(vids[1]), Pose, future, 0.1),
            Spammer(bus, bus.keys.plant_pose(vids[1]), Pose, mismatched, 0.1),
            Spammer(bus, bus.keys.command(vids[0]), Command, huge, 0.5)]
    try:
        end = wait_outcome(bus, status)
    finally:
        for s in spam:
            s.close()
    assert end.state == "succeeded", end.reason
    assert end.collisions == 0 and end.min_separation_m >= 2 * SCN.geometry.r_v
    v_max, w_max = SCN.geometry.v_max, SCN.geometry.w_max
    applied = [m for _, m, _ in poses.snapshot() if m.seq < 10**9]
    assert max(abs(m.v_m_s) for m in applied) <= v_max and max(abs(m.w_rad_s) for m in applied) <= w_max
    ctrl_reasons = health.last(bus.keys.health("controller")).rejected_by_reason
    plant_reasons = health.last(bus.keys.health("plant")).rejected_by_reason
    mission_reasons = health.last(bus.keys.health("mission")).rejected_by_reason
    assert ctrl_reasons.get("Pose: stamp from the future", 0) > 0, ctrl_reasons
    assert ctrl_reasons.get("Pose: key/payload mismatch", 0) > 0, ctrl_reasons
    assert mission_reasons.get("Pose: stamp from the future", 0) > 0, mission_reasons
    assert plant_reasons.get("Command: clamped to the vehicle's limits", 0) > 0, plant_reasons
    # The outcome lists every vehicle's final distance, all within the arrival radius.
    wait_for(lambda: outcome.last(bus.keys.mission_outcome) is not None, 10, "the mission outcome")
    out = outcome.last(bus.keys.mission_outcome)
    assert out.state == "succeeded" and out.vehicle_ids == vids
    assert all(0 <= d <= out.arrival_radius_m for d in out.distance_to_target_m)


def test_a_controller_that_believes_a_stale_pose_fails_the_mission_naming_the_vehicle(bus):
    """Issue 15: with the controller's future check switched off (huge tolerance), a pose of ugv1
    stamped 1000 s ahead is latched and every later command to ugv1 comes from it; the mission
    judges from the plant's poses and fails, naming ugv1, instead of reporting success."""
    poses, status, outcome, health, ctrl = observe(bus)
    start(bus, controller_args=("--stamp-tolerance", "1e6"))
    wait_for(lambda: now_sim_ns(poses) > 3e9, 60, "3 s of mission time")
    vid = SCN.vehicle_ids[1]
    tx, ty, _ = SCN.target

    def fake(k):  # sits on the target: a controller believing it would see ugv1 "arrived"
        return Pose(vehicle_id=vid, seq=10**9 + k, stamp_ns=now_sim_ns(poses) + 1000 * 10**9,
                    x_m=tx, y_m=ty, theta_rad=0.0, v_m_s=0.0, w_rad_s=0.0)

    spam = Spammer(bus, bus.keys.pose(vid), Pose, fake, 1.0)
    spam2 = Spammer(bus, bus.keys.plant_pose(vid), Pose, fake, 1.0)
    try:
        end = wait_outcome(bus, status)
    finally:
        spam.close()
        spam2.close()
    assert end.state == "failed", end.reason
    assert vid in end.reason and "disagrees with the plant" in end.reason, end.reason


def test_a_vehicle_not_under_control_holds_the_swarm_and_is_reported(bus):
    """A LinkHealth saying ugv0 is in MANUAL holds every vehicle (and says why in the mission
    status); GUIDED again releases it and the mission succeeds. The LinkHealth comes from a
    live 'bridge' (this session's liveliness token) and the vehicles' poses on their own keys,
    as a bridge's do: a LinkHealth is believed only so (issue 20)."""
    poses, status, outcome, health, ctrl = observe(bus)
    start(bus, speedup=2.0, plant_args=("--pose-form", "vehicle"))
    vid = SCN.vehicle_ids[0]
    wait_for(lambda: now_sim_ns(poses) > 3e9, 60, "3 s of mission time")
    link = bus.publisher(bus.keys.link(vid), LinkHealth)
    token = bus.session.liveliness().declare_token(bus.keys.alive("bridge", "test-bridge"))

    def put(mode: str) -> None:
        link.put(LinkHealth(seq=0, stamp_ns=now_sim_ns(poses), vehicle_id=vid, connected=True,
                            heartbeat_age_s=0.1, mode=mode, armed=True, system_id=1, instance="test-bridge"))

    try:
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            put("MANUAL")
            time.sleep(0.2)
        cs = ctrl.last(bus.keys.controller_status)
        assert set(cs.stale) == set(SCN.vehicle_ids), cs.stale
        st = status.last(bus.keys.mission_status)
        assert st.state == "running" and f"{vid} in MANUAL" in st.reason, st.reason
        held_since = now_sim_ns(poses)
        time.sleep(1.0)
        moving = [m for _, m, _ in poses.snapshot() if m.stamp_ns > held_since + 0.6e9
                  and (m.v_m_s != 0.0 or m.w_rad_s != 0.0)]
        assert not moving, f"{len(moving)} poses moving while the swarm should hold"
        put("GUIDED")
        wait_for(lambda: not ctrl.last(bus.keys.controller_status).stale, 10, "the swarm released")
    finally:
        link.close()
        token.undeclare()
    end = wait_outcome(bus, status)
    assert end.state == "succeeded", end.reason


def test_the_outcome_is_final_and_a_stopped_mission_says_aborted(bus):
    """After success, losing the plant must not rewrite the reason; a mission service stopped
    while running publishes 'aborted' as its last word."""
    poses, status, outcome, health, ctrl = observe(bus)
    common = start(bus, speedup=10.0)
    end = wait_outcome(bus, status)
    assert end.state == "succeeded", end.reason
    assert bus.stop("plant") == 0 and bus.stop("controller") == 0
    # the mission publishes at 10 Hz: 15 more statuses after both stopped are its chance to overwrite
    seen = len(status.snapshot())
    wait_for(lambda: len(status.snapshot()) >= seen + 15, 30, "15 more mission statuses")
    after = status.last(bus.keys.mission_status)
    assert (after.state, after.reason) == (end.state, end.reason)
    assert bus.stop("mission") == 0
    # A second mission on another prefix would be cleaner; the same prefix, after the first is gone:
    bus.spawn("mission2", "mission", SHORT, *common)
    wait_for(lambda: status.last(bus.keys.mission_status).seq < 5 or
             status.last(bus.keys.mission_status).state == "running", 20, "the new mission running")
    bus.procs["mission2"].send_signal(signal.SIGTERM)
    assert bus.procs["mission2"].wait(15) == 0
    wait_for(lambda: status.last(bus.keys.mission_status).state == "aborted", 10, "the aborted status")
    assert "stopped" in status.last(bus.keys.mission_status).reason
    assert outcome.last(bus.keys.mission_outcome).state == "aborted"
    assert math.isfinite(outcome.last(bus.keys.mission_outcome).elapsed_s)


def test_a_held_swarm_is_held_not_stalled_and_impairments_are_acknowledged(bus):
    """Every pose dropped for longer than the stall time: the swarm is held (status says so),
    never 'stalled', nothing switches; `lbcs impair --drop 0` is acknowledged by the mission and
    the mission then completes."""
    import subprocess
    import sys

    poses, status, outcome, health, ctrl = observe(bus)
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", SHORT, *common, "--drop", "1.0", "--t-limit", "300")
    bus.spawn("plant", "plant", *common, "--speedup", "10", "--start-paused")
    bus.spawn("controller", "controller", *common)
    stall_ns = SCN.controller.stall_time_s * 1e9
    wait_for(lambda: now_sim_ns(poses) > stall_ns + 5e9, 120, "longer than the stall time")
    st = status.last(bus.keys.mission_status)
    assert st.state == "running" and not st.stalled and "held" in st.reason, (st.state, st.stalled, st.reason)
    assert not any(m.stalled for _, m, _ in ctrl.snapshot())
    assert {m.subsystem for _, m, _ in ctrl.snapshot()} == {1}, "switched while held"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "impair", *bus.args(), "--drop", "0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "acknowledged by the mission" in proc.stdout, proc.stdout + proc.stderr
    end = wait_outcome(bus, status)
    assert end.state == "succeeded", end.reason


def test_an_unacknowledged_impairment_is_an_error(bus):
    """Nobody answers the request (a mission that only publishes, as one denied by ACL would look):
    `lbcs impair` says so and exits 1 instead of claiming success."""
    import subprocess
    import sys

    from interfaces.messages import Impairment

    pub = bus.publisher(bus.keys.impairment, Impairment)
    stop = threading.Event()

    def publish():
        while not stop.wait(0.2):
            pub.put(Impairment(seq=0, stamp_ns=0, xi=0.0, xi_seed=0, pos_sigma_m=0.0, heading_sigma_rad=0.0,
                               delay_ms=0.0, jitter_ms=0.0, drop_prob=0.0, seed=0))

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        proc = subprocess.run([sys.executable, "-m", "services.cli", "impair", *bus.args(), "--drop", "0.1",
                               "--timeout", "3"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    finally:
        stop.set()
        t.join(5)
        pub.close()
    assert proc.returncode == 1 and "no acknowledgement" in proc.stderr, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
