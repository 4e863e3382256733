"""What Foxglove accepts as a channel: its JSON Schema parser's rules, written out as a checker.

Foxglove turns a ``jsonschema`` schema into the datatypes its panels use (message paths, the
Plot and Raw Messages panels) before it shows a single message; a schema it cannot parse
fails the whole topic ("Unsupported type undefined for ..."). The rules below follow its
parser (``packages/mcap-support/src/parseJsonSchema.ts`` and ``parseChannel.ts`` of the
open-source Foxglove Studio, the same code in its successors), rule by rule:

* a channel with message encoding ``json`` needs a schema with schema encoding ``jsonschema``
  (no schema at all is refused: "Message encoding json with no encoding is not supported");
  ``protobuf`` needs ``protobuf``; ``msgpack`` is not an encoding Foxglove decodes;
* the root, and every nested object, has ``"type": "object"`` and a ``properties`` mapping
  (the parser iterates it; a map whose keys are data gives ``"properties": {}``);
* every property has exactly one ``type`` among boolean, string, number, integer, object,
  array (``null``, a list of types, or none at all, e.g. a bare ``const`` or ``$ref``, fail);
* a string has no ``contentEncoding`` other than ``base64``;
* an array has an ``items`` schema whose type is boolean, string (no contentEncoding), number,
  integer or object: no arrays of arrays;
* a property with ``oneOf`` is an enum: every alternative a numeric ``const``.

:func:`schema_problems` returns every violation with its path; an empty list means Foxglove
parses the schema. It is pure and used by the tests on every schema the repository emits.
"""

from __future__ import annotations

import json
from typing import Any

FIELD_TYPES = ("boolean", "string", "number", "integer", "object", "array")
ITEM_TYPES = ("boolean", "string", "number", "integer", "object")
# message encoding -> the schema encoding Foxglove requires with it (None: no schema needed)
CHANNEL_ENCODINGS: dict[str, str | None] = {"json": "jsonschema", "protobuf": "protobuf",
                                            "flatbuffer": "flatbuffer", "ros1": "ros1msg",
                                            "cdr": "ros2msg"}


def schema_problems(schema: Any, name: str = "schema") -> list[str]:
    """Every reason Foxglove's JSON Schema parser would refuse ``schema`` (empty: accepted)."""
    out: list[str] = []
    _object(schema, name, out)
    return out


def channel_problems(message_encoding: str, schema_encoding: str | None, schema_data: bytes | str | None,
                     name: str = "channel") -> list[str]:
    """Why Foxglove would not open a channel of this encoding and schema (empty: it opens)."""
    if message_encoding not in CHANNEL_ENCODINGS:
        return [f"{name}: message encoding {message_encoding!r} is not one Foxglove decodes"]
    want = CHANNEL_ENCODINGS[message_encoding]
    if message_encoding == "json" and (not schema_encoding or not schema_data):
        return [f"{name}: json channel without a jsonschema schema (Foxglove refuses it)"]
    if want is not None and schema_encoding != want:
        return [f"{name}: message encoding {message_encoding!r} needs schema encoding {want!r}, "
                f"got {schema_encoding!r}"]
    if message_encoding != "json":
        return []
    try:
        schema = json.loads(schema_data) if schema_data else None
    except ValueError as exc:
        return [f"{name}: schema is not JSON ({exc})"]
    return schema_problems(schema, name)


def _object(schema: Any, path: str, out: list[str]) -> None:
    if not isinstance(schema, dict):
        out.append(f"{path}: a schema must be a JSON object, got {type(schema).__name__}")
        return
    if schema.get("type") != "object":
        out.append(f'{path}: expected "type": "object", got {json.dumps(schema.get("type"))}')
        return
    props = schema.get("properties")
    if not isinstance(props, dict):
        out.append(f"{path}: an object needs a 'properties' mapping (empty for a map), got "
                   f"{json.dumps(props)}")
        return
    for field, sub in props.items():
        _field(sub, f"{path}.{field}", out)


def _field(schema: Any, path: str, out: list[str]) -> None:
    if not isinstance(schema, dict):
        out.append(f"{path}: a property schema must be a JSON object")
        return
    if isinstance(schema.get("oneOf"), list):
        if not all(isinstance(a, dict) and isinstance(a.get("const"), (int, float))
                   and not isinstance(a.get("const"), bool) for a in schema["oneOf"]):
            out.append(f"{path}: oneOf alternatives must all be numeric consts")
        return
    kind = schema.get("type")
    if kind not in FIELD_TYPES:
        out.append(f"{path}: unsupported type {json.dumps(kind)} (one of {', '.join(FIELD_TYPES)})")
    elif kind == "string":
        if schema.get("contentEncoding") not in (None, "base64"):
            out.append(f"{path}: unsupported contentEncoding {json.dumps(schema['contentEncoding'])}")
    elif kind == "object":
        _object(schema, path, out)
    elif kind == "array":
        _items(schema.get("items"), f"{path}[]", out)


def _items(schema: Any, path: str, out: list[str]) -> None:
    if not isinstance(schema, dict):
        out.append(f"{path}: an array needs an 'items' schema")
        return
    kind = schema.get("type")
    if kind not in ITEM_TYPES:
        out.append(f"{path}: unsupported array item type {json.dumps(kind)} (one of {', '.join(ITEM_TYPES)})")
    elif kind == "string" and schema.get("contentEncoding") is not None:
        out.append(f"{path}: contentEncoding is not supported on array items")
    elif kind == "object":
        _object(schema, path, out)
