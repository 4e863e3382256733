"""`lbcs up --listen P` right after a run on P gets P again (services/launch/supervisor.py).

A run whose side closed its connections first leaves TIME_WAIT sockets on 127.0.0.1:P. Zenoh
binds its listener with SO_REUSEADDR and gets P all the same; the launcher's probe must too, or
it moves to another port for nothing. Real sockets on loopback, no process.
"""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from services.launch.supervisor import pick_endpoint, port_is_free


def time_wait_on_own_port() -> int:
    """A port whose listener (SO_REUSEADDR, as Zenoh's) closed a connection first and is gone."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    port = srv.getsockname()[1]
    client = socket.create_connection(("127.0.0.1", port))
    accepted, _ = srv.accept()
    accepted.close()  # the listening side closes first: TIME_WAIT on 127.0.0.1:port
    client.recv(1)
    client.close()
    srv.close()
    return port


def time_wait_ports() -> set[int]:
    ports = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        if state == "06":  # TCP_TIME_WAIT
            ports.add(int(local.split(":")[1], 16))
    return ports


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads socket states from /proc/net/tcp")
def test_a_port_in_time_wait_is_free_for_the_next_run():
    port = time_wait_on_own_port()
    assert port in time_wait_ports(), "the test did not make the TIME_WAIT it is about"
    with socket.socket() as plain:  # what the probe did before: refused
        with pytest.raises(OSError):
            plain.bind(("127.0.0.1", port))
    assert port_is_free("127.0.0.1", port)
    assert pick_endpoint(f"tcp/127.0.0.1:{port}") == (f"tcp/127.0.0.1:{port}", port)


def test_a_port_someone_listens_on_is_taken_and_another_is_picked(capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert not port_is_free("127.0.0.1", port)
        endpoint, other = pick_endpoint(f"tcp/127.0.0.1:{port}")
    assert other != port and endpoint == f"tcp/127.0.0.1:{other}"
    assert "is taken" in capsys.readouterr().err
