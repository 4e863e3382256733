"""The socket layer of ``lbcs mavsim``: one selector loop serving every simulated rover.

Each rover of a :class:`sim_plant.mavsim.MavSwarm` gets its own link on ``base_port + port_step
* i`` (SITL's layout), served as ``udpin`` (the rover binds the port and answers whoever sent
to it) or ``tcpin`` (any number of clients); port 0 lets the OS pick. With a signing key,
outgoing packets are signed and incoming ones unsigned (except RADIO_STATUS) or wrongly signed
are dropped and counted. Simulated time is ``speedup`` x wall time (:class:`ScaledClock`).

``link_delay_s`` (``lbcs mavsim --link-delay-ms``) delays every packet by that much wall time in
each direction, as a slow radio would: what a rover sends leaves that much later, and what it
is sent is handled that much later (a TIMESYNC round trip is twice the delay). Order is kept.
"""

from __future__ import annotations

import heapq
import itertools
import math
import selectors
import socket
import sys
import time
from typing import Any, Callable

from interfaces import mavlink as mv
from interfaces.mavlink import mavlink
from sim_plant.mavsim import MavSwarm


class ScaledClock:
    """Simulated seconds since start = speedup x monotonic wall seconds."""

    def __init__(self, speedup: float = 1.0, wall: Callable[[], float] = time.monotonic) -> None:
        if speedup <= 0:
            raise ValueError("speedup must be > 0")
        self.speedup = speedup
        self.wall = wall
        self.t0 = wall()

    def __call__(self) -> float:
        return (self.wall() - self.t0) * self.speedup

    def wall_until(self, t_sim: float) -> float:
        """Wall seconds from now until simulated time t_sim."""
        return (t_sim - self()) / self.speedup


def _new_parser(sysid: int, key: bytes | None) -> Any:
    p = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    p.robust_parsing = True
    if key is not None:
        p.signing.secret_key = key
        p.signing.sign_outgoing = False
        p.signing.allow_unsigned_callback = mv.unsigned_allowed_default
        p.signing.timestamp = mv.signing_timestamp_now()
    return p


class _Link:
    """One rover's socket: UDP server (peers = whoever sent to it) or TCP server (clients)."""

    PEER_TIMEOUT_S = 30.0

    def __init__(self, index: int, sysid: int, transport: str, host: str, port: int,
                 key: bytes | None, selector: selectors.BaseSelector) -> None:
        self.index = index
        self.selector = selector
        self.sysid = sysid
        self.transport = transport
        self.key = key
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        if key is not None:
            self.enc.signing.secret_key = key
            self.enc.signing.sign_outgoing = True
            self.enc.signing.link_id = 0
            self.enc.signing.timestamp = mv.signing_timestamp_now()
        kind = socket.SOCK_DGRAM if transport == "udp" else socket.SOCK_STREAM
        self.sock = socket.socket(socket.AF_INET, kind)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        if transport == "tcp":
            self.sock.listen(8)
        self.sock.setblocking(False)
        self.host, self.port = self.sock.getsockname()[:2]
        self.peers: dict[Any, list] = {}  # udp: addr -> [parser, last_seen]; tcp: socket -> [parser, addr]
        self.rejected = 0
        self.received = 0

    @property
    def url(self) -> str:
        return f"{self.transport}in:{self.host}:{self.port}"

    def client_url(self) -> str:
        return f"udpout:{self.host}:{self.port}" if self.transport == "udp" else f"tcp:{self.host}:{self.port}"

    def encode(self, msg: Any) -> bytes:
        if self.key is not None:
            mv.refresh_signing_timestamp(self.enc)
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256
        return buf

    def parse(self, parser: Any, data: bytes) -> list[Any]:
        msgs = parser.parse_buffer(data) or []
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                if "signature" in str(getattr(m, "reason", "")).lower():
                    self.rejected += 1
                continue
            good.append(m)
        self.received += len(good)
        return good

    def send(self, buf: bytes, only: Any = None) -> None:
        if self.transport == "udp":
            now = time.monotonic()
            targets = [only] if only is not None else list(self.peers)
            latest = max(self.peers, key=lambda a: self.peers[a][1], default=None)
            for addr in targets:
                if addr not in self.peers:
                    continue
                if only is None and addr != latest and now - self.peers[addr][1] > self.PEER_TIMEOUT_S:
                    del self.peers[addr]
                    continue
                try:
                    self.sock.sendto(buf, addr)
                except OSError:
                    pass
        else:
            targets = [only] if only is not None else list(self.peers)
            for s in targets:
                if s not in self.peers:
                    continue
                try:
                    s.sendall(buf)
                except (BlockingIOError, InterruptedError):
                    pass  # a client that does not read loses packets, like a full serial buffer
                except OSError:
                    self.drop(s)

    def drop(self, s: socket.socket) -> None:
        self.peers.pop(s, None)
        self.selector.unregister(s)
        s.close()

    def close(self) -> None:
        if self.transport == "tcp":
            for s in list(self.peers):
                self.drop(s)
        self.sock.close()


class MavSimServer:
    """The socket layer around :class:`MavSwarm`: one selector loop for every rover."""

    def __init__(self, swarm: MavSwarm, *, transport: str = "udp", host: str = "127.0.0.1",
                 base_port: int = 14550, port_step: int = 10, signing_key: bytes | None = None,
                 speedup: float = 1.0, clock: ScaledClock | None = None, link_delay_s: float = 0.0) -> None:
        if not (math.isfinite(link_delay_s) and 0.0 <= link_delay_s <= 10.0):
            raise ValueError(f"link delay {link_delay_s} s: must be within 0..10 s")
        self.swarm = swarm
        self.link_delay_s = float(link_delay_s)
        # delayed packets, by wall (monotonic) due time: (due, order, what, link, payload, peer)
        self._delayed: list[tuple[float, int, str, _Link, Any, Any]] = []
        self._order = itertools.count()
        self.clock = clock or ScaledClock(speedup)
        self.selector = selectors.DefaultSelector()
        self.links: list[_Link] = []
        try:
            for i, r in enumerate(swarm.rovers):
                port = 0 if base_port == 0 else base_port + port_step * i
                link = _Link(i, r.sysid, transport, host, port, signing_key, self.selector)
                self.links.append(link)
                self.selector.register(link.sock, selectors.EVENT_READ, ("listen", link))
        except OSError:
            self.close()
            raise
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.selector.register(self._wake_r, selectors.EVENT_READ, ("wake", None))
        self.running = False
        self.stop_asked = False  # a stop before run() (a signal during start-up) is kept
        self.ready_sent = False
        self.loops = 0
        self.errors = 0          # messages whose handling raised (counted, logged, loop goes on)
        self._last_error_log = -math.inf

    def stop(self) -> None:
        self.stop_asked = True
        self.running = False
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    def _flush(self, reply_to: dict[int, Any] | None = None) -> None:
        for out in self.swarm.drain():
            link = self.links[out.rover]
            only = reply_to.get(out.rover) if (out.reply_only and reply_to) else None
            if self.link_delay_s > 0.0:
                self._delay("send", link, link.encode(out.msg), only)
            else:
                link.send(link.encode(out.msg), only)

    def _delay(self, what: str, link: _Link, payload: Any, peer: Any) -> None:
        heapq.heappush(self._delayed, (time.monotonic() + self.link_delay_s, next(self._order),
                                       what, link, payload, peer))

    def _release_delayed(self) -> None:
        """Send / handle the delayed packets that are due."""
        now = time.monotonic()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, what, link, payload, peer = heapq.heappop(self._delayed)
            if what == "send":
                link.send(payload, peer)
            else:
                self._handle(link, payload, peer)

    def _on_readable(self, key: selectors.SelectorKey) -> None:
        kind, link = key.data
        if kind == "wake":
            try:
                while self._wake_r.recv(64):
                    pass
            except (BlockingIOError, InterruptedError):
                pass
            return
        if kind == "listen" and link.transport == "tcp":
            try:
                conn, addr = link.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            link.peers[conn] = [_new_parser(link.sysid, link.key), addr]
            self.selector.register(conn, selectors.EVENT_READ, ("client", link))
            return
        if kind == "listen":  # udp datagrams
            for _ in range(64):
                try:
                    data, addr = link.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    return
                peer = link.peers.get(addr)
                if peer is None:
                    peer = link.peers[addr] = [_new_parser(link.sysid, link.key), 0.0]
                peer[1] = time.monotonic()
                self._deliver(link, link.parse(peer[0], data), addr)
            return
        sock = key.fileobj  # tcp client
        if not isinstance(sock, socket.socket):
            return
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            link.drop(sock)
            return
        self._deliver(link, link.parse(link.peers[sock][0], data), sock)

    def _deliver(self, link: _Link, msgs: list[Any], peer: Any) -> None:
        if not msgs:
            return
        if self.link_delay_s > 0.0:
            self._delay("handle", link, msgs, peer)
        else:
            self._handle(link, msgs, peer)

    def _handle(self, link: _Link, msgs: list[Any], peer: Any) -> None:
        t_rx = self.clock()
        self.swarm.advance(t_rx)
        self._flush()
        for m in msgs:
            try:
                self.swarm.handle(link.index, m, t_rx)
            except Exception as exc:  # one bad message must never take every rover down
                self._count_error(f"rover {link.index}: {m.get_type()}: {exc!r}")
        self._flush({link.index: peer})

    def _count_error(self, what: str) -> None:
        self.errors += 1
        now = time.monotonic()
        if now - self._last_error_log >= 1.0:  # at most one line a second
            self._last_error_log = now
            print(f"mavsim: error #{self.errors} handling {what}", file=sys.stderr, flush=True)

    def run(self, ready: Callable[[], None] | None = None) -> None:
        self.running = not self.stop_asked
        if not self.running:
            return
        self.ready_sent = True
        if ready is not None:
            ready()
        while self.running:
            self.loops += 1
            self._release_delayed()
            self.swarm.advance(self.clock())
            self._flush()
            wait = self.clock.wall_until(self.swarm.next_event_time())
            if self._delayed:
                wait = min(wait, self._delayed[0][0] - time.monotonic())
            wait = min(max(wait, 0.0), 0.5)
            for key, _ in self.selector.select(wait):
                try:
                    self._on_readable(key)
                except Exception as exc:
                    self._count_error(f"socket event: {exc!r}")

    def close(self) -> None:
        for link in self.links:
            try:
                self.selector.unregister(link.sock)
            except (KeyError, ValueError):
                pass
            link.close()
        self.links = []
        for s in (getattr(self, "_wake_r", None), getattr(self, "_wake_w", None)):
            if s is not None:
                s.close()
        self.selector.close()
