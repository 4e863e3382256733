"""The secure profile, generated: a CA, one certificate and password per credential, the router's
access control and one Zenoh client config per credential (mutual TLS + user/password + ACL).

One source of truth for deploy/secure (the shipped templates are checked against it in
tests/integration/security/test_security.py), for ``lbcs up --secure`` (a throwaway profile in a private temporary
directory) and for operators who need per-vehicle pose ownership::

    python -m services.launch.secure_profile OUT --owner plant=ugv0,ugv1 --owner plant-b=ugv2,ugv3 \\
        [--host 10.0.0.1 --port 7448 --san IP:10.0.0.1]

writes into OUT (mode 0700, every file 0600 except the certificates): ``ca.pem``, ``ca-key.pem``,
``<cred>.pem``/``<cred>-key.pem`` per credential, ``router.pem``/``router-key.pem``,
``credentials.txt`` (the router's dictionary), ``router.json5`` and ``<cred>.json5``, all with
absolute paths. A credential is a name (user name = certificate common name = ACL subject) and a
role (controller, plant, bridge, mission, recorder, observer, operator); a plant or bridge
credential owns a list of vehicles and may publish poses (and, for a bridge, link health) for
those only. Existing certificates in OUT are kept (new ones issued only where missing).

Re-exported from interfaces/session_errors.py: :func:`explain_connect_error`, the one-line reason
a session could not be opened (unreachable, certificate, password), and :func:`explain_no_ack`,
the reason an acknowledged request got no reply (denied by the ACL or nobody listening).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

from interfaces.session_errors import explain_connect_error, explain_no_ack  # noqa: F401 (re-exported)

from services.core.exit_codes import EXIT_FAILED

ROLES = ("controller", "plant", "bridge", "mission", "recorder", "observer", "operator")
# Service (``lbcs <command>`` or its Service name) -> the credential it runs as by default.
SERVICE_CREDENTIAL = {
    "controller": "controller", "plant": "plant", "bridge": "bridge", "mission": "mission",
    "record": "recorder", "recorder": "recorder", "observer": "observer", "launcher": "observer",
    "topic": "observer", "impair": "operator", "replay": "operator", "param": "operator",
    "operator": "operator",
}
DEFAULT_VEHICLES = ("ugv0", "ugv1", "ugv2", "ugv3")  # scenarios/short_mission.toml
DEFAULT_PORT = 7448
MARKER = ".lbcs-secure-profile"
SYSTEMD_CREDENTIALS = "/run/credentials"  # + /<unit>/: where LoadCredential= puts a unit's files (%d)

# Every key a recording may hold (a replay republishes them on their original keys).
_TYPED_KEYS = ("plant/*/pose", "vehicle/*/pose", "vehicle/*/cmd", "vehicle/*/link", "plant/poses", "vehicle/poses",
               "vehicle/cmds", "controller/status", "controller/param",
               "mission", "mission/impairment", "mission/impairment/set", "mission/status", "clock",
               "health/*")
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class ProfileError(ValueError):
    """A profile that cannot be generated (bad name, openssl failure...); one-line message."""


@dataclass(frozen=True)
class Credential:
    """One login: ``name`` is the user name, the certificate's CN and the ACL subject.
    ``vehicles`` (plant and bridge only): the vehicles whose poses it may publish; None = all."""

    name: str
    role: str
    vehicles: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not _ID.match(self.name) or self.name in ("router", "ca"):
            raise ProfileError(f"credential name {self.name!r}: use letters, digits, '_', '.', '-' "
                               "(not 'router' or 'ca')")
        if self.role not in ROLES:
            raise ProfileError(f"credential {self.name!r}: role {self.role!r} is not one of {', '.join(ROLES)}")
        if self.vehicles is not None:
            if self.role not in ("plant", "bridge"):
                raise ProfileError(f"credential {self.name!r}: only plant and bridge credentials own vehicles")
            for vid in self.vehicles:
                if not _ID.match(vid):
                    raise ProfileError(f"credential {self.name!r}: vehicle id {vid!r} is not a valid key chunk")


def default_credentials(vehicles: Sequence[str] | None = DEFAULT_VEHICLES) -> tuple[Credential, ...]:
    """One credential per role, named after it; plant and bridge own ``vehicles`` (None: all)."""
    owned = None if vehicles is None else tuple(vehicles)
    return tuple(Credential(role, role, owned if role in ("plant", "bridge") else None) for role in ROLES)


# ---------------------------------------------------------------------------------------------
# access control
# ---------------------------------------------------------------------------------------------
def _rule(rule_id: str, messages: Sequence[str], keys: Iterable[str], flow: str = "ingress") -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(keys)}


def _role_rules(cred: Credential, p: str, batches: bool = True) -> list[dict[str, Any]]:
    """The ingress rules one credential needs beyond reading (``p``: the prefix pattern).

    ``batches``: a plant may put swarm-wide PoseBatches on ``plant/poses``. The router cannot see
    which vehicles a batch carries, so this is granted only to a plant that owns the poses of every
    vehicle any credential owns; where poses are owned per vehicle by several credentials it is
    not, and such a plant runs ``--pose-form vehicle``."""
    n, role = cred.name, cred.role
    vids = ["*"] if cred.vehicles is None else list(cred.vehicles)
    # its presence, and its graph tokens (what it publishes and subscribes to: lbcs topic info)
    alive = [_rule(f"{n}-alive", ["liveliness_token"], [f"{p}/alive/{role}/*", f"{p}/graph/{role}/*/**"])]
    if role == "controller":
        return [_rule(f"{n}-put", ["put"], [f"{p}/vehicle/*/cmd", f"{p}/vehicle/cmds", f"{p}/controller/status",
                                            f"{p}/controller/param", f"{p}/health/controller"]),
                # acknowledged parameter changes and the values in force: the controller answers them
                _rule(f"{n}-serve", ["declare_queryable", "reply"],
                      [f"{p}/controller/param/set", f"{p}/controller/param/get"]), *alive]
    if role == "plant":
        batch = [f"{p}/plant/poses"] if batches else []
        return [_rule(f"{n}-put", ["put"], [*(f"{p}/plant/{v}/pose" for v in vids), *batch, f"{p}/clock",
                                            f"{p}/health/plant"]), *alive]
    if role == "bridge":
        return [_rule(f"{n}-put", ["put"], [*(f"{p}/plant/{v}/pose" for v in vids),
                                            *(f"{p}/vehicle/{v}/link" for v in vids),
                                            f"{p}/health/bridge"]), *alive]
    if role == "mission":
        return [_rule(f"{n}-put", ["put"], [f"{p}/vehicle/*/pose", f"{p}/vehicle/poses", f"{p}/mission",
                                            f"{p}/mission/status",
                                            f"{p}/mission/impairment", f"{p}/health/mission"]),
                # the only one answering mission, restart (poses) and impairment-change queries
                _rule(f"{n}-serve", ["declare_queryable", "reply"],
                      [f"{p}/mission", f"{p}/mission/poses", f"{p}/mission/impairment/set"]), *alive]
    if role == "recorder":
        return [_rule(f"{n}-put", ["put"], [f"{p}/health/recorder"]), *alive]
    if role == "operator":
        return [_rule(f"{n}-ask", ["query"], [f"{p}/mission/impairment/set", f"{p}/controller/param/set"]),
                # lbcs replay: recorded messages back on their original keys, as the service "replay"
                _rule(f"{n}-replay", ["put"], [f"{p}/{k}" for k in _TYPED_KEYS]),
                _rule(f"{n}-alive", ["liveliness_token"], [f"{p}/alive/replay/*", f"{p}/alive/impair/*",
                                                          f"{p}/graph/replay/*/**"])]
    return []  # observer: reads only


def _owns_every_vehicle(cred: Credential, credentials: Sequence[Credential]) -> bool:
    """True when ``cred`` owns the poses of every vehicle any credential owns."""
    if cred.vehicles is None:
        return True
    others = [c.vehicles for c in credentials if c.role in ("plant", "bridge") and c is not cred]
    return all(o is not None and set(o) <= set(cred.vehicles) for o in others)


def access_control(credentials: Sequence[Credential], prefix_pattern: str = "lbcs/*") -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, everyone reads ``lbcs/**`` and
    may ask the mission (and its poses), each credential sends only what its role owns."""
    p = prefix_pattern
    names = [c.name for c in credentials]
    if len(set(names)) != len(names):
        raise ProfileError(f"credential names must be unique: {names}")
    rules = [
        # The router forwards to a client whatever that client was allowed to ask for. (Egress must
        # stay open: left to the deny default, samples and replies would vanish without a trace.)
        _rule("deliver", _ALL_MESSAGES, ["lbcs/**"], flow="egress"),
        _rule("subscribe", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
              ["lbcs/**"]),
        # Late joiners fetch the mission; a restarted plant resumes from the mission's last poses.
        # Everyone may read the controller's parameters in force (lbcs param get).
        _rule("ask-mission", ["query"], [f"{p}/mission", f"{p}/mission/poses", f"{p}/controller/param/get"]),
    ]
    policies: list[dict[str, Any]] = [
        {"id": "everyone-reads", "rules": ["deliver", "subscribe", "ask-mission"], "subjects": names}]
    for cred in credentials:
        own = _role_rules(cred, p, batches=_owns_every_vehicle(cred, credentials))
        rules += own
        if own:
            policies.append({"id": cred.name, "rules": [r["id"] for r in own], "subjects": [cred.name]})
    subjects = [{"id": c.name, "usernames": [c.name], "cert_common_names": [c.name]} for c in credentials]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---------------------------------------------------------------------------------------------
# Zenoh configs
# ---------------------------------------------------------------------------------------------
def router_config(directory: Path, credentials: Sequence[Credential], listen: Sequence[str],
                  prefix_pattern: str = "lbcs/*", *, systemd: bool = False) -> dict[str, Any]:
    """The router's config; ``systemd``: paths into the unit's credentials directory
    (``LoadCredential=`` names ca.pem, cert.pem, key.pem, credentials.txt)."""
    d = str(directory)
    cert, key = (f"{SYSTEMD_CREDENTIALS}/lbcs-router.service/cert.pem",
                 f"{SYSTEMD_CREDENTIALS}/lbcs-router.service/key.pem") if systemd else \
        (f"{d}/router.pem", f"{d}/router-key.pem")
    if systemd:
        d = f"{SYSTEMD_CREDENTIALS}/lbcs-router.service"
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {"root_ca_certificate": f"{d}/ca.pem", "listen_private_key": key,
                        "listen_certificate": cert, "enable_mtls": True},
                "tx": {"lease": 3000, "keep_alive": 4},
            },
            "auth": {"usrpwd": {"dictionary_file": f"{d}/credentials.txt"}},
        },
        "access_control": access_control(credentials, prefix_pattern),
    }


def client_config(directory: Path, name: str, password: str, endpoint: str, *,
                  systemd: bool = False) -> dict[str, Any]:
    """A client's config; ``systemd``: paths into the credentials directory of unit
    ``lbcs-<name>.service`` (``LoadCredential=`` names ca.pem, cert.pem, key.pem)."""
    d = str(directory)
    cert, key = f"{d}/{name}.pem", f"{d}/{name}-key.pem"
    if systemd:
        d = f"{SYSTEMD_CREDENTIALS}/lbcs-{name}.service"
        cert, key = f"{d}/cert.pem", f"{d}/key.pem"
    return {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": f"{d}/ca.pem", "enable_mtls": True,
                             "connect_private_key": key,
                             "connect_certificate": cert, "verify_name_on_connect": True}},
            "auth": {"usrpwd": {"user": name, "password": password}},
        },
    }


# ---------------------------------------------------------------------------------------------
# certificates (openssl, as deploy/secure/make-certs.sh)
# ---------------------------------------------------------------------------------------------
def _openssl(args: Sequence[str], cwd: Path) -> None:
    if shutil.which("openssl") is None:
        raise ProfileError("openssl not found: install it (apt-get install openssl) to generate certificates")
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise ProfileError(f"openssl {args[0]} failed: {last}")


def _issue(directory: Path, name: str, san: str, usage: str) -> None:
    _openssl(["req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-subj", f"/CN={name}",
              "-keyout", f"{name}-key.pem", "-out", f"{name}.csr"], directory)
    (directory / f"{name}.ext").write_text(
        f"subjectAltName={san}\nbasicConstraints=CA:FALSE\nextendedKeyUsage={usage}\n")
    _openssl(["x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
              "-days", "365", "-extfile", f"{name}.ext", "-out", f"{name}.pem"], directory)
    (directory / f"{name}.csr").unlink()
    (directory / f"{name}.ext").unlink()


def make_certificates(directory: Path, names: Sequence[str], router_sans: Sequence[str] = ()) -> None:
    """CA (unless ``ca.pem`` and ``ca-key.pem`` exist), router certificate (localhost, 127.0.0.1 and
    ``router_sans``) and one client certificate per name (CN = name), where missing."""
    old = os.umask(0o077)
    try:
        if not (directory / "ca.pem").is_file() or not (directory / "ca-key.pem").is_file():
            _openssl(["req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                      "-days", "365", "-subj", "/CN=lbcs-secure-ca", "-keyout", "ca-key.pem", "-out", "ca.pem"],
                     directory)
        if not (directory / "router.pem").is_file():
            san = ",".join(["DNS:localhost", "IP:127.0.0.1", *router_sans])
            _issue(directory, "router", san, "serverAuth,clientAuth")
        for name in names:
            if not (directory / f"{name}.pem").is_file() or not (directory / f"{name}-key.pem").is_file():
                _issue(directory, name, f"DNS:{name}", "clientAuth")
    finally:
        os.umask(old)
    for f in directory.glob("*.pem"):
        f.chmod(0o600 if f.name.endswith("-key.pem") else 0o644)


# ---------------------------------------------------------------------------------------------
# a whole profile
# ---------------------------------------------------------------------------------------------
def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    path.chmod(0o600)


@dataclass
class SecureProfile:
    """A generated profile in ``directory``: start the router with :meth:`router_argv`, give each
    service :meth:`service_args`, call :meth:`cleanup` at the end (removes the directory unless
    it was asked to be kept)."""

    directory: Path
    endpoint: str
    router_config: Path
    configs: dict[str, Path]                       # credential name -> client config
    credentials: tuple[Credential, ...]
    keep: bool = False
    passwords: dict[str, str] = field(default_factory=dict, repr=False)

    def config_for(self, service: str) -> Path:
        """The client config a service runs with (its own credential if one has its name, else its
        role's default: launcher/topic -> observer, impair/replay -> operator, record -> recorder)."""
        name = service if service in self.configs else SERVICE_CREDENTIAL.get(service, "")
        if name not in self.configs:
            raise ProfileError(f"no credential for service {service!r} in {self.directory}")
        return self.configs[name]

    def router_argv(self, python: str = sys.executable) -> list[str]:
        return [python, "-m", "services.cli", "router", "--zenoh-config", str(self.router_config)]

    def service_args(self, service: str) -> list[str]:
        """Extra command-line arguments for ``lbcs <service>``: ``--zenoh-config <its file>``."""
        return ["--zenoh-config", str(self.config_for(service))]

    def cleanup(self) -> None:
        if not self.keep:
            shutil.rmtree(self.directory, ignore_errors=True)

    def __enter__(self) -> "SecureProfile":
        return self

    def __exit__(self, *exc: object) -> None:
        self.cleanup()


def _prepare_dir(directory: Path) -> None:
    if directory.exists():
        if not directory.is_dir():
            raise ProfileError(f"{directory}: exists and is not a directory")
        if any(directory.iterdir()) and not (directory / MARKER).exists():
            raise ProfileError(f"{directory}: exists, is not empty and is not a profile made by this tool")
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    directory.chmod(0o700)
    (directory / MARKER).touch(mode=0o600)


def write_profile(directory: Path, credentials: Sequence[Credential] | None = None, *,
                  host: str = "127.0.0.1", port: int = DEFAULT_PORT, router_sans: Sequence[str] = (),
                  extra_listen: Sequence[str] = (), prefix_pattern: str = "lbcs/*",
                  keep: bool = True, systemd: bool = False) -> SecureProfile:
    """Generate (or refresh: new passwords, certificates kept) a profile in ``directory``;
    ``systemd``: also ``<name>.systemd.json5`` per credential (and the router) for the units in
    deploy/systemd, whose paths point into the unit's credentials directory."""
    creds = tuple(credentials) if credentials is not None else default_credentials()
    directory = directory.resolve()
    _prepare_dir(directory)
    make_certificates(directory, [c.name for c in creds], router_sans)
    endpoint = f"tls/{host}:{port}" if ":" not in host else f"tls/[{host}]:{port}"
    passwords = {c.name: secrets.token_hex(16) for c in creds}
    _write_private(directory / "credentials.txt", "".join(f"{n}:{pw}\n" for n, pw in passwords.items()))
    router = directory / "router.json5"
    _write_private(router, json.dumps(router_config(directory, creds, [endpoint, *extra_listen],
                                                    prefix_pattern), indent=2) + "\n")
    configs = {}
    for c in creds:
        configs[c.name] = directory / f"{c.name}.json5"
        _write_private(configs[c.name], json.dumps(client_config(directory, c.name, passwords[c.name], endpoint),
                                                   indent=2) + "\n")
        if systemd:
            _write_private(directory / f"{c.name}.systemd.json5", json.dumps(
                client_config(directory, c.name, passwords[c.name], endpoint, systemd=True), indent=2) + "\n")
    if systemd:
        _write_private(directory / "router.systemd.json5", json.dumps(router_config(
            directory, creds, [endpoint, *extra_listen], prefix_pattern, systemd=True), indent=2) + "\n")
    return SecureProfile(directory, endpoint, router, configs, creds, keep, passwords)


def create_secure_profile(vehicles: Sequence[str] | None, *, keep_dir: str | Path | None = None,
                          host: str = "127.0.0.1", port: int | None = None) -> SecureProfile:
    """A throwaway profile for ``lbcs up --secure``: one credential per role (plant and bridge own
    ``vehicles``) in a private temporary directory (0700), or in ``keep_dir``, kept at cleanup."""
    if port is None:
        with socket.socket() as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
    directory = Path(keep_dir) if keep_dir is not None else Path(tempfile.mkdtemp(prefix="lbcs-secure-"))
    try:
        return write_profile(directory, default_credentials(vehicles), host=host, port=port,
                             keep=keep_dir is not None)
    except BaseException:
        if keep_dir is None:
            shutil.rmtree(directory, ignore_errors=True)
        raise


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------
def parse_owner(value: str) -> Credential:
    """``NAME=VID,VID...`` (a plant credential) or ``NAME:bridge=VID,...``."""
    head, sep, tail = value.partition("=")
    if not sep or not tail:
        raise ProfileError(f"--owner {value!r}: expected NAME[:ROLE]=VEHICLE,VEHICLE,... (e.g. plant=ugv0,ugv1)")
    name, _, role = head.partition(":")
    role = role or ("bridge" if name.startswith("bridge") else "plant")
    return Credential(name, role, tuple(v for v in tail.split(",") if v))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.launch.secure_profile",
                                 description="generate a secure profile (CA, certificates, passwords, "
                                             "router ACL, one client config per credential)")
    ap.add_argument("out", help="output directory (created 0700; must be new or made by this tool)")
    ap.add_argument("--owner", action="append", default=[], metavar="NAME[:ROLE]=VID,...",
                    help="a plant (or bridge) credential and the vehicles whose poses it may publish; "
                         "repeatable. Without any: 'plant' and 'bridge' own --vehicles")
    ap.add_argument("--vehicles", default=",".join(DEFAULT_VEHICLES),
                    help=f"vehicles of the default plant and bridge credentials (default {','.join(DEFAULT_VEHICLES)})")
    ap.add_argument("--host", default="127.0.0.1", help="the router's address (listen and connect)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT)
    ap.add_argument("--san", action="append", default=[], metavar="IP:ADDR|DNS:NAME",
                    help="extra names in the router certificate")
    ap.add_argument("--prefix-pattern", default="lbcs/*", help="key prefix pattern the rules apply to")
    ap.add_argument("--systemd", action="store_true",
                    help="also <name>.systemd.json5 for the units in deploy/systemd (LoadCredential= paths)")
    args = ap.parse_args(argv)
    try:
        owners = [parse_owner(o) for o in args.owner]
        vehicles = tuple(v for v in args.vehicles.split(",") if v)
        creds = [c for c in default_credentials(vehicles) if not (owners and c.role in ("plant", "bridge"))]
        creds += owners
        prof = write_profile(Path(args.out), creds, host=args.host, port=args.port, router_sans=args.san,
                             prefix_pattern=args.prefix_pattern, systemd=args.systemd)
    except (ProfileError, OSError) as exc:
        print(f"secure_profile: {exc}", file=sys.stderr)
        return EXIT_FAILED
    print(f"secure profile in {prof.directory}: router.json5, credentials.txt, "
          + ", ".join(f"{n}.json5" for n in prof.configs) + f" (router at {prof.endpoint})")
    return 0


if __name__ == "__main__":
    sys.exit(main())


_ROUTER_HEADER = """\
// The secure profile's router: mutual TLS + user/password authentication + access control.
// TEMPLATE: deploy/secure/set-passwords.sh OUT writes OUT/router.json5 from it (@SECURE_DIR@ ->
// the absolute path of OUT, where make-certs.sh put the certificates and set-passwords.sh the
// dictionary credentials.txt). Generated by services/launch/secure_profile.py (router_template()) for the
// default credentials, one per role, the plant and bridge owning ugv0..ugv3; for your own vehicle
// list (per-vehicle pose ownership) generate a whole profile instead:
//   python -m services.launch.secure_profile OUT --owner plant=ugv0,ugv1 --owner plant-b=ugv2,ugv3
// It listens on loopback only: replace 127.0.0.1 with the address of the interface the other hosts
// reach (and put that address in the router certificate: make-certs.sh OUT IP:<address>).
//
// A client is admitted only when (1) its TLS certificate is signed by our CA (mutual TLS) and (2)
// it presents a user name and password found in credentials.txt. What it may then send is decided
// by `access_control`: deny by default; every credential may subscribe to lbcs/** and ask the
// mission (mission, mission/poses); each sends only what its role owns. A subject requires BOTH the
// user name and the certificate common name, so a stolen password without the private key (or the
// reverse) gets nothing.
//
// Pitfall: a denied message is dropped silently (the sender sees no error; a denied subscriber
// declaration leaves the subscriber receiving nothing; a denied query gets no reply), and the router
// logs a denial only at TRACE level: RUST_LOG=zenoh::net::routing::interceptor::access_control=trace
"""


def router_template() -> str:
    """deploy/secure/router.json5: the router config for :func:`default_credentials` with
    ``@SECURE_DIR@`` for the profile directory."""
    data = router_config(Path("@SECURE_DIR@"), default_credentials(), ["tls/127.0.0.1:7448"])
    acl = data.pop("access_control")
    head = json.dumps(data, indent=2)[:-2]  # without the closing brace
    lines = [f'    {json.dumps(r)},' for r in acl["rules"]]
    subjects = [f'    {json.dumps(s)},' for s in acl["subjects"]]
    policies = [f'    {json.dumps(p)},' for p in acl["policies"]]
    return (_ROUTER_HEADER + head + ',\n  "access_control": {\n    "enabled": true,\n'
            '    "default_permission": "deny",\n    "rules": [\n' + "\n".join("  " + l for l in lines)
            + '\n    ],\n    "subjects": [\n' + "\n".join("  " + l for l in subjects)
            + '\n    ],\n    "policies": [\n' + "\n".join("  " + l for l in policies) + "\n    ]\n  }\n}\n")
