"""A reboot is named at once (issue 19, part 5): mid-mission, one simulated rover's autopilot
restarts (``lbcs mavsim --reboot-at 1@T``, a power glitch: it comes back disarmed in MANUAL, its
time_boot_ms from zero). The bridge says so (log, LinkHealth.reboots) and the mission ends at
once naming the rover, instead of holding the swarm until its 75 s time limit; with ``lbcs
bridge --rearm-after-reboot`` the bridge re-enters GUIDED, re-arms, and the mission goes on.
Real processes (mission, mavsim, bridge, controller), MAVLink over UDP, Zenoh, wall time."""

from __future__ import annotations

import time

import pytest

from interfaces.messages import LinkHealth, MissionStatus, Pose
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, wait_for
from test_mavlink_mission import mavlink_system, wait_outcome

pytestmark = pytest.mark.integration

MAV_SHORT = ROOT / "scenarios" / "mavlink_short.toml"
REBOOT_AT_S = 18.0   # simulated = wall seconds after mavsim starts: the rovers are driving by then


def _armed_before_reboot(links: Latest, key: str) -> bool:
    seen = [m for k, m, _ in links.snapshot() if k == key]
    return any(m.armed and m.mode == "GUIDED" and m.reboots == 0 for m in seen)


@pytest.mark.timeout(150)
def test_a_rebooted_rover_ends_the_mission_at_once_naming_it(bus):
    scenario = load_scenario(MAV_SHORT)
    links, status = Latest(), Latest()
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    key = bus.keys.link("ugv1")
    with mavlink_system(bus, MAV_SHORT, "--reboot-at", f"1@{REBOOT_AT_S}", links=links):
        wait_for(lambda: (h := links.last(key)) is not None and h.reboots == 1, REBOOT_AT_S + 20,
                 "LinkHealth reboots = 1 for ugv1")
        t_named = time.monotonic()
        assert _armed_before_reboot(links, key), "ugv1 was never driving before its reboot"
        h = links.last(key)
        assert (h.mode, h.armed, h.rearm_after_reboot) == ("MANUAL", False, False)
        outcome = wait_outcome(bus, status, 10)
        t_ended = time.monotonic() - t_named
        print(f"\nreboot named; mission ended {t_ended:.2f} s later: {outcome.state}: {outcome.reason}")
        assert outcome.state == "failed"
        assert "ugv1 rebooted" in outcome.reason and "MANUAL, disarmed" in outcome.reason
        assert "--rearm-after-reboot" in outcome.reason
        t_limit = scenario.live.t_limit_s or scenario.simulation.t_end
        assert outcome.elapsed_s < t_limit - 20   # not the silent wait for the time limit
        assert t_ended < 3.0
        assert "autopilot REBOOTED" in bus.log("bridge")
        # the other rovers were not counted as rebooted
        assert all(links.last(bus.keys.link(v)).reboots == 0 for v in scenario.vehicle_ids if v != "ugv1")


@pytest.mark.timeout(150)
def test_with_rearm_after_reboot_the_bridge_rearms_and_the_mission_goes_on(bus):
    links, status, poses = Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    key = bus.keys.link("ugv1")
    with mavlink_system(bus, MAV_SHORT, "--reboot-at", f"1@{REBOOT_AT_S}",
                        bridge_args=("--rearm-after-reboot",), links=links):
        wait_for(lambda: (h := links.last(key)) is not None and h.reboots == 1, REBOOT_AT_S + 20,
                 "LinkHealth reboots = 1 for ugv1")
        assert _armed_before_reboot(links, key)
        assert links.last(key).rearm_after_reboot
        wait_for(lambda: (h := links.last(key)).armed and h.mode == "GUIDED", 15,
                 "ugv1 back in GUIDED and armed by the bridge")
        n = len(poses.snapshot())
        pk = bus.keys.plant_pose("ugv1")
        wait_for(lambda: any(k == pk and abs(m.v_m_s) > 0.05 for k, m, _ in poses.snapshot()[n:]), 20,
                 "ugv1 driven again")
        st = status.last(bus.keys.mission_status)
        assert st.state == "running", st.reason
        log = bus.log("bridge")
        assert "autopilot REBOOTED" in log and "re-entering GUIDED and re-arming" in log
        assert "ugv1 rebooted" in bus.log("mission") and "the bridge re-arms it" in bus.log("mission")
