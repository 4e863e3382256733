"""services.mavlink.bridge between lbcs mavsim (its own process, MAVLink on loopback) and Zenoh
(loopback peer, explicit tcp/127.0.0.1 endpoint, multicast scouting off)."""

from __future__ import annotations

import math
import signal
import threading
import time

import pytest

from interfaces.messages import Command, LinkHealth, Pose
from livebus import Latest, vehicles_scenario, wait_for
from test_mavsim import mavsim_process

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]


class CommandStream:
    """Publishes one Command for a vehicle at 20 Hz from a thread until stopped."""

    def __init__(self, bus, vid: str) -> None:
        self.pub = bus.publisher(bus.keys.command(vid), Command)
        self.vid = vid
        self.v = self.w = 0.0
        self.last_sent = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self, v: float, w: float) -> "CommandStream":
        self.v, self.w = v, w
        self._thread.start()
        return self

    def _run(self) -> None:
        tick = 0
        while not self._stop.wait(0.05):
            self.pub.put(Command(vehicle_id=self.vid, seq=self.pub.next_seq(), stamp_ns=time.time_ns(),
                                 v_m_s=self.v, w_rad_s=self.w, vx_m_s=0.0, vy_m_s=0.0, pose_seq=-1,
                                 pose_stamp_ns=-1, tick=tick, hold=False))
            self.last_sent = time.monotonic()
            tick += 1

    def stop(self) -> float:
        self._stop.set()
        self._thread.join(2.0)
        self.pub.close()
        return self.last_sent


def standstill(poses: Latest, key: str, n: int = 4) -> bool:
    """The vehicle's position unchanged over the next n poses (waits for them, <= 3 s)."""
    a = poses.last(key)
    try:
        wait_for(lambda: poses.last(key).seq >= a.seq + n, 3, "more poses")
    except AssertionError:
        return False
    b = poses.last(key)
    return abs(b.x_m - a.x_m) < 1e-9 and abs(b.y_m - a.y_m) < 1e-9


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_bridge_poses_commands_silence_link_loss(bus, transport):
    poses, links = Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.link_all, LinkHealth, links)
    k0, k1 = bus.keys.plant_pose("ugv0"), bus.keys.plant_pose("ugv1")
    l0, l1 = bus.keys.link("ugv0"), bus.keys.link("ugv1")
    with mavsim_process("--vehicles", "2", "--transport", transport,
                        "--poses", f"0,0,{math.pi / 2};5,-2,0") as sim:
        u0, u1 = (v["client_url"] for v in sim["vehicles"])
        bus.spawn("bridge", "bridge", *bus.args(), "--scenario", vehicles_scenario(bus.log_dir, ["ugv0", "ugv1"]),
                  "--vehicle", f"ugv0={u0}", "--vehicle", f"ugv1={u1}",
                  "--arm", "--command-timeout", "0.5", "--link-timeout", "1.5", "--rate-hz", "20")

        # poses in ENU: ugv0 at the origin facing north, ugv1 at (5, -2) facing east
        wait_for(lambda: poses.last(k0) is not None and poses.last(k1) is not None, 15, "poses of both")
        p0, p1 = poses.last(k0), poses.last(k1)
        assert (p0.x_m, p0.y_m, p0.theta_rad) == pytest.approx((0.0, 0.0, math.pi / 2), abs=1e-5)
        assert (p1.x_m, p1.y_m, p1.theta_rad) == pytest.approx((5.0, -2.0, 0.0), abs=1e-5)
        wait_for(lambda: all((m := links.last(k)) is not None and m.connected and m.armed and m.mode == "GUIDED"
                             for k in (l0, l1)), 15, "both vehicles GUIDED and armed")
        assert {links.last(l0).system_id, links.last(l1).system_id} == {1, 2}

        # forward 1 m/s: ugv0 (facing north) moves north; ugv1 does not move
        stream = CommandStream(bus, "ugv0").start(1.0, 0.0)
        wait_for(lambda: poses.last(k0).y_m > 1.0, 10, "ugv0 to drive north")
        p = poses.last(k0)
        assert abs(p.x_m) < 0.01 and p.v_m_s == pytest.approx(1.0)
        assert (poses.last(k1).x_m, poses.last(k1).y_m) == pytest.approx((5.0, -2.0), abs=1e-6)
        # turn left (CCW in ENU): theta grows past pi/2
        stream.w = 0.5
        wait_for(lambda: poses.last(k0).theta_rad > math.pi / 2 + 0.3, 10, "ugv0 to turn left")
        assert poses.last(k0).x_m < 0.0   # a left turn from north heads west

        # reverse: the pose's speed is the rover's measured one (velocity on the heading), negative
        stream.v, stream.w = -0.5, 0.0
        # (it ramps through zero at ATC_ACCEL_MAX, 1 m/s/s, to the -0.5 m/s asked, never beyond)
        wait_for(lambda: poses.last(k0).v_m_s < -0.499, 5, "ugv0 measured reversing at 0.5 m/s")
        assert poses.last(k0).v_m_s == pytest.approx(-0.5, abs=1e-3)

        # silence: the bridge stops the rover after its 0.5 s command timeout (not GUID_TIMEOUT 3 s)
        last = stream.stop()
        wait_for(lambda: poses.last(k0).v_m_s == 0.0, 3, "the rover measured at rest (zero targets)")
        # the rover decelerates (ATC_ACCEL_MAX, 1 m/s/s) and then stays put
        wait_for(lambda: standstill(poses, k0), 8, "ugv0 to come to a standstill")

        # the simulator dies: the bridge reports the links lost
        proc = sim["proc"]
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        wait_for(lambda: not links.last(l0).connected and not links.last(l1).connected, 6,
                 "link lost on both vehicles")
        if transport == "udp":  # no heartbeat for --link-timeout
            assert links.last(l0).heartbeat_age_s > 1.5
        else:  # TCP: the closed connection is reported at once, not after the timeout
            assert links.last(l0).heartbeat_age_s < 1.5 + 1.0
        assert bus.procs["bridge"].poll() is None
    assert bus.stop("bridge") == 0
