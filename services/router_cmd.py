"""``lbcs router``: a Zenoh router in a Python session (routing only; no zenohd needed).

For deployments across machines: every service connects to the router in client or peer
mode. The router listens on loopback unless told otherwise (``--listen tcp/<addr>:7447`` or a
config file such as deploy/zenoh/router.json5).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

import zenoh

from interfaces.session import SessionConfig, add_session_args, open_session

LOG = logging.getLogger("lbcs.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_session_args(parser)


def run(args: argparse.Namespace) -> int:
    zenoh.try_init_log_from_env()  # RUST_LOG=zenoh::net::routing::interceptor::access_control=trace shows ACL decisions
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    cfg = SessionConfig(mode="router", connect=tuple(args.connect), listen=tuple(args.listen),
                        config_file=args.zenoh_config)
    with open_session(cfg) as session:
        LOG.info("router %s up (listen: %s)", session.info.zid(),
                 ", ".join(args.listen) or "from the config file, else tcp/127.0.0.1:7447")
        stop.wait()
    LOG.info("router stopped")
    return 0
