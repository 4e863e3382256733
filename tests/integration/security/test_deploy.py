"""deploy/: every Zenoh config loads, a router-mode session routes, the TLS profile works, and the
systemd units are sandboxed, each as its own user, and pass systemd-analyze verify and security."""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path

import json5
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


def accepts(port: int) -> bool:
    """Does something accept TCP connections on 127.0.0.1:port (the router's listener)?"""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1.0):
            return True
    except OSError:
        return False


def start_router(tmp_path: Path, port: int, *argv: str) -> subprocess.Popen:
    """``lbcs router ARGV``, returned once it accepts connections on ``port`` (not once it printed
    something: every line of its log names the router)."""
    log = open(tmp_path / "router.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", *argv], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)
    wait_for(lambda: proc.poll() is not None or accepts(port), 30, "the router to accept connections")
    assert proc.poll() is None, (tmp_path / "router.log").read_text()
    return proc


def test_clients_talk_through_a_router_session(tmp_path):
    port = free_port()
    router = start_router(tmp_path, port, "--listen", f"tcp/127.0.0.1:{port}")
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
    router = start_router(tmp_path, port, "--zenoh-config", str(router_cfg))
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


# ---------------------------------------------------------------------------------------------
# systemd units
# ---------------------------------------------------------------------------------------------
SYSTEMD = ROOT / "deploy" / "systemd"
UNITS = sorted(SYSTEMD.glob("lbcs-*.service"))
PREFIX = "/opt/lbcs"   # the install prefix: the only place code is run from
SANDBOX = {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
           "DynamicUser": "yes", "CapabilityBoundingSet": "", "RestrictSUIDSGID": "yes",
           "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes", "ProtectControlGroups": "yes",
           "UMask": "0077", "EnvironmentFile": "/etc/lbcs/lbcs.env"}


def unit_entries(path: Path) -> list[tuple[str, str, str]]:
    """(section, key, value) of a unit file, in order (keys may repeat)."""
    out, section = [], ""
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not key=value: {line!r}"
        out.append((section, key.strip(), value.strip()))
    return out


def test_there_is_a_unit_per_service():
    assert {p.stem for p in UNITS} == {f"lbcs-{s}" for s in
                                       ("router", "controller", "plant", "mission", "recorder", "bridge")}


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_unit_runs_as_its_own_user_sandboxed_with_absolute_paths_from_one_place(unit):
    entries = unit_entries(unit)
    service = dict((k, v) for s, k, v in entries if s == "Service")
    for key, value in SANDBOX.items():
        assert service.get(key) == value, f"{unit.name}: {key}={service.get(key)!r}, want {value!r}"
    assert service.get("User") == unit.stem, unit.name   # its own user, not shared, not root
    exec_start = service["ExecStart"].split()
    assert exec_start[0] == f"{PREFIX}/.venv/bin/lbcs"
    assert exec_start[1] == {"recorder": "record"}.get(unit.stem[5:], unit.stem[5:])
    # every file a unit names is absolute, under /etc/lbcs, the install prefix, or a systemd
    # directory specifier (%d credentials, %S state); nothing relative to a working directory
    for section, key, value in entries:
        if key == "Documentation":
            continue
        for word in re.split(r"[\s:=]+", value):
            if "/" in word and not word.startswith(("%d/", "%S/")) and word != "lbcs/default":
                assert word.startswith(("/etc/lbcs/", f"{PREFIX}/")), f"{unit.name}: {key}={value}"
    creds = [v.split(":", 1) for s, k, v in entries if k == "LoadCredential"]
    names = {n for n, _ in creds}
    assert {"zenoh.json5", "ca.pem", "cert.pem", "key.pem"} <= names, unit.name
    assert dict(creds)["zenoh.json5"] == f"/etc/lbcs/secure/{unit.stem[5:]}.systemd.json5"
    assert "--zenoh-config %d/zenoh.json5" in service["ExecStart"]


def test_the_generated_systemd_configs_match_the_units(tmp_path):
    """python -m services.launch.secure_profile DIR --systemd writes what the units load, with paths
    into each unit's credentials directory."""
    from services.launch import secure_profile as sp
    prof = sp.write_profile(tmp_path / "secure", systemd=True)
    for unit in UNITS:
        name = unit.stem[5:]
        creds = dict(v.split(":", 1) for s, k, v in unit_entries(unit) if k == "LoadCredential")
        for cred_name, path in creds.items():
            if cred_name == "bridge.toml":
                continue  # the site's own bridge config
            local = prof.directory / Path(path).name
            assert local.is_file(), f"{unit.name} loads {path}: the generator makes no {local.name}"
        data = json5.loads((prof.directory / f"{name}.systemd.json5").read_text())
        tls = data["transport"]["link"]["tls"]
        for key, value in tls.items():
            if isinstance(value, str):
                assert value.startswith(f"/run/credentials/{unit.stem}.service/"), (unit.name, key, value)
                assert Path(value).name in creds, (unit.name, value)
        if name == "router":
            assert Path(data["transport"]["auth"]["usrpwd"]["dictionary_file"]).name in creds


def installed_copy(tmp_path: Path) -> list[Path]:
    """The units with the install prefix moved to tmp_path (where the real lbcs entry point is
    linked), as an install into another prefix would do: systemd-analyze checks the executables."""
    root = tmp_path / "opt-lbcs"
    (root / ".venv" / "bin").mkdir(parents=True)
    (root / ".venv" / "bin" / "lbcs").symlink_to(Path(sys.executable).with_name("lbcs"))
    out = []
    for unit in UNITS:
        path = tmp_path / unit.name
        path.write_text(unit.read_text().replace(PREFIX, str(root)))
        out.append(path)
    return out


SYSTEMD_ANALYZE = shutil.which("systemd-analyze")


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze not installed (apt-get install systemd); "
                    "the units are still checked by the parsing tests above")
def test_systemd_analyze_verify_accepts_every_unit(tmp_path):
    assert Path(sys.executable).with_name("lbcs").exists()
    units = installed_copy(tmp_path)
    r = subprocess.run([SYSTEMD_ANALYZE, "verify", *map(str, units)], capture_output=True, text=True, timeout=60)
    # unknown or misspelt keys are only warnings (exit 0): any output at all fails the test
    assert r.returncode == 0 and not r.stdout.strip() and not r.stderr.strip(), r.stdout + r.stderr


@pytest.mark.skipif(SYSTEMD_ANALYZE is None, reason="systemd-analyze not installed")
@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_systemd_analyze_security_rates_each_unit_ok(unit, tmp_path):
    r = subprocess.run([SYSTEMD_ANALYZE, "security", "--offline=yes", "--threshold=20", str(unit)],
                       capture_output=True, text=True, timeout=60)
    if "Unknown option" in r.stderr or "unrecognized option" in r.stderr:
        pytest.skip(f"this systemd-analyze has no offline security check: {r.stderr.strip()}")
    summary = (r.stdout.strip().splitlines() or ["no output"])[-1]
    assert r.returncode == 0, f"{unit.name}: {summary}\n{r.stderr}"
    assert " OK " in summary, summary
