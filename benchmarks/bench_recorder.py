"""Recorder throughput: messages/s sustained with no loss, and file size per minute.

A real publisher process (``tests/integration/recording/test_recorder.py publish``: N vehicles, a Pose and a Command
per vehicle per round, BLOCK congestion control so the publisher itself never drops) sends to a
real ``lbcs record`` process over loopback Zenoh (explicit tcp/127.0.0.1 endpoints). The goal:
>= 20,000 msg/s (100 vehicles at 50 Hz poses + commands) with zero loss.

    python benchmarks/bench_recorder.py [--seconds 10] [--vehicles 100] [--rates 50,100] [--encoding json,msgpack]

It first prints the write path's own capacity, in this process (no network): messages/s that
``McapRecorder.write`` sustains per encoding (json = the default, with its per-message lossless
check; msgpack = raw bytes) and bytes per message. The end-to-end rate is bounded by what one
publisher process can offer on this machine, so the writer figure is the recorder's headroom.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_recorder import HealthWatch, free_port  # noqa: E402

PY = sys.executable


def writer_capacity(encoding: str, n: int, tmp: Path) -> dict:
    """McapRecorder.write throughput for ``n`` Pose + Command payloads of 100 vehicles (no network)."""
    import time

    from interfaces.codec import encode
    from interfaces.keys import Keys
    from interfaces.recording import McapRecorder
    from interfaces.messages import Command, Pose

    k = Keys()
    items = []
    for r in range(n // 200):
        st = 1_700_000_000_000_000_000 + r * 10_000_000
        for i in range(100):
            vid = f"v{i}"
            items.append((k.plant_pose(vid), encode(Pose(vid, r, st, 0.01 * r + i, 1.0 + 0.3 * i, 0.1, 0.5, 0.02))))
            items.append((k.command(vid), encode(Command(vid, r, st, 0.5, 0.01, 0.5, 0.0, r, st, r, False))))
    path = tmp / f"writer-{encoding}.mcap"
    rec = McapRecorder(path, encoding=encoding)
    t0 = time.perf_counter()
    for j, (key, payload) in enumerate(items):
        rec.write(key, payload, 1_700_000_000_000_000_000 + j * 50_000)
    rec.close()
    dt = time.perf_counter() - t0
    return {"encoding": encoding, "messages": len(items), "msg_s": len(items) / dt,
            "bytes_per_msg": path.stat().st_size / len(items)}


def run_once(n_veh: int, rate_hz: float, seconds: float, compression: str, tmp: Path,
             encoding: str = "json") -> dict:
    port, out = free_port(), tmp / f"bench-{n_veh}-{rate_hz:g}-{compression}.mcap"
    rec = subprocess.Popen([PY, "-m", "services.cli", "record", "--out", str(out), "--listen",
                            f"tcp/127.0.0.1:{port}", "--keys", "lbcs/default/plant/**", "--keys",
                            "lbcs/default/vehicle/**", "--compression", compression, "--encoding", encoding,
                            "--log-level", "WARNING"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pub = None
    watch = HealthWatch(port)
    try:
        pub = subprocess.Popen([PY, str(ROOT / "tests" / "test_recorder.py"), "publish", str(port), str(n_veh),
                                str(rate_hz), str(seconds)], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        pout, perr = pub.communicate(timeout=seconds * 5 + 60)
        if pub.returncode != 0:
            raise RuntimeError(f"publisher failed: {perr}")
        sent = json.loads(pout.strip().splitlines()[-1])
        watch.wait(lambda n: n >= sent["sent"], 30)
    finally:
        watch.close()
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=60)
        if pub is not None and pub.poll() is None:
            pub.kill()
    m = re.search(r"recorded (\d+) of (\d+)", err)
    written, received = (int(m.group(1)), int(m.group(2))) if m else (-1, -1)
    size = out.stat().st_size
    return {
        "vehicles": n_veh, "rate_hz": rate_hz, "compression": compression, "encoding": encoding,
        "sent": sent["sent"],
        "offered_msg_s": round(sent["rate"]), "received": received, "written": written,
        "lost": sent["sent"] - written, "file_bytes": size,
        "mb_per_min": size / 1e6 * 60.0 / sent["elapsed_s"], "bytes_per_msg": size / max(written, 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--vehicles", type=int, default=100)
    ap.add_argument("--rates", default="50,100", help="rounds per second (each: a pose + a command per vehicle)")
    ap.add_argument("--compression", default="zstd,lz4")
    ap.add_argument("--encoding", default="json,msgpack", help="storage encodings to measure")
    ap.add_argument("--writer-messages", type=int, default=100_000, help="messages for the write-path figure")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for enc in args.encoding.split(","):
            w = writer_capacity(enc, args.writer_messages, Path(d))
            print(f"write path ({enc}, zstd, in process): {w['msg_s']:,.0f} msg/s over {w['messages']:,} messages, "
                  f"{w['bytes_per_msg']:.1f} B/msg", flush=True)
        for enc in args.encoding.split(","):
            for comp in args.compression.split(","):
                for r in args.rates.split(","):
                    row = run_once(args.vehicles, float(r), args.seconds, comp, Path(d), enc)
                    rows.append(row)
                    print(f"{row['vehicles']} vehicles x {row['rate_hz']:g} Hz x 2 keys ({enc}, {comp}): offered "
                          f"{row['offered_msg_s']:,} msg/s, sent {row['sent']:,}, written {row['written']:,}, "
                          f"lost {row['lost']}, file {row['file_bytes'] / 1e6:.2f} MB = {row['mb_per_min']:.1f} "
                          f"MB/min ({row['bytes_per_msg']:.1f} B/msg)", flush=True)
    print(json.dumps(rows, indent=1))
    return 0 if all(r["lost"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
