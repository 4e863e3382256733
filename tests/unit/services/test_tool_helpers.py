"""The tools' pure helpers: keys resolved against the prefix, period statistics, every option's help line."""

from __future__ import annotations

import pytest
from services.tools.topic import period_stats, resolve_key


# ---------------------------------------------------------------------------------------------
# --help: a line and the default for every option, and examples (the subcommands owned here)
HELP_CHECKED = ["sim", "check", "report", "plot", "rerun", "impair", "info", "recover", "router", "topic", "node",
                "param"]


def _help_problems(parser, where: str) -> list[str]:
    import argparse

    out = []
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                out += _help_problems(sub, f"{where} {name}")
            continue
        name = "/".join(a.option_strings) or a.dest
        flag = isinstance(a, (argparse._StoreTrueAction, argparse._StoreConstAction))
        if not a.help:
            out.append(f"{where} {name}: no help")
        elif a.option_strings and not flag and not a.required and "default" not in a.help:
            out.append(f"{where} {name}: the help does not give the default")
    return out


def test_keys_resolve_against_the_prefix():
    assert resolve_key("plant/*/pose", "lbcs/x") == "lbcs/x/plant/*/pose"
    assert resolve_key("/clock", "lbcs/x") == "lbcs/x/clock"
    assert resolve_key("lbcs/x/vehicle/**", "lbcs/x") == "lbcs/x/vehicle/**"
    with pytest.raises(ValueError, match="KEY ''"):
        resolve_key("", "lbcs/x")


def test_period_statistics():
    s = period_stats([0.0, 0.1, 0.3, 0.6])
    assert s["rate_hz"] == pytest.approx(5.0)
    assert (s["min_period_s"], s["max_period_s"]) == pytest.approx((0.1, 0.3))
    assert s["std_period_s"] == pytest.approx((((0.1 - 0.2) ** 2 + 0 + (0.3 - 0.2) ** 2) / 3) ** 0.5)
    assert period_stats([1.0])["rate_hz"] is None


@pytest.mark.parametrize("command", HELP_CHECKED)
def test_every_option_has_a_help_line_with_its_default_and_the_help_has_examples(command):
    from services.cli import build_parser

    _, parser = build_parser(command)
    assert _help_problems(parser, command) == []
    assert "example" in (parser.epilog or ""), f"lbcs {command} --help shows no example"
