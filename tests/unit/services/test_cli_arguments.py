"""Every verb's parser, walked: each numeric option goes through a shared type of
services/core/args.py, and a bad value (nan, inf, a negative duration, an empty id list) exits 2
with one line ``lbcs VERB: error: --opt: ..., got X`` naming the option, before anything starts
(only the parsers are built: no session, no process)."""

from __future__ import annotations

import argparse
import contextlib
import io
import importlib.util

import pytest

from services.cli import COMMANDS, build_parser
from services.core.args import UsageError, finite, id_list, integer

AVAILABLE = [n for n, (mod, _) in COMMANDS.items() if importlib.util.find_spec(mod) is not None]


def _parsers(name: str) -> list[tuple[str, argparse.ArgumentParser]]:
    """(prog, parser) of verb ``name`` and of each of its actions (``topic echo``...)."""
    _, parser = build_parser(name)
    found = [(parser.prog, parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            found += [(p.prog, p) for p in dict.fromkeys(action.choices.values())]
    return found


def _positionals(parser: argparse.ArgumentParser) -> list[str]:
    return ["x" for a in parser._actions if not a.option_strings and a.nargs not in ("?", "*")
            and not isinstance(a, argparse._SubParsersAction)]


def _numeric_options() -> list[tuple[str, str, argparse.ArgumentParser, argparse.Action]]:
    rows = []
    for name in AVAILABLE:
        for prog, parser in _parsers(name):
            for action in parser._actions:
                if action.option_strings and getattr(action.type, "__name__", "") in ("number", "integer", "float", "int"):
                    rows.append((prog, next(o for o in action.option_strings if o.startswith("--")), parser, action))
    return rows


NUMERIC = _numeric_options()


def _named(parser: argparse.ArgumentParser, opt: str) -> str:
    """How argparse names the option of ``opt`` in its messages (``--window/--timeout``)."""
    return "/".join(next(a for a in parser._actions if opt in a.option_strings).option_strings)


def _parse(parser: argparse.ArgumentParser, argv: list[str]) -> tuple[int, list[str]]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            parser.parse_args([*_positionals(parser), *argv])
        except SystemExit as exc:
            return int(exc.code or 0), err.getvalue().splitlines()
    return 0, []


def test_the_walk_finds_the_options_of_every_verb():
    progs = {prog for prog, *_ in NUMERIC}
    for verb in ("controller", "plant", "mission", "bridge", "record", "replay", "up", "topic echo", "mavsim"):
        assert any(p.startswith(f"lbcs {verb}") for p in progs), verb
    assert len(NUMERIC) >= 80, len(NUMERIC)


def test_every_numeric_option_goes_through_a_shared_type():
    bare = [f"{prog} {opt}" for prog, opt, _, action in NUMERIC if action.type in (float, int)]
    assert not bare, f"type=float/int (accepts nan, inf, any sign): {bare}"


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "abc"])
def test_a_value_that_is_no_finite_number_exits_2_naming_the_option(value):
    problems = []
    for prog, opt, parser, action in NUMERIC:
        code, lines = _parse(parser, [f"{opt}={value}"])
        if code != 2 or len(lines) != 1 or not lines[0].startswith(f"{prog}: error: {_named(parser, opt)}: must be") \
                or f"got {value}" not in lines[0]:
            problems.append(f"{prog} {opt}={value}: exit {code}, {lines}")
    assert not problems, "\n".join(problems)


def test_a_negative_duration_exits_2_naming_the_option():
    durations = [(prog, opt, parser) for prog, opt, parser, action in NUMERIC if action.metavar == "S"]
    assert len(durations) >= 20
    problems = []
    for prog, opt, parser in durations:
        code, lines = _parse(parser, [f"{opt}=-1"])
        if code != 2 or len(lines) != 1 or not lines[0].startswith(f"{prog}: error: {_named(parser, opt)}: must be") \
                or "got -1" not in lines[0]:
            problems.append(f"{prog} {opt}=-1: exit {code}, {lines}")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("verb", ["plant"])
@pytest.mark.parametrize("value, why", [("", "none empty"), ("ugv0,,ugv1", "none empty"),
                                        ("ugv0,ugv0", "ugv0 twice"), ("ugv/0", "key chunks")])
def test_a_bad_id_list_exits_2_at_parse_time(verb, value, why):
    _, parser = build_parser(verb)
    code, lines = _parse(parser, ["--vehicles", value])
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith(f"lbcs {verb}: error: --vehicles: must be") and why in lines[0], lines


def test_the_shared_types_say_what_they_want_and_what_they_got():
    with pytest.raises(argparse.ArgumentTypeError, match=r"^must be >= 0.1 and <= 1000, got 0$"):
        finite(0.1, 1000.0)("0")
    with pytest.raises(argparse.ArgumentTypeError, match=r"^must be a finite number > 0, got nan$"):
        finite(0.0, lo_open=True)("nan")
    with pytest.raises(argparse.ArgumentTypeError, match=r"^must be an integer >= 0 and <= 99, got 1.5$"):
        integer(0, 99)("1.5")
    assert finite(0.0, 1.0)("1") == 1.0 and integer(1)("3") == 3
    assert id_list(" ugv0, ugv1 ") == ("ugv0", "ugv1")


def test_a_rule_over_several_options_is_one_line_and_exit_2():
    _, parser = build_parser("up")
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exc:
        parser.usage_error(UsageError("--keep-credentials DIR", "needs --secure"))
    assert exc.value.code == 2
    assert err.getvalue() == "lbcs up: error: --keep-credentials DIR: needs --secure (see lbcs up --help)\n"
