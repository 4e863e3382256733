"""MAVLink 2 signing end to end: lbcs mavsim --signing-key K, lbcs bridge --signing-key K or
another key, Zenoh commands in, rover motion out.

With the simulator's key the bridge's commands are accepted (GUIDED, armed, the rover drives).
With another key nothing the bridge sends is accepted: the rover stays disarmed and at rest (seen
by an independent ground station holding the right key), the bridge never sees a valid heartbeat
(its LinkHealth says disconnected, no poses), and the simulator counts the rejected packets.
"""

from __future__ import annotations

import time

import pytest

from interfaces import mavlink as mv
from interfaces.messages import LinkHealth, Pose
from livebus import Latest, vehicles_scenario, wait_for
from test_bridge import CommandStream
from test_mavsim import KEY, WRONG_KEY, connect, current_heartbeat, latest, mavsim_process

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]


def rejected_count(stderr: str) -> int:
    """From mavsim's exit line '... N messages received, M rejected (signature)'."""
    return int(stderr.rsplit(" rejected (signature)", 1)[0].rsplit(" ", 1)[1])


def start_bridge(bus, url: str, key: str) -> None:
    bus.spawn("bridge", "bridge", *bus.args(), "--scenario", vehicles_scenario(bus.log_dir, ["ugv0"]),
              "--vehicle", f"ugv0={url}", "--arm",
              "--signing-key", key, "--command-timeout", "0.5", "--link-timeout", "1.5", "--rate-hz", "20")


def test_signed_bridge_drives_the_signed_rover(bus):
    poses, links = Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.link_all, LinkHealth, links)
    pk, lk = bus.keys.plant_pose("ugv0"), bus.keys.link("ugv0")
    with mavsim_process("--transport", "tcp", "--signing-key", KEY, "--poses", "0,0,1.5707963") as sim:
        start_bridge(bus, sim["vehicles"][0]["client_url"], KEY)
        wait_for(lambda: (m := links.last(lk)) is not None and m.connected and m.armed and m.mode == "GUIDED",
                 15, "ugv0 GUIDED and armed over the signed link")
        wait_for(lambda: poses.last(pk) is not None, 10, "a pose")
        start = poses.last(pk)
        assert (start.x_m, start.y_m) == pytest.approx((0.0, 0.0), abs=1e-5)
        stream = CommandStream(bus, "ugv0").start(1.0, 0.0)
        try:
            wait_for(lambda: poses.last(pk).y_m > 1.0, 10, "ugv0 to drive north on signed commands")
        finally:
            stream.stop()
        assert bus.stop("bridge") == 0
    assert sim["signing"] is True
    assert rejected_count(sim["stderr"]) == 0, sim["stderr"]


def test_bridge_with_the_wrong_key_cannot_move_the_rover(bus):
    poses, links = Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.link_all, LinkHealth, links)
    pk, lk = bus.keys.plant_pose("ugv0"), bus.keys.link("ugv0")
    with mavsim_process("--transport", "tcp", "--signing-key", KEY, "--poses", "0,0,1.5707963") as sim:
        url = sim["vehicles"][0]["client_url"]
        start_bridge(bus, url, WRONG_KEY)
        stream = CommandStream(bus, "ugv0").start(1.0, 0.0)
        try:
            # The bridge keeps trying for a while (its GCS heartbeats, signed with its key).
            wait_for(lambda: links.last(lk) is not None, 10, "the bridge's link report")
            # ... for 4 more of its 1 Hz link reports, all the while sending wrongly signed commands
            reports = len(links.snapshot())
            wait_for(lambda: len(links.snapshot()) >= reports + 4, 30, "4 more link reports")
            # An independent ground station with the right key sees a rover that obeyed nothing.
            gcs = connect(url, 1, key=KEY)
            try:
                hb = current_heartbeat(gcs, 1)
                assert not mv.is_armed(hb.base_mode), "a wrongly signed arm was accepted"
                assert hb.custom_mode != mv.GUIDED, "a wrongly signed mode change was accepted"
                pos = latest(gcs, "LOCAL_POSITION_NED", timeout=3.0)
                assert pos is not None
                assert (pos.x, pos.y, pos.vx, pos.vy) == pytest.approx((0.0, 0.0, 0.0, 0.0), abs=1e-6)
            finally:
                gcs.close()
        finally:
            stream.stop()
        # The bridge, for its part, never accepted the rover's (differently signed) packets.
        link = links.last(lk)
        assert not link.connected and not link.armed, link
        assert poses.last(pk) is None
        assert bus.stop("bridge") == 0
    # Never having seen a valid heartbeat, the bridge sends only its 1 Hz GCS heartbeats (it sets
    # GUIDED, arms and sends targets only after the vehicle's first heartbeat): all rejected.
    assert rejected_count(sim["stderr"]) >= 3, sim["stderr"]
