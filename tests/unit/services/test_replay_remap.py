"""`lbcs replay --prefix P` moves every recorded key under P (issue 20 §7)."""

from __future__ import annotations

from services.nodes.replay import remap, source_prefix


def test_the_recordings_prefix_comes_from_its_metadata_or_its_keys():
    keys = ["lbcs/default/plant/poses", "lbcs/default/controller/param", "lbcs/default/clock"]
    assert source_prefix({"lbcs.recording": {"prefix": "lbcs/default"}}, keys) == "lbcs/default"
    assert source_prefix({}, ["lbcs/a/b/vehicle/ugv1/pose"]) == "lbcs/a/b"
    assert source_prefix({}, ["not/a/typed/key"]) is None


def test_remap_moves_every_key_under_the_new_prefix():
    assert remap("lbcs/default/controller/param", "lbcs/default", "lbcs/replayed") == "lbcs/replayed/controller/param"
    assert remap("lbcs/default/vehicle/ugv1/pose", "lbcs/default", "x/y") == "x/y/vehicle/ugv1/pose"
    assert remap("lbcs/defaultx/clock", "lbcs/default", "x") == "lbcs/defaultx/clock"
