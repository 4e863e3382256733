"""lbcs record / replay / recover with real processes on loopback Zenoh (rerun, plot and
report: tests/integration/recording/test_rerun_report.py).

Every process gets explicit ``tcp/127.0.0.1:<free port>`` endpoints (multicast scouting is off
by default in interfaces.session). Waits are on conditions with deadlines; every subprocess is
killed at the end. Run as ``python tests/integration/recording/test_recorder.py publish PORT N_VEH RATE_HZ SECONDS``
this file is also the high-rate publisher process.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
PY = sys.executable
PREFIX = "lbcs/default"
T0 = 1_700_000_000_000_000_000
pytestmark = pytest.mark.timeout(120)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ----------------------------------------------------------------------------------------------
# The publisher process


def publish_main(port: int, n_veh: int, rate_hz: float, seconds: float) -> int:
    import zenoh

    from interfaces.codec import encode
    from interfaces.keys import Keys
    from interfaces.messages import Command, Pose
    from interfaces.session import SessionConfig, open_session

    k = Keys(PREFIX)
    block = zenoh.CongestionControl.BLOCK
    with open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        pubs = [(f"v{i}", s.declare_publisher(k.plant_pose(f"v{i}"), congestion_control=block),
                 s.declare_publisher(k.command(f"v{i}"), congestion_control=block)) for i in range(n_veh)]
        deadline = time.monotonic() + 30
        while not all(p.matching_status.matching and c.matching_status.matching for _, p, c in pubs):
            if time.monotonic() > deadline:
                print("no subscriber", file=sys.stderr)
                return 3
            time.sleep(0.005)
        rounds = int(round(seconds * rate_hz))
        t0 = time.perf_counter()
        sent = 0
        for r in range(rounds):
            due = t0 + r / rate_hz
            while (left := due - time.perf_counter()) > 0:
                time.sleep(min(left, 0.001))
            st = time.time_ns()
            for vid, p, c in pubs:
                p.put(encode(Pose(vid, r, st, 0.01 * r, 1.0, 0.1, 0.5, 0.0)))
                c.put(encode(Command(vid, r, st, 0.5, 0.0, 0.5, 0.0, r, st, r, False)))
                sent += 2
        elapsed = time.perf_counter() - t0
        print(json.dumps({"sent": sent, "elapsed_s": elapsed, "rate": sent / elapsed}), flush=True)
        for _, p, c in pubs:
            p.undeclare()
            c.undeclare()
    return 0


# ----------------------------------------------------------------------------------------------
# Helpers


class Procs:
    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, args: list[str], **kw) -> subprocess.Popen:
        p = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)
        self.procs.append(p)
        return p

    def kill_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            try:
                p.communicate(timeout=10)
            except Exception:
                pass


@pytest.fixture
def procs():
    ps = Procs()
    yield ps
    ps.kill_all()


def lbcs(*args: str) -> list[str]:
    return [PY, "-m", "services.cli", *args]


class HealthWatch:
    """A test-side session that listens to the recorder and tracks its Health.received."""

    def __init__(self, port: int, service: str = "recorder") -> None:
        from interfaces.codec import RejectCounter
        from interfaces.keys import Keys
        from interfaces.messages import Health
        from interfaces.session import SessionConfig, open_session, subscribe_typed

        self.session = open_session(SessionConfig(connect=(f"tcp/127.0.0.1:{port}",)))
        self.received = -1
        self.cond = threading.Condition()

        def on(msg, key, rx):
            with self.cond:
                self.received = max(self.received, msg.received)
                self.cond.notify_all()

        self.sub = subscribe_typed(self.session, Keys(PREFIX).health(service), Health, on, RejectCounter())

    def wait(self, pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not pred(self.received):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(min(left, 0.1))
        return True

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def wait_exit(p: subprocess.Popen, timeout_s: float) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=timeout_s)
    return p.returncode, out, err


# ----------------------------------------------------------------------------------------------
# Recorder


def _start_recorder(procs: Procs, port: int, out: Path, *extra: str) -> subprocess.Popen:
    return procs.start(lbcs("record", "--out", str(out), "--listen", f"tcp/127.0.0.1:{port}",
                            "--keys", f"{PREFIX}/plant/**", "--keys", f"{PREFIX}/vehicle/**",
                            "--log-level", "WARNING", *extra))


def test_records_every_message_at_full_rate_and_sigterm_finishes_file(procs: Procs, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from interfaces.recording import is_finished, read_messages

    port, out = free_port(), tmp_path / "rec.mcap"
    rec = _start_recorder(procs, port, out)
    watch = HealthWatch(port)
    try:
        # 100 vehicles x (pose + command) at 100 Hz for 1 s: 20,000 messages at 20 k msg/s
        pub = procs.start([PY, str(Path(__file__)), "publish", str(port), "100", "100", "1.0"])
        code, pub_out, pub_err = wait_exit(pub, 60)
        assert code == 0, pub_err
        sent = json.loads(pub_out.strip().splitlines()[-1])
        # A burst, whatever the machine gives (~20 k msg/s quiet, under 15 k beside busy loops): the
        # claim is that the recorder keeps up with it, not a rate (benchmarks/ measures that).
        assert sent["sent"] == 20000 and sent["rate"] > 5000, sent
        print(f"\npublished at {sent['rate']:.0f} msg/s")
        assert watch.wait(lambda n: n >= 20000, 20), f"recorder received {watch.received}"
    finally:
        watch.close()
    rec.send_signal(signal.SIGTERM)
    code, _, err = wait_exit(rec, 30)
    assert code == 0, err
    assert "recorded 20000 of 20000" in err and "lost 0" in err
    assert is_finished(out)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.chunk_count >= 1
    msgs = list(read_messages(out))
    assert len(msgs) == 20000
    from interfaces.codec import decode
    from interfaces.messages import Pose

    seqs = sorted(decode(Pose, m.payload).seq for m in msgs if m.key == f"{PREFIX}/plant/v7/pose")
    assert seqs == list(range(100))


def test_kill9_leaves_readable_complete_chunks(procs: Procs, tmp_path: Path) -> None:
    from interfaces.codec import decode
    from interfaces.recording import is_finished, read_messages
    from interfaces.messages import Pose

    port, out = free_port(), tmp_path / "killed.mcap"
    rec = _start_recorder(procs, port, out)
    watch = HealthWatch(port)
    try:
        pub = procs.start([PY, str(Path(__file__)), "publish", str(port), "10", "100", "6.0"])
        # 2,000 msg/s: wait for > 5,000 received (> 2.5 s, so at least 2 periodic flushes)
        assert watch.wait(lambda n: n >= 5000, 30), f"recorder received {watch.received}"
    finally:
        watch.close()
    rec.send_signal(signal.SIGKILL)
    rec.wait(10)
    assert not is_finished(out)
    with pytest.warns(UserWarning, match="truncated or was not finished"):
        msgs = list(read_messages(out))
    assert len(msgs) >= 2000  # at most ~1 s (one flush interval) is lost
    for m in msgs:
        if m.key.endswith("/pose"):
            decode(Pose, m.payload)  # nothing garbled
    pub.kill()
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run(lbcs("recover", str(out), str(fixed)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and f"wrote {len(msgs) + _derived_count(out)} messages" in r.stdout, r.stdout + r.stderr
    assert is_finished(fixed)
    assert [m.payload for m in read_messages(fixed)] == [m.payload for m in msgs]


def _derived_count(path: Path) -> int:
    import warnings

    from interfaces.recording import read_messages

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sum(1 for m in read_messages(path, include_derived=True) if m.key.startswith("/"))


# ----------------------------------------------------------------------------------------------
# Replay


def _burst_recording(path: Path, n: int, span_ns: int = 1_000_000_000) -> None:
    """``n`` poses of 4 vehicles spread evenly over ``span_ns`` (20,000 msg/s for n = 20,000)."""
    from interfaces.codec import encode
    from interfaces.keys import Keys
    from interfaces.recording import McapRecorder
    from interfaces.messages import Pose

    k = Keys(PREFIX)
    with McapRecorder(path, foxglove=False) as rec:
        for i in range(n):
            t = T0 + i * span_ns // n
            vid = f"ugv{i % 4}"
            rec.write(k.plant_pose(vid), encode(Pose(vid, i, t, 0.01 * i, 0.0, 0.0, 0.5, 0.0)), t)


@pytest.mark.timeout(400)
def test_replay_delivers_every_message_to_a_slow_subscriber(procs: Procs, tmp_path: Path) -> None:
    """A subscriber that is behind (100 us per message on its receiving thread) gets all 10,000
    messages of a burst replayed at --rate 5 before the replayer exits: its session close used to
    drop the transmit queue (21,000 of 30,000 lost here). (30,000 at 200 us each kept the
    receiving thread from reading the replayer's keep-alives for longer than the Zenoh lease on
    a loaded machine: the link was closed, 7,820 received, a test of the machine, not the replay.)"""
    from interfaces.codec import decode
    from interfaces.messages import Pose
    from interfaces.session import SessionConfig, open_session
    from services.nodes.replay import declare_sync_queryable

    n = 10_000
    path = tmp_path / "burst.mcap"
    _burst_recording(path, n)
    port = free_port()
    seqs: list[int] = []
    session = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    try:
        def cb(sample) -> None:
            seqs.append(decode(Pose, sample.payload.to_bytes()).seq)
            t = time.perf_counter()
            while time.perf_counter() - t < 100e-6:
                pass

        import zenoh

        sub = session.declare_subscriber(f"{PREFIX}/plant/**", zenoh.handlers.Callback(cb, indirect=False))
        sync = declare_sync_queryable(session, PREFIX, "test")
        # a generous sync timeout: on a loaded machine the 30,000 x 200 us of work can take minutes
        rp = procs.start(lbcs("replay", str(path), "--rate", "5", "--connect", f"tcp/127.0.0.1:{port}",
                              "--wait-subscribers", "20", "--sync-timeout", "300", "--log-level", "WARNING"))
        code, _, err = wait_exit(rp, 380)
        got = len(seqs)  # counted when the replayer has exited: nothing may still be on its way
        assert code == 0, err
        assert got == n, f"received {got} of {n}; replayer said: {err.strip()}"
        assert seqs == list(range(n))
        assert "received by every one of 1 sync-aware subscriber" in err
        sync.undeclare()
        sub.undeclare()
    finally:
        session.close()


@pytest.mark.timeout(400)
def test_replay_into_recorder_loses_nothing(procs: Procs, tmp_path: Path) -> None:
    from interfaces.recording import read_messages

    n = 20_000
    src, out = tmp_path / "src.mcap", tmp_path / "again.mcap"
    _burst_recording(src, n)
    port = free_port()
    rec = _start_recorder(procs, port, out, "--encoding", "msgpack")  # the raw option, end to end
    watch = HealthWatch(port)  # waits for the recorder to be up
    try:
        assert watch.wait(lambda r: r >= 0, 30), "recorder not up"
    finally:
        watch.close()
    rp = procs.start(lbcs("replay", str(src), "--rate", "5", "--connect", f"tcp/127.0.0.1:{port}",
                          "--wait-subscribers", "20", "--sync-timeout", "300", "--log-level", "WARNING"))
    code, _, err = wait_exit(rp, 380)
    assert code == 0 and "received by every one of 1 sync-aware subscriber" in err, err
    rec.send_signal(signal.SIGTERM)  # right away: the sync said the recorder has everything
    code, _, rerr = wait_exit(rec, 60)
    assert code == 0 and f"recorded {n} of {n}" in rerr, rerr
    assert [m.payload for m in read_messages(out)] == [m.payload for m in read_messages(src)]
    assert {m.encoding for m in read_messages(out)} == {"msgpack"}
    assert {m.encoding for m in read_messages(src)} == {"json"}  # the default


def test_replay_bad_file_exits_2_without_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_text("definitely not mcap\n")
    r = subprocess.run(lbcs("replay", str(bad)), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "not an MCAP file" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(lbcs("replay", str(tmp_path / "missing.mcap")), cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "publish":
        sys.path.insert(0, str(ROOT))
        sys.exit(publish_main(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])))
    print(__doc__)
