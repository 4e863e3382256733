"""The public WebSocket port: both names of the Foxglove WebSocket protocol, one SDK server.

The Foxglove WebSocket protocol (github.com/foxglove/ws-protocol) is named
``foxglove.websocket.v1`` in its specification, in ``@foxglove/ws-protocol``, in
foxglove_bridge before 3.x and in the viewers built on them (Lichtblick before 1.22, older
Foxglove apps). foxglove-sdk (0.30.3 here) speaks the same protocol under the name
``foxglove.sdk.v1`` and refuses the handshake of a client that offers only the old name
(HTTP 400, "Missing expected sec-websocket-protocol header"; measured, and the SDK's
``websocket/handshake.rs``). The messages are the same under both names (Foxglove's stated
position; foxglove_bridge 3.x made the same rename).

:class:`SubprotocolPort` listens on the public address and relays every connection to the SDK
server on a private loopback port. A handshake that offers ``foxglove.sdk.v1`` passes
unchanged; one that offers only ``foxglove.websocket.v1`` is handed to the SDK under the new
name and answered under the old one. After the handshake the bytes are relayed untouched, so
every client sees the SDK's server exactly; the relay costs one copy of the traffic.
"""

from __future__ import annotations

import asyncio
import logging
import re
import threading
from typing import Callable

OLD_NAME = "foxglove.websocket.v1"
SDK_NAME = "foxglove.sdk.v1"
MAX_HEADER_BYTES = 64 * 1024
_PROTO_HEADER = re.compile(rb"^(sec-websocket-protocol:)([^\r\n]*)", re.IGNORECASE | re.MULTILINE)

LOG = logging.getLogger("lbcs.foxglove")


def offered(head: bytes) -> list[str]:
    """The subprotocols a handshake request offers (every Sec-WebSocket-Protocol header)."""
    return [p.strip().decode("latin-1") for m in _PROTO_HEADER.finditer(head) for p in m.group(2).split(b",")
            if p.strip()]


def rewrite_request(head: bytes) -> tuple[bytes, bool]:
    """(request for the SDK, whether its answer must name the old protocol)."""
    names = offered(head)
    if SDK_NAME in names or OLD_NAME not in names:
        return head, False
    return _PROTO_HEADER.sub(lambda m: m.group(1) + b" " + SDK_NAME.encode(), head, count=1), True


def rewrite_response(head: bytes) -> bytes:
    """The SDK's answer with the subprotocol named as the client asked."""
    return _PROTO_HEADER.sub(lambda m: m.group(1) + b" " + OLD_NAME.encode(), head, count=1)


class SubprotocolPort:
    """Serves ``host:port`` (0: any free port), relaying to the SDK server at ``127.0.0.1:inner_port``."""

    def __init__(self, host: str, port: int, inner_port: int, on_client: Callable[[int], None] | None = None) -> None:
        self.host, self.inner_port = host, inner_port
        self.clients = 0
        self.connections = 0
        self._on_client = on_client
        self._loop = asyncio.new_event_loop()
        self._server = self._loop.run_until_complete(asyncio.start_server(self._relay, host, port))
        self.port: int = self._server.sockets[0].getsockname()[1]
        self._thread = threading.Thread(target=self._loop.run_forever, name="foxglove-port", daemon=True)
        self._thread.start()

    def close(self) -> None:
        def stop() -> None:
            self._server.close()
            for task in asyncio.all_tasks(self._loop):
                task.cancel()
            self._loop.stop()

        if self._loop.is_running():
            self._loop.call_soon_threadsafe(stop)
            self._thread.join(5.0)

    def _count(self, delta: int) -> None:
        self.clients += delta
        if self._on_client is not None:
            self._on_client(self.clients)

    async def _relay(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        up_writer = None
        try:
            head = await reader.readuntil(b"\r\n\r\n")
            head, old = rewrite_request(head)
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.inner_port)
            up_writer.write(head)
            await up_writer.drain()
            answer = await up_reader.readuntil(b"\r\n\r\n")
            writer.write(rewrite_response(answer) if old else answer)
            await writer.drain()
            self._count(+1)
            try:
                await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))
            finally:
                self._count(-1)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, ConnectionError, OSError) as exc:
            LOG.debug("foxglove connection ended: %r", exc)
        finally:
            for w in (writer, up_writer):
                if w is not None:
                    w.close()


async def _pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
    try:
        while data := await src.read(256 * 1024):
            dst.write(data)
            await dst.drain()
    finally:
        if dst.can_write_eof():
            try:
                dst.write_eof()
            except OSError:
                pass
