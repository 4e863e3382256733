"""The one plant interface (services/plant/port.py): the port's rules with an injected transport
and clock, and a live mixed swarm in which the example backend of docs/plant_backends.md, run as
written there, drives one vehicle while the simulated plant drives the others."""

from __future__ import annotations

import logging
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import Command, CommandBatch, LinkHealth, MissionStatus, Pose, PoseBatch
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, wait_for
from services.plant.port import (
    DRIVING, HOLDING, NO_COMMAND, TIMED_OUT, PlantPort, PoseSample, served_indices,
)

MISSION_IDS = ("a", "b", "c", "d")


class FakeService:
    """What PlantPort uses of a Service: keys, rejects, log, publisher and subscribe."""

    def __init__(self) -> None:
        self.keys = Keys("lbcs/test")
        self.rejects = RejectCounter(logging.getLogger("test"))
        self.log = logging.getLogger("test")
        self.sent: list[tuple[str, object]] = []
        self.handlers: dict[str, object] = {}

    def publisher(self, key: str, cls: type) -> "FakePublisher":
        return FakePublisher(self, key, cls)

    def subscribe(self, key: str, cls: type, handler) -> None:
        self.handlers[key] = handler


class FakePublisher:
    def __init__(self, svc: FakeService, key: str, cls: type) -> None:
        self.svc, self.key, self.cls = svc, key, cls

    def put(self, msg) -> None:
        self.svc.sent.append((self.key, msg))

    def publish(self, msg=None, **fields) -> None:
        self.put(self.cls(seq=0, **fields))


def make_port(ids=("b", "c"), pose_form="both", now=None):
    svc, clock = FakeService(), now if now is not None else [0]
    port = PlantPort(svc, MISSION_IDS, ids, now_ns=lambda: clock[0], command_timeout_s=0.5, v_max_m_s=1.0,
                     w_max_rad_s=2.0, pose_form=pose_form)
    return svc, port, clock


def command(vid: str, stamp_ns: int, v: float = 0.5, w: float = 0.1, hold: bool = False) -> Command:
    return Command(vehicle_id=vid, seq=0, stamp_ns=stamp_ns, v_m_s=v, w_rad_s=w, vx_m_s=0.0, vy_m_s=0.0,
                   pose_seq=-1, pose_stamp_ns=-1, tick=0, hold=hold)


def test_command_timeout_counts_from_receipt_on_the_plant_clock():
    svc, port, clock = make_port()
    assert port.commands().state.tolist() == [NO_COMMAND, NO_COMMAND]
    clock[0] = 10_000_000_000
    # stamped long ago by another clock: receipt, not the stamp, starts the timeout
    port._on_command(command("b", stamp_ns=1), svc.keys.command("b"), 0)
    c = port.commands(clock[0] + 499_000_000)
    assert c.state.tolist() == [DRIVING, NO_COMMAND] and c.v_m_s.tolist() == [0.5, 0.0]
    c = port.commands(clock[0] + 501_000_000)
    assert c.state.tolist() == [TIMED_OUT, NO_COMMAND] and c.v_m_s.tolist() == [0.0, 0.0]
    assert c.reason(0) == "command timeout" and c.reason(1) == "no command"


def test_clamp_hold_late_duplicates_and_vehicles_served_elsewhere():
    svc, port, clock = make_port()
    port._on_command(command("b", 100, v=5.0, w=-9.0), svc.keys.command("b"), 0)
    c = port.commands()
    assert (c.v_m_s[0], c.w_rad_s[0]) == (1.0, -2.0) and port.clamped == 1
    assert any("clamped" in k for k in svc.rejects.snapshot())
    port._on_command(command("b", 50, v=0.1), svc.keys.command("b"), 0)  # older than the one held
    assert port.commands().v_m_s[0] == 1.0
    port._on_command(command("c", 200, hold=True), svc.keys.command("c"), 0)
    assert port.commands().state[1] == HOLDING and port.commands().v_m_s[1] == 0.0
    before = svc.rejects.snapshot()
    port._on_command(command("a", 300), svc.keys.command("a"), 0)  # another plant's vehicle
    assert svc.rejects.snapshot() == before and port.cmd_stamp_ns.tolist() == [100, 200]
    port._on_command(command("zz", 300), svc.keys.command("zz"), 0)
    assert svc.rejects.snapshot().get("Command: unknown vehicle") == 1


def test_command_batch_takes_our_entries_only():
    svc, port, clock = make_port(ids=("d", "b"))
    ids = ("a", "b", "c", "d", "x")
    n = len(ids)
    batch = CommandBatch(seq=0, stamp_ns=7, tick=3, vehicle_ids=ids, v_m_s=np.arange(n) * 0.1,
                         w_rad_s=np.zeros(n), vx_m_s=np.zeros(n), vy_m_s=np.zeros(n), pose_seq=np.full(n, -1),
                         pose_stamp_ns=np.full(n, -1),
                         hold=np.zeros(n, dtype=bool))
    port._on_command_batch(batch, svc.keys.commands, 0)
    c = port.commands()
    assert c.state.tolist() == [DRIVING, DRIVING]
    assert c.v_m_s == pytest.approx([0.3, 0.1])  # in the order of the backend's ids
    assert svc.rejects.snapshot().get("CommandBatch: unknown vehicle") == 1  # "x" only


def test_publish_both_forms_with_one_seq_per_vehicle():
    svc, port, clock = make_port(ids=("b", "c"), pose_form="both")
    state = np.array([[1.0, 2.0, 0.5], [3.0, 4.0, -0.5]])
    port.publish(PoseSample.of_all(5, state, np.zeros(2), np.zeros(2)))
    only_c = PoseSample(np.array([1]), np.array([9]), np.array([3.5]), np.array([4.5]), np.array([0.0]),
                        np.array([0.2]), np.array([0.0]))
    port.publish(only_c)
    batches = [m for k, m in svc.sent if isinstance(m, PoseBatch)]
    poses = [m for k, m in svc.sent if isinstance(m, Pose)]
    assert [b.vehicle_ids for b in batches] == [("b", "c"), ("c",)]
    assert batches[1].pose_seq.tolist() == [1] and batches[1].stamp_ns == 9
    assert [(p.vehicle_id, p.seq, p.stamp_ns) for p in poses] == [("b", 0, 5), ("c", 0, 5), ("c", 1, 9)]
    assert {k for k, m in svc.sent if isinstance(m, Pose)} == {svc.keys.plant_pose("b"), svc.keys.plant_pose("c")}


def test_served_vehicles_must_be_distinct_mission_vehicles():
    assert served_indices(MISSION_IDS, ("c", "a")).tolist() == [1, -1, 0, -1]
    with pytest.raises(ValueError, match="'q' is not in the mission"):
        served_indices(MISSION_IDS, ("q",))
    with pytest.raises(ValueError, match="'a' is given twice"):
        served_indices(MISSION_IDS, ("a", "a"))


# -- live --------------------------------------------------------------------------------------
def example_backend_source(name: str = "my_rovers.py", max_lines: int = 32) -> str:
    """The python block of docs/plant_backends.md that is the file ``name``, as written there."""
    text = (ROOT / "docs" / "plant_backends.md").read_text(encoding="utf-8")
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, flags=re.S) if b.startswith(f'"""{name}')]
    assert len(blocks) == 1, f"docs/plant_backends.md should hold one python block that is {name}"
    assert len(blocks[0].splitlines()) <= max_lines
    return blocks[0]


def near_mission(directory: Path) -> str:
    """short_mission with the landmark and target close by: a wall-time run of ~20 s."""
    import tomllib

    data = tomllib.loads((ROOT / "scenarios" / "short_mission.toml").read_text(encoding="utf-8"))
    data["landmarks"] = [{"x": 8.0, "y": 3.0, "r": 4.0}]
    data["target"] = {"x": 14.0, "y": 3.0, "r": 3.0}
    data["simulation"]["t_end"] = 90.0
    path = directory / "near_mission.toml"
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return str(path)


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_example_backend_drives_one_vehicle_of_a_mixed_swarm(bus, tmp_path, monkeypatch):
    (tmp_path / "my_rovers.py").write_text(example_backend_source(), encoding="utf-8")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    scenario_path = near_mission(tmp_path)
    scenario = load_scenario(scenario_path)
    ids = scenario.vehicle_ids
    mine = ids[-1]
    status, batches, poses = Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    bus.subscribe(bus.keys.plant_poses, PoseBatch, batches)
    bus.subscribe(bus.keys.plant_pose(mine), Pose, poses)
    bus.spawn("mission", "mission", scenario_path, *bus.args())
    bus.spawn("plant", "plant", *bus.args(), "--vehicles", ",".join(ids[:-1]))
    bus.spawn("rovers", "plant", *bus.args(), "--backend", "my_rovers:Rovers", "--vehicles", mine,
              "--pose-form", "vehicle")
    bus.spawn("controller", "controller", *bus.args())
    key = bus.keys.mission_status
    wait_for(lambda: (s := status.last(key)) is not None and s.state != "running", 150, "the outcome")
    outcome = status.last(key)
    assert outcome.state == "succeeded", outcome.reason + "\n" + bus.log("rovers")
    start, final = scenario.poses[-1], poses.last(bus.keys.plant_pose(mine))
    # driven by the example through the mission, and at rest with the swarm
    assert math.hypot(final.x_m - start[0], final.y_m - start[1]) > 8.0
    assert abs(final.v_m_s) < scenario.live.settle_speed_m_s
    assert all(mine not in m.vehicle_ids for _, m, _ in batches.snapshot())
    assert bus.stop("rovers") == 0 and bus.stop("plant") == 0


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_mixed_swarm_of_simulated_vehicles_and_a_mavlink_rover(bus, tmp_path):
    """The issue's mixed swarm in small: the simulated plant serves three vehicles of the mission,
    the bridge (taking its vehicle from the mission) one mavsim rover; the mission succeeds."""
    from test_mavsim import mavsim_process

    scenario_path = near_mission(tmp_path)
    scenario = load_scenario(scenario_path)
    ids, rover = scenario.vehicle_ids, scenario.vehicle_ids[-1]
    x, y, th = scenario.poses[-1].tolist()
    status, links, poses = Latest(), Latest(), Latest()
    bus.subscribe(bus.keys.mission_status, MissionStatus, status)
    bus.subscribe(bus.keys.link(rover), LinkHealth, links)
    bus.subscribe(bus.keys.plant_pose(rover), Pose, poses)
    bus.spawn("mission", "mission", scenario_path, *bus.args())
    with mavsim_process("--vehicles", "1", f"--poses={x!r},{y!r},{th!r}") as sim:
        bus.spawn("bridge", "bridge", *bus.args(), "--arm", "--vehicle", f"{rover}={sim['vehicles'][0]['client_url']}@1")
        wait_for(lambda: (h := links.last(bus.keys.link(rover))) is not None and h.armed and h.mode == "GUIDED",
                 30, "the rover GUIDED and armed")
        bus.spawn("plant", "plant", *bus.args(), "--vehicles", ",".join(ids[:-1]))
        bus.spawn("controller", "controller", *bus.args())
        key = bus.keys.mission_status
        wait_for(lambda: (s := status.last(key)) is not None and s.state != "running", 150, "the outcome")
        outcome = status.last(key)
        assert outcome.state == "succeeded", outcome.reason + "\n" + bus.log("bridge")
        final = poses.last(bus.keys.plant_pose(rover))
        assert math.hypot(final.x_m - x, final.y_m - y) > 8.0  # the rover drove the mission
        assert "not served here" in bus.log("bridge") and all(v in bus.log("bridge") for v in ids[:-1])
        assert bus.stop("bridge") == 0
