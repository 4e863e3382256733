"""The swarm-wide batches as JSON (recordings, the live Foxglove view): buffers as arrays of
items, valid against their schema, and back to exactly the wire bytes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from interfaces.batches import command_batch, pose_batch
from interfaces.codec import decode, encode
from interfaces.messages import Command, CommandBatch, Pose, PoseBatch
from interfaces.recording.wire_json import json_form, to_json, to_wire, unpack
from interfaces.schemas import json_schema


def _poses(n: int, rng: np.random.Generator) -> list[Pose]:
    xs = rng.uniform(-1e6, 1e6, size=(n, 5))
    xs[:, 2] = rng.uniform(-1e4, 1e4, size=n)  # headings are bounded tighter than positions
    xs[0, 3] = -0.0  # signed zero survives
    return [Pose(f"v{i}", int(rng.integers(0, 2**62)), int(rng.integers(0, 2**62)), *map(float, xs[i])) for i in range(n)]


@pytest.mark.parametrize("n", [1, 7, 1000])
def test_pose_batch_json_round_trip(n: int) -> None:
    import jsonschema

    rng = np.random.default_rng(n)
    batch = pose_batch(_poses(n, rng), seq=5)
    wire = encode(batch)
    text = to_json(wire)
    assert text is not None and to_wire(text) == wire
    obj = json.loads(text)
    assert obj["x_m"][0] == float(batch.x_m[0]) and len(obj["theta_rad"]) == n
    jsonschema.validate(obj, json_schema(PoseBatch))
    assert decode(PoseBatch, to_wire(text)) == batch


def test_command_batch_hold_is_boolean_and_exact() -> None:
    import jsonschema

    cmds = [Command(f"v{i}", 3, 9, 0.1 * i, -0.2, 0.3, 0.4, i - 1, 8 if i else -1, 12, i % 3 == 0) for i in range(5)]
    wire = encode(command_batch(cmds, 4))
    text = to_json(wire)
    assert text is not None and to_wire(text) == wire
    obj = json.loads(text)
    assert obj["hold"] == [True, False, False, True, False] and obj["pose_seq"][0] == -1
    jsonschema.validate(obj, json_schema(CommandBatch))


def test_empty_batch_and_what_is_not_exact() -> None:
    empty = encode(pose_batch([], seq=0, stamp_ns=0))
    assert to_wire(to_json(empty)) == empty
    bad = unpack(encode(pose_batch(_poses(2, np.random.default_rng(1)), 1)))
    bad["x_m"] = bad["x_m"][:-3]  # not a whole number of float64 items: kept as bytes, not JSON
    assert isinstance(json_form(bad)["x_m"], bytes)
    nan = dict(bad, x_m=np.array([np.nan, 1.0]).tobytes())
    import msgpack

    assert to_json(msgpack.packb(nan, use_bin_type=True)) is None  # NaN is no JSON: stored as msgpack
