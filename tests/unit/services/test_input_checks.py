"""Unit tests of the checks that make well-formed input right: per-vehicle acceptance, command
clamping at the plant, output sanitising at the controller, the mission's silence tracking and
view check, and the arrival judgement shared by live and offline runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from interfaces.codec import RejectCounter, encode, try_decode
from interfaces.keys import Keys
from interfaces.messages import Command, LinkHealth, Pose
from interfaces.scenario import load_scenario
from lbcs_control.loop import TickResult
from livebus import ROOT
from services.nodes.controller import sanitise
from services.nodes.mission import VEHICLE_LOST_S, SilenceTracker, ViewCheck
from services.core.vehicle_input import VehicleInput
from sim_plant.analysis.arrival import judge_arrival, rest_spread_m, scenario_arrival_radius_m
from sim_plant.command_hold import CommandHold
from sim_plant.plant import SwarmPlant
from sim_plant.from_scenario import control_params
from sim_plant.simulate import simulate

KEYS = Keys("lbcs/t")
S = 1_000_000_000


def pose(vid: str, stamp_ns: int = 0, x: float = 0.0) -> Pose:
    return Pose(vehicle_id=vid, seq=1, stamp_ns=stamp_ns, x_m=x, y_m=0.0, theta_rad=0.0, v_m_s=0.0,
                w_rad_s=0.0)


def gate(now_ns: int = 10 * S, rate: float = 1.0) -> tuple[VehicleInput, RejectCounter]:
    rejects = RejectCounter()
    return VehicleInput(("a", "b"), KEYS, rejects, lambda: now_ns, 0.5, lambda: rate), rejects


def test_vehicle_input_names_each_reason():
    inputs, rejects = gate()
    assert inputs.accept(pose("a", 10 * S), KEYS.plant_pose("a")) == 0
    assert inputs.accept(pose("b", 10 * S), KEYS.pose("b")) == 1
    assert inputs.accept(pose("zz", 10 * S), KEYS.plant_pose("zz")) is None
    assert inputs.accept(pose("b", 10 * S), KEYS.plant_pose("a")) is None  # key says a, payload b
    assert inputs.accept(pose("a", 1010 * S), KEYS.plant_pose("a")) is None  # 1000 s ahead
    assert inputs.accept(pose("a", 10 * S + S // 4), KEYS.plant_pose("a")) == 0  # within 0.5 s
    assert rejects.snapshot() == {"Pose: unknown vehicle": 1, "Pose: key/payload mismatch": 1,
                                  "Pose: stamp from the future": 1}


def test_future_tolerance_scales_with_the_simulated_clock_rate():
    """A receiver that lags 0.5 wall s on a 5x clock sees stamps 2.5 sim s ahead: still fine."""
    inputs, rejects = gate(rate=5.0)
    assert inputs.accept(pose("a", 12 * S), KEYS.plant_pose("a")) == 0
    assert inputs.accept(pose("a", 13 * S), KEYS.plant_pose("a")) is None
    assert rejects.total == 1


def test_vehicle_input_without_a_clock_yet_skips_the_future_check():
    inputs, rejects = gate(now_ns=-1)
    assert inputs.accept(pose("a", 500 * S), KEYS.plant_pose("a")) == 0
    cmd = Command(vehicle_id="b", seq=0, stamp_ns=0, v_m_s=0.0, w_rad_s=0.0, vx_m_s=0.0, vy_m_s=0.0,
                  pose_seq=-1, pose_stamp_ns=-1, tick=0, hold=True)
    assert inputs.accept(cmd, KEYS.command("a")) is None
    assert rejects.snapshot() == {"Command: key/payload mismatch": 1}


def test_absurd_positions_are_rejected_at_decode_naming_the_field():
    for field, value in (("x_m", 1e300), ("y_m", -1e30), ("theta_rad", 1e12)):
        good = encode(pose("a"))
        import msgpack
        raw = msgpack.unpackb(good)
        raw[field] = value
        result = try_decode(Pose, msgpack.packb(raw))
        assert result.msg is None and field in result.reason and "out of range" in result.reason


def test_plant_clamps_commands_to_the_vehicle_limits_and_counts_them():
    hold = CommandHold(2, v_max_m_s=1.0, w_max_rad_s=1.0, timeout_ns=500_000_000)
    assert hold.take_one(0, 1e6, -1e6, False, 0, 0) is True
    assert hold.take_one(1, 0.5, 0.2, False, 0, 0) is False
    plant = SwarmPlant(np.zeros((2, 3)), eta=2.0)
    plant.set(*hold.in_force(0)[:2])
    plant.step(0.1)
    assert plant.applied_v.tolist() == [1.0, 0.5] and plant.applied_w.tolist() == [-1.0, 0.2]
    assert hold.clamped == 1
    assert np.all(np.hypot(*plant.state[:, :2].T) <= 0.1 * 1.0 * math.hypot(1, 1) + 1e-12)


def _result(v, w) -> TickResult:
    n = len(v)
    return TickResult(np.array(v, float), np.array(w, float), np.zeros((n, 2)), np.zeros(n, bool),
                      np.zeros(2), 1, np.zeros(2), 0.0, None, False, False)


def test_non_finite_or_out_of_bounds_outputs_become_holds():
    res, bad = sanitise(_result([0.5, math.nan, 3.0, 0.2], [0.1, 0.0, 0.0, math.inf]), v_max=1.0, w_max=1.0)
    assert bad.tolist() == [False, True, True, True]
    assert res.hold.tolist() == [False, True, True, True]
    assert res.v.tolist() == [0.5, 0.0, 0.0, 0.0] and res.w.tolist() == [0.1, 0.0, 0.0, 0.0]
    same, none = sanitise(_result([1.0, -1.0], [1.0, -1.0]), v_max=1.0, w_max=1.0)
    assert not none.any() and same.v.tolist() == [1.0, -1.0]


def test_silence_tracker_forgives_the_late_vehicles_after_an_outage():
    """A bridge restart after > 5 s: vehicles come back one by one, none is declared lost."""
    t = SilenceTracker(3)
    t.last_rx_ns[:] = 0
    assert t.silent(1 * S).size == 0
    assert t.silent(8 * S).size == 0  # everyone silent: an outage, not one vehicle
    t.last_rx_ns[0] = 9 * S  # the first vehicle reports again
    assert t.silent(9 * S + S // 2).size == 0, "the others were declared lost at once"
    t.last_rx_ns[1:] = 10 * S
    for k in range(10, 30):
        t.last_rx_ns[:2] = k * S  # vehicle 2 never reports again
        lost = t.silent(k * S).tolist()
        if lost:
            break
    assert lost == [2] and (k - 10) >= VEHICLE_LOST_S


def test_view_check_names_a_vehicle_commanded_from_poses_the_plant_never_published(monkeypatch):
    import services.nodes.view_check as mission

    monkeypatch.setattr(mission, "COMMAND_CHECK_DELAY_S", 0.0)
    monkeypatch.setattr(mission, "COMMAND_CHECK_MAX_WAIT_S", 0.0)
    view = ViewCheck(("a", "b"))

    def poses(k):
        for vid in ("a", "b"):
            view.on_pose(Pose(vehicle_id=vid, seq=k, stamp_ns=k * S // 10, x_m=0, y_m=0, theta_rad=0, v_m_s=0,
                              w_rad_s=0))

    def cmd(vid, seq, stamp):
        return Command(vehicle_id=vid, seq=0, stamp_ns=stamp, v_m_s=0, w_rad_s=0, vx_m_s=0, vy_m_s=0,
                       pose_seq=seq, pose_stamp_ns=stamp, tick=0, hold=False)

    got = None
    for k in range(10):
        poses(k)
        if k:  # the plant's poses keep coming in after each command
            view.on_command(cmd("a", k - 1, (k - 1) * S // 10))  # a: every pose the plant published
            view.on_command(cmd("b", 7, 1000 * S))  # b: a pose from 1000 s in the future
        got = view.update(k * S // 5) or got
    assert got is not None and got[0] == "b" and "b disagrees with the plant" in got[1]


def test_view_check_judges_nothing_while_the_mission_itself_takes_in_no_poses(monkeypatch):
    """A mission stalled (busy, or its pose link slow) sees no poses after the commands: a
    command naming a later pose is kept until poses have come in for the whole wait after it."""
    import services.nodes.view_check as mission

    monkeypatch.setattr(mission, "COMMAND_CHECK_DELAY_S", 0.0)
    clock = [100.0]
    monkeypatch.setattr(mission.time, "monotonic", lambda: clock[0])
    view = ViewCheck(("a",))
    view.on_pose(Pose(vehicle_id="a", seq=0, stamp_ns=0, x_m=0, y_m=0, theta_rad=0, v_m_s=0, w_rad_s=0))
    for k in range(1, 30):
        view.on_command(Command(vehicle_id="a", seq=k, stamp_ns=k * S, v_m_s=0, w_rad_s=0, vx_m_s=0, vy_m_s=0,
                                pose_seq=k, pose_stamp_ns=k * S, tick=k, hold=False))
    for _ in range(20):  # 20 s of wall time with no pose taken in
        clock[0] += 1.0
        assert view.update(round(clock[0] * 1e9)) is None and not view.bad_since
    for k in range(1, 3):  # poses again, not reaching the commands' stamps, for longer than the wait
        clock[0] += mission.COMMAND_CHECK_MAX_WAIT_S / 2 + 0.1
        view.on_pose(Pose(vehicle_id="a", seq=100 + k, stamp_ns=k * S // 100, x_m=0, y_m=0, theta_rad=0,
                          v_m_s=0, w_rad_s=0))
        view.update(round(clock[0] * 1e9))
    assert "a" in view.bad_since


def test_view_check_waits_for_poses_still_in_flight(monkeypatch):
    """A command that names a pose the mission has not received yet (another link, a busy
    machine) is judged once that pose arrives, not failed."""
    import services.nodes.view_check as mission

    monkeypatch.setattr(mission, "COMMAND_CHECK_DELAY_S", 0.0)
    view = ViewCheck(("a",))
    p0 = Pose(vehicle_id="a", seq=0, stamp_ns=0, x_m=0, y_m=0, theta_rad=0, v_m_s=0, w_rad_s=0)
    view.on_pose(p0)
    for k in range(1, 40):
        view.on_command(Command(vehicle_id="a", seq=k, stamp_ns=k * S // 20, v_m_s=0, w_rad_s=0, vx_m_s=0,
                                vy_m_s=0, pose_seq=k, pose_stamp_ns=k * S // 20, tick=k, hold=False))
        assert view.update(k * S // 20) is None
    for k in range(1, 40):  # the poses arrive late, all of them
        view.on_pose(Pose(vehicle_id="a", seq=k, stamp_ns=k * S // 20, x_m=0, y_m=0, theta_rad=0, v_m_s=0,
                          w_rad_s=0))
    assert view.update(3 * S) is None and not view.pending and not view.bad_since


def test_rest_spread_matches_the_final_spread_of_offline_runs():
    for name in ("ex8_1_obstacle_free", "ex8_2_linear_formation", "short_mission", "mavlink_short"):
        scn = load_scenario(ROOT / "scenarios" / f"{name}.toml")
        params = control_params(scn)
        spread = rest_spread_m(scn.poses[:, :2], params.gamma, params.beta, params.zeta, scn.geometry.r_v)
        final = simulate(scn).log.poses[-1][:, :2]
        observed = float(np.hypot(*(final - final.mean(axis=0)).T).max())
        assert 0.8 * spread <= observed <= 1.25 * spread, (name, spread, observed)


def test_judge_arrival_names_the_vehicle_outside():
    scn = load_scenario(ROOT / "scenarios" / "short_mission.toml")
    radius = scenario_arrival_radius_m(scn)
    tx, ty, tr = scn.target
    ids = scn.vehicle_ids
    ring = np.array([[tx + 2.0, ty], [tx - 2.0, ty], [tx, ty + 2.0], [tx, ty - 2.0]])
    ok = judge_arrival(ring, scn.target, radius, ids)
    assert ok.arrived and all(abs(d - 2.0) < 1e-9 for d in ok.distance_to_target_m)
    # One vehicle 48 m out, the rest placed so that the centroid stays on the target.
    far = ring.copy()
    far[1] = (tx + 48.0, ty)
    far[0] = (tx - 48.0 + 0.0, ty)
    bad = judge_arrival(far, scn.target, radius, ids)
    assert not bad.arrived and bad.centroid_distance_m < tr and "outside the arrival radius" in bad.reason
    assert bad.reason.startswith(ids[0]) or bad.reason.startswith(ids[1])
    unseen = judge_arrival(np.full((4, 2), np.nan), scn.target, radius, ids)
    assert not unseen.arrived and "no position" in unseen.reason


def test_link_watch_names_vehicles_not_under_control_while_their_reports_are_recent():
    from services.core.link_watch import LinkWatch, not_controlled_reason

    assert not_controlled_reason(True, "GUIDED", True) == ""
    assert not_controlled_reason(False, "GUIDED", True) == "link lost"
    assert not_controlled_reason(True, "MANUAL", True) == "in MANUAL"
    assert not_controlled_reason(True, "GUIDED", False) == "disarmed"
    watch = LinkWatch(max_age_s=3.0)
    assert watch.update("a", "in MANUAL", 0) is True
    assert watch.update("a", "in MANUAL", 1 * S) is False  # no change of state
    assert watch.current(2 * S) == [("a", "in MANUAL")]
    assert watch.current(5 * S) == []  # an old report says nothing (a dead bridge is silent)
    assert watch.update("a", "", 5 * S) is True and watch.current(5 * S) == []


def test_view_check_judges_command_batches_against_pose_batches_and_per_vehicle_poses(monkeypatch):
    """A mixed swarm: a, b in the plant's batches, c on its own key. Commands in one CommandBatch:
    a and c name poses that were published, b a pose never published: b is named; poses still
    in flight are waited for, not failed."""
    import numpy as np

    import services.nodes.view_check as view_check
    from interfaces.messages import CommandBatch

    monkeypatch.setattr(view_check, "COMMAND_CHECK_DELAY_S", 0.0)
    view = ViewCheck(("a", "b", "c"))
    ab = np.array([0, 1])

    def publish(k: int) -> None:
        view.on_pose_batch(np.full(2, k * S // 10), ab, np.array([k, k]))
        view.on_pose(Pose(vehicle_id="c", seq=k, stamp_ns=k * S // 10 + 3, x_m=0, y_m=0, theta_rad=0, v_m_s=0,
                          w_rad_s=0))

    def batch(k: int, b_seq: int) -> CommandBatch:
        z = np.zeros(3)
        return CommandBatch(seq=k, stamp_ns=k * S // 10, tick=k, vehicle_ids=("a", "b", "c"), v_m_s=z, w_rad_s=z,
                            vx_m_s=z, vy_m_s=z, pose_seq=np.array([k, b_seq, k]),
                            pose_stamp_ns=np.array([k * S // 10, k * S // 10, k * S // 10 + 3]),
                            hold=np.zeros(3, dtype=bool))

    publish(0)
    cmd = batch(1, 1)
    view.on_command_batch(cmd, np.arange(3), np.arange(3))
    assert view.update(S // 10) is None and len(view.pending_batches) == 1  # poses of k = 1 in flight
    publish(1)
    assert view.update(S // 10) is None and not view.pending_batches and not view.bad_since
    got = None
    for k in range(2, 30):
        publish(k)
        view.on_command_batch(batch(k, 10**6), np.arange(3), np.arange(3))  # b: a seq never published
        got = view.update(k * S // 10) or got
    assert got is not None and got[0] == "b" and "b disagrees with the plant" in got[1]
    assert set(view.bad_since) == {"b"}


def test_vehicle_input_checks_batch_entries_and_keeps_the_rest():
    """In a batch an unknown vehicle or a stamp from the future drops that entry (counted), not
    the batch; the others come back with their mission indices."""
    import numpy as np

    from interfaces.batches import pose_batch

    inputs, rejects = gate()
    batch = pose_batch([pose("b", 10 * S), pose("zz", 10 * S), pose("a", 20 * S)], seq=0)
    entries, idx = inputs.accept_batch(batch, KEYS.plant_poses, batch.pose_stamp_ns)
    assert entries.tolist() == [0] and idx.tolist() == [1]
    assert rejects.snapshot() == {"PoseBatch: unknown vehicle": 1, "PoseBatch: stamp from the future": 1}
    again = pose_batch([pose("b", 10 * S), pose("a", 10 * S)], seq=1)
    entries, idx = inputs.accept_batch(again, KEYS.plant_poses, np.int64(10 * S), check_stamp=False)
    assert idx.tolist() == [1, 0] and rejects.total == 2


def test_a_plant_paused_for_long_keeps_every_pose_it_re_sent_known(monkeypatch):
    """A paused plant re-sends its t = 0 poses (new seqs) until the controller starts: on a busy
    machine hundreds of times (a loaded run saw the mission fail 'poses the plant never
    published' when only the last 64 were kept). Every one stays known; one never sent does not."""
    import numpy as np

    import services.nodes.view_check as view_check
    from interfaces.messages import CommandBatch

    monkeypatch.setattr(view_check, "COMMAND_CHECK_DELAY_S", 0.0)
    view = ViewCheck(("a", "b"))
    both = np.arange(2)
    for k in range(300):  # 30 s paused at 10 Hz
        view.on_pose_batch(np.zeros(2, dtype=np.int64), both, np.array([k, k]))

    def commands(k: int, seqs: list[int]) -> CommandBatch:
        z = np.zeros(2)
        return CommandBatch(seq=k, stamp_ns=k * S // 10, tick=k, vehicle_ids=("a", "b"), v_m_s=z, w_rad_s=z,
                            vx_m_s=z, vy_m_s=z, pose_seq=np.array(seqs), pose_stamp_ns=np.zeros(2, dtype=np.int64),
                            hold=np.zeros(2, dtype=bool))

    got = None
    for k in range(1, 30):
        view.on_command_batch(commands(k, [75, 299]), both, both)  # the 76th and the last re-send
        got = view.update(k * S // 10) or got
    assert got is None and not view.bad_since
    for k in range(30, 60):
        view.on_command_batch(commands(k, [75, 10**6]), both, both)  # b: a seq never sent at t = 0
        got = view.update(k * S // 10) or got
    assert got is not None and got[0] == "b" and set(view.bad_since) == {"b"}
