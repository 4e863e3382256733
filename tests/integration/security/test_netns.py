"""Several hosts on one machine: controller, plant and mission each in its own network namespace,
the router in a fourth one, as on a small robot LAN.

Layout (every interface and address below exists only inside namespaces this test creates and
deletes; nothing is configured in the machine's own namespace)::

    <tag>-router      br0 10.213.0.1/24   (a switch: the three veth ends are its ports)
      |-- veth -- <tag>-controller  eth0 10.213.0.2/24
      |-- veth -- <tag>-plant       eth0 10.213.0.3/24
      `-- veth -- <tag>-mission     eth0 10.213.0.4/24

``lbcs router`` runs in the router namespace listening on 10.213.0.1; each service runs with
``ip netns exec <ns> python -m services.cli ...`` and connects to it in client mode, once with
the plain profile (deploy/zenoh/router.json5 + client.json5) and once with the secure one
(deploy/secure: mutual TLS, user/password, access control). Skipped only when not root or when
``ip netns add`` is refused.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass

import pytest

from livebus import ROOT
from test_security import run_short_mission, secure_profile, start_router, stop

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

SUBNET = "10.213.0"
ROUTER_ADDR = f"{SUBNET}.1"
HOSTS = {"controller": f"{SUBNET}.2", "plant": f"{SUBNET}.3", "mission": f"{SUBNET}.4"}


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


@dataclass
class Lan:
    ns: dict[str, str]   # host -> namespace name ("router", "controller", "plant", "mission")

    def exec_prefix(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host]]


@pytest.fixture
def lan():
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (this test creates its own hosts with ip netns)")
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed: apt-get install -y iproute2")
    tag = f"lbcs{os.getpid() % 100000}"
    ns = {host: f"{tag}-{host}" for host in ("router", *HOSTS)}
    created: list[str] = []
    try:
        probe = ip("netns", "add", ns["router"], check=False)
        if probe.returncode != 0:
            pytest.skip(f"ip netns add is not permitted here: {probe.stderr.strip()}")
        created.append(ns["router"])
        r = ["netns", "exec", ns["router"], "ip"]
        ip(*r, "link", "set", "lo", "up")
        ip(*r, "link", "add", "br0", "type", "bridge")
        ip(*r, "addr", "add", f"{ROUTER_ADDR}/24", "dev", "br0")
        ip(*r, "link", "set", "br0", "up")
        for host, addr in HOSTS.items():
            ip("netns", "add", ns[host])
            created.append(ns[host])
            h = ["netns", "exec", ns[host], "ip"]
            ip(*h, "link", "set", "lo", "up")
            # Both veth ends are created directly inside the namespaces.
            ip("link", "add", "eth0", "netns", ns[host], "type", "veth", "peer", "name", f"p-{host}",
               "netns", ns["router"])
            ip(*r, "link", "set", f"p-{host}", "master", "br0")
            ip(*r, "link", "set", f"p-{host}", "up")
            ip(*h, "addr", "add", f"{addr}/24", "dev", "eth0")
            ip(*h, "link", "set", "eth0", "up")
        yield Lan(ns)
    finally:
        for name in reversed(created):
            # Anything still running in our namespaces was started by this test: stop it first.
            pids = ip("netns", "pids", name, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            ip("netns", "del", name, check=False)
        left = set(ip("netns", "list", check=False).stdout.split()) & set(created)
        assert not left, f"namespaces not deleted: {left}"


def check_layout(lan: Lan) -> None:
    """Each service host has only its own address; the router host is reachable from it."""
    for host, addr in HOSTS.items():
        out = ip("netns", "exec", lan.ns[host], "ip", "-4", "-o", "addr", "show").stdout
        addrs = {f.split("/")[0] for line in out.splitlines() for f in line.split() if "/" in f}
        assert addrs == {"127.0.0.1", addr}, out
        probe = subprocess.run(
            [*lan.exec_prefix(host), "python3", "-c",
             "import socket,sys; s=socket.socket(); s.settimeout(3); "
             f"sys.exit(s.connect_ex(('{ROUTER_ADDR}', 9)) not in (111,))"],  # 111: refused = reachable
            capture_output=True, timeout=15)
        assert probe.returncode == 0, f"{host}: router host {ROUTER_ADDR} unreachable"


def test_short_mission_across_namespaces_plain(lan, tmp_path):
    check_layout(lan)
    # The shipped router config listens on loopback: on the router host, --listen its LAN address.
    router = start_router(tmp_path, ROOT / "deploy" / "zenoh" / "router.json5", prefix_cmd=lan.exec_prefix("router"),
                          extra_args=["--listen", f"tcp/{ROUTER_ADDR}:7447"])
    client = ROOT / "deploy" / "zenoh" / "client.json5"
    try:
        t0 = time.monotonic()
        run_short_mission(
            tmp_path, lambda role: client, prefix="lbcs/netns",
            cmd_prefix=lambda role: [*lan.exec_prefix(role)],
            extra_args=["--connect", f"tcp/{ROUTER_ADDR}:7447"])
        print(f"plain profile across namespaces: {time.monotonic() - t0:.1f} s")
    finally:
        assert stop(router) == 0, (tmp_path / "router.log").read_text()[-3000:]


def test_short_mission_across_namespaces_secure(lan, tmp_path):
    check_layout(lan)
    paths = secure_profile(tmp_path / "secure", host=ROUTER_ADDR, port=7448,
                           router_sans=[f"IP:{ROUTER_ADDR}"])
    router = start_router(tmp_path, paths["router"], prefix_cmd=lan.exec_prefix("router"))
    try:
        t0 = time.monotonic()
        run_short_mission(tmp_path, lambda role: paths[role], prefix="lbcs/netnssec",
                          cmd_prefix=lambda role: [*lan.exec_prefix(role)])
        print(f"secure profile across namespaces: {time.monotonic() - t0:.1f} s")
    finally:
        assert stop(router) == 0, (tmp_path / "router.log").read_text()[-3000:]
