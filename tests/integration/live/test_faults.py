"""Faults with real processes: kill -9 and restart of each service, a router restarted under a
running system, a vehicle that stops reporting. In each: no vehicle moves on stale commands
beyond the timeout, no collision, the mission completes or ends with a clear reason, and the
recording stays readable."""

from __future__ import annotations

import math
import random
import signal
import zlib

import pytest

from interfaces.recording import read_messages
from interfaces.messages import Command, MissionStatus, Pose
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, free_port, subscribe_vehicles, wait_for
from livebus import assert_no_motion_on_stale_commands  # noqa: F401 (used here and by test_security)

pytestmark = pytest.mark.integration

SHORT = str(ROOT / "scenarios" / "short_mission.toml")
SCN = load_scenario(SHORT)


def observe(bus):
    poses, cmds, status = Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.command_all, Command, cmds)
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    return poses, cmds, status


def last_status(bus, status):
    return status.last(bus.keys.mission_status)


def wait_random_point(bus, status, request, lo_s=5.0, hi_s=45.0) -> float:
    """Wait until a random mission time (seeded by the test's name, printed for a re-run)."""
    seed = zlib.crc32(request.node.nodeid.encode())
    t = random.Random(seed).uniform(lo_s, hi_s)
    print(f"\nfault injected at mission time {t:.2f} s (seed {seed})")
    wait_for(lambda: (s := last_status(bus, status)) is not None and s.elapsed_s >= t, 90,
             f"mission time {t:.1f} s")
    return t


def wait_outcome(bus, status, timeout_s=120) -> MissionStatus:
    wait_for(lambda: (s := last_status(bus, status)) is not None and s.state != "running", timeout_s,
             "the mission outcome")
    return last_status(bus, status)


def kill9(bus, name):
    bus.procs[name].send_signal(signal.SIGKILL)
    bus.procs[name].wait(10)


def start(bus, recorder_path=None, client_of=None, speedup="5", alive=None):
    """Recorder (optional), mission, plant and controller; ``alive(name)`` tells when one is up
    (default: the bus sees its liveliness token)."""
    common = [*bus.args(), "--sim-time"] if client_of is None else \
        ["--mode", "client", "--connect", client_of, "--prefix", bus.keys.prefix, "--sim-time"]
    steps = [("recorder", ["record", "--out", str(recorder_path)])] if recorder_path else []
    steps += [("mission", ["mission", SHORT]), ("plant", ["plant", "--speedup", speedup, "--start-paused"]),
              ("controller", ["controller"])]
    for name, argv in steps:
        bus.spawn(name, argv[0], *argv[1:], *common, wait=alive is None)
        if alive is not None:
            wait_for(lambda n=name: alive(n), 60, f"{name} to come up through the router")
    return common


def test_plant_killed_and_restarted_resumes_where_the_vehicles_were(bus, tmp_path, request):
    poses, cmds, status = observe(bus)
    common = start(bus, tmp_path / "s.mcap")
    wait_random_point(bus, status, request)
    kill9(bus, "plant")
    before = {vid: max((m for _, m, _ in poses.snapshot() if m.vehicle_id == vid), key=lambda m: m.stamp_ns)
              for vid in SCN.vehicle_ids}
    wait_for(lambda: "plant lost" in last_status(bus, status).reason, 10, "the mission to see the plant gone")
    n_before = len(poses.snapshot())
    bus.spawn("plant2", "plant", *common, "--speedup", "5")
    wait_for(lambda: len(poses.snapshot()) > n_before + 8, 30, "poses from the restarted plant")
    after = {}
    for _, m, _ in poses.snapshot()[n_before:]:
        after.setdefault(m.vehicle_id, m)
    for vid in SCN.vehicle_ids:
        jump = math.hypot(after[vid].x_m - before[vid].x_m, after[vid].y_m - before[vid].y_m)
        assert jump < 0.05, f"{vid} jumped {jump:.3f} m across the plant restart"
        assert after[vid].stamp_ns >= before[vid].stamp_ns, "simulated time went back"
    outcome = wait_outcome(bus, status)
    assert outcome.state == "succeeded", outcome.reason
    assert outcome.collisions == 0
    assert_no_motion_on_stale_commands(poses, cmds)
    assert bus.stop("recorder") == 0
    recorded = list(read_messages(tmp_path / "s.mcap"))
    assert len(recorded) > 1000


def test_mission_killed_and_restarted_carries_on_the_same_mission(bus, request):
    """The mission is off the control path (no impairments): the swarm keeps going while it is
    down, and a restarted mission service resumes supervising the same mission."""
    poses, cmds, status = observe(bus)
    common = start(bus)
    wait_random_point(bus, status, request)
    first_id = last_status(bus, status).mission_id
    kill9(bus, "mission")
    n0 = len(cmds.snapshot())
    wait_for(lambda: len(cmds.snapshot()) > n0 + 4 * 40, 20, "commands while the mission is down")
    assert not any(c.hold for _, c, _ in cmds.snapshot()[n0:]), "the controller stopped without the mission"
    bus.spawn("mission2", "mission", SHORT, *common)
    outcome = wait_outcome(bus, status)
    assert outcome.state == "succeeded", outcome.reason
    assert outcome.mission_id == first_id
    assert_no_motion_on_stale_commands(poses, cmds)


def test_impaired_mission_killed_holds_the_vehicles_until_it_is_back(bus, request):
    """With pose impairments on, the controller reads the mission's relay: killing the mission
    starves it, every vehicle is held (and stops), and the restarted mission finishes."""
    poses, cmds, status = observe(bus)
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", SHORT, *common, "--drop", "0.05")
    bus.spawn("plant", "plant", *common, "--speedup", "5", "--start-paused")
    bus.spawn("controller", "controller", *common)
    wait_random_point(bus, status, request)
    kill9(bus, "mission")
    n0 = len(cmds.snapshot())
    wait_for(lambda: sum(c.hold for _, c, _ in cmds.snapshot()[n0:]) >= 4 * 5, 20, "hold commands")
    bus.spawn("mission2", "mission", SHORT, *common, "--drop", "0.05")
    outcome = wait_outcome(bus, status)
    assert outcome.state == "succeeded", outcome.reason
    assert_no_motion_on_stale_commands(poses, cmds)


def test_a_vehicle_that_stops_reporting_ends_the_mission_with_a_reason(bus):
    poses, cmds, status = observe(bus)
    common = [*bus.args(), "--sim-time"]
    bus.spawn("mission", "mission", SHORT, *common)
    bus.spawn("plant", "plant", *common, "--speedup", "5", "--start-paused", "--silence", "ugv2@10")
    bus.spawn("controller", "controller", *common)
    outcome = wait_outcome(bus, status, 60)
    assert outcome.state == "failed" and "ugv2 stopped reporting" in outcome.reason, outcome.reason
    held = [c for _, c, _ in cmds.snapshot() if c.vehicle_id == "ugv2" and c.stamp_ns > 11e9]
    assert held and all(c.hold and c.v_m_s == 0.0 for c in held)
    assert_no_motion_on_stale_commands(poses, cmds)


def test_router_restarted_under_a_running_system(bus, tmp_path):
    port = free_port()
    router_ep = f"tcp/127.0.0.1:{port}"
    bus.spawn("router", "router", "--listen", router_ep, wait=False)
    wait_for(lambda: b"router" in (tmp_path / "router.log").read_bytes(), 30, "the router")
    # The test's own session joins the routed network too, to observe it.
    from interfaces.session import SessionConfig, open_session, subscribe_typed
    from interfaces.codec import RejectCounter
    obs = open_session(SessionConfig(mode="client", connect=(router_ep,)))
    try:
        status, poses, cmds = Latest(), Latest(), Latest()
        up: set[str] = set()
        tokens = obs.liveliness().declare_subscriber(
            bus.keys.alive_all, lambda s: up.add(str(s.key_expr).split("/")[-2]), history=True)
        subs = [tokens, subscribe_typed(obs, bus.keys.mission_status, MissionStatus, status, RejectCounter()),
                *subscribe_vehicles(obs, bus.keys, bus.keys.plant_pose_all, Pose, poses, RejectCounter()),
                *subscribe_vehicles(obs, bus.keys, bus.keys.command_all, Command, cmds, RejectCounter())]
        start(bus, tmp_path / "r.mcap", client_of=router_ep, speedup="3", alive=lambda n: n in up)
        wait_for(lambda: (s := status.last(bus.keys.mission_status)) is not None and s.elapsed_s > 10, 60,
                 "the mission under way")
        kill9(bus, "router")
        bus.spawn("router2", "router", "--listen", router_ep, wait=False)
        wait_for(lambda: (s := status.last(bus.keys.mission_status)) is not None and s.state != "running",
                 150, "the mission outcome after the router restart")
        outcome = status.last(bus.keys.mission_status)
        assert outcome.state == "succeeded", outcome.reason
        assert_no_motion_on_stale_commands(poses, cmds)
        assert bus.stop("recorder") == 0
        assert len(list(read_messages(tmp_path / "r.mcap"))) > 1000
        for s in subs:
            s.undeclare()
    finally:
        obs.close()
