"""Under ``--sim-time`` the system clock is the simulated one (issue 19): ``lbcs bridge
--sim-time`` maps each autopilot's time_boot_ms to the plant's Clock by TIMESYNC, so pose stamps
are simulated ns and a pose's age in that clock is its true age. Here the test publishes the
Clock (1x, starting at 0, 100 Hz steps, as a simulating plant does) and ``lbcs mavsim`` runs at
1x with a 150 ms link delay each way. Real processes, MAVLink over UDP, Zenoh."""

from __future__ import annotations

import threading
import time

import pytest

from interfaces.messages import Clock, LinkHealth, Pose
from livebus import Latest, vehicles_scenario, wait_for
from test_mavsim import mavsim_process

pytestmark = pytest.mark.integration

DELAY_MS = 150


@pytest.mark.timeout(90)
def test_bridge_under_sim_time_stamps_poses_in_the_simulated_clock(bus):
    clock_pub = bus.publisher(bus.keys.clock, Clock)
    # A Clock is followed only from a live plant that names itself (issue 20): this test is that plant.
    plant_token = bus.session.liveliness().declare_token(bus.keys.alive("plant", "test-clock"))
    t0, wall0_ns = time.monotonic(), time.time_ns()
    stop = threading.Event()

    def sim_now_ns() -> int:
        return int((time.monotonic() - t0) * 1e9) // 10_000_000 * 10_000_000   # 10 ms steps

    def tick() -> None:
        while not stop.wait(0.01):
            clock_pub.put(Clock(seq=0, stamp_ns=sim_now_ns(), speedup=1.0, paused=False, instance="test-clock"))

    ticker = threading.Thread(target=tick, daemon=True)
    ticker.start()
    poses, links = Latest(), Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    bus.subscribe(bus.keys.link_all, LinkHealth, links)
    lk = bus.keys.link("ugv0")
    try:
        with mavsim_process("--link-delay-ms", str(DELAY_MS)) as sim:
            url = sim["vehicles"][0]["client_url"]
            bus.spawn("bridge", "bridge", *bus.args(), "--sim-time",
                      "--scenario", vehicles_scenario(bus.log_dir, ["ugv0"]), "--vehicle", f"ugv0={url}@1")
            wait_for(lambda: (h := links.last(lk)) is not None and h.pose_time == "timesync", 20,
                     "poses stamped by TIMESYNC in the simulated clock")
            n = len(poses.snapshot())
            wait_for(lambda: len(poses.snapshot()) > n + 20, 10, "poses")
            # each pose's age when it arrived here: simulated time at receipt minus its stamp
            ages_ms = [((rx_ns - wall0_ns) - m.stamp_ns) * 1e-6 for _, m, rx_ns in poses.snapshot()[n:]]
            h = links.last(lk)
            print(f"\n--sim-time, {DELAY_MS} ms each way: poses {min(ages_ms):.0f}-{max(ages_ms):.0f} ms old "
                  f"(simulated clock) on arrival; TIMESYNC round trip {h.timesync_rtt_s * 1e3:.0f} ms; "
                  f"link stamped at {h.stamp_ns * 1e-9:.1f} s simulated")
            # stamps are simulated ns (seconds since the Clock started, not 1.7e9 s of wall time) ...
            assert all(0 < m.stamp_ns < 600e9 for _, m, _ in poses.snapshot()[n:])
            assert 0 < h.stamp_ns < 600e9
            # ... and carry the link delay (within the 10 ms clock steps and a loaded machine's lag)
            assert DELAY_MS - 20 <= sorted(ages_ms)[len(ages_ms) // 2] <= DELAY_MS + 60
            assert h.timesync_rtt_s == pytest.approx(2 * DELAY_MS * 1e-3, abs=0.12)
            assert bus.stop("bridge") == 0
    finally:
        stop.set()
        ticker.join(2)
        plant_token.undeclare()
