"""Zenoh session setup, typed publisher and typed subscriber helpers.

Configuration precedence: command line > Zenoh json5 config file > our defaults. Our defaults:
peer mode, listen on loopback only (``tcp/127.0.0.1:0`` for peers, ``tcp/127.0.0.1:7447`` for a
router, nothing for clients), multicast scouting off, gossip scouting on (peers need it to learn
about each other through a common peer or router).

Where a command connects (:func:`resolve_target`): ``--connect``/``--listen``/``--zenoh-config``
> the running system found in the runtime files (:mod:`interfaces.discovery`: the ``lbcs up`` of
``--prefix``, or the only one running, or the only ``lbcs router``) > ``LOCAL_UP_ENDPOINT``, said
on stderr. The prefix, when ``--prefix`` is not given, is the system's found.

Every mistake in what a session is told (a config file that is missing or does not parse, a
mode, an endpoint, a listen endpoint in use) raises :class:`SessionConfigError` with one line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Generic, Sequence, TypeVar

import json5
import zenoh

from interfaces import discovery
from interfaces.codec import RejectCounter, encode, message_spec, try_decode
from interfaces.keys import DEFAULT_PREFIX, Keys
from interfaces.session_errors import SessionConfigError, SessionOpenError, config_lookup, explain_connect_error

M = TypeVar("M")
Handler = Callable[[Any, str, int], None]

_LOG = logging.getLogger(__name__)
MODES = ("peer", "client", "router")
MSGPACK_ENCODING = "application/msgpack"
_ENDPOINT = re.compile(
    r"^(?:(?:tcp|udp|tls|quic|ws)/(?:\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})"
    r"|unixsock-stream/[^#?\s]+)(?:[#?]\S*)?$"
)
_DEFAULT_LISTEN = {"peer": ["tcp/127.0.0.1:0"], "router": ["tcp/127.0.0.1:7447"], "client": []}
# Where `lbcs up` listens by default, and so where a command looks when it finds no running system.
LOCAL_UP_ENDPOINT = "tcp/127.0.0.1:7447"
# A command that must reach a system (a tool) gives up after this long, with the reason.
REQUIRED_CONNECT_TIMEOUT_MS = 3000
_RUST_AT = re.compile(r"\s+at \S+\.rs:\d+\.?")


_SERDE = re.compile(r'msg: "(?P<msg>.*?)", location: Some\(Location \{ line: (?P<line>\d+), column: (?P<col>\d+)')
_JSON5 = re.compile(r"^<string>:(?P<line>\d+) (?P<msg>.*?) at column (?P<col>\d+)$")


def zenoh_reason(exc: BaseException) -> str:
    """Zenoh's error text in one line, without the Rust source locations; a config error as
    ``line L, column C: what``."""
    text = " ".join((_RUST_AT.sub("", str(exc)).strip() or type(exc).__name__).split())
    m = _SERDE.search(text)
    return f"line {m['line']}, column {m['col']}: {m['msg']}" if m else text


def _json5_reason(exc: ValueError) -> str:
    m = _JSON5.match(str(exc).strip())
    return f"line {m['line']}, column {m['col']}: {m['msg'].lower()}" if m else str(exc)


def validate_endpoint(endpoint: str) -> str:
    """Check a Zenoh locator such as ``tcp/127.0.0.1:7447``; returns it unchanged."""
    match = _ENDPOINT.match(endpoint) if isinstance(endpoint, str) else None
    if match is None or (match.group(1) is not None and int(match.group(1)) > 65535):
        raise SessionConfigError(
            f"invalid Zenoh endpoint {endpoint!r}: expected <proto>/<host>:<port> with proto one of "
            "tcp, udp, tls, quic, ws (e.g. tcp/127.0.0.1:7447, tcp/[::1]:7447), or unixsock-stream/<path>"
        )
    return endpoint


@dataclass(frozen=True)
class SessionConfig:
    """How to open a Zenoh session. ``None`` means: take it from the config file, else our default."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool | None = None
    gossip_scouting: bool | None = None
    # A one-shot command: opening fails (with the reason) when no connect endpoint answers
    # within REQUIRED_CONNECT_TIMEOUT_MS, instead of a peer that waits for one for ever.
    require_connect: bool = False

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise SessionConfigError(f"Zenoh mode {self.mode!r}: must be one of {', '.join(MODES)}")
        for ep in (*self.connect, *self.listen):
            validate_endpoint(ep)
        if self.config_file is not None:
            path = Path(self.config_file)
            if path.is_dir():
                raise SessionConfigError(f"Zenoh config file {self.config_file!r}: is a directory")
            if not path.is_file():
                raise SessionConfigError(f"Zenoh config file {self.config_file!r}: not found")


_ABSENT = object()


def _read_file(path: str) -> tuple[zenoh.Config, dict[str, Any]]:
    try:
        data = json5.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise SessionConfigError(f"Zenoh config file {path!r}: cannot read ({exc.strerror or exc})") from None
    except ValueError as exc:  # json5's message names line and column
        raise SessionConfigError(f"Zenoh config file {path!r}: cannot read it as json5 ({_json5_reason(exc)})") from None
    if not isinstance(data, dict):
        raise SessionConfigError(f"Zenoh config file {path!r}: top level must be an object")
    try:
        return zenoh.Config.from_file(path), data
    except Exception as exc:  # zenoh raises its own ZError
        raise SessionConfigError(f"Zenoh config file {path!r}: rejected by Zenoh ({zenoh_reason(exc)})") from None


def _insert(config: zenoh.Config, key: str, value: Any) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh raises its own ZError
        raise SessionConfigError(f"Zenoh config {key} = {value!r}: rejected by Zenoh ({zenoh_reason(exc)})") from None


def build_zenoh_config(cfg: SessionConfig) -> zenoh.Config:
    """The ``zenoh.Config`` for ``cfg``: file (if any), then our defaults where the file is silent,
    then the explicit values of ``cfg``."""
    config, data = _read_file(cfg.config_file) if cfg.config_file else (zenoh.Config(), {})
    mode = cfg.mode or (data.get("mode") if isinstance(data.get("mode"), str) else None) or "peer"
    defaults = {
        "mode": mode,
        "listen/endpoints": _DEFAULT_LISTEN.get(mode, []),
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": True,
    }
    if cfg.require_connect:
        defaults["connect/exit_on_failure"] = {"router": False, "peer": True, "client": True}
        defaults["connect/timeout_ms"] = {"router": -1, "peer": REQUIRED_CONNECT_TIMEOUT_MS,
                                          "client": REQUIRED_CONNECT_TIMEOUT_MS}
    for key, value in defaults.items():
        if config_lookup(data, key, _ABSENT) is _ABSENT and (key != "listen/endpoints" or value):
            _insert(config, key, value)
    overrides: dict[str, Any] = {}
    if cfg.mode is not None:
        overrides["mode"] = cfg.mode
    if cfg.connect:
        overrides["connect/endpoints"] = list(cfg.connect)
    if cfg.listen:
        overrides["listen/endpoints"] = list(cfg.listen)
    if cfg.multicast_scouting is not None:
        overrides["scouting/multicast/enabled"] = cfg.multicast_scouting
    if cfg.gossip_scouting is not None:
        overrides["scouting/gossip/enabled"] = cfg.gossip_scouting
    for key, value in overrides.items():
        _insert(config, key, value)
    return config


_LISTEN_FAILED = re.compile(r"(?:listener bound to|bind to) (\S+?):\s.*?(Address already in use|Permission denied|"
                            r"Cannot assign requested address)", re.I)


def open_session(cfg: SessionConfig | None = None) -> zenoh.Session:
    """Open a Zenoh session; close it (``with`` or ``close()``), or the process may hang at exit.
    Raises :class:`SessionOpenError` with the cause in one line (unreachable, certificate,
    password) when the session cannot be opened, :class:`SessionConfigError` when it cannot
    listen where it is told to (the address is in use, not this host's, or privileged)."""
    cfg = cfg or SessionConfig()
    config = build_zenoh_config(cfg)
    try:
        return zenoh.open(config)
    except Exception as exc:  # zenoh's ZError: "Unable to connect to any of [...]"
        listen = _LISTEN_FAILED.search(str(exc))
        if listen is not None:
            raise SessionConfigError(f"cannot listen on {listen.group(1)}: {listen.group(2).lower()}") from None
        raise SessionOpenError(explain_connect_error(exc, cfg)) from None


def close_within(session: zenoh.Session, timeout_s: float) -> bool:
    """Close ``session``, waiting at most ``timeout_s``; False if the close had not finished.

    Zenoh's close waits on its links; on a starved machine with clients still attached it has
    been seen to outlast a supervisor's stop deadline. A process that holds no data to flush
    (a router) may then exit without it rather than be killed."""
    done = threading.Event()

    def close() -> None:
        try:
            session.close()  # type: ignore[no-untyped-call]
        finally:
            done.set()

    threading.Thread(target=close, name="zenoh-close", daemon=True).start()
    return done.wait(timeout_s)


# ----------------------------------------------------------------------------------------------
# Command line


def _endpoint_arg(value: str) -> str:
    try:
        return validate_endpoint(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _prefix_arg(value: str) -> str:
    try:
        return Keys(value).prefix
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_session_args(parser: argparse.ArgumentParser) -> None:
    """Add --zenoh-config, --connect, --listen, --mode, --multicast-scouting and --prefix."""
    group = parser.add_argument_group("Zenoh")
    group.add_argument("--zenoh-config", metavar="FILE", default=None,
                       help="Zenoh json5 config file (command-line options override it; default: none)")
    group.add_argument("--connect", metavar="EP", action="append", type=_endpoint_arg, default=[],
                       help="endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable; default: the "
                            "running lbcs up (or lbcs router) of this user, found in its runtime file, "
                            f"else {LOCAL_UP_ENDPOINT})")
    group.add_argument("--listen", metavar="EP", action="append", type=_endpoint_arg, default=[],
                       help="endpoint to listen on (repeatable; default loopback only)")
    group.add_argument("--mode", choices=MODES, default=None, help="Zenoh mode (default peer)")
    group.add_argument("--multicast-scouting", action="store_const", const=True, default=None,
                       help="enable multicast scouting (off by default)")
    group.add_argument("--prefix", type=_prefix_arg, default=None,
                       help="key prefix, lbcs/<swarm> (default: that of the running system found, "
                            f"else {DEFAULT_PREFIX}); with two systems running, picks one")


@dataclass(frozen=True)
class Target:
    """Where a command connects, under which prefix, and how that was decided."""

    prefix: str
    connect: tuple[str, ...]
    source: str  # "flags" (endpoints or a config file given), "discovered" or "default"
    system: discovery.SystemEntry | None = None
    note: str = ""  # said on stderr when the session opens (the default endpoint, and why)


def _config_endpoints(path: str | None) -> list[str]:
    if not path:
        return []
    try:
        data = json5.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []  # SessionConfig says what is wrong with the file
    found = config_lookup(data, "connect/endpoints", []) if isinstance(data, dict) else []
    return [str(e) for e in found] if isinstance(found, list) else []


def resolve_target(ns: argparse.Namespace) -> Target:
    """The system a command of these arguments talks to (computed once per namespace): flags >
    the running system found (:mod:`interfaces.discovery`) > ``LOCAL_UP_ENDPOINT``. Raises
    :class:`interfaces.discovery.DiscoveryError` when two systems could be meant."""
    cached = getattr(ns, "_lbcs_target", None)
    if isinstance(cached, Target):
        return cached
    prefix: str | None = getattr(ns, "prefix", None)
    connect = tuple(getattr(ns, "connect", None) or ())
    config_file = getattr(ns, "zenoh_config", None)
    explicit = connect or getattr(ns, "listen", None) or config_file or getattr(ns, "mode", None) == "router"
    if explicit:
        target = Target(prefix or DEFAULT_PREFIX, connect, "flags")
        if prefix is None:  # the prefix of the system at the endpoint given, if one is registered
            wanted = set(connect) | set(_config_endpoints(config_file))
            ups = [e for e in discovery.running_systems() if e.kind == "up" and e.endpoint in wanted]
            if len(ups) == 1 and ups[0].prefix:
                target = Target(ups[0].prefix, connect, "flags", ups[0])
    else:
        systems = discovery.running_systems()
        found = discovery.choose(systems, prefix)
        if found is not None:
            target = Target(prefix or found.prefix or DEFAULT_PREFIX, (found.endpoint,), "discovered", found)
        else:
            command = getattr(ns, "command", None)
            note = (f"lbcs{' ' + command if command else ''}: {discovery.describe_none()}; "
                    f"trying the default {LOCAL_UP_ENDPOINT}")
            target = Target(prefix or DEFAULT_PREFIX, (LOCAL_UP_ENDPOINT,), "default", note=note)
    _LOG.debug("connecting to %s (%s), prefix %s", ", ".join(target.connect) or "-", target.source, target.prefix)
    try:
        ns._lbcs_target = target
    except AttributeError:  # a namespace that takes no attributes: computed again next time
        pass
    return target


def session_config_from_args(ns: argparse.Namespace, *, require_connect: bool = False) -> SessionConfig:
    """The session the command line asks for, connected where :func:`resolve_target` says.
    ``require_connect``: a one-shot tool, which fails at once (with the reason) when nothing
    answers there, instead of waiting for a system to come up."""
    target = resolve_target(ns)
    if target.note and not getattr(ns, "_lbcs_noted", False):
        print(target.note, file=sys.stderr, flush=True)  # once, as the session is about to open
        try:
            ns._lbcs_noted = True
        except AttributeError:
            pass
    return SessionConfig(
        mode=getattr(ns, "mode", None), connect=target.connect, listen=tuple(getattr(ns, "listen", None) or ()),
        config_file=getattr(ns, "zenoh_config", None), multicast_scouting=getattr(ns, "multicast_scouting", None),
        require_connect=require_connect and bool(target.connect or getattr(ns, "zenoh_config", None)),
    )


def _listen_problem(endpoint: str) -> str | None:
    """Why a tcp listen endpoint cannot be bound now (another listener holds it, the address is not
    this host's), probed as Zenoh binds (SO_REUSEADDR); None when it can, or when not tcp."""
    import socket

    m = re.match(r"^tcp/(\[[^\]]+\]|[^:/]+):(\d+)", endpoint)
    if m is None or int(m.group(2)) == 0:
        return None
    host = m.group(1).strip("[]")
    try:
        infos = socket.getaddrinfo(host, int(m.group(2)), type=socket.SOCK_STREAM)
    except OSError as exc:
        return f"cannot listen on {endpoint}: {exc.strerror or exc}"
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(addr)
        except OSError as exc:
            return f"cannot listen on {endpoint}: {(exc.strerror or str(exc)).lower()}"
    return None


def check_session_args(ns: argparse.Namespace) -> None:
    """Check the session options of a command line before the command starts anything: the
    config file, mode and endpoints as Zenoh would take them, and that each tcp ``--listen``
    endpoint can be bound. Raises :class:`SessionConfigError` with one line."""
    cfg = SessionConfig(mode=getattr(ns, "mode", None), connect=tuple(getattr(ns, "connect", None) or ()),
                        listen=tuple(getattr(ns, "listen", None) or ()), config_file=getattr(ns, "zenoh_config", None))
    build_zenoh_config(cfg)
    for endpoint in cfg.listen:
        problem = _listen_problem(endpoint)
        if problem is not None:
            raise SessionConfigError(problem)


def keys_from_args(ns: argparse.Namespace) -> Keys:
    """The keys of the prefix :func:`resolve_target` decided (``--prefix``, else the system's)."""
    if not hasattr(ns, "connect") and not hasattr(ns, "zenoh_config"):  # no session options at all
        return Keys(getattr(ns, "prefix", None) or DEFAULT_PREFIX)
    return Keys(resolve_target(ns).prefix)


# ----------------------------------------------------------------------------------------------
# Typed publish / subscribe


class Publisher(Generic[M]):
    """Encodes messages of one class and puts them on one key (msgpack encoding, express)."""

    def __init__(self, session: zenoh.Session, key: str, cls: type[M], *, express: bool = True,
                 priority: zenoh.Priority | None = None,
                 congestion_control: zenoh.CongestionControl | None = None) -> None:
        message_spec(cls)
        self.key, self.cls = key, cls
        self._seq = 0
        self._lock = threading.Lock()
        self._pub = session.declare_publisher(
            key, encoding=zenoh.Encoding(MSGPACK_ENCODING), express=express,
            priority=priority, congestion_control=congestion_control,
        )

    def next_seq(self) -> int:
        """0, 1, 2, ... : the per-publisher sequence numbers for ``seq`` fields."""
        with self._lock:
            seq, self._seq = self._seq, self._seq + 1
        return seq

    def publish(self, msg: M | None = None, /, **fields: Any) -> M:
        """Put a message carrying this publisher's next ``seq``: built from ``fields``, or a copy
        of ``msg`` with ``fields`` replaced. Returns what was put."""
        seq = self.next_seq()
        build: Any = self.cls  # a message dataclass: seq and the given fields are its own
        out: M = build(seq=seq, **fields) if msg is None else dataclasses.replace(msg, seq=seq, **fields)  # type: ignore[type-var]
        self.put(out)
        return out

    def put(self, msg: M) -> None:
        """Put ``msg`` as it is (its ``seq`` included: :meth:`publish` fills it)."""
        if type(msg) is not self.cls:
            raise TypeError(f"publisher on {self.key!r} carries {self.cls.__name__}, got {type(msg).__name__}")
        self._pub.put(encode(msg))

    def close(self) -> None:
        self._pub.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub leaves it untyped

    def __enter__(self) -> "Publisher[M]":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _ErrorLog:
    """Logs handler exceptions with their traceback at most once per interval."""

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0) -> None:
        self._logger, self._interval_s = logger, interval_s
        self._last = -float("inf")
        self._suppressed = 0
        self._lock = threading.Lock()

    def log(self, key: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last < self._interval_s:
                self._suppressed += 1
                return
            suppressed, self._suppressed, self._last = self._suppressed, 0, now
        self._logger.exception("handler for %s raised (%d similar errors suppressed)", key, suppressed)


def subscribe_typed(session: zenoh.Session, key: str, cls: type[M], handler: Callable[[M, str, int], None],
                    counter: RejectCounter, *, logger: logging.Logger | None = None,
                    clock: Callable[[], int] = time.time_ns) -> zenoh.Subscriber[None]:
    """Subscribe to ``key``; decode each sample as ``cls`` and call ``handler(msg, key, rx_ns)``.

    ``rx_ns`` is ``clock()`` at receipt (wall ``time.time_ns()`` by default). Rejected payloads are
    counted in ``counter`` (and logged at most once per second); exceptions raised by ``handler``
    are logged with their traceback (throttled) and counted as ``handler_error: <Type>``. Nothing
    escapes into Zenoh's callback thread. Keep the returned subscriber referenced.
    """
    log = logger or _LOG
    errors = _ErrorLog(log)
    message_spec(cls)

    def callback(sample: zenoh.Sample) -> None:
        rx_ns = clock()
        sample_key = "?"
        try:
            sample_key = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT:
                return
            result = try_decode(cls, sample.payload.to_bytes())
            if result.msg is None:
                counter.add(result.key or "rejected", f"{sample_key}: {result.reason}")
                counter.maybe_log(log)
                return
            handler(result.msg, sample_key, rx_ns)
        except Exception as exc:
            counter.add(f"handler_error: {type(exc).__name__}", f"{sample_key}: {exc!r}")
            errors.log(sample_key)

    return session.declare_subscriber(key, callback)


def config_value(config: zenoh.Config, key: str) -> Any:
    """The value of ``key`` in a built config, parsed from Zenoh's JSON (for inspection and tests)."""
    return json.loads(config.get_json(key))


__all__: Sequence[str] = (
    "SessionConfig", "validate_endpoint", "build_zenoh_config", "open_session", "add_session_args",
    "session_config_from_args", "keys_from_args", "Publisher", "subscribe_typed", "config_value",
    "MSGPACK_ENCODING", "MODES", "SessionOpenError", "SessionConfigError", "LOCAL_UP_ENDPOINT", "Target",
    "resolve_target", "zenoh_reason", "check_session_args",
)
