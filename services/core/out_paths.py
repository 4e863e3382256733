"""Output paths (``--json``, ``--plot``, ``--out``) checked before a command does its work, so a
path that cannot be written is one line and exit 2 at once, not a traceback after the run."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path


def output_problem(path: str | os.PathLike | None, what: str, *, directory: bool = False) -> str | None:
    """Why ``path`` (a file, or a ``directory``) cannot be written; None when it can. Missing
    directories on the way are fine: the commands create them. Probed by writing, not with
    ``os.access``, which says yes to root on a read-only file system or /proc."""
    if path is None:
        return None
    target = Path(path)
    if directory and target.exists() and not target.is_dir():
        return f"{what} {str(target)!r}: exists and is not a directory"
    if not directory and target.is_dir():
        return f"{what} {str(target)!r}: is a directory"
    base = target if directory else target.parent
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        return f"{what} {str(target)!r}: {str(base)!r} is not a directory"
    try:
        fd, probe = tempfile.mkstemp(dir=base, prefix=".lbcs-write-check-")
        os.close(fd)
        os.unlink(probe)
        if not directory and target.exists():
            with open(target, "ab"):
                pass
    except OSError as exc:
        return f"{what} {str(target)!r}: cannot write in {str(base)!r} ({exc.strerror or exc})"
    return None


def check_outputs(command: str, *outputs: tuple[str | os.PathLike | None, str, bool]) -> bool:
    """Check (path, option, is_directory) triples; print the first problem as one line on stderr
    (``lbcs COMMAND: error: ...``) and return False, or return True when all can be written."""
    for path, what, directory in outputs:
        problem = output_problem(path, what, directory=directory)
        if problem is not None:
            print(f"lbcs {command}: error: {problem}", file=sys.stderr)
            return False
    return True
