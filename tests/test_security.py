"""deploy/secure: mutual TLS + user/password + access control through ``lbcs router``.

Every test works on copies of the shipped configs in tmp_path: fresh certificates
(deploy/secure/make-certs.sh), fresh passwords (deploy/secure/set-passwords.sh), our own port.
Checked: who can connect at all (certificate, user, password), who may publish what (a denied
put is dropped silently by the router, so "not delivered" is what we can observe), and the
short mission running with each service on its role's config.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

import pytest
import zenoh

from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import MissionStatus
from interfaces.session import SessionConfig, build_zenoh_config, config_value, open_session, subscribe_typed
from livebus import ROOT, free_port, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

SECURE = ROOT / "deploy" / "secure"
ROLES = ("controller", "plant", "mission", "bridge", "recorder", "observer")
SHORT = str(ROOT / "scenarios" / "short_mission.toml")


# ---------------------------------------------------------------------------------------------
# helpers (also used by tests/test_netns.py)
# ---------------------------------------------------------------------------------------------
def secure_profile(out: Path, *, host: str = "127.0.0.1", port: int | None = None,
                   router_listen: Sequence[str] = (), router_sans: Sequence[str] = ()) -> dict[str, Path]:
    """Copies of deploy/secure/*.json5 in ``out`` with fresh certificates and passwords, the router
    at ``host:port`` (extra router listeners ``router_listen``, extra certificate names
    ``router_sans`` such as ``IP:10.0.0.1``). Returns {"router": path, role: path, ...,
    "credentials": path, "certs": dir}."""
    port = port or free_port()
    out.mkdir(parents=True, exist_ok=True)
    certs = out / "certs"
    subprocess.run(["sh", str(SECURE / "make-certs.sh"), str(certs), *router_sans], check=True,
                   capture_output=True, timeout=60)
    creds = out / "credentials.txt"
    paths: dict[str, Path] = {"certs": certs, "credentials": creds}
    for name in ("router", *ROLES):
        text = (SECURE / f"{name}.json5").read_text()
        text = (text.replace("deploy/secure/out", str(certs))
                    .replace("deploy/secure/credentials.txt", str(creds))
                    .replace("127.0.0.1:7448", f"{host}:{port}"))
        if name == "router" and router_listen:
            listen = ", ".join(json.dumps(ep) for ep in (f"tls/{host}:{port}", *router_listen))
            text = text.replace(f'endpoints: ["tls/{host}:{port}"]', f"endpoints: [{listen}]", 1)
        paths[name] = out / f"{name}.json5"
        paths[name].write_text(text)
    shutil.copy(SECURE / "credentials.txt", creds)
    subprocess.run(["sh", str(SECURE / "set-passwords.sh"), str(out)], check=True, capture_output=True,
                   timeout=30)
    return paths


def variant(path: Path, name: str, edit: Callable[[str], str]) -> Path:
    """A copy of the config ``path`` changed by ``edit``, next to it."""
    new = path.with_name(name)
    text = edit(path.read_text())
    assert text != path.read_text() or name.endswith("same.json5")
    new.write_text(text)
    return new


def start_router(log_dir: Path, config: Path, prefix_cmd: Sequence[str] = (),
                 extra_args: Sequence[str] = ()) -> subprocess.Popen:
    """``lbcs router --zenoh-config CONFIG EXTRA_ARGS`` (under ``prefix_cmd``), logging to
    log_dir/router.log; returns once it is up."""
    log_path = log_dir / "router.log"
    log_path.unlink(missing_ok=True)
    log = open(log_path, "ab")
    proc = subprocess.Popen([*prefix_cmd, sys.executable, "-m", "services.cli", "router", "--zenoh-config",
                             str(config), *extra_args], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    log.close()
    wait_for(lambda: b" up (listen" in log_path.read_bytes() or proc.poll() is not None, 30,
             "the router to come up")
    assert proc.poll() is None, log_path.read_text()
    return proc


def stop(proc: subprocess.Popen, timeout_s: float = 15.0) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
            return None
    return proc.returncode


def session(config: Path) -> zenoh.Session:
    return open_session(SessionConfig(config_file=str(config)))


def delivered(sub_cfg: Path, key: str, publishers: dict[str, Path], duration_s: float = 0.8) -> set[str]:
    """Which of ``publishers`` (name -> config) get a put on ``key`` through to a subscriber on
    ``sub_cfg``. Each one puts its name every 50 ms for ``duration_s``; a publisher whose session
    cannot open at all is reported as delivering nothing."""
    got: set[str] = set()
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.add(sample.payload.to_bytes().decode())

    with session(sub_cfg) as sub_session:
        sub = sub_session.declare_subscriber(key, on_sample)
        time.sleep(0.3)  # the declaration reaches the router
        try:
            for name, cfg in publishers.items():
                try:
                    pub_session = session(cfg)
                except Exception:
                    continue
                with pub_session:
                    deadline = time.monotonic() + duration_s
                    while time.monotonic() < deadline and name not in got:
                        pub_session.put(key, name.encode())
                        time.sleep(0.05)
        finally:
            sub.undeclare()
    return got


def opens(config: Path) -> bool:
    try:
        s = session(config)
    except Exception:
        return False
    s.close()
    return True


# ---------------------------------------------------------------------------------------------
# the shipped files
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ("router", *ROLES))
def test_shipped_secure_configs_load(name):
    config = build_zenoh_config(SessionConfig(config_file=str(SECURE / f"{name}.json5")))
    assert config_value(config, "scouting/multicast/enabled") is False
    if name == "router":
        assert config_value(config, "listen/endpoints") == ["tls/127.0.0.1:7448"]  # loopback only
        assert config_value(config, "access_control/default_permission") == "deny"
    else:
        assert config_value(config, "mode") == "client"
        assert config_value(config, "transport/auth/usrpwd/user") == name
        assert config_value(config, "transport/link/tls/enable_mtls") is True


def test_shipped_passwords_match_the_dictionary():
    users = dict(line.split(":", 1) for line in (SECURE / "credentials.txt").read_text().split())
    assert set(users) == set(ROLES)
    for role in ROLES:
        text = (SECURE / f"{role}.json5").read_text()
        assert re.search(rf'user: "{role}", password: "{re.escape(users[role])}"', text), role


# ---------------------------------------------------------------------------------------------
# the router with the secure profile
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    out = tmp_path_factory.mktemp("secure")
    paths = secure_profile(out)
    router = start_router(out, paths["router"])
    paths["log_dir"] = out
    try:
        yield paths
    finally:
        rc = stop(router)
        assert rc == 0, (out / "router.log").read_text()[-4000:]


CMD = "lbcs/sectest/vehicle/ugv0/cmd"


def test_only_the_controller_role_commands_vehicles(secure):
    pubs = {role: secure[role] for role in ("mission", "observer", "bridge", "recorder", "plant", "controller")}
    got = delivered(secure["plant"], CMD, pubs)
    assert got == {"controller"}, (secure["log_dir"] / "router.log").read_text()[-3000:]
    # the bridge (the other consumer of commands) receives them as well
    assert delivered(secure["bridge"], CMD, {"controller": secure["controller"]}) == {"controller"}


def test_a_client_without_credentials_is_refused(secure):
    no_auth = variant(secure["controller"], "no-auth.json5",
                      lambda t: re.sub(r"auth: \{.*?\n    \},\n", "", t, flags=re.S))
    assert "usrpwd" not in no_auth.read_text()
    assert not opens(no_auth)
    assert delivered(secure["plant"], CMD, {"anonymous": no_auth, "controller": secure["controller"]}) == {"controller"}


def test_a_wrong_password_or_unknown_user_is_refused(secure):
    wrong_pw = variant(secure["controller"], "wrong-pw.json5",
                       lambda t: re.sub(r'password: "[^"]*"', 'password: "not-the-password"', t))
    unknown = variant(secure["controller"], "unknown-user.json5",
                      lambda t: t.replace('user: "controller"', 'user: "mallory"'))
    assert opens(secure["controller"])
    assert not opens(wrong_pw)
    assert not opens(unknown)


def test_a_client_without_a_certificate_is_refused(secure):
    no_cert = variant(secure["controller"], "no-cert.json5",
                      lambda t: "\n".join(l for l in t.replace("enable_mtls: true", "enable_mtls: false")
                                          .splitlines() if "connect_" not in l))
    assert not opens(no_cert)


def test_the_controller_password_with_another_roles_certificate_gets_no_rights(secure):
    """Subjects need the user name AND the certificate's common name of the role."""
    mixed = variant(secure["controller"], "mixed.json5",
                    lambda t: t.replace("controller-key.pem", "observer-key.pem")
                               .replace("controller.pem", "observer.pem"))
    assert opens(mixed)  # authenticated (valid certificate, right password) ...
    assert delivered(secure["plant"], CMD, {"mixed": mixed, "controller": secure["controller"]}) == {"controller"}


def test_plant_poses_come_only_from_the_plant_or_bridge(secure):
    key = "lbcs/sectest/plant/ugv1/pose"
    got = delivered(secure["mission"], key, {r: secure[r] for r in ("observer", "controller", "mission", "plant")})
    assert got == {"plant"}
    assert delivered(secure["observer"], key, {"bridge": secure["bridge"]}) == {"bridge"}


def test_relayed_poses_and_the_mission_come_only_from_the_mission(secure):
    for key in ("lbcs/sectest/vehicle/ugv1/pose", "lbcs/sectest/mission", "lbcs/sectest/mission/status",
                "lbcs/sectest/mission/impairment"):
        got = delivered(secure["controller"], key, {r: secure[r] for r in ("plant", "observer", "mission")},
                        duration_s=0.6)
        assert got == {"mission"}, key


def test_nobody_else_may_publish_elsewhere(secure):
    """Default deny: the clock is the plant's, health keys are each service's own."""
    assert delivered(secure["observer"], "lbcs/sectest/clock",
                     {r: secure[r] for r in ("controller", "observer", "plant")}, 1.0) == {"plant"}
    assert delivered(secure["observer"], "lbcs/sectest/health/mission",
                     {r: secure[r] for r in ("controller", "mission")}, 1.0) == {"mission"}
    assert delivered(secure["observer"], "lbcs/sectest/somewhere/else",
                     {r: secure[r] for r in ROLES}, 0.5) == set()
    assert delivered(secure["observer"], "elsewhere/entirely", {"mission": secure["mission"]}, 0.5) == set()


def test_only_the_mission_role_answers_mission_queries(secure):
    key = "lbcs/sectest/mission"

    def answers(server: Path, asker: Path) -> list[bytes]:
        with session(server) as s_srv, session(asker) as s_ask:
            q = s_srv.declare_queryable(key, lambda query: query.reply(key, b"from-server"))
            try:
                time.sleep(0.3)
                return [r.ok.payload.to_bytes() for r in s_ask.get(key, timeout=1.0) if r.ok is not None]
            finally:
                q.undeclare()

    assert answers(secure["mission"], secure["controller"]) == [b"from-server"]
    assert answers(secure["observer"], secure["controller"]) == []   # an impostor mission is not asked
    assert answers(secure["mission"], secure["observer"]) == [b"from-server"]  # anyone may ask


def test_liveliness_tokens_only_on_the_roles_own_key(secure):
    seen: set[str] = set()
    with session(secure["observer"]) as obs:
        sub = obs.liveliness().declare_subscriber("lbcs/sectest/alive/**",
                                                  lambda s: seen.add(str(s.key_expr)), history=True)
        with session(secure["plant"]) as plant:
            own = plant.liveliness().declare_token("lbcs/sectest/alive/plant/p1")
            fake = plant.liveliness().declare_token("lbcs/sectest/alive/controller/p1")
            wait_for(lambda: "lbcs/sectest/alive/plant/p1" in seen, 5, "the plant's own token")
            time.sleep(0.5)
            own.undeclare()
            fake.undeclare()
        sub.undeclare()
    assert seen == {"lbcs/sectest/alive/plant/p1"}


# ---------------------------------------------------------------------------------------------
# the short mission, each service on its role's config
# ---------------------------------------------------------------------------------------------
def run_short_mission(log_dir: Path, config_for: Callable[[str], Path], *, prefix: str,
                      cmd_prefix: Callable[[str], Sequence[str]] = lambda role: (),
                      extra_args: Sequence[str] = (), timeout_s: float = 120.0) -> dict[str, str]:
    """Start mission (--exit-on-end), plant (--speedup 10 --start-paused) and controller, all with
    --sim-time, each with ``--zenoh-config config_for(role) EXTRA_ARGS`` under ``cmd_prefix(role)``
    (e.g. ``ip netns exec NS``); wait for the mission to exit. Returns every service's log and
    asserts the mission succeeded."""
    argv = {
        "mission": ["mission", SHORT, "--exit-on-end"],
        "plant": ["plant", "--speedup", "10", "--start-paused"],
        "controller": ["controller"],
    }
    procs: dict[str, subprocess.Popen] = {}
    logs = {role: log_dir / f"{role}.log" for role in argv}

    def text(role: str) -> str:
        return logs[role].read_text(errors="replace") if logs[role].exists() else ""

    try:
        for role, args in argv.items():
            log = open(logs[role], "wb")
            procs[role] = subprocess.Popen(
                [*cmd_prefix(role), sys.executable, "-m", "services.cli", *args, "--sim-time",
                 "--prefix", prefix, "--zenoh-config", str(config_for(role)), *extra_args],
                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env={**os.environ, "PYTHONUNBUFFERED": "1"})
            log.close()
            wait_for(lambda: " started (prefix" in text(role) or procs[role].poll() is not None, 30,
                     f"{role} to start")
            assert procs[role].poll() is None, f"{role} exited:\n{text(role)[-3000:]}"
        deadline = time.monotonic() + timeout_s
        while procs["mission"].poll() is None and time.monotonic() < deadline:
            dead = [r for r in ("plant", "controller") if procs[r].poll() is not None]
            assert not dead, f"{dead[0]} exited:\n{text(dead[0])[-3000:]}"
            time.sleep(0.1)
        out = {role: text(role) for role in argv}
        assert procs["mission"].poll() is not None, "no outcome in time:\n" + "\n".join(
            f"----- {r} -----\n{t[-2000:]}" for r, t in out.items())
        assert procs["mission"].returncode == 0 and " succeeded: " in out["mission"], out["mission"][-3000:]
        return out
    finally:
        for role in ("controller", "plant", "mission"):
            if role in procs:
                stop(procs[role])


def test_short_mission_through_the_secure_router(secure, tmp_path):
    prefix = "lbcs/secmission"
    states: list[str] = []
    with session(secure["observer"]) as obs:
        sub = subscribe_typed(obs, Keys(prefix).mission_status, MissionStatus,
                              lambda m, k, rx: states.append(m.state), RejectCounter())
        alive: set[str] = set()
        live = obs.liveliness().declare_subscriber(
            Keys(prefix).alive_all, lambda s: alive.add(str(s.key_expr).split("/")[-2]), history=True)
        try:
            t0 = time.monotonic()
            run_short_mission(tmp_path, lambda role: secure[role], prefix=prefix)
            wall = time.monotonic() - t0
        finally:
            sub.undeclare()
            live.undeclare()
    assert "succeeded" in states, states[-5:]   # the observer saw the outcome on mission/status
    assert {"mission", "plant", "controller"} <= alive
    print(f"secure short mission: {wall:.1f} s wall")
