"""The installed lbcs-swarm version, from the package metadata (one owner: ``lbcs --version``,
the recordings' metadata and ``lbcs recover`` all read it here)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

UNKNOWN = "unknown"


def software_version() -> str:
    """The version of the installed distribution, or ``"unknown"`` when it is not installed."""
    try:
        return version("lbcs-swarm")
    except PackageNotFoundError:
        return UNKNOWN
