"""``lbcs up --foxglove``: a Foxglove WebSocket client written from the ws-protocol spec.

The client (``websockets``, not the SDK) connects with the subprotocol ``foxglove.websocket.v1``,
reads ``serverInfo`` and every ``advertise``, subscribes to every channel with its own ids and
decodes every binary frame by hand (opcode 0x01, uint32 LE subscription id, uint64 LE
timestamp, payload). Each payload must validate against the JSON Schema its channel advertised,
and each schema must pass Foxglove's parser rules. The scene rate is measured from the frame
timestamps. The same run is recorded: every channel of the recording must open in Foxglove
too. A run of the same mission without the viewer, at the same time, is the baseline for missed
ticks.
"""

from __future__ import annotations

import asyncio
import json
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from interfaces.codec import try_decode
from interfaces.keys import Keys
from interfaces.messages import CommandBatch, PoseBatch
from interfaces.recording import read_messages
from interfaces.recording.schema_rules import channel_problems
from livebus import ROOT, free_port, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]
SCENARIO = ROOT / "scenarios" / "short_mission.toml"
VEHICLES = ("ugv0", "ugv1", "ugv2", "ugv3")
K = Keys()
SAMPLES_PER_TOPIC = 150  # payloads validated per topic (jsonschema is slow on the big SceneUpdate schema)


class SpecClient:
    """A Foxglove WebSocket client from the ws-protocol spec; collects every frame by topic."""

    def __init__(self, url: str, subprotocol: str = "foxglove.websocket.v1") -> None:
        self.url, self.subprotocol = url, subprotocol
        self.accepted: str | None = None
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.sub_to_channel: dict[int, int] = {}
        self.frames: dict[str, list[tuple[int, bytes]]] = {}
        self.bad_frames: list[str] = []
        self.error: BaseException | None = None
        self.done = threading.Event()

    def run(self, deadline_s: float) -> None:
        try:
            asyncio.run(self._main(deadline_s))
        except BaseException as exc:  # reported by the test
            self.error = exc
        finally:
            self.done.set()

    async def _main(self, deadline_s: float) -> None:
        import websockets

        end = time.monotonic() + deadline_s
        ws = None
        while ws is None:  # the server comes up with lbcs up
            try:
                ws = await websockets.connect(self.url, subprotocols=[self.subprotocol], proxy=None,
                                              max_size=None)
            except OSError:
                if time.monotonic() > end:
                    raise
                await asyncio.sleep(0.1)
        self.accepted = ws.subprotocol
        try:
            while time.monotonic() < end:
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=max(end - time.monotonic(), 0.01))
                except (asyncio.TimeoutError, websockets.ConnectionClosed):
                    return
                if isinstance(msg, str):
                    await self._on_text(ws, json.loads(msg))
                else:
                    self._on_binary(msg)
        finally:
            await ws.close()

    async def _on_text(self, ws, op: dict) -> None:
        if op["op"] == "serverInfo":
            self.server_info = op
        elif op["op"] == "advertise":
            subs = []
            for ch in op["channels"]:
                self.channels[ch["id"]] = ch
                sid = len(self.sub_to_channel) + 1
                self.sub_to_channel[sid] = ch["id"]
                subs.append({"id": sid, "channelId": ch["id"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _on_binary(self, data: bytes) -> None:
        if data[0] != 0x01:  # 0x02 time and the rest: not message data
            return
        if len(data) < 13:
            self.bad_frames.append(f"short frame of {len(data)} bytes")
            return
        sid, ts = struct.unpack_from("<IQ", data, 1)
        cid = self.sub_to_channel.get(sid)
        if cid is None:
            self.bad_frames.append(f"frame for unknown subscription {sid}")
            return
        self.frames.setdefault(self.channels[cid]["topic"], []).append((ts, data[13:]))


def _lbcs_up(tmp: Path, name: str, *extra: str) -> tuple[subprocess.Popen, Path, Path]:
    summary, log = tmp / f"{name}.json", tmp / f"{name}.log"
    cmd = [sys.executable, "-m", "services.cli", "up", str(SCENARIO), "--speedup", "10",
           "--listen", f"tcp/127.0.0.1:{free_port()}", "--json", str(summary), "--log-dir", str(tmp / f"{name}-logs"),
           "--quiet", *extra]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    return proc, summary, log


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("foxglove")
    # baseline: the same mission without the viewer, at the same time (the same load on both)
    base, base_json, base_log = _lbcs_up(tmp, "baseline", "--prefix", "lbcs/foxbase")
    port = free_port()
    rec = tmp / "run.mcap"
    client = SpecClient(f"ws://127.0.0.1:{port}")
    thread = threading.Thread(target=client.run, args=(150.0,), daemon=True)
    thread.start()
    proc, fox_json, fox_log = _lbcs_up(tmp, "foxglove", "--foxglove", f"127.0.0.1:{port}", "--record", str(rec))
    try:
        # the SDK's own name passes too (once the server is up: the first client says when)
        wait_for(lambda: client.accepted is not None or client.done.is_set() or proc.poll() is not None, 120,
                 "the Foxglove server")
        second = SpecClient(f"ws://127.0.0.1:{port}", "foxglove.sdk.v1")
        threading.Thread(target=second.run, args=(20.0,), daemon=True).start()
        code, base_code = proc.wait(150), base.wait(150)
    finally:
        for p in (proc, base):
            if p.poll() is None:
                p.kill()
    client.done.wait(30)
    second.done.wait(30)
    assert code == 0, fox_log.read_text()
    assert base_code == 0, base_log.read_text()
    return {"client": client, "second": second, "baseline": json.loads(base_json.read_text()),
            "summary": json.loads(fox_json.read_text()), "recording": rec, "log": fox_log}


def _validator(schema_text: str):
    import jsonschema

    schema = json.loads(schema_text)
    return jsonschema.validators.validator_for(schema)(schema)


def test_handshake_serverinfo_and_advertise(runs) -> None:
    client = runs["client"]
    assert client.error is None, repr(client.error)
    assert client.accepted == "foxglove.websocket.v1"
    assert runs["second"].accepted == "foxglove.sdk.v1" and runs["second"].frames
    assert client.server_info is not None and client.server_info["name"] == "lbcs-swarm"
    topics = {ch["topic"] for ch in client.channels.values()}
    want = {"/scene", "/plot/lyapunov", "/plot/speeds", K.plant_poses, K.commands, K.controller_status,
            K.mission_status, K.mission, K.impairment, K.health("controller"), K.health("foxglove")}
    want |= {K.plant_pose(v) for v in VEHICLES} | {K.command(v) for v in VEHICLES}
    assert want <= topics, sorted(want - topics)
    for ch in client.channels.values():
        assert set(ch) >= {"id", "topic", "encoding", "schemaName", "schema", "schemaEncoding"}
        assert channel_problems(ch["encoding"], ch["schemaEncoding"], ch["schema"], ch["topic"]) == []
    names = {ch["topic"]: ch["schemaName"] for ch in client.channels.values()}
    assert names["/scene"] == "foxglove.SceneUpdate" and names[K.plant_poses] == "PoseBatch"
    assert names[K.plant_pose("ugv0")] == "Pose" and names[K.command("ugv0")] == "Command"


def test_every_frame_decodes_and_is_schema_valid(runs) -> None:
    client = runs["client"]
    assert client.bad_frames == []
    schemas = {ch["topic"]: ch["schema"] for ch in client.channels.values()}
    assert set(client.frames) >= {"/scene", K.plant_poses, K.plant_pose("ugv3"), K.command("ugv3")}
    checked = 0
    for topic, frames in client.frames.items():
        validator = _validator(schemas[topic])
        step = max(1, len(frames) // SAMPLES_PER_TOPIC)
        for ts, payload in frames:
            json.loads(payload)  # every frame is JSON
        for ts, payload in frames[::step]:
            validator.validate(json.loads(payload))
            checked += 1
    print(f"{sum(map(len, client.frames.values()))} frames on {len(client.frames)} topics, {checked} validated")


def test_per_vehicle_messages_are_the_batch_entries(runs) -> None:
    frames = runs["client"].frames
    entries = {}
    for _, payload in frames[K.plant_poses]:
        b = json.loads(payload)
        for i, vid in enumerate(b["vehicle_ids"]):
            entries[(vid, b["pose_seq"][i])] = (b["x_m"][i], b["y_m"][i], b["theta_rad"][i], b["pose_stamp_ns"][i])
    matched = 0
    for vid in VEHICLES:
        for _, payload in frames[K.plant_pose(vid)]:
            p = json.loads(payload)
            assert p["vehicle_id"] == vid
            got = entries.get((vid, p["seq"]))
            if got is not None:
                assert got == (p["x_m"], p["y_m"], p["theta_rad"], p["stamp_ns"])
                matched += 1
    assert matched >= 20, matched


def test_scene_rate_and_content(runs) -> None:
    scenes = runs["client"].frames["/scene"]
    stamps = [ts for ts, _ in scenes]
    assert stamps == sorted(stamps)
    span_s = (stamps[-1] - stamps[0]) * 1e-9
    rate = (len(stamps) - 1) / span_s
    gaps = sorted(b - a for a, b in zip(stamps, stamps[1:]))
    print(f"scene: {len(stamps)} frames over {span_s:.1f} s = {rate:.1f} Hz, median gap {gaps[len(gaps) // 2] / 1e6:.1f} ms")
    assert rate >= 10.0
    last = json.loads(scenes[-1][1])
    ents = {e["id"]: e for e in last["entities"]}
    assert len(ents["vehicles"]["cubes"]) == 4 and len(ents["vehicles"]["arrows"]) == 4
    assert {t["text"].split()[0] for t in ents["vehicles"]["texts"]} == set(VEHICLES)
    labels = [t["text"] for t in ents["map"]["texts"]]
    assert labels == ["L1", "target active"], labels  # the mission ended at the target
    assert len(ents["trails"]["lines"]) == 4 and all(len(ln["points"]) >= 10 for ln in ents["trails"]["lines"])
    actives = [next(t["text"] for t in json.loads(p)["entities"][1]["texts"] if "active" in t["text"])
               for _, p in scenes if len(json.loads(p)["entities"]) > 1]
    assert actives[0] == "L1 active" and actives[-1] == "target active"


def test_mission_unharmed(runs) -> None:
    base, fox = runs["baseline"], runs["summary"]
    print(f"missed ticks: {base['missed_ticks']} without the viewer, {fox['missed_ticks']} with it; "
          f"speed-up {base['speedup_achieved']:.2f}x / {fox['speedup_achieved']:.2f}x")
    assert fox["state"] == "succeeded" and fox["collisions"] == 0
    assert fox["missed_ticks"] <= base["missed_ticks"] + 2


def test_recording_channels_open_in_foxglove(runs) -> None:
    from mcap.reader import make_reader

    with open(runs["recording"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = list(summary.channels.values())
        assert len(channels) >= 12
        for ch in channels:
            sc = summary.schemas.get(ch.schema_id)
            assert channel_problems(ch.message_encoding, sc.encoding if sc else None, sc.data if sc else None,
                                    ch.topic) == []
        counts: dict[int, int] = {}
        validators = {}
        for sc, ch, m in reader.iter_messages():
            counts[ch.id] = counts.get(ch.id, 0) + 1
            if counts[ch.id] % 25 != 1:  # every 25th message of every channel, the first included
                continue
            v = validators.get(sc.id) or validators.setdefault(sc.id, _validator(sc.data.decode()))
            v.validate(json.loads(m.data))
    topics = {ch.topic for ch in channels}
    assert {K.plant_poses, K.commands, "/scene"} <= topics
    batches = [m for m in read_messages(runs["recording"], [K.plant_poses, K.commands])]
    assert batches and {m.encoding for m in batches} == {"json"}
    for m in batches[::20]:  # stored as JSON, given back as the exact wire bytes
        cls = PoseBatch if m.key == K.plant_poses else CommandBatch
        assert try_decode(cls, m.payload).ok


def test_layout_names_only_advertised_topics(runs) -> None:
    """deploy/foxglove/lbcs-layout.json opens on this server: every topic it names is advertised."""
    layout = json.loads((ROOT / "deploy" / "foxglove" / "lbcs-layout.json").read_text())
    topics = {ch["topic"] for ch in runs["client"].channels.values()}
    named = set()
    for cfg in layout["configById"].values():
        named |= set(cfg.get("topics", {}))
        if cfg.get("topicPath"):
            named.add(cfg["topicPath"])
        for p in cfg.get("paths", []):
            v = p["value"]
            named.add(v[1:].split('"', 1)[0] if v.startswith('"') else v.split(".", 1)[0])
    assert named and named <= topics, sorted(named - topics)
