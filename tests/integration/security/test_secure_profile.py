"""services/launch/secure_profile.py: the throwaway profile of ``lbcs up --secure`` (private files, gone
at cleanup unless kept), a real router started with it (a controller commands, an anonymous
client cannot connect, a plant cannot command), and the one-line reasons for a refused
connection and for an unacknowledged request."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from interfaces.codec import encode
from interfaces.messages import Command
from interfaces.session import SessionConfig, open_session
from livebus import ROOT, free_port, wait_for
from services.launch import secure_profile as sp
pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

VEHICLES = ("ugv0", "ugv1")
P = "lbcs/sp"


def open_cfg(path: Path) -> zenoh.Session:
    return open_session(SessionConfig(config_file=str(path)))


def start_router(prof: sp.SecureProfile, log: Path) -> subprocess.Popen:
    out = open(log, "wb")
    proc = subprocess.Popen(prof.router_argv(), cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)
    out.close()
    wait_for(lambda: b" up (listen" in log.read_bytes() or proc.poll() is not None, 30, "the router")
    assert proc.poll() is None, log.read_text()
    return proc


def stop(proc: subprocess.Popen) -> int:
    proc.terminate()
    try:
        return proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


def edited(src: Path, dst: Path, edit) -> Path:
    data = json.loads(src.read_text())
    edit(data)
    dst.write_text(json.dumps(data))
    return dst


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    logs = tmp_path_factory.mktemp("sp")
    prof = sp.create_secure_profile(VEHICLES, port=free_port())
    router = start_router(prof, logs / "router.log")
    try:
        yield prof, logs
    finally:
        rc = stop(router)
        prof.cleanup()
        assert rc == 0, (logs / "router.log").read_text()[-3000:]


# ---------------------------------------------------------------------------------------------
def test_a_throwaway_profile_is_private_and_removed_at_cleanup():
    prof = sp.create_secure_profile(VEHICLES)
    d = prof.directory
    try:
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
        secret = [*d.glob("*.json5"), d / "credentials.txt", *d.glob("*-key.pem")]
        assert len(secret) >= 2 * len(sp.ROLES) + 2
        for f in secret:
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
        assert prof.service_args("controller") == ["--zenoh-config", str(d / "controller.json5")]
        assert prof.config_for("record") == d / "recorder.json5"
        assert prof.config_for("impair") == d / "operator.json5"
        assert prof.config_for("launcher") == d / "observer.json5"
        argv = prof.router_argv()
        assert argv[1:4] == ["-m", "services.cli", "router"] and argv[-1] == str(d / "router.json5")
        rules = json.loads((d / "router.json5").read_text())["access_control"]["rules"]
        plant_keys = next(r["key_exprs"] for r in rules if r["id"] == "plant-put")
        # the scenario's vehicles, and their swarm-wide batches (this plant owns every vehicle)
        assert [k for k in plant_keys if "/plant/" in k] == [*(f"lbcs/*/plant/{v}/pose" for v in VEHICLES),
                                                              "lbcs/*/plant/poses"]
    finally:
        prof.cleanup()
    assert not d.exists()


def test_keep_credentials_keeps_them_and_refuses_a_foreign_directory(tmp_path):
    keep = tmp_path / "creds"
    prof = sp.create_secure_profile(VEHICLES, keep_dir=keep)
    prof.cleanup()
    assert (keep / "operator.json5").is_file() and stat.S_IMODE(keep.stat().st_mode) == 0o700
    again = sp.create_secure_profile(VEHICLES, keep_dir=keep)  # ours: refreshed in place
    assert again.passwords["operator"] != prof.passwords["operator"]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(sp.ProfileError, match="not empty"):
        sp.create_secure_profile(VEHICLES, keep_dir=foreign)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_owner_option_parses_to_credentials():
    assert sp.parse_owner("plant-b=ugv2,ugv3") == sp.Credential("plant-b", "plant", ("ugv2", "ugv3"))
    assert sp.parse_owner("east:bridge=ugv4") == sp.Credential("east", "bridge", ("ugv4",))
    with pytest.raises(sp.ProfileError, match="expected NAME"):
        sp.parse_owner("plant")
    with pytest.raises(sp.ProfileError, match="only plant and bridge"):
        sp.Credential("x", "controller", ("ugv0",))


# ---------------------------------------------------------------------------------------------
def test_controller_commands_anonymous_cannot_connect_plant_cannot_command(running, tmp_path):
    prof, _ = running
    cmd_key, canary_key = f"{P}/vehicle/ugv0/cmd", f"{P}/health/plant"
    got: list[tuple[str, bytes]] = []
    cond = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        with cond:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))
            cond.notify_all()

    cmd = encode(Command(vehicle_id="ugv0", seq=0, stamp_ns=1, v_m_s=0.5, w_rad_s=0.1, vx_m_s=0.5, vy_m_s=0.0,
                         pose_seq=-1, pose_stamp_ns=-1, tick=1, hold=False))
    with open_cfg(prof.config_for("bridge")) as listener:   # a command consumer of another role
        subs = [listener.declare_subscriber(k, on_sample) for k in (cmd_key, canary_key)]
        with open_cfg(prof.config_for("controller")) as ctrl:
            deadline = time.monotonic() + 10
            while (cmd_key, cmd) not in got and time.monotonic() < deadline:
                ctrl.put(cmd_key, cmd)          # repeated until the subscription has propagated
                with cond:
                    cond.wait(0.1)
            assert (cmd_key, cmd) in got, "the controller's command did not arrive"
        with open_cfg(prof.config_for("plant")) as plant:
            plant.put(cmd_key, b"spoofed by the plant")
            plant.put(canary_key, b"canary")   # allowed, sent after: once here, the spoof was dropped
            with cond:
                assert cond.wait_for(lambda: (canary_key, b"canary") in got, 10)
        assert (cmd_key, b"spoofed by the plant") not in got
        for s in subs:
            s.undeclare()
    anonymous = {"mode": "client", "connect": {"endpoints": [prof.endpoint]},
                 "scouting": {"multicast": {"enabled": False}}}
    path = tmp_path / "anonymous.json5"
    path.write_text(json.dumps(anonymous))
    with pytest.raises(Exception):
        open_cfg(path).close()


# ---------------------------------------------------------------------------------------------
def explain(path: Path) -> str:
    try:
        open_cfg(path).close()
    except Exception as exc:
        return sp.explain_connect_error(exc, path)
    return "opened"


def test_refusals_name_their_cause(running, tmp_path):
    prof, _ = running
    ctrl = prof.config_for("controller")
    assert explain(ctrl) == "opened"

    def no_cert(d):
        tls = d["transport"]["link"]["tls"]
        del tls["connect_certificate"], tls["connect_private_key"]
        tls["enable_mtls"] = False

    cases = {
        "password": edited(ctrl, tmp_path / "pw.json5",
                           lambda d: d["transport"]["auth"]["usrpwd"].update(password="wrong")),
        "user": edited(ctrl, tmp_path / "user.json5",
                       lambda d: d["transport"]["auth"]["usrpwd"].update(user="mallory")),
        "no-cert": edited(ctrl, tmp_path / "nocert.json5", no_cert),
        "unreachable": edited(ctrl, tmp_path / "unreach.json5",
                              lambda d: d["connect"].update(endpoints=[f"tls/127.0.0.1:{free_port()}"])),
        "missing-file": edited(ctrl, tmp_path / "missing.json5",
                               lambda d: d["transport"]["link"]["tls"].update(root_ca_certificate="/nonexistent/ca.pem")),
    }
    other = sp.write_profile(tmp_path / "other", port=free_port())  # another CA
    cases["foreign-ca"] = edited(other.configs["controller"], tmp_path / "foreign.json5",
                                 lambda d: d["connect"].update(endpoints=[prof.endpoint]))
    cases["foreign-client-cert"] = edited(
        ctrl, tmp_path / "foreign-cert.json5", lambda d: d["transport"]["link"]["tls"].update(
            connect_certificate=str(other.directory / "controller.pem"),
            connect_private_key=str(other.directory / "controller-key.pem")))
    msgs = {name: explain(path) for name, path in cases.items()}
    for name, msg in msgs.items():
        assert msg.startswith("cannot open the Zenoh session: ") and "\n" not in msg, (name, msg)
    assert "password:" in msgs["password"] and "'controller'" in msgs["password"]
    assert "password:" in msgs["user"] and "'mallory'" in msgs["user"]
    assert "certificate:" in msgs["no-cert"] and "gives none" in msgs["no-cert"]
    assert "unreachable:" in msgs["unreachable"]
    assert "certificate:" in msgs["missing-file"] and "/nonexistent/ca.pem" in msgs["missing-file"]
    assert "certificate:" in msgs["foreign-ca"] and "does not verify" in msgs["foreign-ca"]
    assert "certificate:" in msgs["foreign-client-cert"] and "rejected" in msgs["foreign-client-cert"]


def test_an_unacknowledged_request_says_denied_or_nobody_listening(running):
    prof, _ = running
    key = f"{P}/mission/impairment/set"
    with open_cfg(prof.config_for("observer")) as observer:
        # nobody serves it
        assert not [r for r in observer.get(key, timeout=0.5) if r.ok is not None]
        msg = sp.explain_no_ack(observer, P, "mission", key, 0.5, prof.config_for("observer"))
        assert "no mission is running" in msg
        with open_cfg(prof.config_for("mission")) as mission:
            token = mission.liveliness().declare_token(f"{P}/alive/mission/m1")
            q = mission.declare_queryable(key, lambda query: query.reply(key, b"applied"))
            with open_cfg(prof.config_for("operator")) as operator:
                wait_for(lambda: any(r.ok is not None for r in operator.get(key, timeout=1.0)), 10,
                         "the operator's request to be acknowledged")
            # the observer is not allowed to ask: its query is dropped, the mission is alive
            assert not [r for r in observer.get(key, timeout=0.5) if r.ok is not None]
            msg = sp.explain_no_ack(observer, P, "mission", key, 0.5, prof.config_for("observer"))
            assert "access control most likely denies" in msg and "'observer'" in msg, msg
            q.undeclare()
            token.undeclare()


# ---------------------------------------------------------------------------------------------
def test_lbcs_impair_is_acknowledged_for_the_operator_and_an_error_for_a_denied_role(running, tmp_path):
    """Issue 13: a role the ACL denies gets exit 1 and the likely cause, never "impairment set"."""
    prof, logs = running
    short = str(ROOT / "scenarios" / "short_mission.toml")
    log = open(tmp_path / "mission.log", "wb")
    mission = subprocess.Popen([sys.executable, "-m", "services.cli", "mission", short, "--prefix", P,
                                "--zenoh-config", str(prof.config_for("mission"))], cwd=ROOT, stdout=log,
                               stderr=subprocess.STDOUT)
    log.close()

    def impair(role: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "services.cli", "impair", "--prefix", P, "--drop", "0.1",
                               "--timeout", "15", "--zenoh-config", str(prof.config_for(role))],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)

    try:
        ok = impair("impair")  # the operator's credential
        assert ok.returncode == 0 and "acknowledged by the mission" in ok.stdout, ok.stdout + ok.stderr
        denied = impair("observer")
        assert denied.returncode == 1 and "denies" in denied.stderr, denied.stdout + denied.stderr
        assert "Traceback" not in denied.stderr and "impairment set" not in denied.stdout
    finally:
        mission.terminate()
        mission.wait(20)


@pytest.mark.timeout(300)
def test_lbcs_up_secure_runs_the_mission_and_leaves_no_credentials(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    log = tmp_path / "up.log"
    with open(log, "wb") as out:
        # (speedup 5 as in tests/integration/live/test_faults.py: at 10 the 0.5 s simulated pose timeout is 50 ms of wall
        # time, which the extra router hop misses on a loaded machine and the swarm is held)
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "up", str(ROOT / "scenarios" / "short_mission.toml"),
                                 "--secure", "--speedup", "5", "--listen", f"tcp/127.0.0.1:{free_port()}",
                                 "--prefix", "lbcs/upsec", "--log-dir", str(tmp_path / "logs")],
                                cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**__import__("os").environ, "TMPDIR": str(tmp), "PYTHONUNBUFFERED": "1"})
    try:
        wait_for(lambda: any(tmp.glob("lbcs-secure-*/router.json5")) or proc.poll() is not None, 60,
                 "the throwaway profile")
        profile = next(tmp.glob("lbcs-secure-*"))
        assert stat.S_IMODE(profile.stat().st_mode) == 0o700
        endpoint = json.loads((profile / "router.json5").read_text())["listen"]["endpoints"][0]
        anonymous = tmp_path / "anonymous.json5"
        anonymous.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                         "scouting": {"multicast": {"enabled": False}}}))
        wait_for(lambda: b"all services running" in log.read_bytes() or proc.poll() is not None, 90,
                 "the services")
        with pytest.raises(Exception):
            open_cfg(anonymous).close()        # an outside process cannot join lbcs up any more
        assert proc.wait(170) == 0, log.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(20)
    text = log.read_text()
    assert "mission succeeded" in text, text[-3000:]
    assert not list(tmp.glob("lbcs-secure-*")), "the throwaway credentials were left behind"


def test_keep_credentials_without_secure_is_a_usage_error():
    r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--keep-credentials", "/tmp/x"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "needs --secure" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_lbcs_param_is_acknowledged_for_the_operator_and_an_error_for_a_denied_role(running, tmp_path):
    """Anyone may read the controller's parameters; only the operator may change them: a denied
    role gets exit 1 naming the access control, and nothing is applied."""
    prof, logs = running
    short = str(ROOT / "scenarios" / "short_mission.toml")
    procs = []
    for svc, argv in (("mission", ["mission", short]), ("controller", ["controller"])):
        log = open(tmp_path / f"{svc}.log", "wb")
        procs.append(subprocess.Popen([sys.executable, "-m", "services.cli", *argv, "--prefix", P,
                                       "--zenoh-config", str(prof.config_for(svc))], cwd=ROOT, stdout=log,
                                      stderr=subprocess.STDOUT))
        log.close()

    def param(role: str, *argv: str, timeout_s: int = 30) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "services.cli", "param", *argv, "--prefix", P,
                               "--timeout", str(timeout_s), "--zenoh-config", str(prof.config_for(role))],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)

    try:
        ok = param("param", "set", "controller.beta", "12")  # the operator's credential
        assert ok.returncode == 0 and "acknowledged by the controller" in ok.stdout, \
            ok.stdout + ok.stderr + (tmp_path / "controller.log").read_text()[-2000:]
        denied = param("observer", "set", "controller.beta", "3", timeout_s=10)
        assert denied.returncode == 1 and "denies" in denied.stderr, denied.stdout + denied.stderr
        assert "Traceback" not in denied.stderr and "acknowledged" not in denied.stdout
        read = param("observer", "get", "controller.beta")  # reading is allowed: 12, not 3
        assert read.returncode == 0 and read.stdout.strip() == "controller.beta = 12.0", read.stdout + read.stderr
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.wait(20)
