"""True pose age over MAVLink (issue 19, part 3): ``lbcs mavsim --link-delay-ms D`` delays every
packet D ms each way; the bridge stamps each pose with the autopilot's ``time_boot_ms`` mapped
by TIMESYNC, so the controller's pose age (ControllerStatus.pose_age_ns) is D plus the
telemetry phase, not the few ms of a stamp at receipt; a delay beyond the mission's
``live.pose_timeout_s`` (0.5 s) holds the swarm. Real processes, MAVLink over UDP, Zenoh."""

from __future__ import annotations

import statistics

import pytest

from interfaces.messages import Command, ControllerStatus, LinkHealth
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, wait_for
from test_mavlink_mission import mavlink_system

pytestmark = pytest.mark.integration

MAV_SHORT = ROOT / "scenarios" / "mavlink_short.toml"


@pytest.mark.timeout(150)
@pytest.mark.parametrize("delay_ms, held", [(200, False), (500, True)])
def test_pose_age_is_the_link_delay_and_a_slow_link_holds_the_swarm(bus, delay_ms, held):
    scenario = load_scenario(MAV_SHORT)
    ids = scenario.vehicle_ids
    status, links, cmds = Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.controller_status, ControllerStatus, status)
    bus.subscribe(bus.keys.command_all, Command, cmds)
    with mavlink_system(bus, MAV_SHORT, "--link-delay-ms", str(delay_ms), links=links):
        wait_for(lambda: all((h := links.last(bus.keys.link(v))) is not None and h.pose_time == "timesync"
                             for v in ids), 20, "every vehicle's poses stamped by TIMESYNC")
        for v in ids:
            rtt = links.last(bus.keys.link(v)).timesync_rtt_s
            # twice the delay, plus what a loaded machine adds to the best exchange so far
            assert 2 * delay_ms * 1e-3 - 0.005 <= rtt <= 2 * delay_ms * 1e-3 + 0.25, f"{v}: TIMESYNC round trip {rtt:.3f} s"
        n0 = len(status.snapshot())
        wait_for(lambda: len(status.snapshot()) > n0 + 60, 30, "3 s of controller ticks")
        ticks = [m for _, m, _ in status.snapshot()[n0 + 20:]]
        ages_ms = [a * 1e-6 for m in ticks for a in m.pose_age_ns if a >= 0]
        median = statistics.median(ages_ms)
        print(f"\nlink delay {delay_ms} ms each way: controller pose age median {median:.0f} ms "
              f"(min {min(ages_ms):.0f}, max {max(ages_ms):.0f}); TIMESYNC round trips "
              + ", ".join(f"{links.last(bus.keys.link(v)).timesync_rtt_s * 1e3:.0f} ms" for v in ids))
        trace = [(m.tick, [round(a * 1e-6) for a in m.pose_age_ns]) for m in ticks[::10]]
        # the delay, plus up to a telemetry period (20 Hz), a tick and a loaded machine's lag;
        # never the few ms of a stamp at receipt
        assert delay_ms - 5 <= median <= delay_ms + 150, f"pose ages (tick, ms): {trace}"
        assert min(ages_ms) >= delay_ms - 10
        last = ticks[-1]
        late = [m for _, m, _ in cmds.snapshot()[-3 * len(ids):]]
        if held:
            assert set(last.stale) == set(ids), "a 500 ms-old pose is past the 0.5 s pose timeout"
            assert all(m.hold and m.v_m_s == 0.0 for m in late)
        else:
            assert not last.stale
            assert any(not m.hold and abs(m.v_m_s) > 0.05 for m in late)
            # the rovers get their targets the link's delay later: the layer's lag includes it
            lags = [float(line.rsplit("assumes a lag of ", 1)[1].split()[0])
                    for line in (bus.log_dir / "controller.log").read_text().splitlines()
                    if "assumes a lag of" in line]
            wanted = scenario.safety.lag_s + delay_ms * 1e-3
            print(f"the layer's lag, as raised: {lags} s")
            # its poses' arrival carries the hop to the controller and a loaded machine's delays too
            # (a loaded run saw a spike to the cap, lowered again within 2 s): once near the delay,
            # never beyond the pose timeout's worth
            cap = scenario.safety.lag_s + scenario.live.pose_timeout_s
            assert any(wanted - 0.01 <= lag <= wanted + 0.25 for lag in lags), f"the layer's lag: {lags}"
            assert all(wanted - 0.01 <= lag <= cap + 1e-9 for lag in lags), f"the layer's lag: {lags}"
