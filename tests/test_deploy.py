"""deploy/: every Zenoh config loads, a router-mode session routes, and the TLS profile works."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest

from interfaces.session import SessionConfig, build_zenoh_config, config_value, open_session
from livebus import ROOT, free_port, wait_for

CONFIGS = sorted((ROOT / "deploy" / "zenoh").glob("*.json5"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    config = build_zenoh_config(SessionConfig(config_file=str(path)))
    assert config_value(config, "scouting/multicast/enabled") is False


def exchange(pub_cfg: SessionConfig, sub_cfg: SessionConfig, key: str, timeout_s: float = 10.0) -> bool:
    """Open two sessions; True when a put on ``key`` from one reaches the other."""
    got = threading.Event()
    with open_session(sub_cfg) as sub_session, open_session(pub_cfg) as pub_session:
        sub = sub_session.declare_subscriber(key, lambda s: got.set())
        try:
            for _ in range(int(timeout_s / 0.1)):
                pub_session.put(key, b"x")
                if got.wait(0.1):
                    return True
            return False
        finally:
            sub.undeclare()


def start_router(tmp_path: Path, *argv: str) -> subprocess.Popen:
    log = open(tmp_path / "router.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", *argv], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)
    wait_for(lambda: b"router" in (tmp_path / "router.log").read_bytes() or proc.poll() is not None,
             30, "the router to come up")
    assert proc.poll() is None, (tmp_path / "router.log").read_text()
    return proc


def test_clients_talk_through_a_router_session(tmp_path):
    port = free_port()
    router = start_router(tmp_path, "--listen", f"tcp/127.0.0.1:{port}")
    try:
        client = SessionConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        assert exchange(client, client, "lbcs/deploytest/x", timeout_s=20)
    finally:
        router.terminate()
        assert router.wait(10) == 0


def tls_configs(tmp_path: Path, port: int) -> tuple[Path, Path]:
    certs = tmp_path / "certs"
    subprocess.run(["sh", str(ROOT / "deploy" / "tls" / "make-certs.sh"), str(certs)], check=True,
                   capture_output=True)
    out = []
    for name in ("router-tls.json5", "client-tls.json5"):
        text = (ROOT / "deploy" / "zenoh" / name).read_text()
        text = text.replace("deploy/tls/out", str(certs)).replace("127.0.0.1:7448", f"127.0.0.1:{port}")
        path = tmp_path / name
        path.write_text(text)
        out.append(path)
    return out[0], out[1]


def test_mutual_tls_profile_admits_certified_clients_only(tmp_path):
    port = free_port()
    router_cfg, client_cfg = tls_configs(tmp_path, port)
    router = start_router(tmp_path, "--zenoh-config", str(router_cfg))
    try:
        client = SessionConfig(config_file=str(client_cfg))
        assert exchange(client, client, "lbcs/tlstest/x", timeout_s=20), (tmp_path / "router.log").read_text()
        # Without a client certificate the handshake fails: the session never reaches the router.
        text = client_cfg.read_text().replace("enable_mtls: true", "enable_mtls: false")
        no_cert = tmp_path / "no-cert.json5"
        no_cert.write_text("\n".join(l for l in text.splitlines() if "connect_" not in l))
        anonymous = SessionConfig(config_file=str(no_cert))
        try:
            reached = exchange(anonymous, client, "lbcs/tlstest/y", timeout_s=3)
        except Exception:  # zenoh refuses to open a client session it cannot connect
            reached = False
        assert not reached
    finally:
        router.terminate()
        assert router.wait(10) == 0
