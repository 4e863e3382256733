"""An outside, widely used client drives ``lbcs mavsim``: MAVProxy (headless, scripted on its
stdin), over UDP and TCP. Connect, see a Rover, GUIDED, arm, move on velocity targets
(MAVProxy's ``velocity`` command: SET_POSITION_TARGET_LOCAL_NED, BODY_NED, velocity only), stop
on the guided timeout, disarm. A plain pymavlink observer on the same rover link checks what
the rover did, independently of what MAVProxy prints.

MAVProxy's wheel declares heavy GUI dependencies (vtk, opencv, matplotlib) it does not need
headless, so it is installed here with ``pip install --no-deps`` (pymavlink and pyserial, which
it needs, are in the ``test`` extra); without a package index the tests are skipped.
"""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from test_mavsim import connect, heartbeat_where, latest, mavsim_process, wait_msg

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

MAVPROXY_VERSION = "1.8.75"


@pytest.fixture(scope="session")
def mavproxy() -> list[str]:
    if importlib.util.find_spec("MAVProxy") is None:
        r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                            f"mavproxy=={MAVPROXY_VERSION}"], capture_output=True, text=True, timeout=300)
        importlib.invalidate_caches()
        if r.returncode != 0 or importlib.util.find_spec("MAVProxy") is None:
            pytest.skip(f"MAVProxy {MAVPROXY_VERSION} could not be installed: {r.stderr[-500:]}")
    if importlib.util.find_spec("serial") is None:
        pytest.skip("pyserial missing (pip install -e .[test])")
    return [sys.executable, "-m", "MAVProxy.mavproxy"]


class MavProxy:
    """MAVProxy as a subprocess: commands on stdin, output collected from a reader thread."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(argv, cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.out: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._lock:
                self.out.append(line)

    def text(self) -> str:
        with self._lock:
            return "".join(self.out)

    def send(self, cmd: str) -> None:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def wait_output(self, needle: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while needle not in self.text():
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise AssertionError(f"MAVProxy never printed {needle!r}:\n{self.text()[-3000:]}")
            time.sleep(0.05)

    def close(self) -> int:
        if self.proc.poll() is None:
            try:  # "exit", then the end of its input: its input loop blocks reading the next line
                self.send("exit")
                self.proc.stdin.close()
            except (BrokenPipeError, OSError):
                pass
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(2)
        return self.proc.returncode


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_mavproxy_drives_mavsim(mavproxy, tmp_path, transport):
    with mavsim_process("--transport", transport, "--poses", "0,0,0", "--param", "GUID_TIMEOUT=1.0") as sim:
        url = sim["vehicles"][0]["client_url"]
        observer = connect(url, 1, heartbeat_hz=None)
        mp = MavProxy([*mavproxy, f"--master={url}", f"--state-basedir={tmp_path}", "--streamrate=-1"], tmp_path)
        try:
            mp.wait_output("online system 1", 30)          # MAVProxy saw the rover's heartbeat
            hb = heartbeat_where(observer, 1, lambda m: True)
            assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
            mp.wait_output("MANUAL>", 10)                  # ...and names its mode the Rover way

            mp.send("mode GUIDED")
            assert heartbeat_where(observer, 1, lambda m: m.custom_mode == mv.GUIDED, 10) is not None
            mp.send("arm throttle")
            assert heartbeat_where(observer, 1, lambda m: mv.is_armed(m.base_mode), 10) is not None
            mp.wait_output("ARMED", 10)

            # velocity targets, renewed by MAVProxy's command, drive the rover east (it faces east)
            p0 = latest(observer, "LOCAL_POSITION_NED")
            moving = None
            deadline = time.monotonic() + 15
            while moving is None and time.monotonic() < deadline:
                mp.send("velocity 1 0 0")
                moving = wait_msg(observer, "LOCAL_POSITION_NED", 0.4, lambda m: m.vy > 0.5)
            assert moving is not None, mp.text()[-2000:]
            # no more targets: the guided timeout (1 s) stops it, in GUIDED and armed
            st = wait_msg(observer, "STATUSTEXT", 10, lambda m: "target not received" in m.text)
            assert st is not None
            mp.wait_output("target not received last 1.0 secs, stopping", 10)
            stopped = wait_msg(observer, "LOCAL_POSITION_NED", 10, lambda m: m.vx == 0.0 and m.vy == 0.0)
            assert stopped is not None and stopped.y > p0.y + 0.5
            hb = heartbeat_where(observer, 1, lambda m: True)
            assert hb.custom_mode == mv.GUIDED and mv.is_armed(hb.base_mode)

            mp.send("disarm")
            assert heartbeat_where(observer, 1, lambda m: not mv.is_armed(m.base_mode), 10) is not None
            mp.wait_output("DISARMED", 10)
            assert math.isfinite(stopped.x) and sim["proc"].poll() is None
        finally:
            mp.close()   # MAVProxy exits 1 even when all went well: its code is not checked
            observer.close()
