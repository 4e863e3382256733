"""Faults on the MAVLink path, with real processes and real MAVLink on loopback:

* a storm of NaN/inf/garbage at ``lbcs mavsim`` (UDP and TCP): it answers as Rover would, counts
  and goes on serving every rover;
* a TCP vehicle that starts after the bridge and later restarts: the bridge retries forever
  (with backoff) and reports the link in LinkHealth;
* vehicle-side state (HOLD, disarmed, heartbeat stopped while telemetry goes on, NaN and absurd
  positions, a STATUSTEXT flood, GUID_TIMEOUT by PARAM_SET) from a scripted vehicle in the test
  process: LinkHealth is exact and the bridge sends zero targets while the vehicle cannot be
  driven.
"""

from __future__ import annotations

import math
import signal
import socket
import threading
import time
from typing import Any

import pytest

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from interfaces.messages import LinkHealth, Pose
from livebus import Latest, free_port, vehicles_scenario, wait_for
from test_bridge import CommandStream
from test_mavsim import ack_for, connect, guided_armed, heartbeat_where, latest, mavsim_process, wait_msg

pytestmark = [pytest.mark.integration]

NAN, INF = float("nan"), float("inf")


def _storm(c: Any) -> int:
    """Every kind of bad message the issue lists, and some garbage; returns how many."""
    n = 0
    for _ in range(20):
        for vx, vy, rate in ((NAN, 0.0, 0.0), (1.0, 0.0, NAN), (INF, NAN, -INF), (NAN, NAN, NAN)):
            mv.send_velocity_target(c, 1, vx, vy, rate)
            n += 1
        c.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mv.TYPE_MASK_VELOCITY,
                                                 0, 0, 0, NAN, NAN, 0, 0, 0, 0, NAN, NAN)
        mv.command_long(c, 1, mavlink.MAV_CMD_DO_SET_MODE, 1, NAN)
        mv.command_long(c, 1, mavlink.MAV_CMD_DO_SET_MODE, NAN, mv.GUIDED)
        mv.command_long(c, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, INF, 1e5)
        mv.command_long(c, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, NAN)
        mv.command_long(c, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, NAN)
        mv.command_long(c, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, -INF)
        mv.command_long(c, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, NAN)
        c.mav.command_int_send(1, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, 1, NAN, 0, 0, 0, 0, 0)
        c.mav.param_set_send(1, 1, b"GUID_TIMEOUT", NAN, mavlink.MAV_PARAM_TYPE_REAL32)
        c.mav.set_mode_send(1, 1, 2**31)
        c.write(b"\xfd\x09\x00\x00\x00\xff\xbe" + bytes(range(40)))  # a broken MAVLink 2 frame
        n += 12
    return n


@pytest.mark.timeout(90)
@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_nan_storm_at_the_simulator(transport):
    with mavsim_process("--vehicles", "2", "--transport", transport, "--poses", "0,0,0;10,0,0") as sim:
        u0, u1 = (v["client_url"] for v in sim["vehicles"])
        c = connect(u0, 1)
        other = connect(u1, 2)
        guided_armed(c, 1)
        n = _storm(c)
        # the simulator is alive, answers as Rover does, and still serves both rovers
        mv.command_long(c, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, INF, 1e5)
        assert ack_for(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_FAILED
        mv.command_long(c, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, NAN)
        assert ack_for(c, mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_UNSUPPORTED
        assert sim["proc"].poll() is None
        assert heartbeat_where(other, 2, lambda m: True) is not None
        hb = heartbeat_where(c, 1, lambda m: True)
        assert hb.custom_mode == mv.GUIDED and mv.is_armed(hb.base_mode)
        # and rover 0 still drives on a good target, from a finite position
        m = wait_msg(c, "LOCAL_POSITION_NED", 10.0, lambda m: m.vy > 0.5,
                     keepalive=lambda: mv.send_velocity_target(c, 1, 1.0, 0.0, 0.0))
        assert m is not None and all(math.isfinite(v) for v in (m.x, m.y, m.vx, m.vy))
        c.close()
        other.close()
    assert sim["proc"].returncode == 0
    stderr = sim["stderr"]
    assert "with NaN/inf fields" in stderr
    bad = int(stderr.split(" with NaN/inf fields")[0].rsplit(", ", 1)[1])
    assert bad >= n // 2, stderr   # counted (the broken frames and some lost UDP packets aside)
    assert "0 handling errors" in stderr, stderr


@pytest.mark.timeout(120)
def test_tcp_vehicle_that_starts_late_and_restarts(bus):
    port = free_port()
    links, poses = Latest(), Latest()
    bus.subscribe(bus.keys.link_all, LinkHealth, links)
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    key = bus.keys.link("ugv0")
    bus.spawn("bridge", "bridge", *bus.args(), "--scenario", vehicles_scenario(bus.log_dir, ["ugv0"]),
              "--vehicle", f"ugv0=tcp:127.0.0.1:{port}@1", "--arm",
              "--link-timeout", "1.5")
    # nobody listens yet: the bridge keeps trying, and says it is not connected
    wait_for(lambda: "cannot open" in bus.log("bridge"), 10, "the bridge to try and fail")
    wait_for(lambda: (h := links.last(key)) is not None and not h.connected and h.mode == "UNKNOWN"
             and h.heartbeat_age_s == -1.0, 5, "LinkHealth: never connected")
    times = {}
    for round_ in ("late start", "restart"):
        with mavsim_process("--base-port", str(port), "--transport", "tcp") as sim:
            t0 = time.monotonic()
            # first time GUIDED and armed (--arm); after the restart the rover boots disarmed in
            # MANUAL and the bridge never re-arms by itself: LinkHealth shows exactly that
            want = ("GUIDED", True) if round_ == "late start" else ("MANUAL", False)
            wait_for(lambda: (h := links.last(key)) is not None and h.connected and (h.mode, h.armed) == want,
                     20, f"link up after the {round_}")
            times[round_] = time.monotonic() - t0
            n = len(poses.snapshot())
            wait_for(lambda: len(poses.snapshot()) > n + 10, 10, "poses through the bridge")
            sim["proc"].send_signal(signal.SIGKILL)
            sim["proc"].wait(5)
            wait_for(lambda: not links.last(key).connected, 5, "link down after kill -9")
    log = bus.log("bridge")
    assert "Bad file descriptor" not in log
    assert bus.procs["bridge"].poll() is None
    print(f"\nTCP link up {times['late start']:.2f} s after a late vehicle start, "
          f"{times['restart']:.2f} s after its restart (backoff <= 5 s)")


# ---------------------------------------------------------------------------------------------
# a scripted vehicle in the test process
# ---------------------------------------------------------------------------------------------
class ScriptedRover:
    """A MAVLink 'rover' on udpin:127.0.0.1:PORT sending what the test sets: heartbeats (mode,
    armed, on/off), ATTITUDE and LOCAL_POSITION_NED at 20 Hz (positions settable, NaN too). It
    records the targets it receives and answers PARAM_SET with PARAM_VALUE."""

    def __init__(self) -> None:
        self.port = free_port()
        self.conn = mv.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=1, source_component=1)
        self.mode, self.armed, self.heartbeats = mv.GUIDED, True, True
        self.pos = (0.0, 0.0)
        self.targets: list[tuple[float, float, float, float]] = []  # (t, vx, vy, yaw_rate)
        self.params: dict[str, float] = {}
        self.texts: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def say(self, text: str) -> None:
        with self._lock:
            self.texts.append(text)

    def last_targets(self, since: float) -> list[tuple[float, float, float, float]]:
        with self._lock:
            return [t for t in self.targets if t[0] >= since]

    def _run(self) -> None:
        c = self.conn
        next_hb = next_tel = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            m = c.recv_match(blocking=True, timeout=0.01)
            if m is not None:
                t = m.get_type()
                if t == "SET_POSITION_TARGET_LOCAL_NED":
                    with self._lock:
                        self.targets.append((time.monotonic(), m.vx, m.vy, m.yaw_rate))
                elif t == "PARAM_SET":
                    self.params[m.param_id] = m.param_value
                    c.mav.param_value_send(m.param_id.encode(), m.param_value, m.param_type, 1, 0)
            if not c.clients:
                continue  # nobody talked to us yet
            if self.heartbeats and now >= next_hb:
                next_hb = now + 0.5
                c.mav.heartbeat_send(mv.MAV_TYPE_GROUND_ROVER, mv.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                     mv.rover_base_mode(self.mode, self.armed), self.mode,
                                     mv.rover_system_status(self.mode))
            if now >= next_tel:
                next_tel = now + 0.05
                x, y = self.pos
                c.mav.attitude_send(int(now * 1000) & 0xFFFFFFFF, 0, 0, 0.0, 0, 0, 0)
                c.mav.local_position_ned_send(int(now * 1000) & 0xFFFFFFFF, x, y, 0, 0, 0, 0)
            with self._lock:
                texts, self.texts = self.texts, []
            for text in texts:
                c.mav.statustext_send(mavlink.MAV_SEVERITY_WARNING, text.encode()[:50])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


@pytest.mark.timeout(120)
def test_vehicle_state_reaches_link_health_and_the_bridge_holds(bus):
    rover = ScriptedRover()
    links, poses = Latest(), Latest()
    bus.subscribe(bus.keys.link_all, LinkHealth, links)
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    lk, pk = bus.keys.link("ugv0"), bus.keys.plant_pose("ugv0")
    try:
        bus.spawn("bridge", "bridge", *bus.args(), "--scenario", vehicles_scenario(bus.log_dir, ["ugv0"]),
                  "--vehicle", f"ugv0={rover.url()}@1",
                  "--link-timeout", "1.5", "--guid-timeout", "0.5")

        def health(connected: bool, mode: str, armed: bool) -> bool:
            h = links.last(lk)
            return h is not None and (h.connected, h.mode, h.armed) == (connected, mode, armed)

        wait_for(lambda: health(True, "GUIDED", True), 15, "LinkHealth GUIDED, armed")
        # --guid-timeout: PARAM_SET, confirmed by the PARAM_VALUE answer
        wait_for(lambda: "GUID_TIMEOUT = 0.5 s (confirmed" in bus.log("bridge"), 10, "GUID_TIMEOUT set")
        assert rover.params["GUID_TIMEOUT"] == pytest.approx(0.5)

        stream = CommandStream(bus, "ugv0").start(0.8, 0.2)
        moving = lambda: (t := rover.last_targets(time.monotonic() - 0.3)) and all(  # noqa: E731
            (vx, yr) == pytest.approx((0.8, -0.2)) for _, vx, _, yr in t)
        wait_for(moving, 10, "the controller's targets at the vehicle")

        def zero_targets_after(state: str) -> None:
            t0 = time.monotonic()
            wait_for(lambda: len(rover.last_targets(t0)) >= 5 and
                     all(vx == 0.0 and yr == 0.0 for _, vx, _, yr in rover.last_targets(t0)), 5,
                     f"only zero targets while {state}")

        # a pilot switches to HOLD: LinkHealth says so, and the bridge sends zero targets
        rover.mode = mv.HOLD
        wait_for(lambda: health(True, "HOLD", True), 5, "LinkHealth HOLD")
        wait_for(lambda: all(vx == 0.0 for _, vx, _, _ in rover.last_targets(time.monotonic() - 0.3)), 5,
                 "zero targets in HOLD")
        zero_targets_after("in HOLD")
        assert pk and poses.last(pk).v_m_s == 0.0
        rover.mode = mv.GUIDED
        wait_for(moving, 5, "targets again in GUIDED")
        # disarmed in GUIDED
        rover.armed = False
        wait_for(lambda: health(True, "GUIDED", False), 5, "LinkHealth disarmed")
        wait_for(lambda: all(vx == 0.0 for _, vx, _, _ in rover.last_targets(time.monotonic() - 0.3)), 5,
                 "zero targets while disarmed")
        zero_targets_after("disarmed")
        rover.armed = True
        wait_for(moving, 5, "targets again when armed")

        # absurd and NaN positions are not published; good ones still are
        n = len(poses.snapshot())
        for bad in ((1e30, 0.0), (float("nan"), 1.0), (0.0, -2e6)):
            rover.pos = bad
            wait_for(lambda: bus.log("bridge").count("rejected LOCAL_POSITION_NED") >= 1, 5, "a rejection logged")
            time.sleep(0.2)  # several 20 Hz positions of this kind
        rover.pos = (3.0, 4.0)
        wait_for(lambda: (p := poses.last(pk)) is not None and (p.x_m, p.y_m) == (4.0, 3.0), 5, "a good pose")
        assert all(math.isfinite(m.x_m) and math.isfinite(m.y_m) and abs(m.x_m) <= 1e6 and abs(m.y_m) <= 1e6
                   for _, m, _ in poses.snapshot()[n:])

        # a STATUSTEXT flood is logged only a few lines at a time
        for i in range(60):
            rover.say(f"flood {i}")
        wait_for(lambda: "flood 4" in bus.log("bridge"), 5, "the first STATUSTEXTs logged")
        time.sleep(0.5)
        assert bus.log("bridge").count("vehicle says: flood") <= 5

        # heartbeats stop while telemetry goes on: not connected after --link-timeout
        rover.heartbeats = False
        wait_for(lambda: (h := links.last(lk)) is not None and not h.connected, 6, "LinkHealth not connected")
        assert links.last(lk).heartbeat_age_s > 1.5
        zero_targets_after("the heartbeat is missing")
        n = len(poses.snapshot())
        wait_for(lambda: len(poses.snapshot()) > n + 5, 5, "poses still published (telemetry goes on)")
        rover.heartbeats = True
        wait_for(lambda: health(True, "GUIDED", True), 5, "LinkHealth connected again")
        wait_for(moving, 5, "targets again with heartbeats")
        stream.stop()
        assert bus.procs["bridge"].poll() is None
    finally:
        rover.close()
    assert bus.stop("bridge") == 0


@pytest.mark.timeout(90)
def test_bridge_re_requests_rates_a_relay_lowered(bus):
    """A relay (MAVProxy without --streamrate -1) sets the rover's streams to 4 Hz after a while;
    the bridge asks for its 20 Hz again within its re-request period (5 s)."""
    with mavsim_process("--transport", "udp") as sim:
        url = sim["vehicles"][0]["client_url"]
        bus.spawn("bridge", "bridge", *bus.args(), "--scenario", vehicles_scenario(bus.log_dir, ["ugv0"]),
                  "--vehicle", f"ugv0={url}@1", "--telemetry-hz", "20")
        relay = connect(url, 1, heartbeat_hz=None)

        def interval_us(mid: int) -> int | None:
            mv.command_long(relay, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mid)
            m = wait_msg(relay, "MESSAGE_INTERVAL", 2.0, lambda m: m.message_id == mid)
            return None if m is None else m.interval_us

        pos = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        wait_for(lambda: interval_us(pos) == 50_000, 15, "the bridge's 20 Hz")
        mv.set_message_interval(relay, 1, pos, 4.0)          # what the relay does
        assert ack_for(relay, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        assert interval_us(pos) == 250_000
        wait_for(lambda: interval_us(pos) == 50_000, 12, "20 Hz asked for again")
        relay.close()
    assert bus.stop("bridge") == 0
