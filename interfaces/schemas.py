"""JSON Schemas (draft 2020-12) of the wire messages, generated from the dataclasses.

``python -m interfaces.schemas`` rewrites ``interfaces/schemas/<TypeName>.json``;
``python -m interfaces.schemas --check`` exits 1 if any file is missing or out of date.
The schema describes a message's JSON form: the decoded msgpack map, ``_t`` and ``_v``
included, with each array field of a swarm-wide message (on the wire one little-endian ``bin``
buffer) as a JSON array of its items (``x-lbcs-buffer`` says how the wire packs it; the
conversion, lossless both ways, is :mod:`interfaces.recording.wire_json`). That JSON form is
what recordings store and the live Foxglove server sends. NaN and infinities, which JSON cannot
express, are rejected by the codec.

Every schema keeps to what Foxglove's JSON Schema parser accepts
(:mod:`interfaces.recording.schema_rules`): every property has one ``type``, every object has
``properties`` (empty for maps whose keys are data), no arrays of arrays.
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
import typing
from pathlib import Path
from typing import Any, Sequence

from interfaces.codec import message_spec
from interfaces.messages import ID_PATTERN, MAX_STR_LEN, MESSAGE_TYPES

SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"
DRAFT = "https://json-schema.org/draft/2020-12/schema"


def _number_schema(base: str, meta: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"type": base}
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None:
        key = "exclusiveMinimum" if meta.get("lo_open") else "minimum"
        out[key] = int(lo) if base == "integer" else float(lo)
    if hi is not None:
        out["maximum"] = int(hi) if base == "integer" else float(hi)
    return out


def _string_schema(meta: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "string", "maxLength": int(meta.get("max_len", MAX_STR_LEN))}
    if meta.get("ident"):
        out["minLength"] = 1
        out["pattern"] = ID_PATTERN
    if meta.get("choices"):
        out["enum"] = list(meta["choices"])
    return out


def _scalar_schema(hint: Any, meta: Any) -> dict[str, Any]:
    if hint is bool:
        return {"type": "boolean"}
    if hint is int:
        return _number_schema("integer", meta)
    if hint is float:
        return _number_schema("number", meta)
    if hint is str:
        return _string_schema(meta)
    raise TypeError(f"unsupported type {hint!r}")


def _array_schema(meta: Any) -> dict[str, Any]:
    """A buffer field: an array of its items in JSON; on the wire one little-endian msgpack bin."""
    items = {"float64": "number", "int64": "integer", "bool": "boolean"}[meta["dtype"]]
    item = _number_schema(items, meta) if items != "boolean" else {"type": "boolean"}
    size = {"float64": 8, "int64": 8, "bool": 1}[meta["dtype"]]
    return {"type": "array", "items": item, "maxItems": int(meta["max_items"]),
            "x-lbcs-buffer": {"dtype": meta["dtype"], "byteorder": "little", "itemBytes": size}}


def field_schema(hint: Any, meta: Any) -> dict[str, Any]:
    """The schema of one field from its type hint and metadata."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if meta.get("dtype"):
        out: dict[str, Any] = _array_schema(meta)
    elif origin is tuple:
        out = {"type": "array", "items": _scalar_schema(args[0], meta), "maxItems": int(meta["max_items"])}
        if meta.get("unique"):
            out["uniqueItems"] = True
    elif origin is dict and args == (str, int):
        out = {"type": "object", "properties": {}, "additionalProperties": _number_schema("integer", meta),
               "propertyNames": {"maxLength": MAX_STR_LEN}, "maxProperties": int(meta["max_items"])}
    elif origin is dict:  # keys are data (a scenario, parameter values): no fixed properties
        out = {"type": "object", "properties": {}}
    else:
        out = _scalar_schema(hint, meta)
    return {"description": meta["doc"], **out}


def json_schema(cls: type) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of message class ``cls`` on the wire."""
    spec = message_spec(cls)
    props: dict[str, Any] = {
        "_t": {"description": "Message type name.", "type": "string", "const": spec.name},
        "_v": {"description": "Schema version.", "type": "integer", "const": spec.version},
    }
    for name in spec.names:
        props[name] = field_schema(spec.hints[name], spec.meta[name])
    return {
        "$schema": DRAFT,
        "$id": f"urn:lbcs-swarm:interfaces:{spec.name}:v{spec.version}",
        "title": spec.name,
        "description": inspect.cleandoc(cls.__doc__ or ""),
        "type": "object",
        "properties": props,
        "required": ["_t", "_v", *spec.names],
        "additionalProperties": False,
    }


def schema_text(cls: type) -> str:
    """The file contents of ``cls``'s schema (stable formatting, trailing newline)."""
    return json.dumps(json_schema(cls), indent=2) + "\n"


def write_schemas(directory: Path = SCHEMA_DIR) -> list[Path]:
    """Write every message's schema into ``directory``; returns the paths written."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for cls in MESSAGE_TYPES:
        path = directory / f"{cls.TYPE_NAME}.json"
        path.write_text(schema_text(cls), encoding="utf-8")
        paths.append(path)
    return paths


def stale_schemas(directory: Path = SCHEMA_DIR) -> list[str]:
    """Names of the message types whose schema file is missing or differs from the generator."""
    stale = []
    for cls in MESSAGE_TYPES:
        path = directory / f"{cls.TYPE_NAME}.json"
        if not path.is_file() or path.read_text(encoding="utf-8") != schema_text(cls):
            stale.append(cls.TYPE_NAME)
    return stale


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m interfaces.schemas", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if any schema file is out of date")
    parser.add_argument("--dir", type=Path, default=SCHEMA_DIR, help="output directory")
    ns = parser.parse_args(argv)
    if ns.check:
        stale = stale_schemas(ns.dir)
        if stale:
            print(f"out of date: {', '.join(stale)}; run python -m interfaces.schemas", file=sys.stderr)
            return 1
        print("schemas up to date")
        return 0
    for path in write_schemas(ns.dir):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
