"""Messages declared once: @message gives each class its constants, dataclass shape and equality."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from interfaces import messages
from interfaces.codec import decode, encode
from interfaces.messages import (
    DEFAULT_MAX_PAYLOAD, MESSAGE_TYPES, MESSAGE_TYPES_BY_NAME, Clock, CommandBatch, Message, Pose, PoseBatch,
    array_spec, message, spec,
)


def test_every_declared_message_is_listed_once_in_declaration_order() -> None:
    declared = [v for v in vars(messages).values()
                if isinstance(v, type) and issubclass(v, Message) and v is not Message]
    assert list(MESSAGE_TYPES) == declared and len(MESSAGE_TYPES) == 14
    assert set(MESSAGE_TYPES_BY_NAME) == {cls.TYPE_NAME for cls in MESSAGE_TYPES}
    # fields added later: issue 19 (LinkHealth; the safety layer's in ControllerStatus and
    # MissionOutcome; the lag it assumed, in ControllerStatus), issue 20 (a sender's instance, a mission id, progress)
    versions = {"Clock": 2, "Health": 2, "Impairment": 2, "LinkHealth": 3, "ControllerStatus": 3,
                "MissionOutcome": 2}
    assert all(cls.TYPE_NAME == cls.__name__ and cls.SCHEMA_VERSION == versions.get(cls.__name__, 1)
               for cls in MESSAGE_TYPES)


def test_constants_and_dataclass_shape() -> None:
    assert Pose.MAX_PAYLOAD_BYTES == DEFAULT_MAX_PAYLOAD and PoseBatch.MAX_PAYLOAD_BYTES == 32 * 1024 * 1024
    for cls in MESSAGE_TYPES:
        params = cls.__dataclass_params__  # type: ignore[attr-defined]
        assert params.frozen and "__dict__" not in dir(cls), cls  # frozen and slotted
    pose = Pose("v0", 1, 2, 3.0, 4.0, 0.5, 0.1, 0.2)  # positional, in declaration order
    assert [f.name for f in dataclasses.fields(pose)][:3] == ["vehicle_id", "seq", "stamp_ns"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        pose.x_m = 1.0  # type: ignore[misc]
    assert hash(pose) == hash(Pose("v0", 1, 2, 3.0, 4.0, 0.5, 0.1, 0.2))


def test_array_messages_compare_item_by_item_and_are_unhashable() -> None:
    assert PoseBatch.ARRAYS == ("pose_seq", "pose_stamp_ns", "x_m", "y_m", "theta_rad", "v_m_s", "w_rad_s")
    assert CommandBatch.ARRAYS[0] == "v_m_s" and Clock.ARRAYS == ()
    ids = ("a", "b")

    def batch(x: float) -> PoseBatch:
        return PoseBatch(1, 10, ids, np.array([1, 2]), np.array([5, 6]), np.array([x, 2.0]), np.zeros(2),
                         np.zeros(2), np.zeros(2), np.zeros(2))

    assert batch(1.0) == batch(1.0) and batch(1.0) != batch(1.5)
    assert decode(PoseBatch, encode(batch(1.0))) == batch(1.0)
    with pytest.raises(TypeError):
        hash(batch(1.0))


def test_a_new_message_needs_only_the_decorator() -> None:
    @message("Probe", version=3, max_payload=512)
    class Probe(Message):
        """A probe."""

        seq: int = spec("seq", lo=0)
        stamp_ns: int = spec("stamp", lo=0)
        values: np.ndarray = array_spec("values", "float64")

    p = Probe(1, 2, np.array([1.0, 2.0]))
    assert (Probe.TYPE_NAME, Probe.SCHEMA_VERSION, Probe.MAX_PAYLOAD_BYTES, Probe.ARRAYS) == ("Probe", 3, 512, ("values",))
    assert decode(Probe, encode(p)) == p
    with pytest.raises(ValueError, match="exceeds 512"):
        encode(Probe(1, 2, np.zeros(100)))


def test_declaration_mistakes_are_named() -> None:
    with pytest.raises(TypeError, match="must subclass"):
        message("Loose", version=1)(type("Loose", (), {}))
    with pytest.raises(ValueError, match="version"):
        message("Bad", version=0)
    with pytest.raises(ValueError, match="identifier"):
        message("not a name", version=1)
