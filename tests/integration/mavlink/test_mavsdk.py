"""MAVSDK (the native ``mavsdk`` >= 4 Python binding, a widely used outside client) drives
``lbcs mavsim`` over UDP: see an ArduPilot rover, GUIDED (MAVSDK's offboard), arm, move on
velocity targets, stop on the guided timeout when the targets stop, disarm. MAVSDK runs in its
own process (tests/integration/mavlink/mavsdk_drive.py); a pymavlink observer on the same rover link checks what the
rover did."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from interfaces import mavlink as mv
from test_mavsim import connect, heartbeat_where, mavsim_process

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240),
              pytest.mark.skipif(importlib.util.find_spec("mavsdk") is None,
                                 reason="mavsdk not installed (pip install -e .[test])")]

DRIVER = Path(__file__).with_name("mavsdk_drive.py")


def test_mavsdk_drives_mavsim():
    with mavsim_process("--transport", "udp", "--poses", "0,0,0", "--param", "GUID_TIMEOUT=1.0") as sim:
        url = sim["vehicles"][0]["client_url"]           # udpout:127.0.0.1:PORT
        observer = connect(url, 1, heartbeat_hz=None)
        proc = subprocess.Popen([sys.executable, str(DRIVER), url.replace("udpout:", "udpout://")],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        events: list[tuple[str, object]] = []          # what the observer saw, in order
        try:
            deadline = time.monotonic() + 180  # the driver's own waits: 20 s to connect, 40 to reconnect
            while proc.poll() is None and time.monotonic() < deadline:
                m = observer.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED", "STATUSTEXT"],
                                        blocking=True, timeout=0.1)
                if m is None or m.get_srcSystem() != 1:
                    continue
                t = m.get_type()
                if t == "HEARTBEAT":
                    events.append(("hb", (m.custom_mode, mv.is_armed(m.base_mode))))
                elif t == "LOCAL_POSITION_NED":
                    events.append(("pos", (m.y, m.vy)))
                else:
                    events.append(("text", m.text))
            out = proc.communicate(timeout=10)[0]
            # the disarm's heartbeat may come after MAVSDK has exited (1 Hz)
            hb = heartbeat_where(observer, 1, lambda m: not mv.is_armed(m.base_mode), 5)
            if hb is not None:
                events.append(("hb", (hb.custom_mode, False)))
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
            observer.close()
    steps = {s["step"]: s for s in (json.loads(line) for line in out.splitlines() if line.startswith("{"))}
    assert proc.returncode == 0, out
    assert (steps["connect"]["vehicle"], steps["connect"]["autopilot"]) == ("ROVER", "ARDUPILOT")
    assert steps["reconnected"]["connected"] and "disarmed" in steps   # arm/disarm returned success
    # the rover: GUIDED and armed, drove east at ~1 m/s ...
    assert ("hb", (mv.GUIDED, True)) in events
    i_fast = next(i for i, (k, v) in enumerate(events) if k == "pos" and v[1] > 0.9)
    # ... then stopped by its guided timeout, still GUIDED and armed ...
    i_text = next(i for i, (k, v) in enumerate(events) if k == "text" and "target not received last 1.0 secs" in v)
    assert i_text > i_fast
    i_stop = next(i for i, (k, v) in enumerate(events) if i > i_text and k == "pos" and v[1] == 0.0)
    hb_after = [v for k, v in events[i_stop:] if k == "hb"]
    assert hb_after and hb_after[0] == (mv.GUIDED, True)
    # ... and was disarmed at the end
    assert hb_after[-1] == (mv.GUIDED, False)
    assert events[i_stop][1][0] > 1.0   # it had moved east
