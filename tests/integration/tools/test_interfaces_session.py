"""Session configuration, CLI arguments, and a real two-session Zenoh loopback pub/sub."""

from __future__ import annotations

import argparse
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from interfaces.codec import RejectCounter, encode
from interfaces.keys import Keys
from interfaces.messages import Command, Impairment, Pose
from interfaces.session import (
    LOCAL_UP_ENDPOINT, Publisher, SessionConfig, add_session_args, build_zenoh_config, config_value, keys_from_args,
    open_session, session_config_from_args, subscribe_typed, validate_endpoint,
)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_session_args(parser)
    return parser.parse_args(argv)


@pytest.mark.parametrize("ep", ["127.0.0.1:7447", "tcp/127.0.0.1", "http/x:1", "tcp/:7447",
                                "tcp/127.0.0.1:99999", "", "tcp/a b:1"])
def test_invalid_endpoints(ep: str) -> None:
    with pytest.raises(ValueError, match="invalid Zenoh endpoint"):
        validate_endpoint(ep)
    with pytest.raises(ValueError, match="invalid Zenoh endpoint"):
        SessionConfig(connect=(ep,))


def test_defaults_are_loopback_peer_without_multicast() -> None:
    c = build_zenoh_config(SessionConfig())
    assert config_value(c, "mode") == "peer"
    assert config_value(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert config_value(c, "scouting/multicast/enabled") is False
    assert config_value(c, "scouting/gossip/enabled") is True
    assert config_value(build_zenoh_config(SessionConfig(mode="router")), "listen/endpoints") == ["tcp/127.0.0.1:7447"]


def test_precedence_cli_over_file_over_defaults(tmp_path: Path) -> None:
    path = tmp_path / "z.json5"
    path.write_text('{ // comment\n mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:7001"]},\n'
                    ' connect: {endpoints: ["tcp/127.0.0.1:7002"]}, scouting: {multicast: {enabled: true}} }')
    c = build_zenoh_config(SessionConfig(config_file=str(path)))
    assert config_value(c, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert config_value(c, "connect/endpoints") == ["tcp/127.0.0.1:7002"]
    assert config_value(c, "scouting/multicast/enabled") is True
    assert config_value(c, "scouting/gossip/enabled") is True
    c = build_zenoh_config(SessionConfig(config_file=str(path), connect=("tcp/127.0.0.1:7003",),
                                         listen=("tcp/127.0.0.1:7004",), multicast_scouting=False))
    assert config_value(c, "connect/endpoints") == ["tcp/127.0.0.1:7003"]
    assert config_value(c, "listen/endpoints") == ["tcp/127.0.0.1:7004"]
    assert config_value(c, "scouting/multicast/enabled") is False


def test_bad_config_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not found"):
        SessionConfig(config_file=str(tmp_path / "missing.json5"))
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: ")
    with pytest.raises(ValueError, match="cannot read"):
        build_zenoh_config(SessionConfig(config_file=str(bad)))
    with pytest.raises(ValueError, match="mode"):
        SessionConfig(mode="satellite")


def test_cli_args(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LBCS_RUNTIME_DIR", str(tmp_path / "runtime"))  # no running system found
    ns = parse(["--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "--listen", "tcp/127.0.0.1:3",
                "--mode", "client", "--prefix", "lbcs/s2"])
    cfg = session_config_from_args(ns)
    assert cfg == SessionConfig(mode="client", connect=("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"),
                                listen=("tcp/127.0.0.1:3",))
    assert keys_from_args(ns) == Keys("lbcs/s2")
    # Given no endpoint and no file at all, and no system running, a command tries `lbcs up`'s default.
    assert session_config_from_args(parse([])) == SessionConfig(connect=(LOCAL_UP_ENDPOINT,))
    assert session_config_from_args(parse(["--listen", "tcp/127.0.0.1:5"])).connect == ()
    assert keys_from_args(parse([])) == Keys()


def wait_for(predicate: Any, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_loopback_pub_sub_typed() -> None:
    port = free_port()
    keys = Keys("lbcs/test-loopback")
    listen_cfg = SessionConfig(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    connect_cfg = SessionConfig(connect=(f"tcp/127.0.0.1:{port}",), listen=(f"tcp/127.0.0.1:{free_port()}",),
                                multicast_scouting=False)
    got: list[tuple[Any, str, int]] = []
    lock = threading.Lock()
    counter = RejectCounter()

    def handler(msg: Any, key: str, rx_ns: int) -> None:
        with lock:
            got.append((msg, key, rx_ns))

    def raising(msg: Any, key: str, rx_ns: int) -> None:
        raise RuntimeError("handler bug")

    with open_session(listen_cfg) as sub_session, open_session(connect_cfg) as pub_session:
        sub = subscribe_typed(sub_session, keys.pose_all, Pose, handler, counter)
        bad_sub = subscribe_typed(sub_session, keys.impairment_set, Impairment, raising, counter)
        # BLOCK, as the services publish: with Zenoh's default (DROP) a starved receiver loses poses
        with Publisher(pub_session, keys.pose("v1"), Pose, congestion_control=zenoh.CongestionControl.BLOCK) as pub:
            probe = Pose("v1", pub.next_seq(), time.time_ns(), 0.0, 0.0, 0.0, 0.0, 0.0)

            def probe_arrived() -> bool:
                pub.put(probe)
                with lock:
                    return bool(got)
            assert wait_for(probe_arrived), "subscription never matched"
            sent = [Pose("v1", pub.next_seq(), time.time_ns(), float(i), 2.0 * i, 0.1, 0.5, 0.0) for i in range(5)]
            for msg in sent:
                pub.put(msg)
            # BLOCK: a plain put drops under congestion (Zenoh's default), as a busy machine showed
            block = zenoh.CongestionControl.BLOCK
            pub_session.put(keys.pose("v1"), b"\xc1garbage", encoding=zenoh.Encoding("application/msgpack"),
                            congestion_control=block)
            pub_session.put(keys.pose("v2"), encode(Command("v2", 0, 1, 0.0, 0.0, 0.0, 0.0, -1, -1, 0, True)),
                            congestion_control=block)
            assert wait_for(lambda: counter.total >= 2 and len(got) >= 5)
            with pytest.raises(TypeError):
                pub.put(Command("v1", 0, 1, 0.0, 0.0, 0.0, 0.0, -1, -1, 0, True))  # type: ignore[arg-type]
        pub_session.put(keys.impairment_set, encode(Impairment(0, 1, 0.1, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)),
                        congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for(lambda: "handler_error: RuntimeError" in counter.snapshot())
        time.sleep(0.1)
        sub.undeclare()
        bad_sub.undeclare()
    with lock:  # probes still in flight when the subscription matched may come in any time
        rows = [(m, k, r) for m, k, r in got if m != probe]
    received = [m for m, _, _ in rows]
    keys_seen = {k for _, k, _ in rows}
    rx = [r for _, _, r in rows]
    assert received == sent
    assert keys_seen == {keys.pose("v1")}
    assert all(r >= m.stamp_ns for r, m in zip(rx, received))
    snap = counter.snapshot()
    assert snap["Pose: invalid msgpack"] == 1
    assert snap["Pose._t: wrong type"] == 1
    assert snap["handler_error: RuntimeError"] == 1


def test_publish_fills_seq_from_fields_or_a_copy():
    """Publisher.publish numbers what it puts (0, 1, ...): built from fields, or a copy of a
    message with fields replaced; put() sends a message as it is."""
    cfg = SessionConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))
    with open_session(cfg) as session, Publisher(session, "lbcs/pubseq/x", Pose) as pub:
        first = pub.publish(vehicle_id="v1", stamp_ns=5, x_m=1.0, y_m=2.0, theta_rad=0.0, v_m_s=0.0,
                            w_rad_s=0.0)
        second = pub.publish(first, x_m=3.0)
        assert (first.seq, second.seq) == (0, 1)
        assert (second.vehicle_id, second.x_m, second.y_m) == ("v1", 3.0, 2.0)
        with pytest.raises(TypeError):
            pub.publish(vehicle_id="v1", no_such_field=1.0)
