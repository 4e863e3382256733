"""Recorded-channel filters are Zenoh key expressions, matched by Zenoh itself."""

from __future__ import annotations

import argparse
import re

import pytest
import zenoh

from interfaces.recording.keymatch import key_expr, key_matches, matcher
from services.core.args import key_expression

KEYS = ["lbcs/default/plant/ugv0/pose", "lbcs/default/plant/ugv12/pose", "lbcs/default/plant/poses",
        "lbcs/default/vehicle/ugv0/cmd", "lbcs/default/mission", "lbcs/default/mission/status",
        "lbcs/other/mission", "lbcs/default/health/controller"]
EXPRS = ["lbcs/default/**", "lbcs/*/mission", "lbcs/default/plant/*/pose", "lbcs/default/plant/ugv$*/pose",
         "lbcs/default/plant/ugv1$*/**", "**/mission/**", "lbcs/default/mission", "lbcs/**/pose",
         "lbcs/default/*/ugv0/*", "**"]


@pytest.mark.parametrize("expr", EXPRS)
def test_matches_exactly_what_zenoh_includes(expr: str) -> None:
    ke = zenoh.KeyExpr(expr)
    for key in KEYS:
        assert key_matches(expr, key) == ke.includes(zenoh.KeyExpr(key)) == ke.intersects(zenoh.KeyExpr(key))
    match = matcher([expr])
    assert match is not None and [match(k) for k in KEYS] == [key_matches(expr, k) for k in KEYS]


def test_zero_chunk_double_star_and_partial_chunk() -> None:
    assert key_matches("a/**", "a") and key_matches("a/**/c", "a/c") and key_matches("a/**/c", "a/b/d/c")
    assert not key_matches("a/*", "a/b/c") and not key_matches("a/*/c", "a/b/d/c")
    assert key_matches("a/ugv$*", "a/ugv3") and not key_matches("a/ugv$*", "a/uav3")


@pytest.mark.parametrize("bad", ["ugv*", "a/b*", "a//b", "a/", "/a", "a/#", "a/?b", ""])
def test_what_zenoh_rejects_is_rejected_with_the_expression_named(bad: str) -> None:
    with pytest.raises(ValueError, match="key expression"):
        key_expr(bad)
    if not bad.startswith("/"):  # a leading '/' names a derived Foxglove topic instead
        with pytest.raises(ValueError):
            matcher(["lbcs/**", bad])
    with pytest.raises(argparse.ArgumentTypeError, match=re.escape(repr(bad)) if bad else "non-empty"):
        key_expression(bad)
    if bad:  # Zenoh rejects it too: the grammar is Zenoh's, not a copy
        with pytest.raises(zenoh.ZError):
            zenoh.KeyExpr(bad)


def test_non_canonical_input_is_canonised_as_zenoh_does() -> None:
    assert str(key_expr("a/**/**")) == "a/**" and key_expression("a/$*/c") == "a/*/c"
    assert key_matches("a/**/**/c", "a/b/c")


def test_a_topic_that_is_no_zenoh_key_matches_nothing() -> None:
    match = matcher("**")
    assert match is not None and not match("/scene") and match("lbcs/default/mission")


def test_a_derived_foxglove_topic_is_matched_by_its_exact_name():
    match = matcher(["/scene", "lbcs/default/plant/**"])
    assert match is not None and match("/scene") and not match("/plot/speeds")
    assert match("lbcs/default/plant/poses") and not match("lbcs/default/vehicle/cmds")
