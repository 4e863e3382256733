"""sim_plant.mavsim: the core without sockets, and ``lbcs mavsim`` (services.mavlink.mavsim,
services.mavlink.mavsim_server) in its own process against plain pymavlink clients on loopback (UDP
and TCP)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import pytest

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from livebus import mavsim_process  # noqa: F401 (re-exported: the other MAVLink tests import it from here)

ROOT = Path(__file__).resolve().parents[3]
KEY = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"
WRONG_KEY = "ff" * 32


# ---------------------------------------------------------------------------------------------
# helpers (also used by tests/integration/mavlink/test_bridge.py); mavsim_process is in
# tests/livebus.py (tests in other folders start mavsim too)
# ---------------------------------------------------------------------------------------------
def wait_msg(conn: Any, types: str | list[str], timeout: float,
             pred: Callable[[Any], bool] = lambda m: True, keepalive: Callable[[], None] | None = None) -> Any:
    """First message of the given type(s) satisfying pred within timeout s, else None."""
    deadline = time.monotonic() + timeout
    while (remaining := deadline - time.monotonic()) > 0:
        if keepalive is not None:
            keepalive()
        m = conn.recv_match(type=types, blocking=True, timeout=min(remaining, 0.05))
        if m is not None and pred(m):
            return m
    return None


def connect(url: str, sysid: int, key: str | None = None, timeout: float = 5.0,
            heartbeat_hz: float | None = 10.0) -> Any:
    """A pymavlink client: heartbeats until the vehicle's first heartbeat arrives, then (unless
    heartbeat_hz is None) asks for faster vehicle heartbeats to keep the tests short."""
    conn = mv.mavlink_connection(url, signing_key=key)
    hb = wait_msg(conn, "HEARTBEAT", timeout, lambda m: m.get_srcSystem() == sysid,
                  keepalive=lambda: mv.send_gcs_heartbeat(conn))
    assert hb is not None, f"no heartbeat from {url}"
    if heartbeat_hz is not None:
        mv.set_message_interval(conn, sysid, mavlink.MAVLINK_MSG_ID_HEARTBEAT, heartbeat_hz)
        ack = ack_for(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    return conn


def current_heartbeat(conn: Any, sysid: int) -> Any:
    """A heartbeat sent after everything this client sent before (MAV_CMD_REQUEST_MESSAGE)."""
    mv.command_long(conn, sysid, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT)
    assert ack_for(conn, mavlink.MAV_CMD_REQUEST_MESSAGE).result == mavlink.MAV_RESULT_ACCEPTED
    # the requested heartbeat precedes its ACK; take the newest one queued
    return latest(conn, "HEARTBEAT", timeout=0.5)


def ack_for(conn: Any, command: int, timeout: float = 3.0) -> Any:
    return wait_msg(conn, "COMMAND_ACK", timeout, lambda m: m.command == command)


def heartbeat_where(conn: Any, sysid: int, pred: Callable[[Any], bool], timeout: float = 3.0) -> Any:
    return wait_msg(conn, "HEARTBEAT", timeout, lambda m: m.get_srcSystem() == sysid and pred(m))


def guided_armed(conn: Any, sysid: int) -> None:
    mv.set_mode_command(conn, sysid, mv.GUIDED)
    assert ack_for(conn, mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
    mv.arm_command(conn, sysid, True)
    assert ack_for(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED


def latest(conn: Any, mtype: str, timeout: float = 1.0) -> Any:
    """The newest message of a type after draining what is queued."""
    m = wait_msg(conn, mtype, timeout)
    while (n := conn.recv_match(type=mtype, blocking=False)) is not None:
        m = n
    return m


# ---------------------------------------------------------------------------------------------
# the simulator process against pymavlink clients
# ---------------------------------------------------------------------------------------------
@pytest.mark.integration
@pytest.mark.timeout(30)
@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_heartbeat_mode_arm_unknown(transport):
    with mavsim_process("--transport", transport, "--sysid-base", "7") as sim:
        v = sim["vehicles"][0]
        assert v["sysid"] == 7 and v["url"].startswith(transport + "in:")
        c = connect(v["client_url"], 7, heartbeat_hz=None)
        heartbeat_where(c, 7, lambda m: True)  # the first comes at any time within a period
        t0 = time.monotonic()
        hb = heartbeat_where(c, 7, lambda m: True)
        # 1 Hz by default: a period apart, never sooner (later only on a loaded machine)
        assert 0.7 < time.monotonic() - t0 < 5.0
        mv.set_message_interval(c, 7, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 10.0)
        assert ack_for(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        assert (hb.type, hb.autopilot) == (10, 3)
        assert (hb.base_mode, hb.custom_mode) == (65, mv.MANUAL)
        assert hb.system_status == mavlink.MAV_STATE_ACTIVE and hb.mavlink_version == 3
        assert hb.get_srcComponent() == 1

        mv.set_mode_command(c, 7, mv.GUIDED)
        ack = ack_for(c, mavlink.MAV_CMD_DO_SET_MODE)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (255, 190)
        assert heartbeat_where(c, 7, lambda m: m.custom_mode == mv.GUIDED and m.base_mode == 9)

        mv.arm_command(c, 7, True)
        assert ack_for(c, mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
        assert heartbeat_where(c, 7, lambda m: m.base_mode == 137)

        # SET_MODE message: acked with command = SET_MODE's message id (11)
        c.mav.set_mode_send(7, mv.MODE_FLAG_CUSTOM_MODE_ENABLED, mv.HOLD)
        assert ack_for(c, mavlink.MAVLINK_MSG_ID_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
        assert heartbeat_where(c, 7, lambda m: m.custom_mode == mv.HOLD and m.base_mode == 129
                               and m.system_status == mavlink.MAV_STATE_STANDBY)

        mv.set_mode_command(c, 7, 99)
        assert ack_for(c, mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_FAILED

        mv.arm_command(c, 7, False)
        assert ack_for(c, mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
        assert heartbeat_where(c, 7, lambda m: m.base_mode == 1)

        mv.command_long(c, 7, 31010)  # MAV_CMD_USER_1: not handled
        assert ack_for(c, 31010).result == mavlink.MAV_RESULT_UNSUPPORTED

        # a command for another system is ignored
        mv.command_long(c, 8, 31010)
        assert ack_for(c, 31010, timeout=0.5) is None
        c.close()


@pytest.mark.integration
@pytest.mark.timeout(30)
@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_guided_velocity_moves_north_and_yaw_rate_sign(transport):
    # facing north (theta = pi/2 in ENU, yaw 0)
    with mavsim_process("--transport", transport, "--poses", "0,0,1.5707963267948966") as sim:
        c = connect(sim["vehicles"][0]["client_url"], 1)
        guided_armed(c, 1)
        p0 = latest(c, "LOCAL_POSITION_NED")
        assert abs(p0.x) < 1e-6 and abs(p0.y) < 1e-6
        m = wait_msg(c, "LOCAL_POSITION_NED", 5.0, lambda m: m.x > 1.0,
                     keepalive=lambda: mv.send_velocity_target(c, 1, 1.0, 0.0, 0.0))
        assert m is not None, "rover did not move north"
        assert abs(m.y) < 0.01 and m.vx == pytest.approx(1.0, abs=1e-3)
        g = latest(c, "GLOBAL_POSITION_INT")
        assert g.lat > int(-35.363261e7) and g.vx == pytest.approx(100, abs=1)
        # clockwise yaw rate: yaw grows (turning right, towards east)
        att = wait_msg(c, "ATTITUDE", 5.0, lambda m: m.yaw > 0.3,
                       keepalive=lambda: mv.send_velocity_target(c, 1, 1.0, 0.0, 0.5))
        assert att is not None and att.yawspeed == pytest.approx(0.5, abs=1e-3)
        p = latest(c, "LOCAL_POSITION_NED")
        assert p.vy > 0.0                       # heading east of north
        c.close()


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_velocity_only_local_ned_turns_north():
    with mavsim_process("--poses", "0,0,0") as sim:   # facing east
        c = connect(sim["vehicles"][0]["client_url"], 1)
        guided_armed(c, 1)

        def go_north():
            mv.send_velocity_target(c, 1, 1.0, 0.0, None, frame=mavlink.MAV_FRAME_LOCAL_NED)

        att = wait_msg(c, "ATTITUDE", 8.0, lambda m: abs(m.yaw) < 0.05, keepalive=go_north)
        assert att is not None, "rover did not turn to face north"
        x0 = latest(c, "LOCAL_POSITION_NED").x
        m = wait_msg(c, "LOCAL_POSITION_NED", 5.0, lambda m: m.x > x0 + 0.5, keepalive=go_north)
        assert m is not None and m.vx > 0.9
        c.close()


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_guid_timeout_stops_with_statustext_and_params():
    with mavsim_process("--poses", "0,0,1.5707963267948966") as sim:
        c = connect(sim["vehicles"][0]["client_url"], 1)
        c.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
        pv = wait_msg(c, "PARAM_VALUE", 3.0, lambda m: m.param_id == "GUID_TIMEOUT")
        assert pv is not None and pv.param_value == pytest.approx(0.5)
        c.mav.param_request_read_send(1, 1, b"WP_SPEED", -1)
        pv = wait_msg(c, "PARAM_VALUE", 3.0, lambda m: m.param_id == "WP_SPEED")
        assert pv.param_value == pytest.approx(2.0) and pv.param_count >= 3
        c.mav.param_request_list_send(1, 1)
        names = set()
        wait_msg(c, "PARAM_VALUE", 3.0, lambda m: names.add(m.param_id) or len(names) == pv.param_count)
        assert {"WP_SPEED", "GUID_TIMEOUT", "SYSID_THISMAV"} <= names

        guided_armed(c, 1)
        m = wait_msg(c, "LOCAL_POSITION_NED", 5.0, lambda m: m.vx > 0.9,
                     keepalive=lambda: mv.send_velocity_target(c, 1, 1.0, 0.0, 0.0))
        assert m is not None
        t_last = time.monotonic()
        mv.send_velocity_target(c, 1, 1.0, 0.0, 0.0)
        st = wait_msg(c, "STATUSTEXT", 3.0, lambda m: "target not received" in m.text)
        elapsed = time.monotonic() - t_last
        assert st is not None and st.text == "target not received last 0.5 secs, stopping"
        assert st.severity == mavlink.MAV_SEVERITY_WARNING
        assert elapsed > 0.4
        # then it decelerates at ATC_ACCEL_MAX (1 m/s/s) to a standstill, still in GUIDED
        p0 = latest(c, "LOCAL_POSITION_NED")
        p = wait_msg(c, "LOCAL_POSITION_NED", 5.0, lambda m: m.vx == 0.0)
        assert p is not None and p.x > p0.x + 0.1, "a 1 m/s rover cannot stop at once"
        time.sleep(0.3)  # a stopped rover stays put
        assert latest(c, "LOCAL_POSITION_NED").x == pytest.approx(p.x)
        c.close()


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_message_interval_and_data_stream():
    with mavsim_process() as sim:
        c = connect(sim["vehicles"][0]["client_url"], 1)
        mv.set_message_interval(c, 1, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0)
        assert ack_for(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        mv.set_message_interval(c, 1, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0)   # disable
        assert ack_for(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        latest(c, "LOCAL_POSITION_NED")
        counts: dict[str, int] = {}
        t0 = time.monotonic()
        wait_msg(c, ["LOCAL_POSITION_NED", "ATTITUDE"], 1.0,
                 lambda m: counts.__setitem__(m.get_type(), counts.get(m.get_type(), 0) + 1) and False)
        rate = counts.get("LOCAL_POSITION_NED", 0) / (time.monotonic() - t0)
        assert 40 <= rate <= 60, rate
        assert counts.get("ATTITUDE", 0) == 0
        # REQUEST_DATA_STREAM EXTRA1 (ATTITUDE) at 5 Hz
        c.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_EXTRA1, 5, 1)
        assert wait_msg(c, "ATTITUDE", 2.0) is not None
        mv.set_message_interval(c, 1, 999, 10.0)                              # not streamable
        assert ack_for(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_FAILED
        c.close()


@pytest.mark.integration
@pytest.mark.timeout(40)
@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_signing_rejects_unsigned_and_wrong_key(transport):
    with mavsim_process("--transport", transport, "--signing-key", KEY) as sim:
        url = sim["vehicles"][0]["client_url"]
        # unsigned client: reads the (signed) heartbeats but its commands are dropped
        plain = connect(url, 1, heartbeat_hz=None)
        mv.arm_command(plain, 1, True)
        assert ack_for(plain, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, timeout=1.0) is None
        plain.close()
        # wrongly signed client: nothing decodes either way; check the effect with the right key
        wrong = mv.mavlink_connection(url, signing_key=WRONG_KEY)
        for _ in range(5):
            mv.send_gcs_heartbeat(wrong)
            mv.arm_command(wrong, 1, True)
        good = connect(url, 1, key=KEY)
        hb = current_heartbeat(good, 1)
        assert not mv.is_armed(hb.base_mode), "unsigned/wrongly signed arm was accepted"
        assert good.mav.signing.goodsig_count > 0
        mv.arm_command(good, 1, True)
        assert ack_for(good, mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
        assert heartbeat_where(good, 1, lambda m: mv.is_armed(m.base_mode))
        wrong.close()
        good.close()
    # the simulator counted the rejected packets (unsigned arm + 10 wrongly signed)
    rejected = int(sim["stderr"].rsplit(" rejected", 1)[0].rsplit(" ", 1)[1])
    assert rejected >= 10


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_several_vehicles_own_ids_and_ports():
    with mavsim_process("--vehicles", "3", "--sysid-base", "10") as sim:
        vs = sim["vehicles"]
        assert [v["sysid"] for v in vs] == [10, 11, 12]
        assert len({v["port"] for v in vs}) == 3
        conns = [connect(v["client_url"], v["sysid"]) for v in vs]
        # arm only vehicle 11; the others stay disarmed
        mv.arm_command(conns[1], 11, True)
        assert ack_for(conns[1], mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == 0
        assert heartbeat_where(conns[1], 11, lambda m: mv.is_armed(m.base_mode))
        assert heartbeat_where(conns[0], 10, lambda m: not mv.is_armed(m.base_mode))
        assert heartbeat_where(conns[2], 12, lambda m: not mv.is_armed(m.base_mode))
        for c in conns:
            c.close()


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_sigint_exits_zero():
    with mavsim_process() as sim:
        proc = sim["proc"]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=5) == 0
        assert "stopped" in proc.stderr.read()


@pytest.mark.integration
@pytest.mark.timeout(60)
@pytest.mark.parametrize("after_import", [
    "numpy",                    # pymavlink and the simulator still to import
    "services.mavlink.mavsim_server",   # the last import: options, binding the links and the ready line to come
])
def test_sigint_during_startup_exits_interrupted_quietly(after_import):
    """Ctrl-C before the ready line: exit 130, no traceback, no ready line. ``-X importtime``
    reports each import as it ends, which tells where start-up is without a clock."""
    cmd = [sys.executable, "-X", "importtime", "-m", "services.cli", "mavsim", "--base-port", "0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if line.split("|")[-1].strip() == after_import:
                break
        assert seen and seen[-1].split("|")[-1].strip() == after_import, "".join(seen[-5:])
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, (after_import, proc.returncode, err[-2000:])
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-2000:]
    assert '"ready"' not in out
