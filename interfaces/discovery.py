"""Where the running systems of this user listen: one runtime file per ``lbcs up`` (and per
``lbcs router``), so that every command finds the running system with no flag.

``lbcs up`` writes ``<runtime dir>/up-<prefix with '/' as '%'>.<pid>.json`` once its Zenoh
peer listens, and removes it when it ends; ``lbcs router`` writes ``router-<port>.<pid>.json``
(a router carries every prefix). A file is written atomically with mode 0600 and holds::

    {"kind": "up" | "router", "prefix": "lbcs/default" | null, "endpoint": "tcp/127.0.0.1:7447",
     "pid": 1234, "proc_start": "98765", "started_ns": ..., "secure": false, "credentials": null}

The runtime dir is ``$LBCS_RUNTIME_DIR`` if set, else ``$XDG_RUNTIME_DIR/lbcs``, else
``<temp dir>/lbcs-<uid>``; it is created 0700 and refused when it is a symlink or another user
owns it. A file whose process is gone (its pid is not alive, or is alive but started at another
time: a reused pid) is stale: readers remove it and ignore it, so a killed ``lbcs up`` leaves
nothing that misleads the next command.

Which system a command takes (:func:`choose`): the one ``lbcs up`` of ``--prefix`` (or the only
one running when no prefix is given), else the only ``lbcs router``, else none (the caller
falls back to its default). Two candidates and no way to choose is an error that names them, and
so is a ``--prefix`` that no running system has while others run (most likely a typo).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

from interfaces.session_errors import SessionConfigError

ENV_DIR = "LBCS_RUNTIME_DIR"
KINDS = ("up", "router")


class DiscoveryError(SessionConfigError):
    """No single running system to take (ambiguous, or one that needs credentials)."""


@dataclass(frozen=True)
class SystemEntry:
    """One running ``lbcs up`` or ``lbcs router``, as its runtime file says."""

    kind: str
    prefix: str | None
    endpoint: str
    pid: int
    proc_start: str | None
    started_ns: int
    secure: bool = False
    credentials: str | None = None  # lbcs up --secure --keep-credentials DIR
    path: str = ""

    def describe(self) -> str:
        what = f"lbcs up, prefix {self.prefix}" if self.kind == "up" else "lbcs router"
        return f"{what} on {self.endpoint} (pid {self.pid}{', secure profile' if self.secure else ''})"


def runtime_dir(create: bool = False) -> Path:
    """The per-user directory of the runtime files (made 0700 with ``create``)."""
    explicit = os.environ.get(ENV_DIR)
    if explicit:
        base = Path(explicit)
    elif os.environ.get("XDG_RUNTIME_DIR"):
        base = Path(os.environ["XDG_RUNTIME_DIR"]) / "lbcs"
    else:
        uid = os.getuid() if hasattr(os, "getuid") else "user"
        base = Path(tempfile.gettempdir()) / f"lbcs-{uid}"
    if create:
        base.mkdir(mode=0o700, parents=True, exist_ok=True)
    return base


def _dir_problem(base: Path) -> str | None:
    """Why ``base`` must not be trusted (a symlink, or another user's directory)."""
    try:
        st = os.lstat(base)
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"cannot read {base} ({exc.strerror or exc})"
    import stat

    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        return f"{base} is not a plain directory"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"{base} belongs to another user (uid {st.st_uid})"
    return None


def process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (Linux: field 22 of /proc/PID/stat), None elsewhere."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # the command name (field 2) is in parentheses and may hold spaces
    return text.rpartition(")")[2].split()[19] if ")" in text else None


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def is_live(entry: SystemEntry) -> bool:
    """The process that wrote ``entry`` is still running (and is the same process)."""
    if entry.pid <= 0 or not pid_alive(entry.pid):
        return False
    now = process_start(entry.pid)
    return entry.proc_start is None or now is None or now == entry.proc_start


def _file_name(kind: str, prefix: str | None, endpoint: str, pid: int) -> str:
    if kind == "up":
        return f"up-{(prefix or '').replace('/', '%')}.{pid}.json"
    return f"router-{endpoint.rpartition(':')[2]}.{pid}.json"


class Registration:
    """The runtime file of one running system; :meth:`close` (or ``with``) removes it."""

    def __init__(self, entry: SystemEntry) -> None:
        self.entry = entry
        self.path = Path(entry.path)

    def close(self) -> None:
        """Remove the file if it is still this process's (a later system may have replaced it)."""
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return
        if isinstance(data, dict) and data.get("pid") == self.entry.pid:
            try:
                self.path.unlink()
            except OSError:
                pass

    def __enter__(self) -> "Registration":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def register(kind: str, endpoint: str, prefix: str | None = None, *, secure: bool = False,
             credentials: str | None = None) -> Registration:
    """Write the runtime file of this process's system; raises OSError if the dir is unusable.
    Two systems of one prefix both stay visible (a command then asks which one is meant):
    check :func:`others_with_prefix` first and tell the user."""
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r}: must be one of {', '.join(KINDS)}")
    base = runtime_dir(create=True)
    problem = _dir_problem(base)
    if problem is not None:
        raise OSError(f"runtime dir: {problem}")
    path = base / _file_name(kind, prefix, endpoint, os.getpid())
    entry = SystemEntry(kind=kind, prefix=prefix, endpoint=endpoint, pid=os.getpid(),
                        proc_start=process_start(os.getpid()), started_ns=time.time_ns(), secure=secure,
                        credentials=credentials, path=str(path))
    fd, tmp = tempfile.mkstemp(dir=base, prefix=".tmp-", suffix=".json")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:  # mkstemp makes it 0600
            json.dump({k: v for k, v in asdict(entry).items() if k != "path"}, f)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return Registration(entry)


def _read(path: Path) -> SystemEntry | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        entry = SystemEntry(kind=str(data["kind"]), prefix=data.get("prefix"), endpoint=str(data["endpoint"]),
                            pid=int(data["pid"]), proc_start=data.get("proc_start"),
                            started_ns=int(data.get("started_ns", 0)), secure=bool(data.get("secure", False)),
                            credentials=data.get("credentials"), path=str(path))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return entry if entry.kind in KINDS else None


def running_systems(base: Path | None = None) -> list[SystemEntry]:
    """The live systems of this user, oldest first; stale files are removed on the way."""
    base = base or runtime_dir()
    if _dir_problem(base) is not None or not base.is_dir():
        return []
    live: list[SystemEntry] = []
    for path in sorted(base.glob("*.json")):
        entry = _read(path)
        if entry is None:
            continue
        if is_live(entry):
            live.append(entry)
        else:
            try:
                path.unlink()
            except OSError:
                pass
    # lbcs up --secure runs its own lbcs router: that router is the system, not a second one
    ups = {e.endpoint for e in live if e.kind == "up"}
    live = [e for e in live if e.kind == "up" or e.endpoint not in ups]
    return sorted(live, key=lambda e: e.started_ns)


def others_with_prefix(prefix: str, base: Path | None = None) -> list[SystemEntry]:
    """Live ``lbcs up`` systems of ``prefix`` other than this process."""
    return [e for e in running_systems(base) if e.kind == "up" and e.prefix == prefix and e.pid != os.getpid()]


def _listing(entries: Sequence[SystemEntry]) -> str:
    return "; ".join(e.describe() for e in entries)


def choose(systems: Sequence[SystemEntry], prefix: str | None) -> SystemEntry | None:
    """The system a command of ``prefix`` (None: not given) connects to, or None: nothing runs
    that it could take. Raises :class:`DiscoveryError` naming the candidates when two could be
    meant, or when the one found needs credentials."""
    ups = [e for e in systems if e.kind == "up" and (prefix is None or e.prefix == prefix)]
    routers = [e for e in systems if e.kind == "router"]
    if len(ups) > 1:
        how = ("give --prefix to pick one" if prefix is None
               else "give --connect with the endpoint of the one you mean")
        raise DiscoveryError(f"{len(ups)} systems are running{'' if prefix is None else ' with prefix ' + prefix}: "
                             f"{_listing(ups)}; {how}")
    if ups:
        found = ups[0]
    elif len(routers) > 1:
        raise DiscoveryError(f"no lbcs up{'' if prefix is None else ' with prefix ' + prefix} is running, and "
                             f"{len(routers)} routers are: {_listing(routers)}; give --connect")
    elif routers:
        found = routers[0]
    elif prefix is not None and any(e.kind == "up" for e in systems):
        raise DiscoveryError(f"no lbcs up with prefix {prefix} is running (running: {_listing(systems)}); give the "
                             "prefix of one, or --connect")
    else:
        return None
    if found.secure:
        where = (f"{found.credentials}/observer.json5 to look, {found.credentials}/operator.json5 to change "
                 "impairments and parameters" if found.credentials
                 else "a credential's config (lbcs up --secure --keep-credentials DIR keeps them)")
        raise DiscoveryError(f"{found.describe()} runs the secure profile: give --zenoh-config {where}")
    return found


def describe_none(base: Path | None = None) -> str:
    """Why nothing was chosen, for the line a command prints before falling back to its default."""
    return f"no running lbcs up or lbcs router found in {base or runtime_dir()}"


__all__ = ("SystemEntry", "Registration", "DiscoveryError", "register", "running_systems", "choose",
           "runtime_dir", "is_live", "process_start", "others_with_prefix", "describe_none", "ENV_DIR")
