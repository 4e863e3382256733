"""What a mission saw survives a restart of its service (issue 20 §4): the state file."""

from __future__ import annotations

import math
import threading

from services.nodes.mission_state import MissionState, StateKeeper, load_state, save_state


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


def test_the_keeper_never_makes_its_caller_wait_for_the_disk_and_writes_the_latest_state(tmp_path):
    """An fsync that takes seconds on a busy disk stalled the judge loop, and lbcs up's watchdog
    replaced a healthy mission ("no progress for 5.0 s"): keep() returns at once, a state given
    during a slow write replaces the ones not yet started, and close() writes the last one."""
    path = tmp_path / "m.json"
    disk_free = threading.Event()
    started = threading.Event()
    saved: list[int] = []

    def slow_save(p, state):
        started.set()
        if not disk_free.wait(10.0):
            raise AssertionError("the test never freed the disk")
        saved.append(state.collisions)
        save_state(p, state)

    keeper = StateKeeper(path, lambda p, exc: None, save=slow_save)
    keeper.keep(MissionState("m1", collisions=1))
    assert started.wait(5.0)
    for n in (2, 3, 4):  # while the first write hangs
        keeper.keep(MissionState("m1", collisions=n))
    assert saved == [] and not keeper.flush(0.05)
    disk_free.set()
    assert keeper.flush(5.0)
    assert saved == [1, 4]  # 2 and 3 were never written: 4 holds everything they did
    keeper.keep(MissionState("m1", collisions=5))
    assert keeper.close(5.0)
    assert saved == [1, 4, 5] and load_state(path, "m1")[0].collisions == 5


def test_a_failed_write_is_reported_and_the_keeper_goes_on(tmp_path):
    errors = []
    keeper = StateKeeper(tmp_path / "missing-dir-is-a-file" / "m.json", lambda p, exc: errors.append((p, exc)))
    (tmp_path / "missing-dir-is-a-file").write_text("a file where the directory should be")
    keeper.keep(MissionState("m1"))
    assert keeper.flush(5.0) and len(errors) == 1 and "missing-dir-is-a-file" in str(errors[0][0])
    good = tmp_path / "m.json"
    keeper.path = good
    keeper.keep(MissionState("m1", collisions=2))
    assert keeper.close(5.0) and load_state(good, "m1")[0].collisions == 2
