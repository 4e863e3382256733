"""lbcs recover and lbcs info on real files: finished, cut (truncated) and with a damaged chunk."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from mcap.reader import make_reader

from interfaces.codec import decode, encode
from interfaces.keys import Keys
from interfaces.recording import McapRecorder, is_finished, read_messages, read_metadata
from interfaces.messages import Command, Pose

ROOT = Path(__file__).resolve().parents[3]
K = Keys()
T0 = 1_700_000_000_000_000_000
pytestmark = pytest.mark.timeout(120)


def lbcs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=90)


def make_file(path: Path, n: int = 4000) -> None:
    with McapRecorder(path, chunk_size=8192, metadata={"note": "test"}) as rec:
        for i in range(n):
            t = T0 + i * 1_000_000
            rec.write(K.plant_pose("a"), encode(Pose("a", i, t, float(i), 0.0, 0.0, 0.5, 0.0)), t)
            if i % 2 == 0:
                rec.write(K.command("a"), encode(Command("a", i, t, 0.5, 0.0, 0.5, 0.0, i, t, i, False)), t)


def corrupt_chunk(src: Path, dst: Path, which: int) -> None:
    with open(src, "rb") as f:
        cis = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        ci = cis[which]
    data = bytearray(src.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid: mid + 32] = bytes(32)
    dst.write_bytes(bytes(data))


@pytest.fixture
def full(tmp_path: Path) -> Path:
    path = tmp_path / "full.mcap"
    make_file(path)
    return path


def _all(path: Path) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return list(read_messages(path, include_derived=True))


def test_recover_cut_file_writes_a_finished_indexed_file(full: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    assert not is_finished(cut)
    readable = _all(cut)
    out = tmp_path / "rec.mcap"
    r = lbcs("recover", str(cut), str(out))
    assert r.returncode == 0, r.stderr
    assert "truncated or was not finished" in r.stdout and f"wrote {len(readable)} messages" in r.stdout
    assert is_finished(out)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(readable) and summary.chunk_indexes
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the recovered file reads cleanly
        got = list(read_messages(out, include_derived=True))
    assert [(m.key, m.payload, m.log_time_ns) for m in got] == [(m.key, m.payload, m.log_time_ns) for m in readable]
    meta = read_metadata(out)
    assert meta["lbcs.recording"]["note"] == "test" and meta["lbcs.recovered"]["source_finished"] == "false"
    assert 1000 < len([m for m in got if m.key == K.plant_pose("a")]) < 4000


def test_recover_damaged_chunk_keeps_every_other_message(full: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    corrupt_chunk(full, bad, 3)
    total = len(_all(full))
    out = tmp_path / "rec.mcap"
    r = lbcs("recover", str(bad), str(out))
    assert r.returncode == 0, r.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = list(read_messages(out, include_derived=True))
    lost = total - len(got)
    assert 0 < lost < 200  # one 8 KiB chunk
    assert "1 of" in r.stdout and f"{lost} messages lost" in r.stdout  # the loss it reports is the real one
    seqs = [decode(Pose, m.payload).seq for m in got if m.key == K.plant_pose("a")]
    assert seqs == sorted(seqs) and 0 in seqs and 3999 in seqs  # both sides of the damage
    assert read_metadata(out)["lbcs.recovered"]["lost_messages_in_damaged_chunks"] == str(lost)


def test_recover_bad_input_one_line(tmp_path: Path, full: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    for args, text in (((str(junk), str(tmp_path / "o.mcap")), "not an MCAP file"),
                       ((str(tmp_path / "nope.mcap"), str(tmp_path / "o.mcap")), "no such file"),
                       ((str(full), str(full)), "is IN"),
                       ((str(full), str(tmp_path / "no" / "dir" / "o.mcap")), "does not exist")):
        r = lbcs("recover", *args)
        assert r.returncode == 2 and text in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_info_finished_and_cut(full: Path, tmp_path: Path) -> None:
    r = lbcs("info", str(full), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    chans = {c["topic"]: c for c in info["channels"]}
    assert chans[K.plant_pose("a")]["count"] == 4000 and chans[K.command("a")]["count"] == 2000
    assert chans[K.plant_pose("a")]["type"] == "Pose" and chans[K.plant_pose("a")]["encoding"] == "json"
    assert info["state"] == "finished" and info["start_ns"] == T0
    assert info["duration_s"] == pytest.approx(3.999, abs=0.01)
    assert chans[K.plant_pose("a")]["rate_hz"] == pytest.approx(1000, rel=0.01)
    assert info["metadata"]["lbcs.recording"]["note"] == "test"
    text = lbcs("info", str(full))
    assert text.returncode == 0 and K.plant_pose("a") in text.stdout and "4,000 msgs" in text.stdout
    assert "Pose" in text.stdout and "duration:  3.99" in text.stdout
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    r = lbcs("info", str(cut), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["state"].startswith("not finished") and 0 < info["messages"] < 6000
    r = lbcs("info", str(tmp_path / "missing.mcap"))
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr
