"""The one wire codec: msgpack maps with the dataclass field names plus ``_t`` and ``_v``.

``encode(msg)`` packs a message. ``try_decode(cls, payload)`` never raises on bad input: it
returns a :class:`Result` holding either the message or a rejection ``reason`` that names the
field and value (e.g. ``field 'x_m': NaN not allowed``) and a bounded ``key`` for counting
(e.g. ``Pose.x_m: not finite``). ``decode`` raises :class:`DecodeError` instead.
:class:`RejectCounter` counts rejections per key (thread-safe) and logs at most once per second.

Field lists and per-field checkers are built once per class, so the hot path is a ``packb`` of a
small dict on encode and an ``unpackb`` plus one closure call per field on decode. Array fields
(``np.ndarray``, swarm-wide messages) travel as msgpack ``bin`` holding one contiguous
little-endian buffer; they decode to read-only numpy views and are checked with whole-array
operations, and a tuple of ids is checked with one regular-expression match over all of them,
so no check does Python work per vehicle.
"""

from __future__ import annotations

import logging
import math
import operator
import re
import threading
import time
import typing
from dataclasses import fields
from typing import Any, Callable, Generic, NamedTuple, TypeVar

import msgpack
import numpy as np

from interfaces.messages import INT64_MAX, INT64_MIN, MAX_STR_LEN, ID_CHARS

M = TypeVar("M")
Checker = Callable[[Any], Any]

_LOG = logging.getLogger(__name__)
_packb = msgpack.packb
_unpackb = msgpack.unpackb
_isfinite = math.isfinite


class DecodeError(ValueError):
    """A payload was rejected. ``reason`` names the field and value; ``key`` is a bounded category."""

    def __init__(self, reason: str, key: str) -> None:
        super().__init__(reason)
        self.reason = reason
        self.key = key


class _Reject(Exception):
    __slots__ = ("key", "reason")

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason


class Result(NamedTuple, Generic[M]):
    """Outcome of :func:`try_decode`: ``msg`` on success, else ``reason`` and ``key``."""

    msg: M | None = None
    reason: str | None = None
    key: str | None = None

    @property
    def ok(self) -> bool:
        return self.msg is not None


# ----------------------------------------------------------------------------------------------
# Per-class specification


def _short(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _kind_name(value: Any) -> str:
    return type(value).__name__


def _range_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    def num(x: float) -> str:
        return repr(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(x)
    if lo is not None and hi is not None:
        return f"out of range {'(' if lo_open else '['}{num(lo)}, {num(hi)}]"
    if lo is not None:
        return f"must be {'>' if lo_open else '>='} {num(lo)}"
    return f"must be <= {num(hi)}"  # type: ignore[arg-type]


_ARRAY_DTYPES: dict[str, np.dtype[Any]] = {"float64": np.dtype("<f8"), "int64": np.dtype("<i8"), "bool": np.dtype("u1")}
_MIN, _MAX = np.minimum.reduce, np.maximum.reduce  # an array's extremes, without ndarray.min's Python layer


class _Field:
    """Builds the checker closure for one field from its type hint and metadata."""

    def __init__(self, tname: str, name: str, hint: Any, meta: Any) -> None:
        self.tname, self.name, self.meta = tname, name, meta
        self.hint = hint

    def reject(self, label: str, problem: str, detail: str) -> _Reject:
        return _Reject(f"{self.tname}.{self.name}: {problem}", f"field '{label}': {detail}")

    def number_checker(self, is_int: bool, label: str | None = None) -> Checker:
        lo, hi, lo_open = self.meta["lo"], self.meta["hi"], self.meta["lo_open"]
        label = label or self.name
        rng = _range_text(lo, hi, lo_open) if lo is not None or hi is not None else ""
        reject = self.reject

        def check_int(v: Any) -> int:
            if type(v) is not int:
                raise reject(label, "wrong type", f"expected integer, got {_kind_name(v)} {_short(v)}")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise reject(label, "out of range", f"{v} {rng}")
            return v

        def check_float(v: Any) -> float:
            t = type(v)
            if t is int:
                v = float(v)
            elif t is not float:
                raise reject(label, "wrong type", f"expected number, got {_kind_name(v)} {_short(v)}")
            elif not _isfinite(v):
                raise reject(label, "not finite", f"{'NaN' if v != v else repr(v)} not allowed")
            if (lo is not None and (v < lo or (lo_open and v == lo))) or (hi is not None and v > hi):
                raise reject(label, "out of range", f"{v!r} {rng}")
            return v

        return check_int if is_int else check_float

    def str_checker(self, label: str | None = None) -> Checker:
        max_len, ident, choices = self.meta["max_len"], self.meta["ident"], self.meta["choices"]
        label = label or self.name
        reject = self.reject

        def check(v: Any) -> str:
            if type(v) is not str:
                raise reject(label, "wrong type", f"expected string, got {_kind_name(v)} {_short(v)}")
            if len(v) > max_len:
                raise reject(label, "too long", f"string of {len(v)} chars exceeds {max_len}")
            if ident and (not v or not ID_CHARS.issuperset(v)):
                raise reject(label, "bad identifier",
                             f"{_short(v)} must be non-empty letters, digits, '_', '.' or '-'")
            if choices is not None and v not in choices:
                raise reject(label, "bad choice", f"{_short(v)} not one of {', '.join(choices)}")
            return v

        return check

    def bool_checker(self) -> Checker:
        name, reject = self.name, self.reject

        def check(v: Any) -> bool:
            if type(v) is not bool:
                raise reject(name, "wrong type", f"expected boolean, got {_kind_name(v)} {_short(v)}")
            return v

        return check

    def item_checker(self, item: Any, label: str) -> Checker:
        if item is int:
            return self.number_checker(True, label)
        if item is float:
            return self.number_checker(False, label)
        if item is str:
            return self.str_checker(label)
        raise TypeError(f"{self.tname}.{self.name}: unsupported item type {item!r}")

    def tuple_checker(self, item: Any) -> Checker:
        name, max_items, reject = self.name, self.meta["max_items"], self.reject
        checks: dict[int, Checker] = {}

        def item_check(i: int) -> Checker:
            c = checks.get(i)
            if c is None:
                c = checks[i] = self.item_checker(item, f"{name}[{i}]")
            return c

        fast = self.number_tuple_fast(item)

        def check(v: Any) -> tuple[Any, ...]:
            if type(v) is not list:
                raise reject(name, "wrong type", f"expected array, got {_kind_name(v)} {_short(v)}")
            if len(v) > max_items:
                raise reject(name, "too long", f"{len(v)} items exceeds {max_items}")
            if fast is not None:
                good = fast(v)
                if good is not None:
                    return good
            return tuple([item_check(i)(x) for i, x in enumerate(v)])

        return check

    def number_tuple_fast(self, item: Any) -> Callable[[list[Any]], tuple[Any, ...] | None] | None:
        """Numbers checked with C-level loops (types, finiteness, min, max); None when any item
        fails, and the per-item checker then names it. A per-vehicle tuple is 10,000 items."""
        if item not in (int, float):
            return None
        lo, hi, lo_open = self.meta["lo"], self.meta["hi"], self.meta["lo_open"]

        def in_range(v: list[Any]) -> bool:
            if lo is not None and (min(v) <= lo if lo_open else min(v) < lo):
                return False
            return hi is None or max(v) <= hi

        def ints(v: list[Any]) -> tuple[Any, ...] | None:
            return tuple(v) if not v or (set(map(type, v)) == {int} and in_range(v)) else None

        def floats(v: list[Any]) -> tuple[Any, ...] | None:
            if not v:
                return ()
            kinds = set(map(type, v))
            if not kinds <= {float, int} or not all(map(_isfinite, v)) or not in_range(v):
                return None
            return tuple(v) if kinds == {float} else tuple(map(float, v))

        return ints if item is int else floats

    def ident_tuple_checker(self) -> Checker:
        """Ids checked all at once (one join, one regex match); the per-item checker runs only to
        name the first bad item."""
        name, max_items, reject, unique = self.name, self.meta["max_items"], self.reject, self.meta["unique"]
        one = rf"[A-Za-z0-9_.\-]{{1,{int(self.meta['max_len'])}}}"
        pattern = re.compile(rf"(?:{one}\n)*{one}")
        slow = self.tuple_checker(str)

        def check(v: Any) -> tuple[str, ...]:
            if type(v) is not list or len(v) > max_items:
                return slow(v)
            try:
                ok = not v or pattern.fullmatch("\n".join(v)) is not None
            except TypeError:
                ok = False
            if not ok:
                return slow(v)
            if unique and len(set(v)) != len(v):
                seen: set[str] = set()
                dup = next(x for x in v if x in seen or seen.add(x))  # type: ignore[func-returns-value]
                raise reject(name, "duplicate", f"{_short(dup)} appears more than once")
            return tuple(v)

        return check

    def array_checker(self) -> Checker:
        """A little-endian buffer -> a read-only numpy array, checked with whole-array operations."""
        name, reject, max_items = self.name, self.reject, self.meta["max_items"]
        kind = self.meta["dtype"]
        dt = _ARRAY_DTYPES[kind]
        lo, hi, lo_open = self.meta["lo"], self.meta["hi"], self.meta["lo_open"]
        if kind == "int64":  # bounds beyond int64 say nothing about an int64 buffer
            lo = None if lo is not None and lo <= INT64_MIN else lo
            hi = None if hi is not None and hi >= INT64_MAX else hi
        rng = _range_text(lo, hi, lo_open) if lo is not None or hi is not None else ""

        native = dt.newbyteorder("=")
        reorder = native != dt  # little-endian on the wire: a copy only on a big-endian host
        finite_only = kind == "float64"
        bounded = lo is not None or hi is not None

        def within(a: np.ndarray) -> bool:
            """Every item finite and in range, from the two extremes (NaN propagates into both):
            two reductions where the item-wise checks below take six operations."""
            mn, mx = _MIN(a), _MAX(a)
            if finite_only and not (math.isfinite(mn) and math.isfinite(mx)):
                return False
            return ((lo is None or (mn > lo if lo_open else mn >= lo))
                    and (hi is None or mx <= hi))

        def first(bad: np.ndarray) -> int:
            return int(np.argmax(bad))

        def reject_item(a: np.ndarray) -> None:
            """Raise the rejection that names the first bad item (``a`` has one)."""
            if finite_only:
                finite = np.isfinite(a)
                if not finite.all():
                    i = first(~finite)
                    raise reject(f"{name}[{i}]", "not finite", f"{'NaN' if a[i] != a[i] else repr(float(a[i]))} not allowed")
            bad = np.zeros(a.shape, dtype=bool)
            if lo is not None:
                bad |= (a <= lo) if lo_open else (a < lo)
            if hi is not None:
                bad |= a > hi
            if bad.any():
                i = first(bad)
                raise reject(f"{name}[{i}]", "out of range", f"{a[i].item()!r} {rng}")

        def check(v: Any) -> np.ndarray:
            if type(v) is not bytes:
                raise reject(name, "wrong type", f"expected binary buffer of little-endian {kind}, got "
                                                 f"{_kind_name(v)} {_short(v)}")
            if len(v) % dt.itemsize:
                raise reject(name, "bad length", f"{len(v)} bytes is not a whole number of {kind} items")
            a = np.frombuffer(v, dtype=dt)
            if a.size > max_items:
                raise reject(name, "too long", f"{a.size} items exceeds {max_items}")
            if kind == "bool":
                if a.size and int(a.max()) > 1:
                    i = first(a > 1)
                    raise reject(f"{name}[{i}]", "wrong type", f"byte {int(a[i])} is not a boolean (0 or 1)")
                return a.view(np.bool_)
            if a.size and (finite_only or bounded) and not within(a):
                reject_item(a)
            return a.astype(native) if reorder else a

        return check

    def str_int_map_checker(self) -> Checker:
        name, max_items, reject = self.name, self.meta["max_items"], self.reject

        def check(v: Any) -> dict[str, int]:
            if type(v) is not dict:
                raise reject(name, "wrong type", f"expected map, got {_kind_name(v)} {_short(v)}")
            if len(v) > max_items:
                raise reject(name, "too long", f"{len(v)} entries exceeds {max_items}")
            out: dict[str, int] = {}
            for k, x in v.items():
                label = f"{name}[{_short(k)}]"
                if type(k) is not str or len(k) > MAX_STR_LEN:
                    raise reject(label, "bad key", f"keys must be strings of at most {MAX_STR_LEN} chars")
                out[k] = self.number_checker(True, label)(x)
            return out

        return check

    def any_map_checker(self) -> Checker:
        name, reject = self.name, self.reject

        def check(v: Any) -> dict[str, Any]:
            if type(v) is not dict:
                raise reject(name, "wrong type", f"expected map, got {_kind_name(v)} {_short(v)}")
            where = _non_finite_at(v, name)
            if where is not None:  # JSON-like data: NaN and inf have no meaning in a parameter
                raise reject(where, "not finite", "a NaN or infinite number")
            return v

        return check

    def checker(self) -> Checker:
        hint = self.hint
        if self.meta.get("dtype"):
            return self.array_checker()
        if hint is bool:
            return self.bool_checker()
        if hint in (int, float):
            return self.number_checker(hint is int)
        if hint is str:
            return self.str_checker()
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            if args[0] is str and self.meta["ident"] and self.meta["choices"] is None:
                return self.ident_tuple_checker()
            return self.tuple_checker(args[0])
        if origin is dict and args == (str, int):
            return self.str_int_map_checker()
        if origin is dict:
            return self.any_map_checker()
        raise TypeError(f"{self.tname}.{self.name}: unsupported field type {hint!r}")


def _non_finite_at(value: Any, path: str) -> str | None:
    """The path of the first NaN or infinite float inside nested maps and lists, or None."""
    if type(value) is float:
        return None if math.isfinite(value) else path
    if type(value) is dict:
        items: Any = value.items()
    elif type(value) in (list, tuple):
        items = enumerate(value)
    else:
        return None
    for k, item in items:
        found = _non_finite_at(item, f"{path}.{k}" if type(value) is dict else f"{path}[{k}]")
        if found is not None:
            return found
    return None


class MessageSpec:
    """Precomputed field names, getter and checkers of one message class."""

    def __init__(self, cls: type[Any]) -> None:
        self.cls = cls
        self.name: str = cls.TYPE_NAME
        self.version: int = cls.SCHEMA_VERSION
        self.max_payload: int = cls.MAX_PAYLOAD_BYTES
        hints = typing.get_type_hints(cls)
        dfields = fields(cls)
        self.names: tuple[str, ...] = tuple(f.name for f in dfields)
        self.hints: dict[str, Any] = {f.name: hints[f.name] for f in dfields}
        self.meta: dict[str, Any] = {f.name: f.metadata for f in dfields}
        self.checks: tuple[tuple[str, Checker], ...] = tuple(
            (f.name, _Field(self.name, f.name, hints[f.name], f.metadata).checker()) for f in dfields
        )
        self.getter = operator.attrgetter(*self.names)
        self.arrays: tuple[tuple[str, np.dtype], ...] = tuple(
            (f.name, _ARRAY_DTYPES[f.metadata["dtype"]]) for f in dfields if f.metadata.get("dtype"))
        self.allowed = frozenset(self.names) | {"_t", "_v"}
        self.n_keys = len(self.allowed)
        self.has_check = callable(getattr(cls, "check", None))
        # older schema versions still read (recordings): version -> the map upgraded in place
        self.upgrades: dict[int, Any] = dict(getattr(cls, "UPGRADES", {}))
        self.unpack_limits = {
            "max_str_len": self.max_payload, "max_bin_len": self.max_payload,
            "max_array_len": self.max_payload, "max_map_len": self.max_payload // 2, "max_ext_len": 0,
        }


_SPECS: dict[type, MessageSpec] = {}


def message_spec(cls: type) -> MessageSpec:
    """The cached :class:`MessageSpec` of a message class."""
    spec = _SPECS.get(cls)
    if spec is None:
        if not hasattr(cls, "TYPE_NAME") or not hasattr(cls, "SCHEMA_VERSION"):
            raise TypeError(f"{cls!r} is not an interfaces message class")
        spec = _SPECS[cls] = MessageSpec(cls)
    return spec


# ----------------------------------------------------------------------------------------------
# Encode


def _default(obj: Any) -> Any:
    """msgpack fallback: numpy scalars and arrays become plain Python values."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot encode {type(obj).__name__} {_short(obj)}")


def encode(msg: Any, *, check: bool = False) -> bytes:
    """Pack ``msg`` as a msgpack map; ``check=True`` also validates it as a receiver would."""
    spec = _SPECS.get(type(msg)) or message_spec(type(msg))
    data = {"_t": spec.name, "_v": spec.version}
    data.update(zip(spec.names, spec.getter(msg)))
    for name, dt in spec.arrays:
        data[name] = np.ascontiguousarray(data[name], dtype=dt).tobytes()
    payload: bytes = _packb(data, use_bin_type=True, default=_default)
    if len(payload) > spec.max_payload:
        raise ValueError(f"{spec.name}: encoded payload of {len(payload)} bytes exceeds {spec.max_payload}")
    if check:
        result = try_decode(type(msg), payload)
        if not result.ok:
            raise ValueError(f"{spec.name}: {result.reason}")
    return payload


# ----------------------------------------------------------------------------------------------
# Decode


def _unpack(spec: MessageSpec, payload: Any) -> dict[str, Any]:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise _Reject(f"{spec.name}: not bytes", f"payload: expected bytes, got {_kind_name(payload)}")
    if len(payload) > spec.max_payload:
        raise _Reject(f"{spec.name}: oversize",
                      f"payload: {len(payload)} bytes exceeds max {spec.max_payload}")
    try:
        obj = _unpackb(payload, raw=False, strict_map_key=True, use_list=True, **spec.unpack_limits)
    except Exception as exc:  # untrusted bytes: any parser failure is a rejection
        raise _Reject(f"{spec.name}: invalid msgpack",
                      f"payload: not valid msgpack ({type(exc).__name__}: {_short(str(exc), 80)})") from None
    if type(obj) is not dict:
        raise _Reject(f"{spec.name}: not a map", f"payload: expected a msgpack map, got {_kind_name(obj)}")
    return obj


def _check_header(spec: MessageSpec, obj: dict[str, Any]) -> None:
    t = obj.get("_t")
    if t != spec.name:
        raise _Reject(f"{spec.name}._t: wrong type", f"field '_t': expected {spec.name!r}, got {_short(t)}")
    v = obj.get("_v")
    if type(v) is not int or v != spec.version:
        raise _Reject(f"{spec.name}._v: wrong version",
                      f"field '_v': expected schema version {spec.version}, got {_short(v)}")
    if len(obj) != spec.n_keys:
        for key in obj:
            if key not in spec.allowed:
                raise _Reject(f"{spec.name}: unknown field", f"field {_short(key)}: unknown field")


def _build(spec: MessageSpec, obj: dict[str, Any]) -> Any:
    v = obj.get("_v")
    if spec.upgrades and type(v) is int and v in spec.upgrades and obj.get("_t") == spec.name:
        spec.upgrades[v](obj)
        obj["_v"] = spec.version
    _check_header(spec, obj)
    values = []
    for name, check in spec.checks:
        try:
            value = obj[name]
        except KeyError:
            raise _Reject(f"{spec.name}.{name}: missing", f"field '{name}': missing") from None
        values.append(check(value))
    msg = spec.cls(*values)
    if spec.has_check:
        problem = msg.check()
        if problem is not None:
            match = re.match(r"field '([^'\[]+)", problem)  # the field, not the item: a bounded key
            where = f".{match.group(1)}" if match else ""
            raise _Reject(f"{spec.name}{where}: inconsistent", problem)
    return msg


def try_decode(cls: type[M], payload: Any) -> Result[M]:
    """Decode and validate; never raises on bad input (the reason is in the :class:`Result`)."""
    spec = _SPECS.get(cls) or message_spec(cls)
    try:
        return Result(_build(spec, _unpack(spec, payload)))
    except _Reject as rej:
        return Result(None, rej.reason, rej.key)
    except Exception as exc:  # a bug in a check(): reject, and say so loudly
        _LOG.exception("unexpected error decoding %s", spec.name)
        return Result(None, f"payload: internal decode error ({type(exc).__name__}: {_short(str(exc), 80)})",
                      f"{spec.name}: internal error")


def decode(cls: type[M], payload: Any) -> M:
    """Decode and validate; raises :class:`DecodeError` naming the field on rejection."""
    result = try_decode(cls, payload)
    if result.msg is None:
        raise DecodeError(result.reason or "rejected", result.key or "rejected")
    return result.msg


# ----------------------------------------------------------------------------------------------
# Counting rejections


class RejectCounter:
    """Thread-safe rejection counts per reason key, with throttled logging.

    At most ``max_keys`` distinct keys are kept; further ones are counted under ``"other"``.
    When ``logger`` is given, :meth:`add` logs a summary at most once per ``interval_s``.
    """

    def __init__(self, logger: logging.Logger | None = None, *, interval_s: float = 1.0,
                 max_keys: int = 64) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._total = 0
        self._since_log = 0
        self._last_detail = ""
        self._last_log = -math.inf
        self._logger = logger
        self._interval_s = interval_s
        self._max_keys = max_keys

    def add(self, key: str, detail: str | None = None, *, warn: bool = True) -> None:
        """Count one rejection under ``key``. ``warn=False``: an expected one (a start-up race,
        nothing wrong with the sender): counted as any other, left out of the warning summary."""
        with self._lock:
            if key not in self._counts and len(self._counts) >= self._max_keys:
                key = "other"
            self._counts[key] = self._counts.get(key, 0) + 1
            self._total += 1
            if warn:
                self._since_log += 1
                self._last_detail = detail or key
        if self._logger is not None and warn:
            self.maybe_log(self._logger)

    def count(self, result: Result[Any]) -> bool:
        """Count ``result`` if it is a rejection; returns ``result.ok``."""
        if result.msg is None:
            self.add(result.key or "rejected", result.reason)
            return False
        return True

    @property
    def total(self) -> int:
        with self._lock:
            return self._total

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def maybe_log(self, logger: logging.Logger, *, now: float | None = None) -> bool:
        """Log the rejections since the last log, at most once per ``interval_s``; True if logged."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self._since_log == 0 or now - self._last_log < self._interval_s:
                return False
            since, total, last = self._since_log, self._total, self._last_detail
            self._since_log, self._last_log = 0, now
        logger.warning("rejected %d payload(s) since last report (total %d); last: %s", since, total, last)
        return True
