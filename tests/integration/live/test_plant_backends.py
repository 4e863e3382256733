"""The one plant interface (services/plant/port.py): the port's rules with an injected transport
and clock, and a live mixed swarm in which the example backend of docs/plant_backends.md, run as
written there, drives one vehicle while the simulated plant drives the others."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import pytest
import tomli_w

from interfaces.messages import LinkHealth, MissionStatus, Pose, PoseBatch
from interfaces.scenario import load_scenario
from livebus import ROOT, Latest, mavsim_process, wait_for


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
