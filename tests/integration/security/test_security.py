"""deploy/secure: mutual TLS + user/password + access control through ``lbcs router``.

Every test works on profiles generated in tmp_path, never on the repository's files: fresh
certificates (deploy/secure/make-certs.sh) and passwords (deploy/secure/set-passwords.sh, from
the templates), or a whole profile from services/launch/secure_profile.py, on our own port.
Checked: who can connect at all (certificate, user, password) and why not, what each role may
do (the table in docs/deploy.md, one test per cell; a denied put is dropped silently by the
router, so "not delivered" is what we observe, proven against a later message on the same
session that is delivered), per-vehicle pose ownership, and the short mission (and a plant and
controller killed and restarted) with each service on its role's config.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

import json5
import pytest
import zenoh

from interfaces.codec import RejectCounter
from interfaces.keys import Keys
from interfaces.messages import Command, MissionStatus, Pose
from interfaces.scenario import load_scenario
from interfaces.session import SessionConfig, build_zenoh_config, config_value, open_session, subscribe_typed
from livebus import ROOT, free_port, wait_for
from services.launch import secure_profile as sp
pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

SECURE = ROOT / "deploy" / "secure"
ROLES = ("controller", "plant", "mission", "bridge", "recorder", "observer", "operator")
SHORT = str(ROOT / "scenarios" / "short_mission.toml")
SHORT_SCN = load_scenario(SHORT)


# ---------------------------------------------------------------------------------------------
# helpers (also used by tests/integration/security/test_netns.py)
# ---------------------------------------------------------------------------------------------
def secure_profile(out: Path, *, host: str = "127.0.0.1", port: int | None = None,
                   router_listen: Sequence[str] = (), router_sans: Sequence[str] = ()) -> dict[str, Path]:
    """A profile in ``out`` made the operator's way: deploy/secure/make-certs.sh OUT, then
    deploy/secure/set-passwords.sh OUT (the templates with fresh passwords and absolute paths),
    the router at ``host:port`` (extra router listeners ``router_listen``, extra certificate names
    ``router_sans`` such as ``IP:10.0.0.1``). Returns {"router": path, role: path, ...,
    "credentials": path, "certs": dir}."""
    port = port or free_port()
    subprocess.run(["sh", str(SECURE / "make-certs.sh"), str(out), *router_sans], check=True,
                   capture_output=True, timeout=60)
    subprocess.run(["sh", str(SECURE / "set-passwords.sh"), str(out)], check=True, capture_output=True,
                   timeout=30)
    paths: dict[str, Path] = {"certs": out, "credentials": out / "credentials.txt"}
    for name in ("router", *ROLES):
        path = out / f"{name}.json5"
        text = path.read_text().replace("127.0.0.1:7448", f"{host}:{port}")
        if name == "router" and router_listen:
            listen = ",\n      ".join(json.dumps(ep) for ep in (f"tls/{host}:{port}", *router_listen))
            text = text.replace(f'"tls/{host}:{port}"', listen, 1)
        path.write_text(text)
        paths[name] = path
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


def until(cond, timeout_s: float) -> bool:
    """Wait (at most ``timeout_s``) for ``cond()``; whether it held."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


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
        try:
            for name, cfg in publishers.items():
                try:
                    pub_session = session(cfg)
                except Exception:
                    continue
                with pub_session:
                    pub = pub_session.declare_publisher(key)
                    # the subscriber's declaration has reached this publisher (never, where the
                    # router keeps them apart): an observed state, not a fixed wait
                    until(lambda: pub.matching_status.matching, duration_s)
                    deadline = time.monotonic() + duration_s
                    while time.monotonic() < deadline and name not in got:
                        pub.put(name.encode())
                        time.sleep(0.05)
                    pub.undeclare()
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
# the shipped files: templates only
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ("router", *ROLES))
def test_shipped_secure_templates_load_and_hold_no_secrets(name):
    path = SECURE / f"{name}.json5"
    config = build_zenoh_config(SessionConfig(config_file=str(path)))
    assert config_value(config, "scouting/multicast/enabled") is False
    text = path.read_text()
    assert "@SECURE_DIR@/" in text and "deploy/secure/out" not in text  # no repository-relative paths
    if name == "router":
        assert config_value(config, "listen/endpoints") == ["tls/127.0.0.1:7448"]  # loopback only
        assert config_value(config, "access_control/default_permission") == "deny"
    else:
        assert config_value(config, "mode") == "client"
        assert config_value(config, "transport/auth/usrpwd/user") == name
        assert config_value(config, "transport/auth/usrpwd/password") == "@PASSWORD@"
        assert config_value(config, "transport/link/tls/enable_mtls") is True
    assert not (SECURE / "credentials.txt").exists()


def test_shipped_templates_are_what_the_generator_makes():
    """deploy/secure/*.json5 and services/launch/secure_profile.py cannot drift apart."""
    router = json5.loads((SECURE / "router.json5").read_text())
    assert router == sp.router_config(Path("@SECURE_DIR@"), sp.default_credentials(), ["tls/127.0.0.1:7448"]), \
        "regenerate: python -c 'from services.launch.secure_profile import router_template as t; print(t(), end=\"\")' " \
        "> deploy/secure/router.json5"
    for role in ROLES:
        data = json5.loads((SECURE / f"{role}.json5").read_text())
        assert data == sp.client_config(Path("@SECURE_DIR@"), role, "@PASSWORD@", "tls/127.0.0.1:7448"), role


def _tree_digest(directory: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(directory.rglob("*")):
        if f.is_file():
            h.update(f.relative_to(directory).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def test_set_passwords_writes_private_files_outside_the_repository(tmp_path):
    before = _tree_digest(SECURE)
    out = tmp_path / "creds"
    paths = secure_profile(out)
    assert _tree_digest(SECURE) == before, "set-passwords.sh or make-certs.sh changed the repository's files"
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    for f in [*out.glob("*.json5"), out / "credentials.txt", *out.glob("*-key.pem")]:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    users = dict(line.split(":", 1) for line in paths["credentials"].read_text().split())
    assert set(users) == set(ROLES)
    assert len(set(users.values())) == len(ROLES) and all(len(pw) == 32 for pw in users.values())
    for role in ROLES:
        config = build_zenoh_config(SessionConfig(config_file=str(paths[role])))
        assert config_value(config, "transport/auth/usrpwd/password") == users[role]
        cert = config_value(config, "transport/link/tls/connect_certificate")
        assert Path(cert).is_absolute() and Path(cert).is_file(), cert   # works from any directory
    router = build_zenoh_config(SessionConfig(config_file=str(paths["router"])))
    assert config_value(router, "transport/auth/usrpwd/dictionary_file") == str(out.resolve() / "credentials.txt")
    # run again: new passwords, same certificates
    old = users
    secure_profile(out)
    new = dict(line.split(":", 1) for line in paths["credentials"].read_text().split())
    assert all(new[r] != old[r] for r in ROLES)


def test_the_output_directories_are_ignored_by_git():
    for path in ("deploy/secure/out/credentials.txt", "secure-profile/operator.json5"):
        r = subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT, timeout=10)
        assert r.returncode == 0, f"{path} is not ignored by git"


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
            querier = s_ask.declare_querier(key, timeout=1.0)
            try:
                until(lambda: querier.matching_status.matching, 2.0)  # the queryable is known (or never)
                return [r.ok.payload.to_bytes() for r in querier.get() if r.ok is not None]
            finally:
                querier.undeclare()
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
# what each role can and cannot do: docs/deploy.md's table, one test per cell
# ---------------------------------------------------------------------------------------------
T = "lbcs/acl"
# Pose ownership in this profile: plant owns ugv0 and ugv1, bridge owns ugv2 and ugv3.
OWNERS = {"plant": ("ugv0", "ugv1"), "bridge": ("ugv2", "ugv3")}
SERVICE_OF_ROLE = {r: r for r in ROLES} | {"operator": "replay"}  # whose health/liveliness keys it uses
ANYONE = frozenset(ROLES)

# action -> (kind, key or key template, roles allowed). Kinds: put, token, serve, query, subscribe.
ACTIONS: dict[str, tuple[str, str, frozenset[str]]] = {
    "put vehicle/*/cmd": ("put", "vehicle/ugv0/cmd", frozenset({"controller", "operator"})),
    "put plant/<plant's vehicle>/pose": ("put", "plant/ugv0/pose", frozenset({"plant", "operator"})),
    "put plant/<bridge's vehicle>/pose": ("put", "plant/ugv3/pose", frozenset({"bridge", "operator"})),
    "put vehicle/<bridge's vehicle>/link": ("put", "vehicle/ugv2/link", frozenset({"bridge", "operator"})),
    "put vehicle/<plant's vehicle>/link": ("put", "vehicle/ugv0/link", frozenset({"operator"})),
    "put vehicle/*/pose": ("put", "vehicle/ugv1/pose", frozenset({"mission", "operator"})),
    "put mission": ("put", "mission", frozenset({"mission", "operator"})),
    "put mission/status": ("put", "mission/status", frozenset({"mission", "operator"})),
    "put mission/impairment": ("put", "mission/impairment", frozenset({"mission", "operator"})),
    "put mission/impairment/set": ("put", "mission/impairment/set", frozenset({"operator"})),
    "put controller/status": ("put", "controller/status", frozenset({"controller", "operator"})),
    "put controller/param": ("put", "controller/param", frozenset({"controller", "operator"})),
    "put clock": ("put", "clock", frozenset({"plant", "operator"})),
    "put its own health/<service>": ("put", "health/{service}", ANYONE - {"observer"}),
    "put health/controller": ("put", "health/controller", frozenset({"controller", "operator"})),
    "put any other key": ("put", "somewhere/else", frozenset()),
    "liveliness token alive/<its service>/*": ("token", "alive/{service}/{role}", ANYONE - {"observer"}),
    "liveliness token alive/controller/*": ("token", "alive/controller/by-{role}", frozenset({"controller"})),
    "answer mission queries": ("serve", "mission", frozenset({"mission"})),
    "answer mission/poses (plant restart)": ("serve", "mission/poses", frozenset({"mission"})),
    "acknowledge mission/impairment/set": ("serve", "mission/impairment/set", frozenset({"mission"})),
    "acknowledge controller/param/set": ("serve", "controller/param/set", frozenset({"controller"})),
    "answer controller/param/get": ("serve", "controller/param/get", frozenset({"controller"})),
    "query mission": ("query", "mission", ANYONE),
    "query mission/poses": ("query", "mission/poses", ANYONE),
    "query mission/impairment/set (change impairments)": ("query", "mission/impairment/set", frozenset({"operator"})),
    "query controller/param/set (change parameters)": ("query", "controller/param/set", frozenset({"operator"})),
    "query controller/param/get (read parameters)": ("query", "controller/param/get", ANYONE),
    "subscribe lbcs/**": ("subscribe", "**", ANYONE),
}
NO_MERGE = zenoh.ConsolidationMode.NONE  # every reply, not one per key
CELLS = [(action, role) for action in ACTIONS for role in ROLES]


class Listener:
    """The far end of every cell: a mission-role session (its own credential, so that nothing
    reaches it locally, without the router) subscribed to lbcs/acl/** (samples and
    liveliness) that also answers queries on mission, mission/poses and mission/impairment/set,
    plus a controller-role one answering controller/param/set. Everything it hears goes into
    one ordered list, so a later "canary" proves an earlier message would have arrived."""

    def __init__(self, mission: zenoh.Session, controller: zenoh.Session) -> None:
        self.events: list[str] = []
        self.cond = threading.Condition()
        self._decl = [mission.declare_subscriber(f"{T}/**", self._on_sample),
                      mission.liveliness().declare_subscriber(f"{T}/alive/**", self._on_token)]
        for key in ("mission", "mission/poses", "mission/impairment/set"):
            self._decl.append(mission.declare_queryable(f"{T}/{key}", self._on_query))
        for key in ("controller/param/set", "controller/param/get"):
            self._decl.append(controller.declare_queryable(f"{T}/{key}", self._on_query))

    def _add(self, event: str) -> None:
        with self.cond:
            self.events.append(event)
            self.cond.notify_all()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._add(sample.payload.to_bytes().decode(errors="replace"))

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._add(f"token {sample.key_expr}")

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes().decode() if query.payload is not None else ""
        self._add(f"query {query.key_expr} {payload}")
        query.reply(query.key_expr, b"listener")

    def wait(self, event: str, timeout_s: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: event in self.events, timeout_s)

    def seen(self, event: str) -> bool:
        with self.cond:
            return event in self.events

    def close(self) -> None:
        for d in self._decl:
            d.undeclare()


def canary(s: zenoh.Session, listener: Listener, tag: str) -> None:
    """A query every role may send, answered by the listener: when it has arrived, whatever the
    same session sent before has been routed (or dropped) by the router."""
    replies = list(s.get(f"{T}/mission", payload=tag.encode(), timeout=10.0))
    assert any(r.ok is not None for r in replies), "the canary query got no reply"
    assert listener.wait(f"query {T}/mission {tag}"), "the canary never reached the listener"


@pytest.fixture(scope="module")
def acl(tmp_path_factory):
    """A profile from services/launch/secure_profile.py with per-vehicle ownership, its router, one open
    session per role and the listener."""
    out = tmp_path_factory.mktemp("acl") / "profile"
    creds = [c for c in sp.default_credentials() if c.role not in OWNERS]
    creds += [sp.Credential(role, role, vids) for role, vids in OWNERS.items()]
    creds += [sp.Credential("listener-m", "mission"), sp.Credential("listener-c", "controller"),
              sp.Credential("asker", "operator")]
    prof = sp.write_profile(out, creds, port=free_port())
    router = start_router(out, prof.router_config)
    sessions: dict[str, zenoh.Session] = {}
    try:
        for role in ROLES:
            sessions[role] = session(prof.configs[role])
        for name in ("listener-m", "listener-c", "asker"):
            sessions[name] = session(prof.configs[name])
        listener = Listener(sessions["listener-m"], sessions["listener-c"])
        time.sleep(0.2)  # (only to let the declarations settle; every check below waits on a canary)
        for role in ROLES:
            canary(sessions[role], listener, f"ready-{role}")
        yield prof, sessions, listener
        listener.close()
    finally:
        for s in sessions.values():
            s.close()
        rc = stop(router)
        assert rc == 0, (out / "router.log").read_text()[-4000:]


@pytest.mark.parametrize("action,role", CELLS, ids=[f"{r}-{a}" for a, r in CELLS])
def test_role_table_cell(acl, action, role):
    prof, sessions, listener = acl
    kind, key, allowed = ACTIONS[action]
    expected = role in allowed
    s = sessions[role]
    key = f"{T}/{key.format(service=SERVICE_OF_ROLE[role], role=role)}"
    tag = f"{role}|{action}|{time.monotonic_ns()}"
    if kind == "put":
        s.put(key, tag.encode())
        canary(s, listener, tag)
        # An allowed put can reach the listener's sample callback after the canary's query
        # callback (two callback paths; seen on a busy machine): wait for it. A denied one must
        # still be absent once the canary has come through.
        assert (listener.wait(tag) if expected else listener.seen(tag)) is expected
    elif kind == "token":
        token = s.liveliness().declare_token(key)
        try:
            canary(s, listener, tag)
            token_tag = f"token {key}"
            assert (listener.wait(token_tag) if expected else listener.seen(token_tag)) is expected
        finally:
            token.undeclare()
    elif kind == "serve":
        q = s.declare_queryable(key, lambda query: query.reply(query.key_expr, tag.encode()))
        try:
            canary(s, listener, tag)  # the declaration has reached the router
            replies = [r.ok.payload.to_bytes().decode() for r in sessions["asker"].get(key, timeout=2.0, consolidation=NO_MERGE)
                       if r.ok is not None]
            assert (tag in replies) is expected, replies
        finally:
            q.undeclare()
    elif kind == "query":
        replies = [r.ok.payload.to_bytes() for r in s.get(key, payload=tag.encode(), timeout=2.0, consolidation=NO_MERGE)
                   if r.ok is not None]
        assert (b"listener" in replies) is expected, replies
        assert listener.seen(f"query {key} {tag}") is expected
    elif kind == "subscribe":
        got = threading.Event()
        sub = s.declare_subscriber(key, lambda sample: got.set() if sample.payload.to_bytes() == tag.encode()
                                   else None)
        try:
            canary(s, listener, tag)  # the declaration has reached the router
            deadline = time.monotonic() + 10
            while not got.is_set() and time.monotonic() < deadline:
                sessions["listener-m"].put(f"{T}/mission/status", tag.encode())
                got.wait(0.1)
            assert got.is_set() is expected
        finally:
            sub.undeclare()
    else:
        raise AssertionError(kind)


def test_role_table_in_the_docs_matches_the_tests():
    """docs/deploy.md shows the same table (yes/no per role) as ACTIONS above."""
    text = (ROOT / "docs" / "deploy.md").read_text()
    rows = {}
    for line in text.splitlines():
        cells = [c.strip().replace("`", "") for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) == len(ROLES) + 1 and cells[0] in ACTIONS:
            rows[cells[0]] = cells[1:]
    assert set(rows) == set(ACTIONS), set(ACTIONS) ^ set(rows)
    for action, (_, _, allowed) in ACTIONS.items():
        assert rows[action] == ["yes" if r in allowed else "no" for r in ROLES], action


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


# ---------------------------------------------------------------------------------------------
# faults under the secure profile: kill -9 and restart of plant, controller, mission; the router
# ---------------------------------------------------------------------------------------------
class SecureSystem:
    """A router on a fresh profile from services/launch/secure_profile.py (the plant owning the short
    mission's vehicles, as ``lbcs up --secure`` makes it), an observer session, and services
    started each with its own role's config."""

    def __init__(self, log_dir: Path, prefix: str, vehicles: Sequence[str] | None = None) -> None:
        from livebus import Latest, subscribe_vehicles

        self.log_dir, self.keys = log_dir, Keys(prefix)
        self.prof = sp.create_secure_profile(vehicles or SHORT_SCN.vehicle_ids, port=free_port())
        self.router = start_router(log_dir, self.prof.router_config)
        self.procs: dict[str, subprocess.Popen] = {}
        self.obs = session(self.prof.config_for("observer"))
        self.poses, self.cmds, self.status = Latest(), Latest(), Latest()
        self.cmd_rejects = RejectCounter()  # what the observer could not take (in a failure's message)
        self.up: dict[str, int] = {}
        self._subs = [
            self.obs.liveliness().declare_subscriber(self.keys.alive_all, self._on_alive, history=True),
            *subscribe_vehicles(self.obs, self.keys, self.keys.plant_pose_all, Pose, self.poses, RejectCounter()),
            *subscribe_vehicles(self.obs, self.keys, self.keys.command_all, Command, self.cmds, self.cmd_rejects),
            subscribe_typed(self.obs, self.keys.mission_status, MissionStatus, self.status, RejectCounter()),
        ]

    def _on_alive(self, s: zenoh.Sample) -> None:
        name = str(s.key_expr).split("/")[-2]
        self.up[name] = self.up.get(name, 0) + (1 if s.kind == zenoh.SampleKind.PUT else -1)

    def text(self, name: str) -> str:
        p = self.log_dir / f"{name}.log"
        return p.read_text(errors="replace")[-3000:] if p.exists() else ""

    def spawn(self, name: str, service: str, *argv: str, sim_time: bool = True) -> None:
        log = open(self.log_dir / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *argv, *(["--sim-time"] if sim_time else []),
             "--prefix", self.keys.prefix,
             *self.prof.service_args(service)],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        log.close()
        wait_for(lambda: self.up.get(service, 0) > 0 or self.procs[name].poll() is not None, 60,
                 f"{name} to come up through the secure router")
        assert self.procs[name].poll() is None, f"{name} exited:\n{self.text(name)}"

    def last(self) -> MissionStatus | None:
        return self.status.last(self.keys.mission_status)

    def kill9(self, name: str) -> None:
        self.procs[name].send_signal(signal.SIGKILL)
        self.procs[name].wait(10)

    def outcome(self, timeout_s: float = 150) -> MissionStatus:
        wait_for(lambda: (s := self.last()) is not None and s.state != "running", timeout_s, "the mission outcome")
        return self.last()

    def close(self) -> None:
        for name in ("controller2", "controller", "bridge2", "bridge", "plant2", "plant", "mission2", "mission"):
            if name in self.procs:
                stop(self.procs[name])
        for s in self._subs:
            s.undeclare()
        self.obs.close()
        stop(self.router)
        self.prof.cleanup()


@pytest.fixture
def system(tmp_path, request):
    sys_ = SecureSystem(tmp_path, f"lbcs/sf{abs(hash(request.node.nodeid)) % 10**6}")
    yield sys_
    failed = getattr(request.node, "rep_call", None) is not None and request.node.rep_call.failed
    sys_.close()
    if failed:
        for name in [*sys_.procs, "router"]:
            print(f"----- {name} -----\n{sys_.text(name)}")


@pytest.mark.parametrize("fault", ["plant", "controller", "mission", "router"])
def test_kill9_and_restart_under_the_secure_profile(system, fault):
    """As tests/integration/live/test_faults.py on the open profile: the system carries on and the mission
    succeeds. The plant case is the one that deadlocked: the restarted plant must resume from the
    mission's last poses (query on mission/poses), not from the start poses."""
    import math
    from livebus import assert_no_motion_on_stale_commands
    SCN = SHORT_SCN

    s = system
    s.spawn("mission", "mission", "mission", SHORT)
    s.spawn("plant", "plant", "plant", "--speedup", "5", "--start-paused")
    s.spawn("controller", "controller", "controller")
    wait_for(lambda: (st := s.last()) is not None and st.elapsed_s >= 12, 90, "the mission under way")
    if fault == "plant":
        s.kill9("plant")
        before = {vid: max((m for _, m, _ in s.poses.snapshot() if m.vehicle_id == vid), key=lambda m: m.stamp_ns)
                  for vid in SCN.vehicle_ids}
        wait_for(lambda: "plant lost" in s.last().reason, 15, "the mission to see the plant gone")
        n_before = len(s.poses.snapshot())
        s.spawn("plant2", "plant", "plant", "--speedup", "5")
        wait_for(lambda: len(s.poses.snapshot()) > n_before + 8, 30, "poses from the restarted plant")
        after: dict[str, Pose] = {}
        for _, m, _ in s.poses.snapshot()[n_before:]:
            after.setdefault(m.vehicle_id, m)
        for vid in SCN.vehicle_ids:
            jump = math.hypot(after[vid].x_m - before[vid].x_m, after[vid].y_m - before[vid].y_m)
            assert jump < 0.05, f"{vid} jumped {jump:.3f} m across the plant restart (resumed from the start?)"
    elif fault == "controller":
        s.kill9("controller")
        s.spawn("controller2", "controller", "controller")
    elif fault == "mission":
        first = s.last().mission_id
        s.kill9("mission")
        s.spawn("mission2", "mission", "mission", SHORT)
        wait_for(lambda: s.up.get("mission", 0) > 0, 30, "the new mission")
        assert s.outcome().mission_id == first
    else:
        s.router.send_signal(signal.SIGKILL)
        s.router.wait(10)
        s.router = start_router(s.log_dir, s.prof.router_config)
    outcome = s.outcome()
    assert outcome.state == "succeeded", outcome.reason
    assert outcome.collisions == 0
    assert_no_motion_on_stale_commands(s.poses, s.cmds, f"observer rejected {s.cmd_rejects.snapshot()}")


@pytest.mark.timeout(200)
def test_bridge_killed_and_restarted_under_the_secure_profile(tmp_path):
    """tests/integration/mavlink/test_mavlink_mission.py's bridge fault on the secure profile: lbcs mavsim (MAVLink
    on loopback UDP), the bridge on its role's credential owning the rovers' poses, kill -9,
    a restarted bridge reconnects and the mission completes (wall time)."""
    from interfaces.messages import LinkHealth
    from interfaces.scenario import load_scenario
    from livebus import MAV_SHORT, Latest, mavsim_process, poses_arg

    scenario = load_scenario(MAV_SHORT)
    ids = scenario.vehicle_ids
    s = SecureSystem(tmp_path, "lbcs/sfbridge", vehicles=ids)
    links = Latest()
    s._subs.append(subscribe_typed(s.obs, s.keys.link_all, LinkHealth, links, RejectCounter()))
    try:
        s.spawn("mission", "mission", "mission", str(MAV_SHORT), sim_time=False)
        with mavsim_process("--vehicles", str(scenario.n), poses_arg(scenario), "--param", "GUID_TIMEOUT=0.5") as sim:
            vehicles = [a for vid, v in zip(ids, sim["vehicles"]) for a in ("--vehicle", f"{vid}={v['client_url']}@{v['sysid']}")]
            s.spawn("bridge", "bridge", "bridge", "--arm", *vehicles, sim_time=False)
            wait_for(lambda: all((h := links.last(s.keys.link(v))) is not None and h.connected and h.armed
                                 and h.mode == "GUIDED" for v in ids), 30, "every vehicle GUIDED and armed")
            s.spawn("controller", "controller", "controller", sim_time=False)
            wait_for(lambda: all((p := s.poses.last(s.keys.plant_pose(v))) is not None and abs(p.v_m_s) > 0.2
                                 for v in ids), 30, "every vehicle driving")
            s.kill9("bridge")
            n_before = len(s.poses.snapshot())
            s.spawn("bridge2", "bridge", "bridge", "--arm", *vehicles, sim_time=False)
            wait_for(lambda: {m.vehicle_id for _, m, _ in s.poses.snapshot()[n_before:]} == set(ids), 30,
                     "poses through the restarted bridge")
            outcome = s.outcome(150)
            assert outcome.state == "succeeded", outcome.reason
    except BaseException:
        for name in [*s.procs, "router"]:
            print(f"----- {name} -----\n{s.text(name)}")
        raise
    finally:
        s.close()
