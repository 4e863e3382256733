"""Why a Zenoh session could not be opened, or a request was not acknowledged, in one line.

``zenoh.open`` reports every refusal the same way ("Unable to connect to any of [...]", after the
connect timeout). :func:`explain_connect_error` probes the configured endpoints to tell the cases
apart: nothing listening (unreachable), a certificate problem (missing file, a router certificate
that does not verify, no or a foreign client certificate), or a refused login (password or user).
Access control never refuses a connection (it drops messages silently): for a request that got
no reply, :func:`explain_no_ack` tells "denied" (the service is alive) from "nobody listening".
"""

from __future__ import annotations

import re
import socket
import ssl
from pathlib import Path
from typing import Any, Mapping

import json5


class SessionOpenError(ConnectionError):
    """A Zenoh session that could not be opened; the message is the one-line reason."""


class SessionConfigError(ValueError):
    """A session described wrongly (a config file that is missing or does not parse, a bad
    endpoint or mode, an endpoint that cannot be listened on, no single system to join): the
    message is one line naming what and where. Commands exit 2 (a usage error) on it."""


def _config_data(config: Any) -> dict[str, Any]:
    """The json5 data of ``config``: a path, a SessionConfig (its config_file), a dict or None."""
    if config is None:
        return {}
    if isinstance(config, Mapping):
        return dict(config)
    path = getattr(config, "config_file", config)
    if path is None:
        return {}
    try:
        data = json5.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def config_lookup(data: Mapping[str, Any], path: str, default: Any = None) -> Any:
    """The value at ``path`` ("transport/auth/usrpwd/user") of a Zenoh config dict, or ``default``."""
    node: Any = data
    for part in path.split("/"):
        if not isinstance(node, Mapping) or part not in node:
            return default
        node = node[part]
    return node


_EP = re.compile(r"^(tcp|tls|udp|quic|ws)/(\[[^\]]+\]|[^:/]+):(\d+)")


def _tls_problem(host: str, port: int, data: Mapping[str, Any], timeout_s: float) -> str | None:
    """None when a TLS handshake with the config's CA and client certificate is accepted by the
    router, else what is wrong with the certificates."""
    tls = config_lookup(data, "transport/link/tls") or {}
    ca, cert, key = (tls.get("root_ca_certificate"), tls.get("connect_certificate"), tls.get("connect_private_key"))
    for what, path in (("CA certificate", ca), ("client certificate", cert), ("client key", key)):
        if path and not Path(path).is_file():
            return f"certificate: the {what} file {path} does not exist"
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname = bool(tls.get("verify_name_on_connect", True))
    try:
        if ca:
            ctx.load_verify_locations(ca)
        else:
            ctx.load_default_certs()
        if cert and key:
            ctx.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as exc:
        return f"certificate: cannot load the certificates of this config ({exc.__class__.__name__}: {exc})"
    try:
        with socket.create_connection((host.strip("[]"), port), timeout=timeout_s) as raw:
            with ctx.wrap_socket(raw, server_hostname=host.strip("[]")) as tls_sock:
                tls_sock.settimeout(min(timeout_s, 1.0))
                try:
                    tls_sock.recv(1)  # the router answers a rejected client certificate with an alert
                except (socket.timeout, TimeoutError):
                    return None
                except ssl.SSLError as exc:
                    reason = exc.reason or str(exc)
                    if not (cert and key):
                        return ("certificate: the router requires a client certificate (mutual TLS) and "
                                "this config gives none")
                    return f"certificate: the router rejected this client certificate ({reason})"
                except OSError:
                    pass
                return None
    except ssl.SSLCertVerificationError as exc:
        return (f"certificate: the router's certificate does not verify against {ca or 'the system CAs'} "
                f"for {host} ({exc.verify_message})")
    except ssl.SSLError as exc:
        return f"certificate: TLS handshake with {host}:{port} failed ({exc.reason or exc})"
    except OSError:
        return None  # reachability was checked before; a race: let the caller's generic message stand


def explain_connect_error(exc: BaseException, config: Any, timeout_s: float = 2.0) -> str:
    """One line saying why ``zenoh.open`` failed for ``config`` (a config file path, a
    ``SessionConfig`` or the config's data): unreachable, certificate or password. Probes the
    configured endpoints (TCP, then a TLS handshake with the config's certificates)."""
    data = _config_data(config)
    endpoints = list(getattr(config, "connect", ()) or ()) or list(config_lookup(data, "connect/endpoints") or [])
    detail = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
    if not endpoints:
        return f"cannot open the Zenoh session: no endpoint to connect to ({detail})"
    reasons = []
    for ep in endpoints:
        m = _EP.match(ep)
        if m is None:
            reasons.append(f"{ep}: cannot diagnose this endpoint ({detail})")
            continue
        proto, host, port = m.group(1), m.group(2), int(m.group(3))
        try:
            socket.create_connection((host.strip("[]"), port), timeout=timeout_s).close()
        except OSError as err:
            why = "connection refused" if isinstance(err, ConnectionRefusedError) else (err.strerror or str(err))
            reasons.append(f"unreachable: nothing answers at {ep} ({why}); is the router running there?")
            continue
        if proto == "tls":
            problem = _tls_problem(host, port, data, timeout_s)
            if problem is not None:
                reasons.append(f"{problem} [{ep}]")
                continue
        user = config_lookup(data, "transport/auth/usrpwd/user")
        if user:
            reasons.append(f"password: {ep} accepted the connection{' and certificate' if proto == 'tls' else ''} "
                           f"but refused the login of user {user!r} (wrong password or unknown user)")
        elif proto == "tls":
            reasons.append(f"password: {ep} accepted the certificate but refused the session; this config has no "
                           "user/password (transport/auth/usrpwd) and the router probably requires one")
        else:
            reasons.append(f"{ep} accepted TCP but refused the session: the router may require TLS "
                           f"(tls/...) or a user/password ({detail})")
    return "cannot open the Zenoh session: " + "; ".join(reasons)


def explain_no_ack(session: Any, prefix: str, service: str, key: str, timeout_s: float,
                   config: Any = None) -> str:
    """One line for an acknowledged request on ``key`` that got no reply within ``timeout_s``:
    if ``service`` (e.g. mission, controller) is alive, the request was most likely denied by the
    access control (a denied query is dropped silently); otherwise nobody is listening."""
    user = config_lookup(_config_data(config), "transport/auth/usrpwd/user")
    who = f" for user {user!r}" if user else ""
    alive = []
    try:
        for reply in session.liveliness().get(f"{prefix}/alive/{service}/*", timeout=min(timeout_s, 2.0)):
            if reply.ok is not None:
                alive.append(str(reply.ok.key_expr))
    except Exception:  # the session itself is gone: say so below
        alive = []
    if alive:
        return (f"no acknowledgement on {key} within {timeout_s:g} s although {service} is running: the "
                f"router's access control most likely denies this request{who} (it drops denied queries "
                "silently); use a credential with the operator role")
    return (f"no acknowledgement on {key} within {timeout_s:g} s: no {service} is running under {prefix} "
            "(nobody listening; check --prefix and that the service is up)")
