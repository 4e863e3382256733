"""Recordings made before the safety layer stay readable: a version-1 ControllerStatus or
MissionOutcome decodes as one without the layer; an unknown version is still refused."""

from __future__ import annotations

import msgpack

from interfaces.codec import encode, try_decode
from interfaces.messages import ControllerStatus, MissionOutcome

NEW = ("safety_filter", "safety_modified", "safety_braking", "safety_exposed", "interventions", "safety_lag_s")


def _as_version_1(msg, drop) -> dict:
    data = msgpack.unpackb(encode(msg), raw=False)
    for key in drop:
        del data[key]
    data["_v"] = 1
    return data


def test_a_version_1_controller_status_reads_as_one_without_the_layer():
    msg = ControllerStatus(3, 125, 7, 2, 3, (1.0, 2.5, 0.0), 1.0, 2.0, 10.0, 1500, 80_000, 0, (100, -1),
                           ("v1",), (12.5,), False, False, 4, "m1", True, ("v0",), (), ("v1",), (3, 0))
    old = _as_version_1(msg, NEW)
    got = try_decode(ControllerStatus, msgpack.packb(old, use_bin_type=True))
    assert got.msg is not None, got.reason
    assert got.msg.safety_filter is False and got.msg.interventions == () and got.msg.tick == 7
    old["_v"] = 7
    refused = try_decode(ControllerStatus, msgpack.packb(old, use_bin_type=True))
    assert refused.msg is None and "expected schema version 3, got 7" in refused.reason


def test_a_version_2_controller_status_reads_with_the_layers_lag_not_reported():
    msg = ControllerStatus(3, 125, 7, 2, 3, (1.0, 2.5, 0.0), 1.0, 2.0, 10.0, 1500, 80_000, 0, (100, -1),
                           ("v1",), (12.5,), False, False, 4, "m1", True, ("v0",), (), ("v1",), (3, 0), 0.3)
    assert try_decode(ControllerStatus, encode(msg)).msg.safety_lag_s == 0.3
    old = _as_version_1(msg, ("safety_lag_s",))
    old["_v"] = 2
    got = try_decode(ControllerStatus, msgpack.packb(old, use_bin_type=True))
    assert got.msg is not None, got.reason
    assert got.msg.safety_lag_s == -1.0 and got.msg.safety_modified == ("v0",) and got.msg.interventions == (3, 0)


def test_a_version_1_outcome_reads_with_the_layer_unknown():
    msg = MissionOutcome(10, 132, "m1", "succeeded", "at rest", 55.0, ("v0", "v1"), (2.5, -1.0), 9.0,
                         0.4, 3.2, 0, 0, "on", (3, 0))
    got = try_decode(MissionOutcome, msgpack.packb(_as_version_1(msg, ("safety_filter", "interventions")),
                                                   use_bin_type=True))
    assert got.msg is not None and got.msg.safety_filter == "unknown" and got.msg.interventions == ()
