"""``lbcs topic list/echo/hz`` and ``lbcs node list`` as real processes against real services.

The services (mission, plant, controller) and the tools run as separate OS processes on a
loopback Zenoh bus with explicit endpoints (tests/livebus.py); the tests read the tools'
``--json`` output, never their human text.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import pytest

from interfaces.codec import encode
from interfaces.messages import Pose
from interfaces.scenario import load_scenario
from livebus import Latest, ROOT, SHORT, start_system, wait_for

VIDS = load_scenario(SHORT).vehicle_ids


def tool(bus, *argv: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    """Run ``lbcs ARGV... <bus session args>`` to its end."""
    return subprocess.run([sys.executable, "-m", "services.cli", *argv, *bus.args()], cwd=ROOT,
                          capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=timeout_s)


def json_lines(proc: subprocess.CompletedProcess) -> list[dict]:
    assert "Traceback" not in proc.stderr, proc.stderr
    return [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]


def start_tool(bus, *argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.cli", *argv, *bus.args()], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                            text=True)


def read_lines(proc: subprocess.Popen, n: int, timeout_s: float) -> list[str]:
    """The first ``n`` lines of a running tool's stdout (fails after ``timeout_s``)."""
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout.readline() for _ in range(n)),
                              daemon=True)
    reader.start()
    reader.join(timeout_s)
    if reader.is_alive():
        proc.kill()
        raise AssertionError(f"no {n} lines from {proc.args} within {timeout_s:.0f} s: {lines}")
    return lines


@pytest.fixture
def system(bus):
    """mission + plant + controller in real time (the short mission lasts ~70 s of it)."""
    poses = Latest()
    bus.subscribe(bus.keys.plant_pose_all, Pose, poses)
    # per-vehicle keys beside the batches: the tools are shown on the hardware-style keys
    start_system(bus, speedup=1.0, plant_args=("--pose-form", "both"))
    wait_for(lambda: len(poses.snapshot()) > 10, 60, "poses from the plant")
    return bus


@pytest.mark.integration
def test_tools_see_the_running_system(system):
    bus, vid = system, VIDS[0]

    # node list: every service, with the instance of its real process and its health
    def nodes() -> dict[str, dict]:
        r = tool(bus, "node", "list", "--json")
        assert r.returncode == 0, r.stderr
        (doc,) = json_lines(r)
        assert doc["prefix"] == bus.keys.prefix
        return {n["service"]: n for n in doc["nodes"]}

    seen: dict[str, dict] = {}

    def all_running() -> bool:
        seen.clear()
        seen.update(nodes())
        return all(seen.get(s, {}).get("state") == "running" and seen[s]["received"] > 0
                   for s in ("mission", "plant", "controller")) and seen["controller"]["rate_hz"] > 0

    wait_for(all_running, 60, "node list to show mission, plant and controller running and receiving, "
             "and the controller's tick rate", interval_s=0.5)
    for service in ("mission", "plant", "controller"):
        node = seen[service]
        assert node["alive"] is True
        assert node["instance"].endswith(f"-{bus.procs[service].pid}"), node
        assert node["rejected"] == 0 and node["top_rejections"] == [], node

    # topic echo: three decoded poses of that vehicle
    r = tool(bus, "topic", "echo", f"plant/{vid}/pose", "--count", "3", "--json", "--timeout", "30")
    assert r.returncode == 0, r.stderr
    msgs = json_lines(r)
    assert len(msgs) == 3
    assert all(m["key"] == bus.keys.plant_pose(vid) and m["type"] == "Pose" for m in msgs)
    assert all(m["msg"]["vehicle_id"] == vid for m in msgs)
    assert [m["msg"]["seq"] for m in msgs] == sorted(m["msg"]["seq"] for m in msgs)

    # a wildcard, given as a full key: commands of every vehicle
    r = tool(bus, "topic", "echo", f"{bus.keys.prefix}/vehicle/*/cmd", "--count", "12", "--json",
             "--timeout", "30")
    assert r.returncode == 0, r.stderr
    cmds = json_lines(r)
    assert len(cmds) == 12 and all(c["type"] == "Command" for c in cmds)
    assert {c["msg"]["vehicle_id"] for c in cmds} <= set(VIDS)
    assert all(c["key"] == bus.keys.command(c["msg"]["vehicle_id"]) for c in cmds)

    # topic hz: a rate, and the period statistics that go with it
    r = tool(bus, "topic", "hz", f"plant/{vid}/pose", "--count", "3", "--window", "2", "--json")
    assert r.returncode == 0, r.stderr
    reports = json_lines(r)
    assert len(reports) == 3
    last = reports[-1]
    assert last["rate_hz"] > 0 and last["samples"] >= 2 and last["keys"] == 1
    assert 0 < last["min_period_s"] <= last["max_period_s"] and last["std_period_s"] >= 0

    # topic list: the pose and command keys with their types, health of every service
    r = tool(bus, "topic", "list", "--json", "--window", "2.5")
    assert r.returncode == 0, r.stderr
    (doc,) = json_lines(r)
    topics = {t["key"]: t for t in doc["topics"]}
    for v in VIDS:
        assert topics[bus.keys.plant_pose(v)]["type"] == "Pose"
        assert topics[bus.keys.command(v)]["type"] == "Command"
        assert topics[bus.keys.plant_pose(v)]["rate_hz"] > 0
    for service in ("mission", "plant", "controller"):
        assert topics[bus.keys.health(service)]["type"] == "Health"
    assert topics[bus.keys.mission_status]["type"] == "MissionStatus"
    assert all(t["rejected"] == 0 for t in topics.values())


@pytest.mark.integration
def test_ctrl_c_and_a_closed_pipe_end_the_tools_quietly(system):
    bus = system
    echo = start_tool(bus, "topic", "echo", "plant/*/pose")
    hz = start_tool(bus, "topic", "hz", "plant/*/pose", "--json")
    read_lines(echo, 2, 30)
    read_lines(hz, 1, 30)
    for proc in (echo, hz):
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode in (0, 130), err
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err

    # `lbcs topic echo KEY | head -2`: the reader goes away, the writer ends with 0 and no traceback
    piped = start_tool(bus, "topic", "echo", "plant/*/pose", "--json")
    read_lines(piped, 2, 30)
    piped.stdout.close()
    piped.wait(30)
    err = piped.stderr.read()
    assert piped.returncode == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err


def test_echo_shows_a_rejected_payload_with_its_reason(bus):
    """Garbage on a typed key is shown with the codec's reason naming the field, beside good poses."""
    proc = start_tool(bus, "topic", "echo", "plant/*/pose", "--count", "6", "--json", "--timeout", "60")
    good = Pose(vehicle_id="a", seq=0, stamp_ns=1, x_m=1.0, y_m=2.0, theta_rad=0.0, v_m_s=0.0, w_rad_s=0.0)
    bad = encode(good).replace(b"x_m", b"x_q")  # an unknown field, same length
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        bus.put_raw(bus.keys.plant_pose("a"), encode(good))
        bus.put_raw(bus.keys.plant_pose("b"), bad)
        time.sleep(0.05)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    msgs = [json.loads(line) for line in out.splitlines()]
    assert len(msgs) == 6 and all(m["type"] == "Pose" for m in msgs)
    oks = [m for m in msgs if "msg" in m]
    errors = [m for m in msgs if "error" in m]
    assert oks and errors
    assert all(m["key"] == bus.keys.plant_pose("a") and m["msg"]["x_m"] == 1.0 for m in oks)
    assert all(m["key"] == bus.keys.plant_pose("b") and "field 'x_m': missing" in m["error"] for m in errors)


def test_tools_on_an_empty_bus_say_so(bus):
    r = tool(bus, "node", "list", "--json", "--window", "1")
    assert r.returncode == 1 and "no service under" in r.stderr and "Traceback" not in r.stderr
    assert json.loads(r.stdout) == {"prefix": bus.keys.prefix, "nodes": []}
    r = tool(bus, "topic", "echo", "clock", "--count", "1", "--timeout", "1", "--json")
    assert r.returncode == 1 and r.stdout == "" and "0 of 1 messages" in r.stderr
    r = tool(bus, "topic", "list", "--window", "1")
    assert r.returncode == 1 and "nothing published under" in r.stderr


@pytest.mark.parametrize("argv, named", [
    (("topic", "echo", "plant//pose"), "KEY 'plant//pose'"),
    (("topic", "hz", "clock", "--window", "-1"), "--window: must be > 0, got -1"),
    (("topic", "echo", "clock", "--count", "0"), "--count: must be >= 1, got 0"),
    (("topic", "list", "--window", "nan"), "--window/--timeout: must be a finite number > 0, got nan"),
    (("node", "list", "--window", "x"), "--window/--timeout: must be a number, got x"),
    (("topic", "echo", "clock", "--connect", "tcp/nowhere"), "invalid Zenoh endpoint"),
])
def test_bad_options_exit_2_naming_the_value(argv, named):
    r = subprocess.run([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert named in r.stderr and "Traceback" not in r.stderr


def test_node_rows_join_tokens_and_health():
    from interfaces.messages import Health
    from services.tools.node import node_rows

    def health(service: str, instance: str, reasons: dict[str, int]) -> Health:
        return Health(seq=0, stamp_ns=0, service=service, instance=instance, state="running", received=9,
                      rejected=sum(reasons.values()), rejected_by_reason=reasons, rate_hz=20.0, detail="")

    rows = node_rows({("controller", "a"), ("plant", "b")},
                     {("controller", "a"): health("controller", "a", {"x": 1, "y": 5, "z": 5, "w": 2}),
                      ("mission", "c"): health("mission", "c", {})})
    by = {(r["service"], r["instance"]): r for r in rows}
    assert [(r["service"], r["instance"]) for r in rows] == [("controller", "a"), ("mission", "c"), ("plant", "b")]
    assert by[("controller", "a")]["alive"] and by[("controller", "a")]["rejected"] == 13
    assert by[("controller", "a")]["top_rejections"] == [
        {"reason": "y", "count": 5}, {"reason": "z", "count": 5}, {"reason": "w", "count": 2}]
    assert by[("mission", "c")]["alive"] is False and by[("mission", "c")]["state"] == "running"
    assert by[("plant", "b")]["alive"] and by[("plant", "b")]["state"] is None


# ---------------------------------------------------------------------------------------------
# output paths and pipes of the offline tools (sim, report, plot, rerun)
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "sim.mcap"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "sim", SHORT, "--t-end", "5", "--quiet",
                           "--out", str(path)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert path.exists(), proc.stdout + proc.stderr
    return path


UNWRITABLE = [
    ("sim", "--json", "{blocker}/x.json"), ("sim", "--plot", "{blocker}/figs"), ("sim", "--out", "{dir}"),
    ("sim", "--json", "/proc/lbcs-none/x.json"), ("report", "--json", "{blocker}/x.json"),
    ("plot", "--out", "{blocker}"), ("rerun", "--json", "{dir}"),
    ("up", "--log-dir", "{blocker}/logs"), ("up", "--json", "{blocker}/x.json"), ("up", "--record", "{dir}"),
]


@pytest.mark.parametrize("command,option,where", UNWRITABLE, ids=[f"{c}{o}-{w}" for c, o, w in UNWRITABLE])
def test_an_unwritable_output_fails_before_the_run_in_one_line(exported, tmp_path, command, option, where):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    path = where.format(blocker=blocker, dir=tmp_path)
    # ex8_1 runs for seconds: a check after the run would print its summary first
    first = str(ROOT / "scenarios" / "ex8_1_obstacle_free.toml") if command in ("sim", "up") else str(exported)
    proc = subprocess.run([sys.executable, "-m", "services.cli", command, first, option, path], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stdout == "" and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"lbcs {command}: error: {option} ") and path in lines[0], lines


@pytest.mark.parametrize("command", ["report", "info"])
def test_a_closed_pipe_ends_an_offline_tool_quietly(exported, command):
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", command, str(exported)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line: every write fails
    err = proc.stderr.read().decode()
    assert proc.wait(120) in (0, 1) and "Traceback" not in err and "BrokenPipe" not in err, err


def test_router_help_offers_only_what_a_router_uses():
    r = subprocess.run([sys.executable, "-m", "services.cli", "router", "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "--listen" in r.stdout and "--zenoh-config" in r.stdout
    for unused in ("--prefix", "--mode", "--multicast-scouting"):
        assert unused not in r.stdout, unused
