"""Codec: round trips, every kind of rejection, fuzzing, schema files up to date."""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from interfaces import schemas
from interfaces.codec import (
    DecodeError, RejectCounter, decode, encode, message_spec, try_decode,
)
from interfaces.messages import (
    MESSAGE_TYPES, Clock, Command, CommandBatch, ControllerStatus, Health, Impairment, LinkHealth, Mission,
    MissionOutcome, MissionStatus, ParamChange, ParamValues, Pose, PoseBatch,
)
from interfaces.scenario import scenario_from_dict, scenario_to_dict
from livebus import fuzz_examples


def scenario_dict() -> dict[str, Any]:
    s = scenario_from_dict({"vehicles": {"poses": [[0, 0, 0], [5, 0, 0]]}, "target": {"x": 50, "y": 50, "r": 5}})
    return scenario_to_dict(s)


def samples() -> dict[type, Any]:
    return {
        Pose: Pose("v0", 1, 123, 1.5, -2.0, 0.25, 0.5, -0.1),
        Command: Command("v0", 2, 124, 0.5, 0.1, 0.4, 0.3, 1, 123, 7, False),
        ControllerStatus: ControllerStatus(3, 125, 7, 2, 3, (1.0, 2.5, 0.0), 1.0, 2.0, 10.0, 1500, 80_000, 0,
                                           (100, -1), ("v1",), (12.5,), False, False, 4, "m1",
                                           True, ("v0",), (), ("v1",), (3, 0)),
        Mission: Mission(4, 126, "m1", scenario_dict()),
        Impairment: Impairment(5, 127, 0.2, 9, 0.05, 0.01, 20.0, 5.0, 0.1, 3),
        MissionStatus: MissionStatus(6, 128, "m1", "running", "", 1, 2, 30.0, 1.2, 0, False, 12.0),
        Clock: Clock(7, 129, 2.0, False),
        Health: Health(8, 130, "controller", "host-1", "running", 100, 2, {"Pose.x_m: not finite": 2}, 20.0, "ok"),
        LinkHealth: LinkHealth(9, 131, "v0", True, 0.3, "GUIDED", True, 1),
        MissionOutcome: MissionOutcome(10, 132, "m1", "succeeded", "at rest", 55.0, ("v0", "v1"),
                                       (2.5, -1.0), 9.0, 0.4, 3.2, 0, 0, "on", (3, 0)),
        ParamChange: ParamChange(11, 133, "m1", "controller.beta", "12", True, "", 40, 2_000_000_000),
        ParamValues: ParamValues(12, 134, "m1", 41, {"controller.beta": 12.0, "controller.form": "exact"}, 1),
        PoseBatch: PoseBatch(11, 133, ("v0", "v1", "v2"), np.array([4, 4, 5]), np.array([133, 133, 120]),
                             np.array([1.5, -3.0, 0.0]), np.array([-2.0, 4.0, 1e5]), np.array([0.25, -7.0, 0.0]),
                             np.array([0.5, 0.0, -1.0]), np.array([-0.1, 0.0, 0.3])),
        CommandBatch: CommandBatch(12, 134, 7, ("v0", "v1", "v2"), np.array([0.5, 0.0, -1.0]),
                                   np.array([0.1, 0.0, 0.2]), np.array([0.4, 0.0, 0.0]), np.array([0.3, 0.0, 1.0]),
                                   np.array([4, -1, 5]), np.array([133, -1, 120]), np.array([False, True, False])),
    }


def wire_map(msg: Any) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(data: Any) -> bytes:
    return msgpack.packb(data, use_bin_type=True)


def test_every_type_has_a_sample() -> None:
    assert set(samples()) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.TYPE_NAME)
def test_round_trip(cls: type) -> None:
    msg = samples()[cls]
    payload = encode(msg)
    assert decode(cls, payload) == msg
    data = msgpack.unpackb(payload, raw=False)
    assert data["_t"] == cls.TYPE_NAME and data["_v"] == cls.SCHEMA_VERSION >= 1
    assert set(data) == {f.name for f in dataclasses.fields(cls)} | {"_t", "_v"}


def test_int_accepted_for_float_and_becomes_float() -> None:
    data = wire_map(samples()[Pose]) | {"x_m": 3}
    msg = decode(Pose, pack(data))
    assert msg.x_m == 3.0 and type(msg.x_m) is float


def test_numpy_values_encode() -> None:
    np = pytest.importorskip("numpy")
    msg = Pose("v0", 1, 2, np.float64(1.0), 2.0, 3.0, 0.0, 0.0)
    assert decode(Pose, encode(dataclasses.replace(msg, seq=np.int64(4)))).seq == 4


def test_encode_check_rejects_bad_outgoing_message() -> None:
    with pytest.raises(ValueError, match="x_m"):
        encode(dataclasses.replace(samples()[Pose], x_m=math.nan), check=True)


def reject(cls: type, payload: Any) -> str:
    result = try_decode(cls, payload)
    assert not result.ok and result.msg is None
    assert result.key and result.reason
    with pytest.raises(DecodeError):
        decode(cls, payload)
    return result.reason


def mutated(cls: type, **changes: Any) -> bytes:
    return pack(wire_map(samples()[cls]) | changes)


def test_reject_not_a_map() -> None:
    assert "map" in reject(Pose, pack([1, 2, 3]))
    assert "map" in reject(Pose, pack(42))


def test_reject_truncated_and_random_bytes() -> None:
    payload = encode(samples()[Pose])
    assert "msgpack" in reject(Pose, payload[:-5])
    assert "msgpack" in reject(Pose, b"\xc1\xff\x00garbage")
    assert "msgpack" in reject(Pose, payload + b"\x00")  # trailing bytes
    assert "bytes" in reject(Pose, "not bytes")


def test_reject_wrong_type_name_and_version() -> None:
    assert "'_t'" in reject(Pose, encode(samples()[Command]))
    assert "'_v'" in reject(Pose, mutated(Pose, _v=2))
    assert "'_v'" in reject(Pose, mutated(Pose, _v=True))


def test_reject_missing_and_unknown_fields() -> None:
    data = wire_map(samples()[Pose])
    del data["y_m"]
    assert reject(Pose, pack(data)) == "field 'y_m': missing"
    assert reject(Pose, mutated(Pose, z_m=1.0)) == "field 'z_m': unknown field"


@pytest.mark.parametrize(("cls", "name", "value"), [
    (Pose, "x_m", "1.0"), (Pose, "seq", 1.0), (Pose, "seq", True), (Pose, "vehicle_id", 5),
    (Command, "hold", 1), (Command, "tick", None), (ControllerStatus, "lyapunov", 1.0),
    (ControllerStatus, "stale", [3]), (Health, "rejected_by_reason", [1]), (Mission, "scenario", [1]),
    (Clock, "speedup", True),
])
def test_reject_wrong_type(cls: type, name: str, value: Any) -> None:
    reason = reject(cls, mutated(cls, **{name: value}))
    assert f"field '{name}" in reason and "expected" in reason


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_reject_non_finite(value: float) -> None:
    reason = reject(Pose, mutated(Pose, x_m=value))
    assert reason.startswith("field 'x_m':") and "not allowed" in reason
    assert "field 'lyapunov[1]'" in reject(ControllerStatus, mutated(ControllerStatus, lyapunov=[0.0, value, 1.0]))


def test_nan_reason_text() -> None:
    assert reject(Pose, mutated(Pose, x_m=math.nan)) == "field 'x_m': NaN not allowed"


@pytest.mark.parametrize(("cls", "name", "value"), [
    (Impairment, "drop_prob", 1.5), (Impairment, "drop_prob", -0.1), (Impairment, "xi", 2.0),
    (Impairment, "pos_sigma_m", -1.0), (Impairment, "heading_sigma_rad", -0.1), (Impairment, "seed", -1),
    (Pose, "seq", -1), (Pose, "stamp_ns", -5), (ControllerStatus, "subsystem", 0),
    (ControllerStatus, "pose_age_ns", [-2]), (Clock, "speedup", 0.0), (LinkHealth, "system_id", 256),
    (MissionStatus, "landmark_index", 0), (Health, "rejected_by_reason", {"a": -1}),
])
def test_reject_out_of_range(cls: type, name: str, value: Any) -> None:
    reason = reject(cls, mutated(cls, **{name: value}))
    assert reason.startswith(f"field '{name}") and ("range" in reason or "must be" in reason)
    if not isinstance(value, (list, dict)):
        assert str(value) in reason


def test_reject_bad_strings() -> None:
    assert "exceeds 256" in reject(MissionStatus, mutated(MissionStatus, reason="x" * 257))
    assert "field 'vehicle_id'" in reject(Pose, mutated(Pose, vehicle_id="a/b"))
    assert "field 'vehicle_id'" in reject(Pose, mutated(Pose, vehicle_id=""))
    assert "field 'state'" in reject(MissionStatus, mutated(MissionStatus, state="exploded"))
    assert "field 'state'" in reject(Health, mutated(Health, state="dead"))


def test_reject_inconsistent_messages() -> None:
    assert "field 'subsystem'" in reject(ControllerStatus, mutated(ControllerStatus, subsystem=4))
    assert "field 'landmark_index'" in reject(MissionStatus, mutated(MissionStatus, landmark_index=4))
    assert "field 'scenario'" in reject(Mission, mutated(Mission, scenario={"vehicles": {}}))


def test_reject_oversize() -> None:
    assert "exceeds max 65536" in reject(Pose, b"\x00" * (64 * 1024 + 1))
    big = mutated(ControllerStatus, lyapunov=[0.0] * 4097, n_subsystems=4097)
    assert "field 'lyapunov'" in reject(ControllerStatus, big)
    assert message_spec(Mission).max_payload == 1024 * 1024
    assert "exceeds max 1048576" in reject(Mission, b"\x00" * (1024 * 1024 + 1))
    with pytest.raises(ValueError, match="exceeds"):
        encode(dataclasses.replace(samples()[Health], rejected_by_reason={f"k{i:05d}" + "x" * 250: 1 for i in range(256)}))


def test_reject_ext_types_and_non_string_keys() -> None:
    assert "msgpack" in reject(Pose, pack({1: 2}))
    assert "msgpack" in reject(Pose, msgpack.packb(msgpack.ExtType(5, b"abc")))


def test_reject_counter_counts_and_logs_throttled(caplog: pytest.LogCaptureFixture) -> None:
    counter = RejectCounter()

    def decoder(payload: bytes) -> Pose | None:  # how the services decode: try, count rejections
        result = try_decode(Pose, payload)
        counter.count(result)
        return result.msg

    assert decoder(encode(samples()[Pose])) == samples()[Pose]
    threads = [threading.Thread(target=lambda: [decoder(b"\xc1") for _ in range(100)]) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert decoder(mutated(Pose, x_m=math.nan)) is None
    assert counter.total == 401
    assert counter.snapshot() == {"Pose: invalid msgpack": 400, "Pose.x_m: not finite": 1}
    logger = logging.getLogger("test.reject")
    with caplog.at_level(logging.WARNING, logger="test.reject"):
        assert counter.maybe_log(logger, now=100.0)
        counter.add("k")
        assert not counter.maybe_log(logger, now=100.5)
        assert counter.maybe_log(logger, now=101.1)
        assert not counter.maybe_log(logger, now=105.0)  # nothing new
        counter.add("expected", warn=False)  # counted, not in the warning summary
        assert not counter.maybe_log(logger, now=110.0)
    assert len(caplog.records) == 2
    assert counter.snapshot()["expected"] == 1 and counter.total == 403


def test_reject_counter_bounds_distinct_keys() -> None:
    counter = RejectCounter(max_keys=3)
    for i in range(10):
        counter.add(f"k{i}")
    assert counter.snapshot() == {"k0": 1, "k1": 1, "k2": 1, "other": 7}


# ----------------------------------------------------------------------------------------------
# Fuzzing: try_decode never raises

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=300) | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=20,
)


@settings(max_examples=fuzz_examples(1500), deadline=None)
@given(payload=st.binary(max_size=300), cls=st.sampled_from(MESSAGE_TYPES))
def test_fuzz_random_bytes(payload: bytes, cls: type) -> None:
    result = try_decode(cls, payload)
    assert result.ok or result.reason


@settings(max_examples=fuzz_examples(1500), deadline=None)
@given(data=st.dictionaries(st.text(max_size=12), json_values, max_size=12), cls=st.sampled_from(MESSAGE_TYPES))
def test_fuzz_random_maps(data: dict[str, Any], cls: type) -> None:
    result = try_decode(cls, pack(data))
    assert result.ok or result.reason


@settings(max_examples=fuzz_examples(2500), deadline=None)
@given(cls=st.sampled_from(MESSAGE_TYPES), st_data=st.data())
def test_fuzz_mutated_valid_maps(cls: type, st_data: st.DataObject) -> None:
    data = wire_map(samples()[cls])
    names = sorted(data)
    for name in st_data.draw(st.lists(st.sampled_from(names), max_size=3)):
        data[name] = st_data.draw(json_values)
    if st_data.draw(st.booleans()):
        data.pop(st_data.draw(st.sampled_from(names)), None)
    result = try_decode(cls, pack(data))
    if result.ok:
        assert encode(result.msg) is not None
    else:
        assert result.reason and ("field" in result.reason or "payload" in result.reason)


# ----------------------------------------------------------------------------------------------
# JSON Schemas


def test_schema_files_up_to_date() -> None:
    assert schemas.stale_schemas() == [], "run: python -m interfaces.schemas"


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.TYPE_NAME)
def test_schema_shape(cls: type) -> None:
    schema = schemas.json_schema(cls)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["properties"]["_t"]["const"] == cls.TYPE_NAME
    assert set(schema["required"]) == set(wire_map(samples()[cls]))
    assert schema["additionalProperties"] is False


def test_schema_check_cli(tmp_path: Any) -> None:
    assert schemas.main(["--check", "--dir", str(tmp_path)]) == 1
    assert schemas.main(["--dir", str(tmp_path)]) == 0
    assert schemas.main(["--check", "--dir", str(tmp_path)]) == 0


# ----------------------------------------------------------------------------------------------
# Swarm-wide messages: buffers on the wire, checked as whole arrays


def buf(values: Any, dtype: str = "<f8") -> bytes:
    return np.asarray(values, dtype=dtype).tobytes()


def test_batch_arrays_travel_as_little_endian_buffers() -> None:
    msg = samples()[PoseBatch]
    data = wire_map(msg)
    assert data["x_m"] == buf([1.5, -3.0, 0.0]) and data["pose_seq"] == buf([4, 4, 5], "<i8")
    assert wire_map(samples()[CommandBatch])["hold"] == b"\x00\x01\x00"
    got = decode(PoseBatch, encode(msg))
    assert got.x_m.dtype == np.float64 and got.pose_stamp_ns.dtype == np.int64
    assert not got.x_m.flags.writeable  # a view of the payload: consumers copy before changing it
    assert decode(CommandBatch, encode(samples()[CommandBatch])).hold.dtype == np.bool_


def test_empty_batch_and_lists_encode() -> None:
    empty = PoseBatch(0, 5, (), *([np.zeros(0)] * 7))
    assert decode(PoseBatch, encode(empty)) == empty
    listed = dataclasses.replace(samples()[PoseBatch], x_m=[1.0, 2.0, 3.0])  # any sequence encodes
    assert decode(PoseBatch, encode(listed)).x_m.tolist() == [1.0, 2.0, 3.0]


@pytest.mark.parametrize(("cls", "changes", "reason"), [
    (PoseBatch, {"x_m": buf([0.0, math.nan, 1.0])}, "field 'x_m[1]': NaN not allowed"),
    (PoseBatch, {"y_m": buf([0.0, 1.0, math.inf])}, "field 'y_m[2]': inf not allowed"),
    (PoseBatch, {"x_m": buf([0.0, 2e6, 1.0])}, "field 'x_m[1]': 2000000.0 out of range [-1000000, 1000000]"),
    (PoseBatch, {"theta_rad": buf([0.0, 0.0, -1e5])}, "field 'theta_rad[2]': -100000.0 out of range [-10000, 10000]"),
    (PoseBatch, {"pose_seq": buf([1, -1, 2], "<i8")}, "field 'pose_seq[1]': -1 must be >= 0"),
    (PoseBatch, {"pose_stamp_ns": buf([133, 134, 1], "<i8")},
     "field 'pose_stamp_ns[1]': 134 is after the batch's stamp_ns 133"),
    (PoseBatch, {"v_m_s": buf([0.0, 1.0])}, "field 'v_m_s': 2 values for 3 vehicle_ids"),
    (PoseBatch, {"x_m": b"\x00" * 7}, "field 'x_m': 7 bytes is not a whole number of float64 items"),
    (PoseBatch, {"x_m": [1.0, 2.0, 3.0]}, "field 'x_m': expected binary buffer of little-endian float64, got list [1.0, 2.0, 3.0]"),
    (PoseBatch, {"vehicle_ids": ["v0", "v1", "v0"]}, "field 'vehicle_ids': 'v0' appears more than once"),
    (PoseBatch, {"vehicle_ids": ["v0", "a/b", "v2"]},
     "field 'vehicle_ids[1]': 'a/b' must be non-empty letters, digits, '_', '.' or '-'"),
    (PoseBatch, {"vehicle_ids": ["v0", 7, "v2"]}, "field 'vehicle_ids[1]': expected string, got int 7"),
    (PoseBatch, {"vehicle_ids": ["v0", "", "v2"]},
     "field 'vehicle_ids[1]': '' must be non-empty letters, digits, '_', '.' or '-'"),
    (CommandBatch, {"hold": b"\x00\x02\x00"}, "field 'hold[1]': byte 2 is not a boolean (0 or 1)"),
    (CommandBatch, {"pose_stamp_ns": buf([1, -2, 3], "<i8")}, "field 'pose_stamp_ns[1]': -2 must be >= -1"),
    (CommandBatch, {"w_rad_s": buf([0.0, 0.0, 0.0, 0.0])}, "field 'w_rad_s': 4 values for 3 vehicle_ids"),
    (CommandBatch, {"tick": -1}, "field 'tick': -1 out of range [0, 18446744073709551615]"),
])
def test_batch_rejections_name_the_field_and_item(cls: type, changes: dict[str, Any], reason: str) -> None:
    assert reject(cls, mutated(cls, **changes)) == reason
    key = try_decode(cls, mutated(cls, **changes)).key
    assert key.startswith(f"{cls.TYPE_NAME}.{next(iter(changes))}:") and "[" not in key  # bounded keys


def test_batch_helpers_round_trip_per_vehicle_messages() -> None:
    from interfaces.batches import command_batch, commands_of, pose_batch, poses_of

    pb = samples()[PoseBatch]
    poses = poses_of(pb)
    assert poses[2] == Pose("v2", 5, 120, 0.0, 1e5, 0.0, -1.0, 0.3)
    assert pose_batch(poses, pb.seq, pb.stamp_ns) == pb
    cb = samples()[CommandBatch]
    cmds = commands_of(cb)
    assert cmds[1] == Command("v1", 12, 134, 0.0, 0.0, 0.0, 0.0, -1, -1, 7, True)
    assert command_batch(cmds, cb.seq) == cb


def test_status_and_batches_carry_ten_thousand_vehicles() -> None:
    n = 10_000
    ids = tuple(f"ugv{i}" for i in range(n))
    status = dataclasses.replace(samples()[ControllerStatus], pose_age_ns=tuple(range(n)), stale=ids)
    assert decode(ControllerStatus, encode(status)) == status
    batch = PoseBatch(1, 10, ids, np.arange(n), np.full(n, 10), *([np.linspace(-1, 1, n)] * 5))
    assert decode(PoseBatch, encode(batch)) == batch
