"""The runtime files by which every command finds the running system (interfaces/discovery.py),
and where a command's arguments make it connect (interfaces/session.py: resolve_target)."""

from __future__ import annotations

import argparse
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from interfaces import discovery
from interfaces.discovery import DiscoveryError, SystemEntry, choose, register, running_systems
from interfaces.session import LOCAL_UP_ENDPOINT, add_session_args, resolve_target, session_config_from_args


@pytest.fixture
def rt(tmp_path, monkeypatch) -> Path:
    d = tmp_path / "runtime"
    monkeypatch.setenv(discovery.ENV_DIR, str(d))
    return d


def entry(kind="up", prefix="lbcs/default", endpoint="tcp/127.0.0.1:7447", pid=1, secure=False,
          credentials=None) -> SystemEntry:
    return SystemEntry(kind, prefix, endpoint, pid, None, pid, secure, credentials)


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_session_args(p)
    return p.parse_args(argv)


def test_a_registration_is_private_found_and_removed_at_close(rt):
    reg = register("up", "tcp/127.0.0.1:40001", "lbcs/a")
    path = Path(reg.entry.path)
    assert stat.S_IMODE(rt.stat().st_mode) == 0o700
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert json.loads(path.read_text())["endpoint"] == "tcp/127.0.0.1:40001"
    (found,) = running_systems()
    assert (found.kind, found.prefix, found.endpoint, found.pid) == ("up", "lbcs/a", "tcp/127.0.0.1:40001", os.getpid())
    reg.close()
    assert not path.exists() and running_systems() == []


def test_a_dead_or_reused_pid_is_stale_and_its_file_removed(rt):
    rt.mkdir(mode=0o700)
    dead = rt / "up-lbcs%dead.1.json"
    dead.write_text(json.dumps({"kind": "up", "prefix": "lbcs/dead", "endpoint": "tcp/127.0.0.1:1",
                                "pid": dead_pid(), "proc_start": None, "started_ns": 1}))
    reused = rt / "up-lbcs%reused.2.json"  # our own pid, but a process that started at another time
    reused.write_text(json.dumps({"kind": "up", "prefix": "lbcs/reused", "endpoint": "tcp/127.0.0.1:2",
                                  "pid": os.getpid(), "proc_start": "1", "started_ns": 2}))
    garbage = rt / "up-x.3.json"
    garbage.write_text("{not json")
    live = register("up", "tcp/127.0.0.1:3", "lbcs/live")
    if discovery.process_start(os.getpid()) is None:
        pytest.skip("no process start times on this system")
    assert [e.prefix for e in running_systems()] == ["lbcs/live"]
    assert not dead.exists() and not reused.exists()
    assert garbage.exists()  # unreadable files are left alone, never trusted
    live.close()


def test_a_runtime_dir_of_another_user_or_a_symlink_is_not_trusted(tmp_path, monkeypatch):
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "up-lbcs%x.1.json").write_text(json.dumps({"kind": "up", "prefix": "lbcs/x",
                                                         "endpoint": "tcp/1.2.3.4:1", "pid": os.getpid()}))
    link = tmp_path / "link"
    link.symlink_to(target)
    monkeypatch.setenv(discovery.ENV_DIR, str(link))
    assert running_systems() == []
    with pytest.raises(OSError, match="not a plain directory"):
        register("up", "tcp/127.0.0.1:1", "lbcs/x")


def test_choose_the_one_system_of_the_prefix_or_name_them_all():
    a, b = entry(prefix="lbcs/default", pid=10), entry(prefix="lbcs/b", endpoint="tcp/127.0.0.1:40211", pid=11)
    router = entry(kind="router", prefix=None, endpoint="tcp/127.0.0.1:7447", pid=12)
    assert choose([], None) is None
    assert choose([a], None) is a
    assert choose([a, b], "lbcs/b") is b
    with pytest.raises(DiscoveryError) as err:
        choose([a, b], None)
    text = str(err.value)
    assert "2 systems are running" in text and "lbcs/default" in text and "lbcs/b" in text and "--prefix" in text
    with pytest.raises(DiscoveryError, match="--connect"):  # two of one prefix: only the endpoint tells them apart
        choose([a, entry(prefix="lbcs/default", endpoint="tcp/127.0.0.1:5", pid=13)], "lbcs/default")
    # no lbcs up of that prefix: a router carries every prefix; without one, the prefix is a mistake
    assert choose([b, router], "lbcs/c") is router
    with pytest.raises(DiscoveryError, match=r"no lbcs up with prefix lbcs/c is running \(running: lbcs up, prefix lbcs/b"):
        choose([b], "lbcs/c")
    assert choose([router], None) is router
    with pytest.raises(DiscoveryError, match="routers"):
        choose([router, entry(kind="router", prefix=None, endpoint="tcp/127.0.0.1:8", pid=14)], None)


def test_a_secure_system_asks_for_credentials_naming_them():
    kept = entry(secure=True, endpoint="tls/127.0.0.1:7448", credentials="/home/u/creds")
    with pytest.raises(DiscoveryError, match=r"--zenoh-config /home/u/creds/observer.json5 to look, /home/u/creds/operator.json5"):
        choose([kept], None)
    with pytest.raises(DiscoveryError, match="keep-credentials"):
        choose([entry(secure=True)], None)


def test_the_router_of_an_lbcs_up_secure_is_not_a_second_system(rt):
    up = register("up", "tls/127.0.0.1:7448", "lbcs/s", secure=True)
    router = register("router", "tls/127.0.0.1:7448", None, secure=True)
    assert [e.kind for e in running_systems()] == ["up"]
    up.close()
    router.close()


def test_precedence_flags_then_discovered_then_default(rt, capsys):
    # nothing running: the default, said on stderr
    ns = parse([])
    ns.command = "topic"
    target = resolve_target(ns)
    assert (target.connect, target.prefix, target.source) == ((LOCAL_UP_ENDPOINT,), "lbcs/default", "default")
    assert capsys.readouterr().err == ""  # said when the session opens, not before
    assert session_config_from_args(ns).connect == (LOCAL_UP_ENDPOINT,)
    assert "no running lbcs up or lbcs router found" in capsys.readouterr().err
    with register("up", "tcp/127.0.0.1:40100", "lbcs/swarm2"):
        # discovered, and its prefix taken
        target = resolve_target(parse([]))
        assert (target.connect, target.prefix, target.source) == (("tcp/127.0.0.1:40100",), "lbcs/swarm2", "discovered")
        assert session_config_from_args(parse([])).connect == ("tcp/127.0.0.1:40100",)
        # a --prefix of no running system while another runs: named, not guessed
        with pytest.raises(DiscoveryError, match="lbcs/swarm2"):
            resolve_target(parse(["--prefix", "lbcs/other"]))
        # flags win; the prefix of the system registered at that endpoint is taken
        target = resolve_target(parse(["--connect", "tcp/127.0.0.1:40100"]))
        assert (target.source, target.prefix) == ("flags", "lbcs/swarm2")
        target = resolve_target(parse(["--connect", "tcp/127.0.0.1:9"]))
        assert (target.source, target.prefix, target.connect) == ("flags", "lbcs/default", ("tcp/127.0.0.1:9",))
        with register("up", "tcp/127.0.0.1:40101", "lbcs/swarm3"):
            with pytest.raises(DiscoveryError, match="give --prefix"):
                resolve_target(parse([]))
            assert resolve_target(parse(["--prefix", "lbcs/swarm3"])).connect == ("tcp/127.0.0.1:40101",)
