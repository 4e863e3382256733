"""What a mission has seen so far, kept across a restart of its service (``--state-file``).

A mission judges from everything it saw: the smallest separation, the collisions, the landmark
reached, the outcome once reached. A mission service that is killed and restarted (by ``lbcs
up``, systemd, an operator) must carry these on, or a restarted judge forgets that two vehicles
came within 5 m and reports the 6.4 m it saw afterwards. The service writes them to a JSON file
once a second and when the outcome is reached, atomically (a temporary file in the same
directory, fsync, then ``os.replace``: a kill at any instant leaves the old or the new file,
never half of one), and a service started with the same file and the same mission id resumes
from it. The writing is :class:`StateKeeper`'s, on a thread of its own: an fsync on a busy disk
can take seconds, and the judge loop that asks for it must not wait (it would stop proving
progress, and ``lbcs up``'s watchdog would replace a healthy mission). ``lbcs up`` gives its
mission ``--state-file LOG_DIR/mission-state.json``; the summary names the statistics carried
over (``carried_over``) and the outcome's ``restarts`` counts the mission restarts that resumed
from the file.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

STATE_VERSION = 1
# The statistics a restarted mission carries over (the names of the outcome's fields).
CARRIED = ("min_separation_m", "collisions", "landmark_index", "outcome")


@dataclass
class MissionState:
    mission_id: str
    min_separation_m: float = math.inf
    collisions: int = 0
    landmark_index: int = 1
    restarts: int = 0
    outcome: dict[str, Any] | None = None  # the MissionOutcome's fields once reached (final)
    carried_over: list[str] = field(default_factory=list)  # what the latest restart resumed

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["min_separation_m"] = None if not math.isfinite(self.min_separation_m) else self.min_separation_m
        return {"version": STATE_VERSION, **data}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "MissionState":
        if data.get("version") != STATE_VERSION:
            raise ValueError(f"state version {data.get('version')!r}, expected {STATE_VERSION}")
        sep = data.get("min_separation_m")
        return cls(mission_id=str(data["mission_id"]),
                   min_separation_m=math.inf if sep is None else float(sep),
                   collisions=int(data.get("collisions", 0)), landmark_index=int(data.get("landmark_index", 1)),
                   restarts=int(data.get("restarts", 0)), outcome=data.get("outcome"),
                   carried_over=list(data.get("carried_over") or []))


def save_state(path: str | Path, state: MissionState) -> None:
    """Write ``state`` atomically (see the module docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(state.to_json(), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


class StateKeeper:
    """Writes the latest :class:`MissionState` given to :meth:`keep` to ``path``, on its own thread.

    :meth:`keep` never waits for the disk. A state given while an earlier one is still being
    written replaces any not yet started (only the latest matters: each holds everything seen
    so far). ``on_error(path, exc)`` hears a failed write (from the writer thread, which goes on). :meth:`close`
    writes what is still pending, then stops the thread.
    """

    def __init__(self, path: str | Path, on_error: Callable[[Path, Exception], None],
                 save: Callable[[Path, MissionState], None] = save_state) -> None:
        self.path = Path(path)
        self._on_error, self._save = on_error, save
        self._cond = threading.Condition()
        self._pending: MissionState | None = None
        self._busy = False  # a write in progress
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="state-keeper", daemon=True)
        self._thread.start()

    def keep(self, state: MissionState) -> None:
        with self._cond:
            self._pending = state
            self._cond.notify()

    def flush(self, timeout_s: float) -> bool:
        """Wait until every state given so far is written (False if ``timeout_s`` passed first)."""
        with self._cond:
            return self._cond.wait_for(lambda: self._pending is None and not self._busy, timeout_s)

    def close(self, timeout_s: float = 10.0) -> bool:
        """Write what is pending and stop; False if the disk did not finish within ``timeout_s``."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closing)
                state, self._pending = self._pending, None
                if state is None:
                    return  # closing, nothing left
                self._busy = True
            try:
                self._save(self.path, state)
            except Exception as exc:  # reported, and the next state is still written
                self._on_error(self.path, exc)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()


def load_state(path: str | Path, mission_id: str) -> tuple[MissionState | None, str]:
    """The saved state of ``mission_id`` (None if there is none or it is another mission's or
    unreadable), and why not when None ('' when there is simply no file)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        state = MissionState.from_json(data)
    except FileNotFoundError:
        return None, ""
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return None, f"{path}: unreadable ({exc}); starting afresh"
    if state.mission_id != mission_id:
        return None, f"{path}: mission {state.mission_id!r}, not {mission_id!r}; starting afresh"
    return state, ""
