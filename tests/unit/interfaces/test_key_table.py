"""The key layout is one table: accessors, type lookup, docstring and docs all agree with it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import zenoh

from interfaces import keys as keys_module
from interfaces.keys import KEY_TABLE, TYPED_KEYS, KeySpec, KeyTemplate, Keys
from interfaces.messages import MESSAGE_TYPES, Pose

ROOT = Path(__file__).resolve().parents[3]


def concrete(k: Keys, row: KeySpec) -> str:
    """The key of ``row`` with an example identifier in each slot."""
    value = getattr(k, row.name)
    return value(*("x1" for _ in row.slots)) if isinstance(row, KeyTemplate) else value


def test_every_row_is_an_accessor_and_maps_back_to_its_message() -> None:
    k = Keys("lbcs/t1")
    names = [row.name for row in KEY_TABLE]
    assert len(names) == len(set(names)) >= 27 and all(hasattr(k, name) for name in names)
    for row in TYPED_KEYS:
        key = concrete(k, row)
        assert key == f"lbcs/t1/{row.suffix.replace('{vid}', 'x1').replace('{service}', 'x1')}"
        assert k.message_type_for_key(key) is row.message, row.name
    assert {row.message for row in TYPED_KEYS} == set(MESSAGE_TYPES)  # every message has a key
    assert k.message_type_for_key(k.mission_poses) is Pose


def test_every_accessor_is_a_valid_zenoh_expression_and_wildcards_cover_their_rows() -> None:
    k = Keys()
    for row in KEY_TABLE:
        expr = concrete(k, row) if not row.slots else getattr(k, row.name)(*("a" for _ in row.slots))
        assert str(zenoh.KeyExpr(expr)) == expr  # canonical Zenoh
    for template in (Keys.plant_pose, Keys.pose, Keys.command, Keys.link, Keys.health):
        wildcard = zenoh.KeyExpr(f"{k.prefix}/{template.pattern}")
        assert wildcard.includes(zenoh.KeyExpr(getattr(k, template.name)("ugv-7")))
    assert zenoh.KeyExpr(k.alive_all).includes(zenoh.KeyExpr(k.alive("svc", "i")))
    assert all(zenoh.KeyExpr(k.everything).includes(zenoh.KeyExpr(concrete(k, row))) for row in TYPED_KEYS)


def test_swarm_wide_keys_meet_no_per_vehicle_wildcard() -> None:
    k = Keys()
    for batch in (k.plant_poses, k.poses, k.commands):
        for wildcard in (k.plant_pose_all, k.pose_all, k.command_all, k.link_all):
            assert not zenoh.KeyExpr(wildcard).intersects(zenoh.KeyExpr(batch)), (wildcard, batch)


def test_accessors_are_cached_per_instance_and_check_their_identifiers() -> None:
    k = Keys("lbcs/c")
    assert k.plant_pose is k.plant_pose and k.mission is k.mission
    assert k == Keys("lbcs/c") and hash(k) == hash(Keys("lbcs/c"))  # the cache is no field
    with pytest.raises(ValueError, match="vehicle id 'a/b'"):
        k.plant_pose("a/b")
    with pytest.raises(TypeError, match=r"Keys.alive\(\) takes 2 identifier"):
        k.alive("svc")


def test_module_docstring_table_is_the_key_table() -> None:
    doc = keys_module.__doc__ or ""
    for row in KEY_TABLE:
        line = next(l for l in doc.splitlines() if l.startswith(f"``{{p}}/{row.suffix}``"))
        assert (row.message.__name__ if row.message else "(none)") in line and row.doc in line


def test_docs_interfaces_lists_every_typed_key_with_its_message() -> None:
    text = (ROOT / "docs" / "interfaces.md").read_text(encoding="utf-8")
    listed = dict(re.findall(r"^\| `\{prefix\}/([^`]+)` \| ([A-Za-z]+)", text, re.M))
    for row in TYPED_KEYS:
        if row.name.endswith("_all"):
            continue
        assert listed.get(row.suffix) == row.message.__name__, f"docs/interfaces.md: {row.suffix}"
