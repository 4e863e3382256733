"""Every JSON Schema the repository emits passes Foxglove's schema parser rules, and the rule
checker (interfaces/recording/schema_rules.py, written from Foxglove's parseJsonSchema.ts and
parseChannel.ts) refuses what Foxglove refuses."""

from __future__ import annotations

import json

import pytest

from interfaces.messages import MESSAGE_TYPES
from interfaces.recording.foxglove import (
    LYAPUNOV_SCHEMA, SPEEDS_SCHEMA, foxglove_schema, lyapunov_schema, speeds_schema,
)
from interfaces.recording.schema_rules import channel_problems, schema_problems
from interfaces.recording.writer import UNTYPED_SCHEMA
from interfaces.schemas import SCHEMA_DIR, json_schema


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.TYPE_NAME)
def test_every_message_schema_opens_in_foxglove(cls: type) -> None:
    assert schema_problems(json_schema(cls), cls.TYPE_NAME) == []
    on_disk = json.loads((SCHEMA_DIR / f"{cls.TYPE_NAME}.json").read_text())
    assert schema_problems(on_disk, cls.TYPE_NAME) == []
    assert on_disk["properties"]["_t"] == {"description": "Message type name.", "type": "string",
                                           "const": cls.TYPE_NAME}


def test_derived_and_official_schemas_open_in_foxglove() -> None:
    for schema in (LYAPUNOV_SCHEMA, SPEEDS_SCHEMA, lyapunov_schema(3), speeds_schema(["a", "b"]), UNTYPED_SCHEMA,
                   json.loads(foxglove_schema("SceneUpdate"))):
        assert schema_problems(schema) == []
    assert set(lyapunov_schema(3)["properties"]["L"]["properties"]) == {"L1", "L2", "L3"}


@pytest.mark.parametrize("bad, says", [
    ({"type": "object", "properties": {"_t": {"const": "Pose"}}}, 'unsupported type undefined'.replace("undefined", "null")),
    ({"type": "object"}, "'properties' mapping"),
    ({"type": "object", "properties": {"m": {"type": "object", "additionalProperties": {"type": "number"}}}},
     "'properties' mapping"),
    ({"type": "object", "properties": {"a": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}}},
     "array item type"),
    ({"type": "object", "properties": {"a": {"type": ["number", "null"]}}}, "unsupported type"),
    ({"type": "object", "properties": {"a": {"type": "null"}}}, "unsupported type"),
    ({"type": "object", "properties": {"a": {"$ref": "#/$defs/x"}}}, "unsupported type"),
    ({"type": "object", "properties": {"a": {"type": "string", "contentEncoding": "hex"}}}, "contentEncoding"),
    ({"type": "object", "properties": {"a": {"type": "array"}}}, "'items'"),
    ({"type": "object", "properties": {"a": {"oneOf": [{"const": "x"}]}}}, "numeric consts"),
    ({"type": "array"}, '"type": "object"'),
])
def test_rules_refuse_what_foxglove_refuses(bad: dict, says: str) -> None:
    problems = schema_problems(bad, "T")
    assert problems and says in problems[0], problems


def test_channel_rules() -> None:
    ok = json.dumps({"type": "object", "properties": {}})
    assert channel_problems("json", "jsonschema", ok) == []
    assert "not one Foxglove decodes" in channel_problems("msgpack", None, None)[0]
    assert "without a jsonschema schema" in channel_problems("json", None, None)[0]
    assert "needs schema encoding 'jsonschema'" in channel_problems("json", "protobuf", ok)[0]
    assert channel_problems("protobuf", "protobuf", b"\x0a\x00") == []
