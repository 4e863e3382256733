"""What a mission saw survives a restart of its service (issue 20 §4): the state file."""

from __future__ import annotations

import math

from services.nodes.mission_state import MissionState, load_state, save_state


def test_state_round_trips_atomically_and_belongs_to_one_mission(tmp_path):
    path = tmp_path / "m.json"
    assert load_state(path, "m1") == (None, "")
    save_state(path, MissionState("m1", min_separation_m=5.0, collisions=1, landmark_index=2, restarts=1,
                                  carried_over=["min_separation_m"]))
    state, why = load_state(path, "m1")
    assert why == "" and (state.min_separation_m, state.collisions, state.landmark_index) == (5.0, 1, 2)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind
    other, why = load_state(path, "m2")
    assert other is None and "m1" in why
    save_state(path, MissionState("m1"))
    assert math.isinf(load_state(path, "m1")[0].min_separation_m)


def test_an_unreadable_state_file_is_said_and_ignored(tmp_path):
    path = tmp_path / "m.json"
    path.write_text("{not json")
    state, why = load_state(path, "m1")
    assert state is None and "unreadable" in why
