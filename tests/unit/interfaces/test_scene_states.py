"""The scene's vehicle states (law, held, safety-modified, braking) and the active landmark."""

from __future__ import annotations

from interfaces.keys import Keys
from interfaces.recording.scene import SwarmView, safety_marks

IDS = ["a", "b", "c", "d"]


def test_safety_marks_read_ids_or_codes_and_ignore_counts() -> None:
    assert safety_marks({"safety_modified": ["a"], "safety_braking": ["b"]}, IDS) == {"a": "modified", "b": "braking"}
    assert safety_marks({"safety_state": [0, 1, 2, 0]}, IDS) == {"b": "modified", "c": "braking"}
    assert safety_marks({"safety_interventions_total": [5, 5, 5, 5], "stale": ["a"]}, IDS) == {}
    assert safety_marks(None, IDS) == {} and safety_marks({"safety_state": "x"}, IDS) == {}


def test_view_states_and_active_landmark() -> None:
    k = Keys()
    view = SwarmView(k)
    view.feed(k.mission, {"scenario": {"vehicles": {"ids": IDS}, "landmarks": [{"x": 0, "y": 0, "r": 1}] * 2,
                                       "target": {"x": 9, "y": 9, "r": 1}}, "stamp_ns": 0})
    for i, v in enumerate(IDS):
        view.feed(k.plant_pose(v), {"vehicle_id": v, "x_m": float(i), "y_m": 0.0, "theta_rad": 0.0, "stamp_ns": 5})
    view.feed(k.controller_status, {"subsystem": 2, "stale": ["d"], "safety_braking": ["a"]})
    assert view.vehicle_states() == {"a": "braking", "b": "law", "c": "law", "d": "held"}
    _, scene = view.scene(0)
    ents = {e["id"]: e for e in scene["entities"]}
    assert [t["text"] for t in ents["map"]["texts"]] == ["L1", "L2 active", "target"]
    assert ents["vehicles"]["cubes"][0]["color"]["r"] > 0.9 and "[braking]" in ents["vehicles"]["texts"][0]["text"]


def test_the_safety_layer_fields_of_a_controller_status_mark_this_tick_only():
    """ControllerStatus v2: modified and braking ids mark the vehicles; the cumulative
    `interventions` counts and the `safety_exposed` ids mark nothing."""
    from interfaces.recording.scene import safety_marks

    status = {"safety_filter": True, "safety_modified": ["v1"], "safety_braking": ["v2"],
              "safety_exposed": ["v0"], "interventions": [5, 3, 9]}
    assert safety_marks(status, ["v0", "v1", "v2"]) == {"v1": "modified", "v2": "braking"}
