"""The live system with real processes on loopback Zenoh: mission, plant and controller services."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from interfaces.codec import encode
from interfaces.messages import (
    Clock, Command, ControllerStatus, Health, Impairment, Mission, MissionStatus, Pose,
)
from interfaces.scenario import load_scenario
from livebus import Latest, ROOT, start_system, wait_for
from sim_plant.analysis.metrics import one_sided_distance
from sim_plant.sampled import simulate_sampled

pytestmark = pytest.mark.integration

SHORT = str(ROOT / "scenarios" / "short_mission.toml")


def wait_outcome(bus, status: Latest, timeout_s: float) -> MissionStatus:
    key = bus.keys.mission_status
    wait_for(lambda: status.last(key) is not None and status.last(key).state != "running",
             timeout_s, "the mission outcome")
    return status.last(key)


def test_up_completes_the_short_mission(tmp_path):
    """`lbcs up` (the README's main command) starts everything, succeeds and exits 0."""
    summary_path = tmp_path / "summary.json"
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", SHORT, "--speedup", "10", "--quiet",
         "--prefix", "lbcs/uptest", "--log-dir", str(tmp_path), "--json", str(summary_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(summary_path.read_text(encoding="utf-8"))  # read, not parsed from print
    assert summary["state"] == "succeeded" and summary["collisions"] == 0, summary
    assert summary["mission_time_s"] > 0 and summary["restarts"] == []
    # A clean run warns about nothing (the Clocks that overtake a plant's token at start-up, or
    # are in flight as it exits, are counted in Health, not warned about).
    assert "warning" not in proc.stderr, proc.stderr


def test_lockstep_run_reproduces_the_offline_sampled_simulation(bus):
    """Lockstep: the live trajectory equals the offline sampled-data simulation to rounding."""
    poses, status = Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    start_system(bus, lockstep=True, speedup=0.0)
    outcome = wait_outcome(bus, status, 150)
    assert outcome.state == "succeeded", outcome.reason
    scenario = load_scenario(SHORT)
    ref = simulate_sampled(scenario, stop_on_convergence=False, t_end_s=60.0)
    live = {(m.vehicle_id, m.stamp_ns): (m.x_m, m.y_m) for _, m, _ in poses.snapshot()}
    pose_ns = round(1e9 / scenario.live.plant_rate_hz)
    worst, compared = 0.0, 0
    for t, row in zip(ref.t, ref.poses):
        stamp = (round(t * 1e9) // pose_ns) * pose_ns
        for i, vid in enumerate(scenario.vehicle_ids):
            if (vid, stamp) in live:
                x, y = live[(vid, stamp)]
                worst = max(worst, math.hypot(x - row[i, 0], y - row[i, 1]))
                compared += 1
    assert compared > 0.9 * len(ref.t) * scenario.n
    assert worst < 1e-6, f"live lockstep deviates from offline by {worst:.3g} m"


def test_free_running_speedup_follows_the_offline_paths(bus):
    """Free-running at 10x: each vehicle's path stays within 0.5 m of its offline path.

    Paths, not time-aligned positions: on a loaded 2-core machine a free-running run may lag
    by some ticks, which shifts it in time without changing where the vehicles go.
    """
    poses = Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    start_system(bus, speedup=10.0)
    wait_for(lambda: any(m.stamp_ns >= 40e9 for _, m, _ in poses.snapshot()[-8:]), 60, "40 s of sim time")
    scenario = load_scenario(SHORT)
    ref = simulate_sampled(scenario, stop_on_convergence=False, t_end_s=60.0)
    worst = 0.0
    for i, vid in enumerate(scenario.vehicle_ids):
        live = np.array([(m.x_m, m.y_m) for _, m, _ in poses.snapshot()
                         if m.vehicle_id == vid and m.stamp_ns <= 40e9][::5])
        worst = max(worst, one_sided_distance(live, ref.poses[:, i, :2]))
    assert worst < 0.5, f"free-running 10x leaves the offline path by {worst:.3f} m"


def test_killed_controller_stops_vehicles_and_a_restarted_one_finishes(bus):
    poses, cmds, status = Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.command_all, Command, cmds)
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    start_system(bus, speedup=5.0)
    key = bus.keys.mission_status
    wait_for(lambda: status.last(key) is not None and status.last(key).landmark_index >= 2, 60,
             "the swarm to reach landmark 1")
    bus.procs["controller"].send_signal(signal.SIGKILL)
    bus.procs["controller"].wait(10)
    last_cmd_ns = max(m.stamp_ns for _, m, _ in cmds.snapshot())
    timeout_ns = round(load_scenario(SHORT).live.command_timeout_s * 1e9)
    deadline_ns = last_cmd_ns + timeout_ns + 20_000_000  # + one physics step and one pose period
    wait_for(lambda: any(m.stamp_ns > deadline_ns + 1e9 for _, m, _ in poses.snapshot()[-8:]), 30,
             "poses after the command timeout")
    late = [m for _, m, _ in poses.snapshot() if m.stamp_ns > deadline_ns]
    assert late and all(m.v_m_s == 0.0 and m.w_rad_s == 0.0 for m in late), \
        "a vehicle moved on a stale command beyond the timeout"
    wait_for(lambda: "controller lost" in status.last(key).reason, 10, "the mission to report the lost controller")
    bus.spawn("controller2", "controller", *bus.args(), "--sim-time")
    outcome = wait_outcome(bus, status, 120)
    assert outcome.state == "succeeded", outcome.reason
    indices = [m.landmark_index for _, m, _ in status.snapshot()]
    assert indices == sorted(indices), "the restarted controller went back to an earlier subsystem"


def samples(vid: str) -> dict[type, object]:
    """One valid message of every type a service subscribes to."""
    return {
        Pose: Pose(vehicle_id=vid, seq=1, stamp_ns=1, x_m=0.0, y_m=0.0, theta_rad=0.0, v_m_s=0.0,
                   w_rad_s=0.0),
        Command: Command(vehicle_id=vid, seq=1, stamp_ns=1, v_m_s=0.1, w_rad_s=0.0, vx_m_s=0.1,
                         vy_m_s=0.0, pose_seq=1, pose_stamp_ns=1, tick=1, hold=False),
        Impairment: Impairment(seq=1, stamp_ns=1, xi=0.0, xi_seed=0, pos_sigma_m=0.0,
                               heading_sigma_rad=0.0, delay_ms=0.0, jitter_ms=0.0, drop_prob=0.0, seed=0),
        Clock: Clock(seq=1, stamp_ns=1, speedup=1.0, paused=False),
    }


def bad_payloads(msg) -> list[bytes]:
    """Garbage, truncated, NaN, wrong version, wrong type, not a map, oversize, random bytes."""
    good = encode(msg)
    as_map = msgpack.unpackb(good)
    number = next(k for k, v in as_map.items() if isinstance(v, float))
    return [b"", b"\xc1garbage", good[: len(good) // 2], msgpack.packb(dict(as_map, **{number: float("nan")})),
            msgpack.packb(dict(as_map, _v=99)), msgpack.packb(dict(as_map, **{number: "north"})),
            msgpack.packb([1, 2, 3]), b"\x00" * 70_000, np.random.default_rng(1).bytes(200)]


def test_malformed_payloads_are_counted_and_the_controller_keeps_its_rate(bus):
    health, ctrl_status = Latest(), Latest()
    bus.subscribe(bus.keys.health_all, Health, health)
    bus.subscribe(bus.keys.controller_status, ControllerStatus, ctrl_status)
    start_system(bus, speedup=1.0)
    wait_for(lambda: len(ctrl_status.snapshot()) > 20, 30, "controller ticks")
    vids = load_scenario(SHORT).vehicle_ids
    sample = samples(vids[0])
    # Every key one of the services subscribes to, with corrupted messages of that key's type.
    flood = [(bus.keys.pose(vids[0]), bad_payloads(sample[Pose])),
             (bus.keys.pose("intruder"), [encode(samples("intruder")[Pose])]),
             (bus.keys.plant_pose(vids[1]), bad_payloads(sample[Pose])),
             (bus.keys.command(vids[2]), bad_payloads(sample[Command])),
             (bus.keys.impairment, bad_payloads(sample[Impairment])),
             (bus.keys.impairment_set, bad_payloads(sample[Impairment])),
             (bus.keys.clock, bad_payloads(sample[Clock])),
             (bus.keys.mission_status, bad_payloads(sample[Pose])),
             (bus.keys.controller_status, bad_payloads(sample[Pose]))]
    t0 = time.monotonic()
    n0 = len(ctrl_status.snapshot())
    sent = 0
    while time.monotonic() - t0 < 3.0:  # bounded flood: ~3 s
        for key, payloads in flood:
            for p in payloads:
                bus.put_raw(key, p)
                sent += 1
        time.sleep(0.005)
    during = [m for _, m, _ in ctrl_status.snapshot()[n0:]]
    # Behaviour, not wall-clock rate (a shared machine may be slow): the controller kept ticking
    # through the flood and skipped no tick of its clock.
    assert len(during) > 10, f"controller published {len(during)} statuses during the flood"
    ticks = [m.tick for m in during]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "ticks skipped under the flood"
    assert during[-1].missed_ticks == during[0].missed_ticks
    for svc in ("controller", "plant", "mission"):
        wait_for(lambda s=svc: (h := health.last(bus.keys.health(s))) is not None and h.rejected > 0, 10,
                 f"{svc} health to count rejections")
        h = health.last(bus.keys.health(svc))
        assert h.state == "running"
        reasons = " ".join(h.rejected_by_reason)
        assert "not finite" in reasons and "version" in reasons, h.rejected_by_reason
    for name in ("controller", "plant", "mission"):
        assert bus.procs[name].poll() is None, f"{name} died under malformed input"
    last = ctrl_status.snapshot()[-1][1]
    assert last.rejected > 0
    assert "unknown vehicle" in " ".join(health.last(bus.keys.health("controller")).rejected_by_reason)


def test_late_joining_controller_gets_the_mission_and_services_exit_cleanly(bus):
    status, cmds = Latest(), Latest()
    bus.subscribe(bus.keys.controller_status, ControllerStatus, status)
    bus.subscribe(bus.keys.command_all, Command, cmds)
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", SHORT, *common)
    bus.spawn("plant", "plant", *common, "--speedup", "2")
    missions = Latest()
    bus.subscribe(bus.keys.mission, Mission, missions)
    # the mission was published (twice: once a second) well before the controller exists
    wait_for(lambda: len(missions.snapshot()) >= 2, 30, "the mission published twice")
    bus.spawn("controller", "controller", *common)
    wait_for(lambda: len(status.snapshot()) > 5, 30, "controller status")
    mission_ids = {m.mission_id for _, m, _ in status.snapshot()}
    assert len(mission_ids) == 1 and next(iter(mission_ids)).startswith("short_mission")
    for name in ("controller", "plant", "mission"):
        assert bus.stop(name) == 0, bus.log(name)
    vids = load_scenario(SHORT).vehicle_ids
    for vid in vids:
        last = cmds.last(bus.keys.command(vid))
        assert last.hold and last.v_m_s == 0.0 and last.w_rad_s == 0.0, "no final zero command"


def test_impairments_change_at_run_time(bus):
    """`lbcs impair --drop 1` starves the controller (vehicles held); `--drop 0` restores it."""
    status, imps = Latest(), Latest()
    bus.subscribe(bus.keys.controller_status, ControllerStatus, status)
    bus.subscribe(bus.keys.impairment, Impairment, imps)
    start_system(bus, speedup=2.0)
    wait_for(lambda: len(status.snapshot()) > 10 and not status.snapshot()[-1][1].stale, 30, "fresh poses")

    def impair(*argv: str) -> None:
        proc = subprocess.run([sys.executable, "-m", "services.cli", "impair", *bus.args(), *argv],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stdout + proc.stderr

    impair("--drop", "1.0", "--xi", "0.3")
    wait_for(lambda: imps.last(bus.keys.impairment).drop_prob == 1.0, 10, "the new impairment")
    assert imps.last(bus.keys.impairment).xi == 0.3
    wait_for(lambda: len(status.snapshot()[-1][1].stale) == 4, 10, "every vehicle held on stale poses")
    impair("--drop", "0")
    wait_for(lambda: not status.snapshot()[-1][1].stale, 10, "fresh poses again")
    assert "noise level xi = 0.300" in bus.log("controller")
    bad = subprocess.run([sys.executable, "-m", "services.cli", "impair", *bus.args(), "--drop", "1.5"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--drop: must be >= 0 and <= 1, got 1.5" in bad.stderr and "Traceback" not in bad.stderr
