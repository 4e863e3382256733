"""``lbcs topic pub KEY JSON``: put one typed message (or ``--count N`` at ``--rate HZ``) on KEY.

The payload is the message as JSON (or json5: ``{x_m: 1.5}``), validated as the message type
of KEY before anything is sent, with the receivers' own decoder (:func:`interfaces.codec.try_decode`):
a missing, unknown, mistyped or out-of-range field is refused naming the field, exit 2. So that
a message is quick to write:

- ``seq`` may be left out (0, 1, 2, ... per message);
- ``stamp_ns`` may be left out or be ``"now"``: the bus clock, i.e. the latest simulated
  ``Clock`` (advanced by its speed-up since it arrived) when the system runs on simulated time,
  else wall time;
- on a per-vehicle key ``vehicle_id`` may be left out (the key's id), and must match the key
  when given (every service rejects a payload whose id disagrees with its key);
- the arrays of a batch are JSON lists (``"x_m": [0.0, 1.5]``).

Like ``ros2 topic pub``, it waits (at most ``--timeout`` s) until a subscriber matches before
the first message, so that nothing is sent into the void; with none, it still sends and exits 1.
Request keys answered by a queryable (``controller/param/set``) are refused: ``lbcs param`` and
``lbcs impair`` make those requests and wait for the answer.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from typing import Any

from services.core.args import positive, positive_int
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from services.tools.common import emit, message_to_json, resolve_key, say

# Keys that are queries (answered), not topics: a put there reaches nobody.
QUERY_KEYS = {"controller/param/set": "lbcs param set", "controller/param/get": "lbcs param get",
              "mission/poses": None}
CLOCK_WAIT_S = 1.0  # how long a message stamped "now" waits for the simulated clock, if there is one
_ARRAY_KINDS = {"float64": ((int, float), "numbers"), "int64": ((int,), "integers"), "bool": ((bool,), "booleans")}


class PubError(ValueError):
    """A message that cannot be sent as given; one line naming the field."""


def parse_json(text: str) -> dict[str, Any]:
    import json5

    try:
        data = json5.loads(text)
    except ValueError as exc:
        raise PubError(f"JSON {text[:60]!r}: does not parse ({exc})") from None
    if not isinstance(data, dict):
        raise PubError(f"JSON {text[:60]!r}: must be an object of field: value, e.g. '{{\"x_m\": 1.5}}'")
    return data


def _array_bytes(name: str, dtype: str, value: Any) -> Any:
    import numpy as np

    if not isinstance(value, list):
        return value  # the decoder names the wrong type
    kinds, what = _ARRAY_KINDS[dtype]
    for i, v in enumerate(value):
        if not isinstance(v, kinds) or (dtype != "bool" and isinstance(v, bool)):
            raise PubError(f"field '{name}[{i}]': expected {what[:-1]}, got {type(v).__name__} {v!r}")
    return np.asarray(value, dtype=dtype).astype(np.dtype(dtype).newbyteorder("<")).tobytes()


def build(keys: Any, key: str, data: dict[str, Any], *, seq: int, stamp_ns: int) -> tuple[bytes, Any]:
    """(wire payload, decoded message) of ``data`` for ``key``: validated as the receivers do."""
    import msgpack

    from interfaces.codec import encode, message_spec, try_decode

    cls = keys.message_type_for_key(key)
    spec = message_spec(cls)
    data = dict(data)
    for head, want in (("_t", spec.name), ("_v", spec.version)):
        if head in data and data.pop(head) != want:
            raise PubError(f"field '{head}': {key} carries {spec.name} version {spec.version}")
    names = list(spec.names)
    unknown = [k for k in data if k not in names]
    if unknown:
        raise PubError(f"{spec.name}: unknown field {unknown[0]!r} (a {spec.name} has {', '.join(names)})")
    data.setdefault("seq", seq)
    if data.get("stamp_ns", "now") == "now":
        data["stamp_ns"] = stamp_ns
    if "vehicle_id" in names:
        try:
            vid = keys.vehicle_id_from_key(key)
        except ValueError:
            vid = None
        if vid is not None:
            given = data.setdefault("vehicle_id", vid)
            if given != vid:
                raise PubError(f"field 'vehicle_id': {given!r}, but {key} is the key of vehicle {vid!r}")
    missing = [n for n in names if n not in data]
    if missing:
        raise PubError(f"{spec.name}: missing field{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                       f"(a {spec.name} has {', '.join(names)})")
    for name, dtype in spec.arrays:
        data[name] = _array_bytes(name, str(dtype), data[name])
    try:
        payload = msgpack.packb({"_t": spec.name, "_v": spec.version, **data}, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise PubError(f"{spec.name}: cannot encode ({exc})") from None
    result = try_decode(cls, payload)
    if result.msg is None:
        raise PubError(f"{spec.name}: {result.reason}")
    return encode(result.msg), result.msg


class BusClock:
    """The bus's clock: the latest simulated Clock, advanced by its speed-up, else wall time."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._last: tuple[int, float, float, bool] | None = None  # stamp_ns, monotonic, speedup, paused
        self._seen = threading.Event()

    def on_clock(self, msg: Any, key: str, rx_ns: int) -> None:
        with self._lock:
            self._last = (msg.stamp_ns, time.monotonic(), msg.speedup, msg.paused)
        self._seen.set()

    def wait(self, timeout_s: float) -> bool:
        """True once a simulated Clock arrived (the plant puts one every 10 ms of wall time)."""
        return self._seen.wait(timeout_s)

    def now_ns(self) -> int:
        with self._lock:
            last = self._last
        if last is None:
            return time.time_ns()
        stamp, at, speedup, paused = last
        return stamp if paused else stamp + int((time.monotonic() - at) * speedup * 1e9)

    @property
    def simulated(self) -> bool:
        return self._last is not None


def topic_pub(args: argparse.Namespace) -> int:
    import zenoh

    from interfaces.codec import RejectCounter
    from interfaces.messages import Clock
    from interfaces.session import MSGPACK_ENCODING, keys_from_args, subscribe_typed
    from services.tools.common import tool_session

    keys = keys_from_args(args)
    try:
        key = resolve_key(args.key, keys.prefix)
        problem = key_problem(keys, key)
        if problem is not None:
            raise PubError(problem)
        data = parse_json(args.message)
        build(keys, key, data, seq=0, stamp_ns=0)  # refused before anything is sent
    except (PubError, ValueError) as exc:
        say("topic pub", f"error: {exc}")
        return EXIT_USAGE
    clock = BusClock()
    with tool_session(args) as session:
        clock_sub = subscribe_typed(session, keys.clock, Clock, clock.on_clock, RejectCounter())
        pub = session.declare_publisher(key, encoding=zenoh.Encoding(MSGPACK_ENCODING), express=True,
                                        allowed_destination=zenoh.Locality.REMOTE)
        try:
            matched = wait_matching(pub, args.timeout)
            if data.get("stamp_ns", "now") == "now":
                clock.wait(CLOCK_WAIT_S)  # on simulated time, stamp in it
            period = 1.0 / args.rate if args.rate else 0.0
            next_at = time.monotonic()
            for i in range(args.count):
                payload, msg = build(keys, key, data, seq=i, stamp_ns=clock.now_ns())
                pub.put(payload)
                body = {"key": key, "type": type(msg).TYPE_NAME, "msg": message_to_json(msg)}
                emit(json.dumps(body) if args.json else f"publishing #{i + 1}: {json.dumps(body['msg'])}")
                next_at += period
                if i + 1 < args.count:
                    time.sleep(max(0.0, next_at - time.monotonic()))
        finally:
            pub.undeclare()
            clock_sub.undeclare()
    if not matched:
        say("topic pub", f"no subscriber to {key} within {args.timeout:g} s: the message{'s' if args.count > 1 else ''} "
                         "reached nobody (is a system running with this --prefix?)")
        return EXIT_FAILED
    return EXIT_OK


def key_problem(keys: Any, key: str) -> str | None:
    """Why nothing can be published on ``key`` (None: it is a typed key)."""
    if any(c in key for c in "*$"):
        return f"KEY {key!r}: a wildcard; topic pub puts on one key"
    rel = key[len(keys.prefix) + 1:]
    if rel in QUERY_KEYS:
        tool = QUERY_KEYS[rel]
        return f"KEY {key!r}: a request key answered by a queryable{', use ' + tool if tool else ''}"
    if keys.message_type_for_key(key) is None:
        typed = ", ".join(k[len(keys.prefix) + 1:] for k, _ in keys.patterns())
        return f"KEY {key!r}: carries no message type (typed keys under the prefix: {typed})"
    return None


def wait_matching(pub: Any, timeout_s: float) -> bool:
    """True once a subscriber (outside this process) matches ``pub``; False after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        status = pub.matching_status
        if bool(getattr(status, "matching", status)):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def add_parser(sub: Any) -> None:
    from interfaces.session import add_session_args

    p = sub.add_parser("pub", help="publish a typed message on KEY (validated first)",
                       description="Publish the message JSON on KEY, validated as KEY's message type "
                                   "first (a bad field is refused by name). seq, stamp_ns (\"now\": the "
                                   "bus clock) and a per-vehicle key's vehicle_id may be left out.",
                       epilog="examples: lbcs topic pub mission/impairment/set '{xi: 0, xi_seed: 0, "
                              "pos_sigma_m: 0.2, heading_sigma_rad: 0, delay_ms: 0, jitter_ms: 0, "
                              "drop_prob: 0, seed: 1}'; lbcs topic pub plant/v9/pose "
                              "'{x_m: 1, y_m: 2, theta_rad: 0, v_m_s: 0, w_rad_s: 0}' --count 10 --rate 50")
    p.add_argument("key", metavar="KEY", help="a key (no wildcards), relative to --prefix or full")
    p.add_argument("message", metavar="JSON", help="the message's fields as a JSON (or json5) object")
    p.add_argument("--count", type=positive_int, default=1, metavar="N",
                   help="publish N messages (default 1)")
    p.add_argument("--rate", type=positive, default=None, metavar="HZ",
                   help="messages per second with --count (default: back to back)")
    p.add_argument("--timeout", type=positive, default=5.0, metavar="S",
                   help="wait at most S seconds for a subscriber before the first message (default 5)")
    p.add_argument("--json", action="store_true", help="print each message sent as one JSON object")
    add_session_args(p)
