"""Key-expression layout and parsing."""

from __future__ import annotations

import pytest

from interfaces.keys import DEFAULT_PREFIX, Keys, message_type_for_key
from interfaces.messages import (
    Clock, Command, ControllerStatus, Health, Impairment, LinkHealth, Mission, MissionOutcome, MissionStatus, ParamChange, Pose,
)


def test_default_layout() -> None:
    k = Keys()
    assert k.prefix == DEFAULT_PREFIX == "lbcs/default"
    assert k.plant_pose("v0") == "lbcs/default/plant/v0/pose"
    assert k.plant_pose_all == "lbcs/default/plant/*/pose"
    assert k.pose("v0") == "lbcs/default/vehicle/v0/pose"
    assert k.pose_all == "lbcs/default/vehicle/*/pose"
    assert k.command("v0") == "lbcs/default/vehicle/v0/cmd"
    assert k.command_all == "lbcs/default/vehicle/*/cmd"
    assert k.link("v0") == "lbcs/default/vehicle/v0/link"
    assert k.controller_status == "lbcs/default/controller/status"
    assert k.mission == "lbcs/default/mission"
    assert k.impairment == "lbcs/default/mission/impairment"
    assert k.impairment_set == "lbcs/default/mission/impairment/set"
    assert k.mission_status == "lbcs/default/mission/status"
    assert k.clock == "lbcs/default/clock"
    assert k.health("controller") == "lbcs/default/health/controller"
    assert k.alive("controller", "host-1.42") == "lbcs/default/alive/controller/host-1.42"
    assert k.alive_all == "lbcs/default/alive/**"
    assert k.everything == "lbcs/default/**"


def test_custom_prefix_and_swarm() -> None:
    assert Keys("lbcs/field_2").command("ugv-3") == "lbcs/field_2/vehicle/ugv-3/cmd"
    assert Keys("lbcs/alpha").prefix == "lbcs/alpha"


@pytest.mark.parametrize("prefix", ["", "lbcs/", "/lbcs", "lbcs//x", "lbcs/*", "lbcs/**", "lbcs/$x",
                                    "lbcs/a#b", "lbcs/a?b", "lbcs/a b"])
def test_bad_prefix(prefix: str) -> None:
    with pytest.raises(ValueError, match="prefix"):
        Keys(prefix)


@pytest.mark.parametrize("vid", ["", "a/b", "*", "v$", "v#1", "v?", "x" * 129])
def test_bad_ids(vid: str) -> None:
    k = Keys()
    for method in (k.pose, k.plant_pose, k.command, k.link, k.health):
        with pytest.raises(ValueError):
            method(vid)
    with pytest.raises(ValueError, match="instance"):
        k.alive("svc", vid)


def test_wildcard_error_message_mentions_wildcards() -> None:
    with pytest.raises(ValueError, match=r"wildcards"):
        Keys().pose("*")


def test_vehicle_id_from_key() -> None:
    k = Keys("lbcs/s1")
    for key in (k.pose("v7"), k.plant_pose("v7"), k.command("v7"), k.link("v7")):
        assert k.vehicle_id_from_key(key) == "v7"
    for key in ("lbcs/s1/clock", "lbcs/other/vehicle/v7/pose", "lbcs/s1/vehicle/v7/status",
                "lbcs/s1/vehicle/v7", "lbcs/s1/plant/v7/cmd", "lbcs/s1/vehicle/*/pose"):
        with pytest.raises(ValueError):
            k.vehicle_id_from_key(key)


def test_message_type_for_key() -> None:
    k = Keys()
    expected = {
        k.plant_pose("a"): Pose, k.pose("a"): Pose, k.command("a"): Command, k.link("a"): LinkHealth,
        k.controller_status: ControllerStatus, k.mission: Mission, k.impairment: Impairment,
        k.impairment_set: Impairment, k.mission_status: MissionStatus, k.clock: Clock,
        k.health("svc"): Health,
    }
    for key, cls in expected.items():
        assert k.message_type_for_key(key) is cls
        assert message_type_for_key(key) is cls
    for key in (k.alive("svc", "i"), "lbcs/default/unknown", "other/mission", "lbcs/default/vehicle/a/b/pose"):
        assert k.message_type_for_key(key) is None
    assert Keys("lbcs/x").message_type_for_key("lbcs/x/clock") is Clock
    assert message_type_for_key("lbcs/x/clock", prefix="lbcs/x") is Clock


def test_patterns_cover_every_typed_key() -> None:
    pats = dict(Keys().patterns())
    assert pats["lbcs/default/vehicle/*/cmd"] is Command
    assert pats["lbcs/default/mission"] is Mission
    assert len(pats) == 19  # with mission/poses, the queryable whose replies are Pose
    assert pats["lbcs/default/mission/poses"] is Pose
    assert pats["lbcs/default/controller/param"] is ParamChange
    assert pats["lbcs/default/mission/outcome"] is MissionOutcome
