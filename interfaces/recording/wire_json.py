"""Lossless conversion between a bus payload (msgpack) and its JSON form in a recording.

A recording stores each typed bus message as JSON so that Foxglove can show and plot it
(Foxglove decodes json, not msgpack). Replay and rerun need the exact wire bytes back, so a
payload is stored as JSON only when ``packb(loads(dumps(unpackb(payload)))) == payload``
holds, which :func:`to_json` checks on every message. Why it holds for our codec:

* integers: JSON has arbitrary-precision integers in Python, so int64/uint64 values (seq,
  stamp_ns up to 2**64 - 1) come back exactly; msgpack re-packs an int in its smallest form,
  which is what the codec wrote. (JavaScript viewers show integers above 2**53 rounded; the
  file itself holds them exactly.)
* floats: ``json.dumps`` writes the shortest repr that parses back to the same double, and a
  float stays a float (``1.0``, never ``1``); ``-0.0`` survives. NaN and +-inf are not JSON:
  the codec rejects them anyway, and a payload holding one is stored as msgpack instead.
* arrays come back as lists (msgpack writes tuples and lists alike); map order is kept.
* the buffer fields of a swarm-wide message (``PoseBatch``, ``CommandBatch``: one little-endian
  float64/int64/bool ``bin`` per field on the wire) are written as JSON arrays of their items
  (numbers, or true/false for a bool buffer), which Foxglove shows and plots; on the way back
  :func:`to_wire` packs them into the same bytes. Which fields are buffers, and of which item
  type, comes from the message's ``_t`` (its class in :mod:`interfaces.messages`), so a JSON
  file needs no side information to be turned back into the wire form.

Anything else (other bin/ext types, non-string map keys, float32, a non-minimal encoding from some
other encoder, bytes that are not msgpack) fails the check and the payload is stored as the
raw msgpack bytes, on a sibling channel of the same topic: nothing is ever altered.
"""

from __future__ import annotations

import json
from typing import Any

import msgpack
import numpy as np

from interfaces.codec import message_spec
from interfaces.messages import MESSAGE_TYPES

_packb = msgpack.packb
_unpackb = msgpack.unpackb
_dumps = json.JSONEncoder(ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode
_loads = json.loads

# JSON item type of each buffer kind: numbers, or true/false for a bool buffer (bytes 0/1)
_ITEM_DTYPES = {"float64": np.dtype("<f8"), "int64": np.dtype("<i8"), "bool": np.dtype("?")}


def _buffers(cls: type) -> dict[str, np.dtype[Any]]:
    spec = message_spec(cls)
    return {name: _ITEM_DTYPES[spec.meta[name]["dtype"]] for name, _ in spec.arrays}


# message type name -> {buffer field: item dtype}, for the message types that have buffers
BUFFERS: dict[str, dict[str, np.dtype[Any]]] = {cls.TYPE_NAME: b for cls in MESSAGE_TYPES if (b := _buffers(cls))}


def json_form(obj: Any) -> Any:
    """The JSON form of a decoded wire map: buffer fields as lists of items; anything else as is.

    A buffer whose length is not a whole number of items is left as bytes (the caller's JSON
    encoding then fails and the payload is kept as msgpack)."""
    fields = BUFFERS.get(obj.get("_t")) if isinstance(obj, dict) else None  # type: ignore[arg-type]
    if not fields:
        return obj
    out = dict(obj)
    for name, dt in fields.items():
        raw = out.get(name)
        if isinstance(raw, bytes) and len(raw) % dt.itemsize == 0:
            out[name] = np.frombuffer(raw, dtype=dt).tolist()
    return out


def wire_form(obj: Any) -> Any:
    """The inverse of :func:`json_form`: buffer fields packed back into little-endian bytes."""
    fields = BUFFERS.get(obj.get("_t")) if isinstance(obj, dict) else None  # type: ignore[arg-type]
    if not fields:
        return obj
    out = dict(obj)
    for name, dt in fields.items():
        items = out.get(name)
        if isinstance(items, list):
            arr = np.array(items, dtype=dt) if items else np.empty(0, dtype=dt)
            out[name] = arr.tobytes()
    return out


def unpack(payload: bytes) -> Any:
    """The decoded msgpack object, or None when the payload is not msgpack."""
    try:
        return _unpackb(payload, raw=False)
    except Exception:
        return None


def to_json(payload: bytes, obj: Any = None) -> bytes | None:
    """The JSON bytes of ``payload`` when they convert back to exactly ``payload``, else None.

    ``obj``: the already unpacked payload (saves a decode), or None to unpack here.
    """
    if obj is None:
        obj = unpack(payload)
        if obj is None:
            return None
    try:
        text = _dumps(json_form(obj))
        if _packb(wire_form(_loads(text))) != payload:
            return None
    except (TypeError, ValueError, OverflowError):
        return None
    return text.encode()


def to_wire(data: bytes) -> bytes:
    """The msgpack wire bytes of a payload stored as JSON by :func:`to_json`."""
    return _packb(wire_form(_loads(data)))
