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

Anything else (bin/ext types, non-string map keys, float32, a non-minimal encoding from some
other encoder, bytes that are not msgpack) fails the check and the payload is stored as the
raw msgpack bytes, on a sibling channel of the same topic: nothing is ever altered.
"""

from __future__ import annotations

import json
from typing import Any

import msgpack

_packb = msgpack.packb
_unpackb = msgpack.unpackb
_dumps = json.JSONEncoder(ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode
_loads = json.loads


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
        text = _dumps(obj)
        if _packb(_loads(text)) != payload:
            return None
    except (TypeError, ValueError, OverflowError):
        return None
    return text.encode()


def to_wire(data: bytes) -> bytes:
    """The msgpack wire bytes of a payload stored as JSON by :func:`to_json`."""
    return _packb(_loads(data))
