"""Recorder throughput: messages/s sustained with no loss, and file size per minute.

A real publisher process (``tests/test_recorder.py publish``: N vehicles, a Pose and a Command
per vehicle per round, BLOCK congestion control so the publisher itself never drops) sends to a
real ``lbcs record`` process over loopback Zenoh (explicit tcp/127.0.0.1 endpoints). The goal:
>= 20,000 msg/s (100 vehicles at 50 Hz poses + commands) with zero loss.

    python benchmarks/bench_recorder.py [--seconds 10] [--vehicles 100] [--rates 50,100]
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


def run_once(n_veh: int, rate_hz: float, seconds: float, compression: str, tmp: Path) -> dict:
    port, out = free_port(), tmp / f"bench-{n_veh}-{rate_hz:g}-{compression}.mcap"
    rec = subprocess.Popen([PY, "-m", "services.cli", "record", "--out", str(out), "--listen",
                            f"tcp/127.0.0.1:{port}", "--keys", "lbcs/default/plant/**", "--keys",
                            "lbcs/default/vehicle/**", "--compression", compression, "--log-level", "WARNING"],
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
        "vehicles": n_veh, "rate_hz": rate_hz, "compression": compression, "sent": sent["sent"],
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
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for comp in args.compression.split(","):
            for r in args.rates.split(","):
                row = run_once(args.vehicles, float(r), args.seconds, comp, Path(d))
                rows.append(row)
                print(f"{row['vehicles']} vehicles x {row['rate_hz']:g} Hz x 2 keys ({comp}): offered "
                      f"{row['offered_msg_s']:,} msg/s, sent {row['sent']:,}, written {row['written']:,}, "
                      f"lost {row['lost']}, file {row['file_bytes'] / 1e6:.2f} MB = {row['mb_per_min']:.1f} MB/min "
                      f"({row['bytes_per_msg']:.1f} B/msg)", flush=True)
    print(json.dumps(rows, indent=1))
    return 0 if all(r["lost"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
