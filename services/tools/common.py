"""What the bus tools (``lbcs topic``, ``lbcs node``) share: output, option types, keys, decoding,
and the per-vehicle view of the swarm-wide batches.

A plant may publish its poses only as swarm-wide batches (``plant/poses``, what ``lbcs up``
does) and the controller its commands as one batch per tick (``vehicle/cmds``) beside the
per-vehicle keys. :class:`VehicleView` makes ``plant/v0/pose``, ``plant/*/pose``,
``vehicle/*/cmd`` ... work either way: it also subscribes to the batch that carries those keys
and hands on each matching entry as the per-vehicle message on its per-vehicle key (an entry of
a vehicle seen on its own key is not handed on twice).
"""

from __future__ import annotations

import argparse
import math
import os
import queue
import re
import sys
import threading
import time
from dataclasses import dataclass, fields
from typing import Any, Callable, Iterable

import numpy as np

from services.core.exit_codes import EXIT_OK


class PipeClosed(Exception):
    """The reader of stdout went away (``lbcs topic echo KEY | head``)."""


# ----------------------------------------------------------------------------------------------
# Output


def emit(text: str) -> None:
    """Print one line (or block) and flush; a closed pipe becomes :class:`PipeClosed`."""
    try:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    except BrokenPipeError:
        raise PipeClosed() from None


def say(command: str, text: str) -> None:
    """One line for the user on stderr, ``lbcs COMMAND: TEXT``."""
    print(f"lbcs {command}: {text}", file=sys.stderr, flush=True)


def quiet_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush does not complain."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def run_quietly(body: Callable[[], int]) -> int:
    """Run a tool: Ctrl-C and a closed pipe end it with code 0 and no traceback."""
    try:
        return body()
    except KeyboardInterrupt:
        return EXIT_OK
    except PipeClosed:
        quiet_stdout()
        return EXIT_OK


def json_value(value: Any) -> Any:
    """A message field as JSON data: numpy arrays and tuples become lists, numpy scalars
    Python numbers, non-finite floats null."""
    if isinstance(value, np.ndarray):
        return json_value(value.tolist())
    if isinstance(value, np.generic):
        return json_value(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [json_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): json_value(v) for k, v in value.items()}
    return value


def message_to_json(msg: Any) -> dict[str, Any]:
    """A decoded message as a JSON object (field names as in interfaces/messages.py)."""
    return {f.name: json_value(getattr(msg, f.name)) for f in fields(msg)}


def text_value(value: Any, limit: int = 200) -> str:
    """One field for people: numbers as Python writes them, the rest as JSON, cut at ``limit``."""
    import json

    value = json_value(value)
    text = json.dumps(value) if isinstance(value, (dict, list, str)) or value is None else repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def period_stats(times_s: list[float]) -> dict[str, float | None]:
    """Rate and period statistics of arrival times (s), as ``ros2 topic hz`` gives them."""
    if len(times_s) < 2:
        return {"rate_hz": None, "min_period_s": None, "max_period_s": None, "std_period_s": None}
    periods = [b - a for a, b in zip(times_s, times_s[1:])]
    mean = sum(periods) / len(periods)
    std = math.sqrt(sum((p - mean) ** 2 for p in periods) / len(periods))
    return {"rate_hz": 1.0 / mean if mean > 0 else None, "min_period_s": min(periods),
            "max_period_s": max(periods), "std_period_s": std}


# ----------------------------------------------------------------------------------------------
# Fields


def field_path(text: str) -> tuple[str | int, ...]:
    """``a.b.3`` -> ("a", "b", 3): names, and list indexes as integers."""
    parts = text.split(".")
    if not text or any(not p for p in parts):
        raise ValueError(f"--field {text!r}: expected NAME[.NAME|.INDEX ...], e.g. x_m or lyapunov.0")
    return tuple(int(p) if p.isdigit() else p for p in parts)


def field_value(data: Any, path: tuple[str | int, ...]) -> Any:
    """The value at ``path`` in a message's JSON form; KeyError naming what is missing."""
    node = data
    for depth, part in enumerate(path):
        where = ".".join(map(str, path[:depth + 1]))
        if isinstance(part, int) and isinstance(node, list):
            if part >= len(node):
                raise KeyError(f"{where}: index {part} beyond the {len(node)} items")
            node = node[part]
        elif isinstance(node, dict) and str(part) in node:
            node = node[str(part)]
        else:
            have = ", ".join(node) if isinstance(node, dict) else type(node).__name__
            raise KeyError(f"{where}: no such field (fields: {have})")
    return node


def check_field(cls: Any, path: tuple[str | int, ...]) -> str | None:
    """Why ``path`` cannot be a field of messages of ``cls`` (None: it may be, or cls unknown)."""
    if cls is None or isinstance(path[0], int):
        return None if cls is None else f"--field must start with a field name, got {path[0]}"
    names = [f.name for f in fields(cls)]
    if path[0] not in names:
        return f"--field {'.'.join(map(str, path))}: {cls.TYPE_NAME} has no field {path[0]!r} (fields: {', '.join(names)})"
    return None


# ----------------------------------------------------------------------------------------------
# Keys and decoding


def resolve_key(text: str, prefix: str) -> str:
    """KEY relative to the prefix, or a full key under it; checked as a Zenoh key expression."""
    import zenoh

    key = text.strip()
    if not key:
        raise ValueError(f"KEY {text!r}: empty")
    if key != prefix and not key.startswith(prefix + "/"):
        key = f"{prefix}/{key.lstrip('/')}"
    try:
        zenoh.KeyExpr(key)
    except Exception as exc:  # zenoh's ZError, with the Rust source location at the end
        why = re.sub(r"\s+at \S+:\d+\.?$", "", str(exc)).strip()
        raise ValueError(f"KEY {text!r}: {key!r} is not a valid Zenoh key expression ({why})") from None
    return key


def expr_type(keys: Any, expr: str) -> Any:
    """The message type every key of ``expr`` carries, when the layout says (``plant/*/pose``)."""
    if "**" in expr or "$" in expr:
        return None
    return keys.message_type_for_key(expr.replace("/*/", "/id/").replace("/*", "/id"))


def decode_sample(keys: Any, key: str, payload: bytes) -> tuple[str | None, Any, str | None]:
    """(type name, message or None, rejection reason or None) of one payload on ``key``.

    The type comes from the key layout; on a key outside it, from the payload's ``_t``."""
    from interfaces.codec import try_decode
    from interfaces.messages import MESSAGE_TYPES_BY_NAME
    from interfaces.recording.wire_json import unpack

    cls = keys.message_type_for_key(key)
    if cls is None:
        obj = unpack(payload)
        name = obj.get("_t") if isinstance(obj, dict) else None
        cls = MESSAGE_TYPES_BY_NAME.get(name) if isinstance(name, str) else None
        if cls is None:
            return None, None, f"unknown key, payload of {len(payload)} bytes is not a typed message"
    result = try_decode(cls, payload)
    return cls.TYPE_NAME, result.msg, result.reason


@dataclass(frozen=True)
class Received:
    """One sample as the main thread takes it."""

    key: str
    payload: bytes
    rx_ns: int        # wall time of receipt
    t: float          # monotonic time of receipt
    msg: Any = None   # set for an entry of a batch (already decoded)
    via: str | None = None  # the batch key it came in


class Inbox:
    """Samples from Zenoh's callback thread, taken one by one in the main thread."""

    def __init__(self) -> None:
        self._q: queue.Queue[Received] = queue.Queue()

    def __call__(self, sample: Any) -> None:
        import zenoh

        if sample.kind != zenoh.SampleKind.PUT:
            return
        self._q.put(Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(), time.monotonic()))

    def put(self, item: Received) -> None:
        self._q.put(item)

    def get(self, timeout_s: float) -> Received | None:
        try:
            return self._q.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    def drain(self) -> Iterable[Received]:
        while True:
            try:
                yield self._q.get_nowait()
            except queue.Empty:
                return


def tool_session(args: argparse.Namespace) -> Any:
    """The session of a one-shot tool: where :func:`interfaces.session.resolve_target` says, and
    an error at once (unreachable, refused) when nothing answers there."""
    from interfaces.session import open_session, session_config_from_args

    return open_session(session_config_from_args(args, require_connect=True))


# ----------------------------------------------------------------------------------------------
# Per-vehicle keys from the batches

# (batch key, per-vehicle key pattern, per-vehicle key of an id), relative to the prefix
_BATCHES = (("plant/poses", "plant/*/pose", "plant/{}/pose"),
            ("vehicle/poses", "vehicle/*/pose", "vehicle/{}/pose"),
            ("vehicle/cmds", "vehicle/*/cmd", "vehicle/{}/cmd"))


def batch_sources(expr: str, prefix: str) -> list[tuple[str, str]]:
    """(batch key, per-vehicle key template) of every batch carrying keys that ``expr`` matches,
    unless ``expr`` matches the batch key itself (``vehicle/**``: the batches are shown as they are)."""
    import zenoh

    want = zenoh.KeyExpr(expr)
    out = []
    for batch, pattern, template in _BATCHES:
        if want.intersects(zenoh.KeyExpr(f"{prefix}/{pattern}")) and not want.intersects(zenoh.KeyExpr(f"{prefix}/{batch}")):
            out.append((f"{prefix}/{batch}", f"{prefix}/{template}"))
    return out


class VehicleView:
    """Subscribes to ``expr`` and to the batches that carry its per-vehicle keys; puts into
    ``inbox`` the samples of ``expr`` as they come, and every matching batch entry as the
    per-vehicle message (``Received.msg``, ``Received.via`` the batch key)."""

    def __init__(self, session: Any, keys: Any, expr: str, inbox: Inbox) -> None:
        import zenoh

        self._keys, self._expr, self._inbox = keys, zenoh.KeyExpr(expr), inbox
        self._match: dict[str, bool] = {}
        # The two subscriptions call back on different threads, and a key's first samples on its
        # own key may come after newer entries of it in a batch: the switch from batch to own key
        # must neither repeat nor reverse a message, so both paths decide under one lock, and a
        # key's own samples are shown only once newer than the last entry handed on from a batch.
        self._lock = threading.Lock()
        self._direct: set[str] = set()
        self._batch_stamp_ns: dict[str, int] = {}
        self._subs = [session.declare_subscriber(expr, self._on_direct)]
        self.sources = batch_sources(expr, keys.prefix)
        for batch, template in self.sources:
            self._subs.append(session.declare_subscriber(batch, self._batch_handler(batch, template)))

    def _on_direct(self, sample: Any) -> None:
        key = str(sample.key_expr)
        with self._lock:
            self._direct.add(key)
            last_ns = self._batch_stamp_ns.get(key)
            if last_ns is not None:
                if _stamp_ns(self._keys, key, sample) <= last_ns:
                    return  # handed on already, from a batch
                del self._batch_stamp_ns[key]
            self._inbox(sample)

    def _matches(self, key: str) -> bool:
        hit = self._match.get(key)
        if hit is None:
            import zenoh

            hit = self._match[key] = self._expr.intersects(zenoh.KeyExpr(key))
        return hit

    def _batch_handler(self, batch_key: str, template: str) -> Callable[[Any], None]:
        from interfaces.batches import command_at, pose_at
        from interfaces.codec import try_decode

        cls = self._keys.message_type_for_key(batch_key)
        entry: Callable[[Any, int], Any] = command_at if batch_key.endswith("/cmds") else pose_at

        def on_batch(sample: Any) -> None:
            import zenoh

            if sample.kind != zenoh.SampleKind.PUT:
                return
            rx_ns, t = time.time_ns(), time.monotonic()
            result = try_decode(cls, sample.payload.to_bytes())
            if result.msg is None:  # shown on the batch key by those who ask for it
                return
            with self._lock:
                for i, vid in enumerate(result.msg.vehicle_ids):
                    key = template.format(vid)
                    if self._matches(key) and key not in self._direct:
                        msg = entry(result.msg, i)
                        self._batch_stamp_ns[key] = max(msg.stamp_ns, self._batch_stamp_ns.get(key, msg.stamp_ns))
                        self._inbox.put(Received(key, b"", rx_ns, t, msg, batch_key))

        return on_batch

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def _stamp_ns(keys: Any, key: str, sample: Any) -> int:
    """The stamp of a per-vehicle sample; one that does not decode sorts after every stamp, so
    that it is shown (as rejected) rather than dropped."""
    from interfaces.codec import try_decode

    result = try_decode(keys.message_type_for_key(key), sample.payload.to_bytes())
    return sys.maxsize if result.msg is None else int(result.msg.stamp_ns)
