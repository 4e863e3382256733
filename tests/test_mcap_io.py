"""MCAP recorder/reader: round trip of every message type, broken files, Foxglove channels."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
from mcap.reader import make_reader

from interfaces.codec import decode, encode
from interfaces.keys import Keys
from interfaces.mcap_io import (
    LYAPUNOV_TOPIC, SCENE_TOPIC, SPEEDS_TOPIC, McapRecorder, RecordingError, is_finished,
    key_matches, read_messages, read_metadata,
)
from interfaces.messages import (
    Clock, Command, ControllerStatus, Health, Impairment, LinkHealth, Mission, MissionStatus, Pose,
)
from interfaces.scenario import load_scenario, scenario_to_dict
from interfaces.schemas import json_schema

ROOT = Path(__file__).resolve().parents[1]
K = Keys()
T0 = 1_700_000_000_000_000_000
pytestmark = pytest.mark.timeout(60)


def scenario_dict() -> dict:
    return scenario_to_dict(load_scenario(ROOT / "scenarios" / "short_mission.toml"))


def one_of_each() -> list[tuple[str, object]]:
    st = T0 + 5
    return [
        (K.plant_pose("ugv0"), Pose("ugv0", 1, st, 1.0, 2.0, 0.3, 0.5, -0.1)),
        (K.pose("ugv0"), Pose("ugv0", 1, st, 1.1, 2.1, 0.3, 0.5, -0.1)),
        (K.command("ugv0"), Command("ugv0", 2, st, 0.4, 0.1, 0.3, 0.2, 1, st, 7, False)),
        (K.link("ugv0"), LinkHealth(3, st, "ugv0", True, 0.2, "GUIDED", True, 1)),
        (K.controller_status, ControllerStatus(4, st, 7, 1, 2, (3.0, 9.0), 1.0, 2.0, 30.0, 100, 2000, 0,
                                               (1000, 2000, 3000, 4000), (), (), False, False, 0, "m1")),
        (K.mission, Mission(5, T0, "m1", scenario_dict())),
        (K.impairment, Impairment(6, st, 0.2, 9, 0.0, 0.0, 0.0, 0.0, 0.0, 1)),
        (K.impairment_set, Impairment(7, st, 0.1, 9, 0.01, 0.0, 5.0, 1.0, 0.1, 1)),
        (K.mission_status, MissionStatus(8, st, "m1", "running", "", 1, 1, 30.0, 5.0, 0, False, 1.0)),
        (K.clock, Clock(9, st, 1.0, False)),
        (K.health("controller"), Health(10, st, "controller", "h-1", "running", 5, 0, {}, 20.0, "")),
    ]


def test_round_trip_every_message_type(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    items = one_of_each()
    with McapRecorder(path, scenario=scenario_dict()) as rec:
        for i, (key, msg) in enumerate(items):
            rec.write(key, encode(msg), T0 + 1000 * i)
    assert is_finished(path)
    got = list(read_messages(path))
    assert [m.key for m in got] == [k for k, _ in items]
    for m, (key, msg) in zip(got, items):
        assert m.payload == encode(msg)
        assert decode(type(msg), m.payload) == msg
        assert m.type_name == type(msg).TYPE_NAME
        assert m.encoding == "msgpack"
        assert m.publish_time_ns == msg.stamp_ns
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {ch.topic: ch for ch in summary.channels.values()}
    for key, msg in items:
        ch = by_topic[key]
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema" and schema.name == type(msg).TYPE_NAME
        assert json.loads(schema.data) == json_schema(type(msg))
    meta = read_metadata(path)
    assert meta["lbcs.recording"]["prefix"] == "lbcs/default"
    assert json.loads(meta["lbcs.recording"]["scenario"])["meta"]["name"] == "short_mission"
    assert meta["lbcs.mission"]["mission_id"] == "m1"


def test_unknown_key_recorded_raw_without_schema(tmp_path: Path) -> None:
    path = tmp_path / "raw.mcap"
    with McapRecorder(path) as rec:
        rec.write("lbcs/default/something/else", b"\x00\x01 not msgpack", T0)
        rec.write("other/prefix/x", b"abc", T0 + 1)
    got = list(read_messages(path))
    assert [(m.key, m.payload, m.type_name) for m in got] == [
        ("lbcs/default/something/else", b"\x00\x01 not msgpack", None), ("other/prefix/x", b"abc", None)]
    assert got[0].publish_time_ns == T0  # no stamp: receive time


def test_key_filter_and_time_range(tmp_path: Path) -> None:
    path = tmp_path / "f.mcap"
    with McapRecorder(path) as rec:
        for i in range(100):
            for vid in ("a", "b"):
                rec.write(K.plant_pose(vid), encode(Pose(vid, i, T0 + i, 0.0, 0.0, 0.0, 0.0, 0.0)), T0 + i * 10)
            rec.write(K.command("a"), encode(Command("a", i, T0 + i, 0, 0, 0, 0, i, T0, i, False)), T0 + i * 10)
    assert len(list(read_messages(path, "lbcs/default/plant/**"))) == 200
    assert len(list(read_messages(path, "lbcs/default/plant/a/pose"))) == 100
    assert len(list(read_messages(path, ["lbcs/default/*/a/*"]))) == 200
    sel = list(read_messages(path, start_ns=T0 + 100, end_ns=T0 + 200))
    assert len(sel) == 30 and all(T0 + 100 <= m.log_time_ns < T0 + 200 for m in sel)


def test_key_matches() -> None:
    assert key_matches("a/**", "a/b/c") and key_matches("a/**", "a")
    assert key_matches("a/*/c", "a/b/c") and not key_matches("a/*/c", "a/b/d/c")
    assert key_matches("a/**/c", "a/b/d/c") and not key_matches("a/*", "a/b/c")


def _write_many(path: Path, n: int, **kw) -> list[bytes]:
    payloads = []
    rec = McapRecorder(path, chunk_size=4096, **kw)
    for i in range(n):
        p = encode(Pose("ugv0", i, T0 + i, float(i), 0.0, 0.0, 0.0, 0.0))
        rec.write(K.plant_pose("ugv0"), p, T0 + i * 1000)
        payloads.append(p)
    return payloads, rec


def test_truncated_file_recovers_complete_chunks(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    payloads, rec = _write_many(path, 5000)
    rec.close()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert not is_finished(cut)
    with pytest.warns(UserWarning, match="truncated or was not finished"):
        got = list(read_messages(cut))
    assert 0 < len(got) < 5000
    assert [m.payload for m in got] == payloads[: len(got)]  # a clean prefix, nothing garbled


def test_unfinished_file_is_readable(tmp_path: Path) -> None:
    path = tmp_path / "open.mcap"
    payloads, rec = _write_many(path, 3000)
    rec.flush()  # as the periodic flush does; never closed (like kill -9)
    with pytest.warns(UserWarning, match="recovered 3000 messages"):
        got = list(read_messages(path))
    assert [m.payload for m in got] == payloads
    rec.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(list(read_messages(path))) == 3000


@pytest.mark.parametrize("content", [b"", b"hello world, not a recording\n", b"\x89PNG\r\n\x1a\n" + b"0" * 100])
def test_foreign_file_raises_clear_error(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "foreign.bin"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match="not an MCAP"):
        list(read_messages(path))


def test_missing_file_raises(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="no such file"):
        list(read_messages(tmp_path / "nope.mcap"))


def test_foxglove_channels_are_valid_json(tmp_path: Path) -> None:
    path = tmp_path / "fox.mcap"
    sc = scenario_dict()
    with McapRecorder(path, scene_hz=10.0) as rec:
        rec.write(K.mission, encode(Mission(0, T0, "m1", sc)), T0)
        for k in range(40):  # 2 s at 20 Hz
            t = T0 + k * 50_000_000
            for i, vid in enumerate(("ugv0", "ugv1", "ugv2", "ugv3")):
                rec.write(K.plant_pose(vid), encode(Pose(vid, k, t, k * 0.1 + i, 2.0 * i, 0.1 * k, 0.5, 0.1)), t)
            rec.write(K.controller_status, encode(ControllerStatus(
                k, t, k, 1, 2, (100.0 - k, 200.0 - k), 1.0, 2.0, 30.0, 0, 0, 0, (0, 0, 0, 0), (), (),
                False, False, 0, "m1")), t)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chans = {ch.topic: ch for ch in summary.channels.values()}
    for topic in (SCENE_TOPIC, LYAPUNOV_TOPIC, SPEEDS_TOPIC):
        assert chans[topic].message_encoding == "json"
        schema = summary.schemas[chans[topic].schema_id]
        assert schema.encoding == "jsonschema"
        json.loads(schema.data)
    assert summary.schemas[chans[SCENE_TOPIC].schema_id].name == "foxglove.SceneUpdate"
    derived = [m for m in read_messages(path, include_derived=True) if m.encoding == "json"]
    scenes = [json.loads(m.payload) for m in derived if m.key == SCENE_TOPIC]
    lyap = [json.loads(m.payload) for m in derived if m.key == LYAPUNOV_TOPIC]
    speeds = [json.loads(m.payload) for m in derived if m.key == SPEEDS_TOPIC]
    assert 15 <= len(scenes) <= 25 and len(speeds) == len(scenes)  # ~10 Hz over 2 s
    assert len(lyap) == 40 and lyap[5]["L"] == {"L1": 95.0, "L2": 195.0} and lyap[5]["active"] == 95.0
    ents = {e["id"]: e for e in scenes[-1]["entities"]}
    assert len(ents["vehicles"]["arrows"]) == 4 and len(ents["vehicles"]["cubes"]) == 4
    assert len(ents["map"]["cylinders"]) == 2  # one landmark + the target
    assert ents["centroid_path"]["lines"][0]["type"] == 0 and len(ents["centroid_path"]["lines"][0]["points"]) >= 2
    for e in ents.values():
        assert e["frame_id"] == "world" and set(e["timestamp"]) == {"sec", "nsec"}
    q = ents["vehicles"]["arrows"][0]["pose"]["orientation"]
    assert abs(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 - 1.0) < 1e-12
    assert set(speeds[-1]["v"]) == {"ugv0", "ugv1", "ugv2", "ugv3"}
    # the derived channels are not bus messages: the default read skips them
    assert all(m.encoding == "msgpack" for m in read_messages(path))


def test_threaded_writes_lose_nothing(tmp_path: Path) -> None:
    import threading

    path = tmp_path / "thr.mcap"
    rec = McapRecorder(path)

    def worker(vid: str) -> None:
        for i in range(2000):
            rec.write(K.plant_pose(vid), encode(Pose(vid, i, T0 + i, 0.0, 0.0, 0.0, 0.0, 0.0)), T0 + i)

    threads = [threading.Thread(target=worker, args=(f"v{j}",)) for j in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    rec.close()
    got = list(read_messages(path))
    assert len(got) == 8000
    for j in range(4):
        seqs = sorted(decode(Pose, m.payload).seq for m in got if m.key == K.plant_pose(f"v{j}"))
        assert seqs == list(range(2000))
