"""Local TCP ports: a free one to listen on, and whether one is free now."""

from __future__ import annotations

import socket


def free_port(host: str = "127.0.0.1") -> int:
    """A port the kernel has free on ``host`` now (another process may take it before we do)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_is_free(host: str, port: int) -> bool:
    """Whether a listener can bind ``host:port`` now. With SO_REUSEADDR, as Zenoh binds its
    listeners: the TIME_WAIT sockets a run just ended leaves on its port do not count (without
    it the probe said "taken" right after every run whose side closed first)."""
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]"), port))
        except OSError:
            return False
    return True
