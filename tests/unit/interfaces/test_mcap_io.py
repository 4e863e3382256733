"""MCAP recorder/reader: round trip of every message type, broken files, Foxglove channels."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
from mcap.reader import make_reader

from interfaces.codec import decode, encode
from interfaces.keys import Keys
from interfaces.recording import (
    LYAPUNOV_TOPIC, SCENE_TOPIC, SPEEDS_TOPIC, McapRecorder, RecordingError, is_finished,
    key_matches, read_messages, read_metadata,
)
from interfaces.messages import (
    Clock, Command, ControllerStatus, Health, Impairment, LinkHealth, Mission, MissionStatus, Pose,
)
from interfaces.scenario import load_scenario, scenario_to_dict
from interfaces.schemas import json_schema

ROOT = Path(__file__).resolve().parents[3]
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
        assert m.encoding == "json"  # stored as JSON (Foxglove reads it), returned as the wire bytes
        assert m.publish_time_ns == msg.stamp_ns
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {ch.topic: ch for ch in summary.channels.values()}
    for key, msg in items:
        ch = by_topic[key]
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema" and schema.name == type(msg).TYPE_NAME
        assert json.loads(schema.data) == json_schema(type(msg))
        assert ch.message_encoding == "json" and ch.metadata["lbcs.wire"] == "msgpack"
    # every stored JSON message is valid against its channel's schema (what Foxglove reads)
    import jsonschema

    with open(path, "rb") as f:
        for schema, ch, m in make_reader(f).iter_messages():
            if ch.topic in {k for k, _ in items}:
                jsonschema.validate(json.loads(m.data), json.loads(schema.data))
    meta = read_metadata(path)
    assert meta["lbcs.recording"]["prefix"] == "lbcs/default"
    assert json.loads(meta["lbcs.recording"]["scenario"])["meta"]["name"] == "short_mission"
    assert meta["lbcs.mission"]["mission_id"] == "m1"


def test_a_mission_metadata_record_that_cannot_be_written_is_logged_and_counted(tmp_path: Path, caplog) -> None:
    """The lbcs.mission metadata copy fails (a scenario that is not JSON): the message itself is
    still recorded, the failure counted and logged (it used to pass silently)."""
    import msgpack

    path = tmp_path / "meta.mcap"
    payload = msgpack.packb({"_t": "Mission", "_v": 1, "seq": 0, "stamp_ns": T0, "mission_id": "m1",
                             "scenario": b"\x00 not JSON"}, use_bin_type=True)
    with caplog.at_level("WARNING", logger="lbcs.recording"):
        with McapRecorder(path) as rec:
            rec.write(K.mission, payload, T0)
            assert rec.metadata_errors == 1 and rec.written == 1
    assert [m.payload for m in read_messages(path)] == [payload]
    assert "lbcs.mission" not in read_metadata(path)
    assert any("lbcs.mission metadata record was not written" in r.getMessage() for r in caplog.records)


def test_one_software_version_for_the_cli_and_the_recordings(tmp_path: Path) -> None:
    from importlib.metadata import version

    from interfaces.version import software_version
    from services.cli import version as cli_version

    assert software_version() == version("lbcs-swarm") == cli_version()
    path = tmp_path / "v.mcap"
    McapRecorder(path).close()
    assert read_metadata(path)["lbcs.recording"]["software_version"] == software_version()


def test_unknown_key_recorded_raw_without_schema(tmp_path: Path) -> None:
    path = tmp_path / "raw.mcap"
    with McapRecorder(path) as rec:
        rec.write("lbcs/default/something/else", b"\x00\x01 not msgpack", T0)
        rec.write("other/prefix/x", b"abc", T0 + 1)
    got = list(read_messages(path))
    assert [(m.key, m.payload, m.type_name) for m in got] == [
        ("lbcs/default/something/else", b"\x00\x01 not msgpack", None), ("other/prefix/x", b"abc", None)]
    assert got[0].publish_time_ns == T0  # no stamp: receive time
    assert {m.encoding for m in got} == {"msgpack"}  # not msgpack at all: kept as the raw bytes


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
    assert {m.encoding for m in read_messages(path)} == {"json"} and all(
        m.type_name in ("Mission", "Pose", "ControllerStatus") for m in read_messages(path))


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


# ----------------------------------------------------------------------------------------------
# JSON storage: exact round trip to the wire form


def test_json_storage_is_exact_for_int64_uint64_and_floats(tmp_path: Path) -> None:
    import msgpack

    path = tmp_path / "exact.mcap"
    floats = [0.1, -0.0, 5e-324, 1.7976931348623157e308, 1 / 3, 2.0**-1074 * 3, 123456789.123456789, 1.0]
    def inside(x: float) -> float:  # positions and headings are bounded; speeds are not
        return x if abs(x) <= 1e3 else 1e3 / 7

    msgs = [Pose("ugv0", 2**64 - 1, 2**63 - 1, inside(f), -inside(f), inside(f / 3), f, -f) for f in floats]
    msgs.append(Command("ugv0", 0, 0, 0.5, -0.25, 1e-300, -1e300, 2**63 - 1, 2**63 - 1, 2**64 - 1, True))
    payloads = [encode(m) for m in msgs]
    # not JSON-expressible (NaN, inf, a float32, a bin field): stored raw, still returned exactly
    odd = [msgpack.packb({"_t": "Pose", "x_m": float("nan")}), msgpack.packb({"v": float("inf")}),
           msgpack.packb({"f": 1.5}, use_single_float=True), msgpack.packb({"b": b"\x00\x01"})]
    with McapRecorder(path) as rec:
        for i, p in enumerate(payloads + odd):
            rec.write(K.plant_pose("ugv0"), p, T0 + i)
        assert rec.raw_fallbacks == len(odd)
    got = [m.payload for m in read_messages(path)]
    assert got == payloads + odd
    assert [m.encoding for m in read_messages(path)] == ["json"] * len(payloads) + ["msgpack"] * len(odd)
    assert [decode(Pose, p) for p in got[: len(floats)]] == msgs[: len(floats)]
    # the JSON text holds the integers exactly (a JSON reader with big ints gets them back)
    with open(path, "rb") as f:
        texts = [m.data for _, ch, m in make_reader(f).iter_messages() if ch.message_encoding == "json"
                 and ch.topic == K.plant_pose("ugv0")]
    assert b"18446744073709551615" in texts[0] and b"9223372036854775807" in texts[0]


def test_msgpack_encoding_option_stores_raw_bytes(tmp_path: Path) -> None:
    path = tmp_path / "raw.mcap"
    items = one_of_each()
    with McapRecorder(path, encoding="msgpack") as rec:
        for i, (key, msg) in enumerate(items):
            rec.write(key, encode(msg), T0 + i)
    with open(path, "rb") as f:
        stored = [(ch.message_encoding, m.data) for _, ch, m in make_reader(f).iter_messages()
                  if not ch.topic.startswith("/")]
    assert stored == [("msgpack", encode(msg)) for _, msg in items]
    assert [m.payload for m in read_messages(path)] == [encode(msg) for _, msg in items]
    assert read_metadata(path)["lbcs.recording"]["encoding"] == "msgpack"
    with pytest.raises(ValueError, match="encoding 'cbor'"):
        McapRecorder(tmp_path / "x.mcap", encoding="cbor")


# ----------------------------------------------------------------------------------------------
# Foxglove: official schema, valid messages, consistent scenes


def test_scene_schema_is_the_official_file_and_messages_validate(tmp_path: Path) -> None:
    import jsonschema

    from interfaces.recording.foxglove import FOXGLOVE_SCHEMA_DIR, LYAPUNOV_SCHEMA, SPEEDS_SCHEMA

    official = (FOXGLOVE_SCHEMA_DIR / "SceneUpdate.json").read_bytes()
    props = json.loads(official)["properties"]["entities"]["items"]["properties"]
    for name in ("spheres", "triangles", "models"):  # the ones the hand-kept copy left empty
        assert props[name]["items"]["properties"], name
    path = tmp_path / "fox.mcap"
    with McapRecorder(path) as rec:
        rec.write(K.mission, encode(Mission(0, T0, "m1", scenario_dict())), T0)
        for k in range(30):
            t = T0 + k * 50_000_000
            for i, vid in enumerate(("ugv0", "ugv1", "ugv2", "ugv3")):
                rec.write(K.plant_pose(vid), encode(Pose(vid, k, t, 100.0 * k + i, 0.0, 0.0, 0.5, 0.1)), t)
                rec.write(K.command(vid), encode(Command(vid, k, t, 0.7, 0.0, 0.7, 0.0, k, t, k, False)), t)
            # a tick with no L_p (a controller that holds): no "active", not a null
            lyap = () if k % 3 == 0 else (10.0, 20.0)
            rec.write(K.controller_status, encode(ControllerStatus(
                k, t, k, 1, 2, lyap, 1.0, 2.0, 30.0, 0, 0, 0, (0, 0, 0, 0), (), (), False, False, 0, "m1")), t)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {ch.topic: ch for ch in summary.channels.values()}
        assert summary.schemas[chans[SCENE_TOPIC].schema_id].data == official
        by_topic: dict[str, list] = {}
        for schema, ch, m in reader.iter_messages(topics=[SCENE_TOPIC, LYAPUNOV_TOPIC, SPEEDS_TOPIC]):
            by_topic.setdefault(ch.topic, []).append(json.loads(m.data))
    official_schema = json.loads(official)
    for msg in by_topic[SCENE_TOPIC]:
        jsonschema.validate(msg, official_schema)
        xs = [a["pose"]["position"]["x"] - i for i, a in enumerate(_vehicles(msg)["arrows"])]
        assert len(set(xs)) == 1, xs  # every vehicle of a scene at the same sample
    for msg in by_topic[LYAPUNOV_TOPIC]:
        jsonschema.validate(msg, LYAPUNOV_SCHEMA)
    assert sum("active" not in m for m in by_topic[LYAPUNOV_TOPIC]) == 10
    for msg in by_topic[SPEEDS_TOPIC]:
        jsonschema.validate(msg, SPEEDS_SCHEMA)
    last = by_topic[SPEEDS_TOPIC][-1]
    assert last["v"]["ugv0"] == 0.5 and last["v_cmd"]["ugv0"] == 0.7  # applied beside commanded
    # the last sample is shown too (a scene at close)
    assert {a["pose"]["position"]["x"] for a in _vehicles(by_topic[SCENE_TOPIC][-1])["arrows"]} == {
        2900.0, 2901.0, 2902.0, 2903.0}


def _vehicles(scene: dict) -> dict:
    return next(e for e in scene["entities"] if e["id"] == "vehicles")


# ----------------------------------------------------------------------------------------------
# Damaged files


def _corrupt_one_chunk(src: Path, dst: Path, which: int = 2) -> int:
    """Copy src to dst with garbage in the data of its chunk number ``which``; returns its message count."""
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    cis = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    ci = cis[which]
    data = bytearray(src.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid: mid + 64] = b"\xa5" * 64
    dst.write_bytes(bytes(data))
    with open(src, "rb") as f:  # times increase in these files, so chunks do not overlap
        return sum(1 for _ in make_reader(f).iter_messages(starting_at=ci.message_start_time,
                                                           ending_at=ci.message_end_time))


def test_damaged_chunk_in_finished_file_reads_the_rest(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    payloads, rec = _write_many(path, 5000)
    rec.close()
    bad = tmp_path / "bad.mcap"
    lost = _corrupt_one_chunk(path, bad)
    assert 0 < lost < 5000
    with pytest.warns(UserWarning, match=rf"1 of \d+ chunks damaged, {lost} messages lost; recovered {5000 - lost}"):
        got = list(read_messages(bad))
    assert len(got) == 5000 - lost
    seqs = [decode(Pose, m.payload).seq for m in got]
    assert seqs == sorted(seqs) and set(seqs) < set(range(5000))
    assert [m.payload for m in got] == [p for p in payloads if decode(Pose, p).seq in set(seqs)]
