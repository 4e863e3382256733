"""A radio link that can be cut: a UDP relay on loopback between one MAVLink client (the
bridge, ``udpout:127.0.0.1:<port>``) and one UDP vehicle (``lbcs mavsim``'s ``udpin`` port).

While cut, every datagram either way is dropped (counted), as when a radio goes out of range;
restored, traffic flows again through the same sockets. Real sockets, real MAVLink bytes.
"""

from __future__ import annotations

import select
import socket
import threading


class CuttableLink:
    def __init__(self, vehicle_port: int, host: str = "127.0.0.1") -> None:
        self.vehicle = (host, vehicle_port)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # the client talks to this
        self.front.bind((host, 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)    # this talks to the vehicle
        self.back.bind((host, 0))
        self.port = self.front.getsockname()[1]
        self.client: tuple[str, int] | None = None
        self.cut = threading.Event()
        self.dropped = 0
        self.relayed = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"cut-{vehicle_port}", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self.front:
                    self.client = addr
                    dest = self.vehicle
                else:
                    dest = self.client
                if self.cut.is_set() or dest is None:
                    self.dropped += 1
                    continue
                try:
                    (self.back if sock is self.front else self.front).sendto(data, dest)
                    self.relayed += 1
                except OSError:
                    self.dropped += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.front.close()
        self.back.close()
