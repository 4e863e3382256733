"""Whole missions through MAVLink: ``lbcs mavsim`` (simulated ArduPilot Rovers) and
``lbcs bridge`` in their own processes, real MAVLink 2 over UDP on loopback, real Zenoh, wall
time (1x). Bounded: the short mission takes ~75 s, the rest use scenarios/mavlink_short.toml
(3 UGVs, ~40 s)."""

from __future__ import annotations

import contextlib
import math
import signal
import subprocess
import sys
import time
from typing import Iterator

import pytest

from interfaces.codec import try_decode
from interfaces.keys import Keys
from interfaces.recording import read_messages
from interfaces.messages import Command, ControllerStatus, LinkHealth, MissionStatus, Pose
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, free_port, wait_for
from sim_plant.analysis.metrics import min_separation_from_poses, path_deviation, paths_from_poses
from sim_plant.sampled import simulate_sampled
from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from test_bridge import standstill
from test_mavsim import ack_for, connect, mavsim_process

from livebus import MAV_SHORT, poses_arg  # noqa: F401 (poses_arg: also imported from here)

pytestmark = pytest.mark.integration


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def steering_share(cmds: list[Command], eta: float, phi_max: float, moving: float = 1e-3) -> tuple[float, float]:
    """(share of moving commands, share of ticks with any command) needing atan(eta|w|/|v|) > phi_max."""
    above, total, ticks = 0, 0, {}
    for c in cmds:
        if c.hold or math.hypot(c.v_m_s, 0.5 * eta * c.w_rad_s) <= moving:
            continue
        total += 1
        hit = math.atan2(eta * abs(c.w_rad_s), abs(c.v_m_s)) > phi_max
        above += hit
        ticks[c.tick] = ticks.get(c.tick, False) or hit
    return above / max(total, 1), sum(ticks.values()) / max(len(ticks), 1)


@contextlib.contextmanager
def mavlink_system(bus, scenario_path, *mavsim_args: str, bridge_args: tuple[str, ...] = (),
                   links: Latest | None = None) -> Iterator[dict]:
    """mission (wall time), mavsim, bridge --arm (all vehicles GUIDED and armed), controller."""
    scenario = load_scenario(scenario_path)
    links = links if links is not None else Latest()
    bus.subscribe(bus.keys.link_all, LinkHealth, links)
    bus.spawn("mission", "mission", str(scenario_path), *bus.args())
    with mavsim_process("--vehicles", str(scenario.n), poses_arg(scenario), *mavsim_args) as sim:
        vehicles = [f"{vid}={v['client_url']}@{v['sysid']}" for vid, v in zip(scenario.vehicle_ids, sim["vehicles"])]
        bus.spawn("bridge", "bridge", *bus.args(), "--arm", *bridge_args,
                  *(a for v in vehicles for a in ("--vehicle", v)))
        wait_for(lambda: all((h := links.last(bus.keys.link(vid))) is not None and h.connected and h.armed
                             and h.mode == "GUIDED" for vid in scenario.vehicle_ids), 20,
                 "every vehicle GUIDED and armed")
        bus.spawn("controller", "controller", *bus.args())
        yield sim


def wait_outcome(bus, status: Latest, timeout_s: float) -> MissionStatus:
    key = bus.keys.mission_status
    wait_for(lambda: (m := status.last(key)) is not None and m.state != "running", timeout_s,
             "the mission outcome", interval_s=0.2)
    return status.last(key)


# ---------------------------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------------------------
@pytest.mark.timeout(240)
def test_up_plant_mavlink_completes_the_mission(tmp_path):
    """`lbcs up mavlink_short.toml --plant mavlink --record`: succeeds, exits 0, collision-free,
    and stays close to the offline sampled-data paths (which assume ideal, instant actuation)."""
    rec = tmp_path / "run.mcap"
    prefix = "lbcs/mavup"
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", str(MAV_SHORT), "--plant", "mavlink", "--quiet",
         "--record", str(rec), "--prefix", prefix, "--log-dir", str(tmp_path / "logs"),
         "--listen", f"tcp/127.0.0.1:{free_port()}"],
        cwd=ROOT, capture_output=True, text=True, timeout=220)
    wall = time.monotonic() - t0
    logs = "".join(f"\n--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
                   for p in sorted((tmp_path / "logs").glob("*.log")))
    assert proc.returncode == 0, proc.stdout + proc.stderr + logs
    assert "mission succeeded" in proc.stdout

    scenario = load_scenario(MAV_SHORT)
    keys = Keys(prefix)
    poses = [m for r in read_messages(rec, keys.plant_pose_all) if (m := try_decode(Pose, r.payload).msg)]
    statuses = [m for r in read_messages(rec, keys.mission_status)
                if (m := try_decode(MissionStatus, r.payload).msg)]
    assert len(poses) > 20 * 25 * scenario.n  # ~20 Hz per vehicle for well over 25 s
    final = [s for s in statuses if s.state != "running"]
    assert final and final[0].state == "succeeded" and final[0].collisions == 0
    sep = min_separation_from_poses(poses, scenario.vehicle_ids)
    assert sep > 2.0 * scenario.geometry.r_v, f"separation {sep:.3f} m < 2 r_V"
    ref = simulate_sampled(scenario)
    diff, end = path_deviation(paths_from_poses(poses, scenario.vehicle_ids), ref.poses, scenario.vehicle_ids)
    print(f"\nmission over MAVLink: {final[0].elapsed_s:.1f} s mission time "
          f"({wall:.0f} s wall in all), min separation {sep:.2f} m, path difference from the "
          f"offline ideal {diff:.3f} m (final positions {end:.3f} m)")
    # the simulated rovers have Rover's speed (1 m/s/s) and turn-rate (120 deg/s/s) limits, which
    # the offline ideal lacks: 0.15-0.52 m measured with both (0.14 m with neither). A loaded
    # machine adds what the offline run cannot have, ticks missed and vehicles held on late poses
    # (1.13 m on a CI run): then the bound is what the mission may lose, still collision-free.
    status = [m for r in read_messages(rec, keys.controller_status)
              if (m := try_decode(ControllerStatus, r.payload).msg)]
    assert diff < (2.0 * scenario.geometry.r_v if disturbed(status) else 0.8), (diff, disturbed(status))


def disturbed(statuses: list[ControllerStatus]) -> bool:
    """Whether a live run had what its offline reference cannot: ticks missed, or vehicles held on
    late poses after the start (a loaded machine)."""
    return any(m.missed_ticks > 0 or m.stale for m in statuses[len(statuses) // 20:])


@pytest.mark.timeout(180)
def test_steering_limited_rovers_still_complete(bus):
    """Front-steered limits (no turning in place) in the simulator: the mission still succeeds
    without collision; the path difference from the ideal offline run is printed."""
    scenario = load_scenario(MAV_SHORT)
    poses, cmds, status, ctrl = Latest(), Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.command_all, Command, cmds)
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    bus.subscribe(bus.keys.controller_status, ControllerStatus, ctrl)
    # instant speed changes (ATC_ACCEL_MAX=0): the offline steering-limited plant it is compared
    # with has no acceleration limit (with Rover's 1 m/s/s this mission came to 2.501 m < 2 r_V)
    with mavlink_system(bus, MAV_SHORT, "--steering-limit", "--param", "ATC_ACCEL_MAX=0"):
        outcome = wait_outcome(bus, status, 120)
    assert outcome.state == "succeeded", outcome.reason
    assert outcome.collisions == 0
    ids, g = scenario.vehicle_ids, scenario.geometry
    live_poses = [m for _, m, _ in poses.snapshot()]
    sep = min_separation_from_poses(live_poses, ids)
    assert sep > 2.0 * g.r_v
    live = paths_from_poses(live_poses, ids)
    ideal = simulate_sampled(scenario)
    limited = simulate_sampled(scenario, steering_limit=True, t_end_s=outcome.elapsed_s + 10.0,
                               safety_filter=True)  # as live: the layer on
    diff_ideal, end_ideal = path_deviation(live, ideal.poses, ids)
    diff_limited, _ = path_deviation(live, limited.poses, ids)
    share_cmd, share_tick = steering_share([m for _, m, _ in cmds.snapshot()], g.eta, g.phi_max)
    print(f"\nsteering-limited over MAVLink: succeeded at {outcome.elapsed_s:.1f} s, min separation "
          f"{sep:.2f} m; path difference from the ideal offline run {diff_ideal:.3f} m (final "
          f"{end_ideal:.3f} m), from the steering-limited offline run {diff_limited:.3f} m; "
          f"commands needing > phi_max: {100 * share_cmd:.1f}% of moving commands, "
          f"{100 * share_tick:.1f}% of ticks")
    assert math.isfinite(diff_ideal)
    # the limited run really is limited: at least one vehicle could not turn on the spot
    assert share_cmd > 0.0 and diff_ideal > 0.05
    # and the simulator's limits are the offline plant's: same paths to within half a metre, where
    # the run was timed as modelled (0.66 m on a loaded CI machine)
    statuses = [m for _, m, _ in ctrl.snapshot()]
    assert diff_limited < (2.0 * g.r_v if disturbed(statuses) else 0.5), (diff_limited, disturbed(statuses))


@pytest.mark.timeout(120)
def test_lost_link_is_reported_and_the_controller_holds_the_vehicles(bus):
    """kill -9 the simulator mid-mission: LinkHealth connected=False for every vehicle, and the
    controller sends hold commands (zero v and w) once the poses are stale."""
    scenario = load_scenario(MAV_SHORT)
    ids = scenario.vehicle_ids
    poses, cmds, links, ctrl = Latest(), Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.command_all, Command, cmds)
    bus.subscribe(bus.keys.controller_status, ControllerStatus, ctrl)
    with mavlink_system(bus, MAV_SHORT, bridge_args=("--link-timeout", "1.5"), links=links) as sim:
        wait_for(lambda: all((p := poses.last(bus.keys.plant_pose(v))) is not None and abs(p.v_m_s) > 0.2
                             for v in ids), 20, "every vehicle driving")
        assert all(not m.hold for _, m, _ in cmds.snapshot()[-len(ids):])
        sim["proc"].send_signal(signal.SIGKILL)
        sim["proc"].wait(5)
        t_kill, t_kill_ns = time.monotonic(), time.time_ns()
        wait_for(lambda: all(not links.last(bus.keys.link(v)).connected for v in ids), 6,
                 "LinkHealth connected=False for every vehicle")
        t_lost = time.monotonic() - t_kill
        assert all(links.last(bus.keys.link(v)).heartbeat_age_s > 1.5 for v in ids)
        # no pose after the kill (nothing to publish), so the controller holds everyone
        last_pose_ns = max(m.stamp_ns for _, m, _ in poses.snapshot())
        assert last_pose_ns <= t_kill_ns + 50_000_000
        pose_timeout_ns = round(scenario.live.pose_timeout_s * 1e9)
        wait_for(lambda: any(m.stamp_ns > last_pose_ns + pose_timeout_ns + 500_000_000
                             for _, m, _ in cmds.snapshot()[-len(ids):]), 5, "commands after the timeout")
        late = [m for _, m, _ in cmds.snapshot() if m.stamp_ns > last_pose_ns + pose_timeout_ns + 60_000_000]
        assert {m.vehicle_id for m in late} == set(ids)
        assert all(m.hold and m.v_m_s == 0.0 and m.w_rad_s == 0.0 for m in late), \
            "a vehicle got a motion command after its poses went stale"
        assert set(ctrl.snapshot()[-1][1].stale) == set(ids)
        for name in ("bridge", "controller", "mission"):
            assert bus.procs[name].poll() is None, f"{name} died with the link"
        print(f"\nlink loss: reported {t_lost:.2f} s after kill -9 (link timeout 1.5 s); "
              f"{len(late)} hold commands after the poses went stale")
    assert bus.stop("controller") == 0
    assert bus.stop("bridge") == 0


@pytest.mark.timeout(200)
@pytest.mark.parametrize("outage_s", [2.0, 5.5])  # 5.5: longer than the mission's 5 s lost-vehicle limit
def test_bridge_killed_and_restarted_the_rovers_stop_then_finish(bus, outage_s):
    """kill -9 the bridge mid-mission: each rover stops on its own GUIDED timeout (set to 0.5 s by
    the bridge's --guid-timeout, PARAM_SET at link-up), decelerating at ATC_ACCEL_MAX, so it moves
    little while nobody commands it; a restarted bridge reconnects and the mission completes."""
    scenario = load_scenario(MAV_SHORT)
    ids = scenario.vehicle_ids
    poses, status = Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    with mavlink_system(bus, MAV_SHORT, bridge_args=("--guid-timeout", "0.5")) as sim:
        wait_for(lambda: bus.log("bridge").count("GUID_TIMEOUT = 0.5 s (confirmed") == len(ids), 10,
                 "GUID_TIMEOUT set on every rover")
        wait_for(lambda: all((p := poses.last(bus.keys.plant_pose(v))) is not None and abs(p.v_m_s) > 0.2
                             for v in ids), 20, "every vehicle driving")
        bus.procs["bridge"].send_signal(signal.SIGKILL)
        bus.procs["bridge"].wait(5)
        killed_ns = time.time_ns()
        before = {v: poses.last(bus.keys.plant_pose(v)) for v in ids}
        n_before = len(poses.snapshot())
        time.sleep(outage_s)  # the outage itself: nobody bridges the rovers
        vehicles = [f"{vid}={v['client_url']}@{v['sysid']}" for vid, v in zip(ids, sim["vehicles"])]
        bus.spawn("bridge2", "bridge", *bus.args(), "--arm", *(a for v in vehicles for a in ("--vehicle", v)))
        wait_for(lambda: {m.vehicle_id for _, m, _ in poses.snapshot()[n_before:]} == set(ids), 20,
                 "poses through the restarted bridge")
        first_after = {}
        for _, m, _ in poses.snapshot()[n_before:]:
            first_after.setdefault(m.vehicle_id, m)
        for v in ids:
            moved = math.hypot(first_after[v].x_m - before[v].x_m, first_after[v].y_m - before[v].y_m)
            # at most v_max from the last pose seen to the kill (the last target may be newer than
            # that pose: a busy machine delays poses, not the rover) and over GUID_TIMEOUT, plus
            # the stop from v_max at ATC_ACCEL_MAX (1 m/s/s: v^2 / 2a); never the whole outage
            v_max = scenario.geometry.v_max
            unseen_s = max(0.2, (killed_ns - before[v].stamp_ns) / 1e9)
            assert moved < v_max * (unseen_s + 0.5) + v_max ** 2 / 2.0, \
                f"{v} moved {moved:.2f} m without a bridge (its last pose seen {unseen_s:.2f} s before the kill)"
        outcome = wait_outcome(bus, status, 120)
        assert outcome.state == "succeeded", outcome.reason


@pytest.mark.timeout(150)
def test_manual_mid_mission_is_in_link_health_and_the_bridge_holds(bus):
    """A pilot (a second MAVLink client on the rover's link, as an RC mode switch would) sets
    MANUAL on one rover mid-mission: its LinkHealth says MANUAL within a heartbeat, the bridge
    sends only zero targets to it (its poses, which carry what it measures, come to v = w = 0),
    and the rover stays put. Back in GUIDED,
    the bridge forwards the controller's commands again. (The mission-level hold is the
    mission's and controller's part.)"""
    scenario = load_scenario(MAV_SHORT)
    ids = scenario.vehicle_ids
    poses, links = Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    with mavlink_system(bus, MAV_SHORT, links=links) as sim:
        vid, v0 = ids[0], sim["vehicles"][0]
        pk, lk = bus.keys.plant_pose(vid), bus.keys.link(vid)
        wait_for(lambda: (p := poses.last(pk)) is not None and abs(p.v_m_s) > 0.2, 20, f"{vid} driving")
        pilot = connect(v0["client_url"], v0["sysid"], heartbeat_hz=None)
        try:
            mv.set_mode_command(pilot, v0["sysid"], mv.MANUAL)
            assert ack_for(pilot, mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
            wait_for(lambda: links.last(lk).mode == "MANUAL" and links.last(lk).connected
                     and links.last(lk).armed, 5, "LinkHealth: MANUAL")
            # the poses carry what the rover measures: it slows down (ATC_DECEL_MAX) to a stop
            wait_for(lambda: poses.last(pk).v_m_s == 0.0 and poses.last(pk).w_rad_s == 0.0, 5,
                     f"{vid} measured at rest in MANUAL")
            # MANUAL without RC input: the rover comes to rest and stays there
            wait_for(lambda: standstill(poses, pk), 8, f"{vid} at rest in MANUAL")
            assert "sending zero targets (mode MANUAL)" in bus.log("bridge")
            mv.set_mode_command(pilot, v0["sysid"], mv.GUIDED)
            assert ack_for(pilot, mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
            wait_for(lambda: links.last(lk).mode == "GUIDED", 5, "LinkHealth: GUIDED again")
            wait_for(lambda: poses.last(pk).v_m_s != 0.0 or poses.last(pk).w_rad_s != 0.0, 10,
                     "the controller's commands forwarded again")
        finally:
            pilot.close()
        for name in ("bridge", "controller", "mission"):
            assert bus.procs[name].poll() is None, f"{name} died"
    assert bus.stop("controller") == 0
    assert bus.stop("bridge") == 0


@pytest.mark.timeout(240)
def test_up_drives_vehicles_already_running_elsewhere(tmp_path):
    """`lbcs up --plant mavlink --vehicle ID=URL@SYSID ...` with rovers that run elsewhere (here
    an `lbcs mavsim` the test starts, over TCP, standing in for SITL): the launcher starts no
    simulator, the bridge sets GUID_TIMEOUT (--guid-timeout), and the mission succeeds."""
    scenario = load_scenario(MAV_SHORT)
    logs = tmp_path / "logs"
    with mavsim_process("--vehicles", str(scenario.n), "--transport", "tcp", poses_arg(scenario)) as sim:
        vehicles = [a for vid, v in zip(scenario.vehicle_ids, sim["vehicles"])
                    for a in ("--vehicle", f"{vid}={v['client_url']}@{v['sysid']}")]
        proc = subprocess.run(
            [sys.executable, "-m", "services.cli", "up", str(MAV_SHORT), "--plant", "mavlink", "--quiet",
             "--prefix", "lbcs/mavext", "--log-dir", str(logs), "--guid-timeout", "0.5", *vehicles,
             "--listen", f"tcp/127.0.0.1:{free_port()}"],
            cwd=ROOT, capture_output=True, text=True, timeout=220)
        text = "".join(f"\n--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(logs.glob("*.log")))
        assert proc.returncode == 0, proc.stdout + proc.stderr + text
        assert "mission succeeded" in proc.stdout
        assert not (logs / "mavsim.log").exists(), "the launcher started a simulator of its own"
        assert (logs / "bridge.log").read_text().count("GUID_TIMEOUT = 0.5 s (confirmed") == scenario.n
        assert sim["proc"].poll() is None
    # a scenario vehicle without --vehicle is refused before anything starts
    bad = subprocess.run([sys.executable, "-m", "services.cli", "up", str(MAV_SHORT), "--plant", "mavlink",
                          "--log-dir", str(tmp_path / "bad"), "--vehicle", "ugv0=tcp:127.0.0.1:9@1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--vehicle must name every scenario vehicle" in bad.stderr
