"""Shared argparse types: every usage error is argparse's own (``lbcs VERB: error: ...``, exit 2).

Use them as ``type=``: ``parser.add_argument("--speedup", type=finite(lo=0, lo_open=True))``.
Each names the value it rejects and why; argparse adds the option's name.
"""

from __future__ import annotations

import argparse
import math
from typing import Callable


def finite(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False) -> Callable[[str], float]:
    """A finite float within [lo, hi] (``lo_open``/``hi_open``: that bound excluded)."""
    lo_text = "" if lo is None else f"{'>' if lo_open else '>='} {lo:g}"
    hi_text = "" if hi is None else f"{'<' if hi_open else '<='} {hi:g}"
    wanted = " and ".join(t for t in (lo_text, hi_text) if t)

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text}: must be a finite number")
        below = lo is not None and (value <= lo if lo_open else value < lo)
        above = hi is not None and (value >= hi if hi_open else value > hi)
        if below or above:
            raise argparse.ArgumentTypeError(f"{text}: must be {wanted}")
        return value

    parse.__name__ = "number"  # argparse names the type in "invalid <name> value" messages
    return parse


def integer(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An integer within [lo, hi]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            bounds = " and ".join(t for t in ("" if lo is None else f">= {lo}", "" if hi is None else f"<= {hi}") if t)
            raise argparse.ArgumentTypeError(f"{text}: must be {bounds}")
        return value

    parse.__name__ = "integer"
    return parse


positive = finite(lo=0.0, lo_open=True)
non_negative = finite(lo=0.0)
positive_int = integer(lo=1)
duration_s = non_negative  # seconds: a finite number >= 0


def key_expression(text: str) -> str:
    """A Zenoh key expression (Zenoh's grammar, canonised: ``a/**/**`` becomes ``a/**``)."""
    from interfaces.recording.keymatch import key_expr

    try:
        return str(key_expr(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def module_factory(text: str) -> str:
    """``MODULE:FACTORY`` (an importable module, then a name in it); checked for shape only."""
    module, sep, name = text.partition(":")
    if not sep or not module or not name.isidentifier() or not all(p.isidentifier() for p in module.split(".")):
        raise argparse.ArgumentTypeError(f"{text!r}: expected MODULE:FACTORY, e.g. my_robots.plant:make")
    return text
