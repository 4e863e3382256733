"""One place for argument checks: shared argparse types, the one-line parser, the usage error.

Every usage error of every verb reads the same and exits 2 (``EXIT_USAGE``)::

    lbcs controller: error: --rate-hz: must be >= 0.1 and <= 1000, got nan (see lbcs controller --help)

- A value is checked where it is parsed, by a ``type=`` of this module:
  ``parser.add_argument("--speedup", type=finite(lo=0))``. It says what it wants and what it
  got; argparse adds the option's name, :class:`OneLineParser` the verb.
- A rule over several options (``--rearm-after-reboot`` needs ``--arm``), or one that needs the
  mission (``--vehicles`` names a vehicle it does not have), raises :class:`UsageError`, from
  the verb's ``check(args)`` or from its ``run``; ``services.cli`` turns it into the same line.
- Precedence, for every verb: command line > file (``--config``, the scenario) > defaults. An
  option left out is ``None`` (or its default), never assigned after parsing: each node builds a
  frozen options object from ``args`` once (``ControllerOptions.from_args``).
"""

from __future__ import annotations

import argparse
import math
from typing import Callable, NoReturn

from services.core.exit_codes import EXIT_USAGE


class UsageError(ValueError):
    """Bad arguments or input found after parsing: one line, exit 2. ``option`` names it."""

    def __init__(self, option: str, message: str) -> None:
        super().__init__(f"{option}: {message}" if option else message)
        self.option = option


class OneLineParser(argparse.ArgumentParser):
    """argparse with its usage errors in one line: ``lbcs VERB: error: --opt: why, got X``."""

    def error(self, message: str) -> NoReturn:
        if message.startswith("argument "):  # argparse's "argument --opt: ..." -> "--opt: ..."
            message = message[len("argument "):]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def usage_error(self, exc: UsageError) -> NoReturn:
        """The same line for an error found after parsing (the help named when an option is)."""
        if exc.option:
            self.error(str(exc))
        self.exit(EXIT_USAGE, f"{self.prog}: error: {exc}\n")


def _bounds(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool, fmt: str) -> str:
    lo_text = "" if lo is None else f"{'>' if lo_open else '>='} {lo:{fmt}}"
    hi_text = "" if hi is None else f"{'<' if hi_open else '<='} {hi:{fmt}}"
    return " and ".join(t for t in (lo_text, hi_text) if t)


def _wrong(wanted: str, text: str) -> argparse.ArgumentTypeError:
    return argparse.ArgumentTypeError(f"must be {wanted}, got {text.strip() or repr(text)}")


def finite(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False) -> Callable[[str], float]:
    """A finite float within [lo, hi] (``lo_open``/``hi_open``: that bound excluded)."""
    wanted = _bounds(lo, hi, lo_open, hi_open, "g")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise _wrong("a number", text) from None
        if not math.isfinite(value):
            raise _wrong(f"a finite number{' ' + wanted if wanted else ''}", text)
        below = lo is not None and (value <= lo if lo_open else value < lo)
        above = hi is not None and (value >= hi if hi_open else value > hi)
        if below or above:
            raise _wrong(wanted, text)
        return value

    parse.__name__ = "number"  # argparse names the type in "invalid <name> value" messages
    return parse


def integer(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An integer within [lo, hi]."""
    wanted = _bounds(lo, hi, False, False, "d")

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise _wrong(f"an integer{' ' + wanted if wanted else ''}", text) from None
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise _wrong(wanted, text)
        return value

    parse.__name__ = "integer"
    return parse


positive = finite(lo=0.0, lo_open=True)
non_negative = finite(lo=0.0)
positive_int = integer(lo=1)
non_negative_int = integer(lo=0)
probability = finite(0.0, 1.0)
duration_s = non_negative              # seconds: a finite number >= 0
positive_duration_s = positive         # seconds: a finite number > 0 (a timeout, a window)
rate_hz = positive                     # a rate: a finite number > 0
system_id = integer(1, 255)            # a MAVLink system or component id
seed = integer(0, 2**64 - 1)           # a random generator's seed (the wire's uint64)


def id_list(text: str) -> tuple[str, ...]:
    """``ID,ID,...``: one or more vehicle ids (key chunks), none twice."""
    from interfaces.ids import id_problem

    ids = tuple(v.strip() for v in text.split(","))
    if not text.strip() or not all(ids):
        raise _wrong("a comma-separated list of ids, none empty", repr(text))
    for vid in ids:
        problem = id_problem(vid)
        if problem:
            raise _wrong(f"ids that are key chunks (id {vid!r}: {problem})", repr(text))
    twice = sorted({v for v in ids if ids.count(v) > 1})
    if twice:
        raise _wrong(f"ids named once each ({', '.join(twice)} twice)", repr(text))
    return ids


def key_value(text: str) -> tuple[str, str]:
    """``KEY=VALUE`` (a non-empty key)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise _wrong("KEY=VALUE", repr(text))
    return key, value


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
        raise _wrong("MODULE:FACTORY, e.g. my_robots.plant:make", repr(text))
    return text
