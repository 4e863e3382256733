"""services.mavlink.reboot_watch: when a reboot in LinkHealth ends the mission."""

from __future__ import annotations

from interfaces.messages import LinkHealth
from services.mavlink.reboot_watch import RebootWatch


def link(vid: str, reboots: int, mode: str = "GUIDED", armed: bool = True, rearm: bool = False) -> LinkHealth:
    return LinkHealth(seq=0, stamp_ns=1, vehicle_id=vid, connected=True, heartbeat_age_s=0.1, mode=mode,
                      armed=armed, system_id=1, guid_timeout_s=0.5, pose_time="timesync",
                      timesync_rtt_s=0.001, reboots=reboots, rearm_after_reboot=rearm)


def test_a_reboot_ends_the_mission_naming_the_vehicle_and_its_state():
    w = RebootWatch()
    assert w.update(link("ugv0", 0)) is None and w.update(link("ugv1", 0)) is None
    reason = w.update(link("ugv1", 1, "MANUAL", False))
    assert reason == ("vehicle ugv1 rebooted: its autopilot came back MANUAL, disarmed "
                      "(the bridge re-arms only with --rearm-after-reboot)")
    assert w.reason == reason
    assert w.update(link("ugv0", 1, "MANUAL", False)) is None   # the first reason stays
    assert w.reason == reason


def test_reboots_before_the_mission_saw_the_vehicle_do_not_count():
    w = RebootWatch()
    assert w.update(link("ugv0", 2)) is None
    assert w.update(link("ugv0", 2)) is None and w.reason is None


def test_a_bridge_that_rearms_lets_the_mission_go_on():
    w = RebootWatch()
    w.update(link("ugv0", 0, rearm=True))
    assert w.update(link("ugv0", 1, "MANUAL", False, rearm=True)) is None
    assert w.reason is None and w.notes == ["ugv0 rebooted (back MANUAL, disarmed); the bridge re-arms it"]


def test_a_restarted_bridge_counts_from_zero_and_its_reboots_still_count():
    w = RebootWatch()
    w.update(link("ugv0", 1))
    w.update(link("ugv0", 0))            # bridge restarted
    assert w.update(link("ugv0", 1, "MANUAL", False)) is not None
