"""sim_plant.mavsim (no sockets): TIMESYNC answered as ArduPilot's GCS_MAVLINK::handle_timesync,
and reboots (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN as handle_preflight_reboot, and the scheduled
power glitch behind ``lbcs mavsim --reboot-at``)."""

from __future__ import annotations

import pytest

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from interfaces.mavlink_time import TimeSync
from sim_plant.mavsim import REBOOT_S, MavSwarm


def _msg(m):
    m._header = mavlink.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
    return m


def _command(cmd: int, *p: float):
    p = list(p) + [0.0] * (7 - len(p))
    return _msg(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))


def _sent(sim: MavSwarm, mtype: str) -> list:
    return [o.msg for o in sim.drain() if o.msg.get_type() == mtype]


def _ack(sim: MavSwarm, cmd: int) -> int:
    return next(m.result for m in _sent(sim, "COMMAND_ACK") if m.command == cmd)


def guided_armed(sim: MavSwarm) -> None:
    sim.handle(0, _command(mavlink.MAV_CMD_DO_SET_MODE, 1, mv.GUIDED))
    sim.handle(0, _command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    sim.drain()


def test_timesync_is_answered_with_the_boot_clock_at_receipt():
    sim = MavSwarm(1)
    sim.advance(12.0)
    sim.drain()
    sim.handle(0, _msg(mavlink.MAVLink_timesync_message(0, 987654321)), t_rx=12.0034)
    (reply,) = _sent(sim, "TIMESYNC")
    assert reply.ts1 == 987654321
    assert reply.tc1 == 12_003_400_000                    # ns since boot, when it arrived
    # a reply to someone's request (tc1 != 0) is not answered
    sim.handle(0, _msg(mavlink.MAVLink_timesync_message(5, 6)))
    assert _sent(sim, "TIMESYNC") == []


def test_an_estimator_fed_by_mavsim_maps_time_boot_ms_to_the_system_clock():
    """The bridge's estimator against mavsim's answers: system clock = sim time + 1000 s, no
    delay; a LOCAL_POSITION_NED stamped by time_boot_ms maps back to when it was made."""
    sim, ts = MavSwarm(1, telemetry_hz=20.0), TimeSync()
    offset_ns = 1000 * 10**9
    for k in range(3):
        t = 1.0 + 0.2 * k
        sim.advance(t)
        sim.drain()
        ts1 = ts.request(int(t * 1e9) + offset_ns)
        sim.handle(0, _msg(mavlink.MAVLink_timesync_message(0, ts1)), t_rx=t)
        (reply,) = _sent(sim, "TIMESYNC")
        ts.on_reply(reply.tc1, reply.ts1, int(t * 1e9) + offset_ns)
    assert ts.synced and ts.offset_ns == offset_ns
    sim.advance(3.0)
    pos = [m for m in _sent(sim, "LOCAL_POSITION_NED")][-1]
    assert ts.stamp_ns(pos.time_boot_ms, int(3.0e9) + offset_ns) == pos.time_boot_ms * 10**6 + offset_ns


def test_reboot_is_refused_armed_and_accepted_disarmed():
    sim = MavSwarm(1, params={"GUID_TIMEOUT": 0.5})
    guided_armed(sim)
    sim.handle(0, _command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1))
    assert _ack(sim, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) == mavlink.MAV_RESULT_FAILED
    sim.handle(0, _command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    sim.drain()
    sim.handle(0, _command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 3))  # bootloader: not simulated
    assert _ack(sim, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) == mavlink.MAV_RESULT_UNSUPPORTED
    sim.advance(20.0)
    sim.drain()
    sim.handle(0, _command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1))
    assert _ack(sim, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) == mavlink.MAV_RESULT_ACCEPTED
    assert sim.reboots[0] == 1


def test_a_power_glitch_mid_drive_comes_back_disarmed_in_manual_with_its_clock_from_zero():
    sim = MavSwarm(1, params={"GUID_TIMEOUT": 2.0})
    guided_armed(sim)
    sim.schedule_reboot(0, 10.0)
    target = _msg(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_OFFSET_NED, mv.TYPE_MASK_VELOCITY_YAW_RATE, 0, 0, 0, 1.0, 0, 0,
        0, 0, 0, 0, 0))
    while sim.t < 9.9:
        sim.handle(0, target)
        sim.advance(sim.t + 0.1)
    assert sim.v[0] == pytest.approx(1.0)
    last_ms = _sent(sim, "LOCAL_POSITION_NED")[-1].time_boot_ms
    assert last_ms >= 9800
    sim.advance(10.0 + REBOOT_S - 0.1)
    assert sim.v[0] == 0.0 and sim.is_down(0)
    assert _sent(sim, "HEARTBEAT") == [] and _sent(sim, "LOCAL_POSITION_NED") == []   # silent
    sim.handle(0, target)                       # nobody listens while it boots
    sim.advance(10.0 + REBOOT_S + 0.5)
    out = sim.drain()
    hb = [o.msg for o in out if o.msg.get_type() == "HEARTBEAT"][0]
    assert hb.custom_mode == mv.MANUAL and not mv.is_armed(hb.base_mode)
    pos = [o.msg for o in out if o.msg.get_type() == "LOCAL_POSITION_NED"]
    assert pos and pos[0].time_boot_ms == pytest.approx(REBOOT_S * 1000, abs=20)   # from zero again
    assert sim.rovers[0].params["GUID_TIMEOUT"] == 2.0                              # kept (EEPROM)
    assert sim.v[0] == 0.0 and sim.kind[0] == 0
