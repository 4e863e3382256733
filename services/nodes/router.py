"""``lbcs router``: a Zenoh router in a Python session (routing only; no zenohd needed).

For deployments across machines: every service connects to the router in client or peer
mode. The router listens on loopback unless told otherwise (``--listen tcp/<addr>:7447`` or a
config file such as deploy/zenoh/router.json5).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading

import zenoh

from interfaces import discovery
from interfaces.session import SessionConfig, close_within, config_value, open_session, validate_endpoint

ROUTER_DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
SIGNAL_POLL_S = 0.2  # how soon a stop is seen (see run)
CLOSE_TIMEOUT_S = 5.0  # within the launchers' and tests' stop deadlines (10-15 s)

LOG = logging.getLogger("lbcs.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # Only what a router uses: it routes every key (no --prefix), is always a router (no --mode)
    # and finds its peers by its endpoints (no multicast scouting).
    parser.add_argument("--zenoh-config", metavar="FILE", default=None,
                        help="Zenoh json5 router config, e.g. deploy/zenoh/router.json5 (command-line "
                             "endpoints override it; default: none)")
    parser.add_argument("--listen", metavar="EP", action="append", type=endpoint_arg, default=[],
                        help="endpoint to listen on, e.g. tcp/10.0.0.1:7447 (repeatable; default: the "
                             f"config file's, else {ROUTER_DEFAULT_LISTEN})")
    parser.add_argument("--connect", metavar="EP", action="append", type=endpoint_arg, default=[],
                        help="another router to connect to (repeatable; default: none)")
    parser.epilog = ("examples:  lbcs router --listen tcp/10.0.0.1:7447   |   "
                     "lbcs router --zenoh-config deploy/zenoh/router.json5")


def endpoint_arg(value: str) -> str:
    try:
        return validate_endpoint(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    zenoh.try_init_log_from_env()  # RUST_LOG=zenoh::net::routing::interceptor::access_control=trace shows ACL decisions
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cfg = SessionConfig(mode="router", connect=tuple(args.connect), listen=tuple(args.listen),
                        config_file=args.zenoh_config)
    session = open_session(cfg)
    try:
        LOG.info("router %s up (listen: %s)", session.info.zid(),
                 ", ".join(args.listen) or f"from the config file, else {ROUTER_DEFAULT_LISTEN}")
        registration = register(args)
        try:
            # Timed, as every service's loop: Python runs a signal's handler only when the main
            # thread wakes, and a signal the kernel gives one of Zenoh's threads does not wake an
            # untimed wait (a router once sat out a test's 15 s stop deadline after SIGTERM).
            while not stop.wait(SIGNAL_POLL_S):
                pass
        finally:
            if registration is not None:
                registration.close()
    finally:
        LOG.info("router stopping: closing its Zenoh session")
        closed = close_within(session, CLOSE_TIMEOUT_S)
    if not closed:
        # A router holds nothing to flush: exit now rather than be killed at the stop deadline.
        LOG.warning("router stopped: its Zenoh session did not close within %.0f s", CLOSE_TIMEOUT_S)
        logging.shutdown()
        os._exit(0)
    LOG.info("router stopped")
    return 0


def local_endpoint(endpoint: str) -> str | None:
    """How a command on this host reaches a listen endpoint (a wildcard address as loopback)."""
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.partition("#")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit() or int(port) == 0:
        return None
    host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}.get(host, host)
    return f"{proto}/{host}:{port}"


def register(args: argparse.Namespace) -> discovery.Registration | None:
    """The runtime file by which commands on this host find the router with no flag."""
    from interfaces.session import build_zenoh_config

    cfg = build_zenoh_config(SessionConfig(mode="router", listen=tuple(args.listen), config_file=args.zenoh_config))
    listen = config_value(cfg, "listen/endpoints") or []
    if isinstance(listen, dict):  # the per-mode form {router: [...], peer: [...]}
        listen = listen.get("router", [])
    endpoint = next((ep for ep in map(local_endpoint, map(str, listen)) if ep), None)
    if endpoint is None:
        return None
    secure = endpoint.startswith("tls/") or bool(config_value(cfg, "transport/auth/usrpwd/dictionary_file"))
    try:
        return discovery.register("router", endpoint, None, secure=secure)
    except OSError as exc:
        LOG.warning("cannot write the runtime file in %s (%s): commands need --connect %s",
                    discovery.runtime_dir(), exc, endpoint)
        return None
