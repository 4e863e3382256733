"""Replay timing: how closely ``lbcs replay`` reproduces a recording's inter-arrival times.

A real ``lbcs replay`` process sends 300 poses with irregular gaps (2..12 ms, ~2 s) to a
subscriber in this process over loopback Zenoh; printed per rate: the median and 90th
percentile of the inter-arrival error against the recording (scaled by 1/rate), the median
absolute schedule error, and the drift at the end. Goals (a quiet machine): median error
< 1 ms, 90th percentile < 5 ms, end drift < 1 % of the span + 5 ms. This was a test; timing
on a shared machine is a figure to watch, not a pass/fail (see tests/integration/recording/test_recorder.py).

    python benchmarks/bench_replay.py [--rates 1,2] [--count 300]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_recorder import PREFIX, T0, free_port  # noqa: E402


def timing_recording(path: Path, count: int) -> np.ndarray:
    from interfaces.codec import encode
    from interfaces.keys import Keys
    from interfaces.recording import McapRecorder
    from interfaces.messages import Pose

    k = Keys(PREFIX)
    gaps = np.random.default_rng(3).uniform(2e6, 12e6, count).astype(np.int64)
    times = T0 + np.cumsum(gaps)
    with McapRecorder(path) as rec:
        for i, t in enumerate(times):
            rec.write(k.plant_pose("ugv0"), encode(Pose("ugv0", i, int(t), 0.0, 0.0, 0.0, 0.0, 0.0)), int(t))
    return times


def run_once(path: Path, times: np.ndarray, rate: float) -> dict:
    from interfaces.codec import decode
    from interfaces.messages import Pose
    from interfaces.session import SessionConfig, open_session

    port = free_port()
    arrivals: list[tuple[int, int]] = []
    done = threading.Event()
    session = open_session(SessionConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    try:
        def cb(sample) -> None:
            arrivals.append((time.perf_counter_ns(), decode(Pose, sample.payload.to_bytes()).seq))
            if len(arrivals) == len(times):
                done.set()

        sub = session.declare_subscriber(f"{PREFIX}/plant/**", cb)
        rp = subprocess.Popen([sys.executable, "-m", "services.cli", "replay", str(path), "--rate", str(rate),
                               "--connect", f"tcp/127.0.0.1:{port}", "--wait-subscribers", "20",
                               "--log-level", "WARNING"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        done.wait(120)
        rp.communicate(timeout=60)
        sub.undeclare()
    finally:
        session.close()
    arr = np.array([t for t, _ in arrivals], dtype=np.int64)
    n = len(arr)
    got = np.diff(arr) * 1e-9
    want = np.diff(times[:n]) * 1e-9 / rate
    err = np.abs(got - want)
    sched = (arr - arr[0]) * 1e-9 - (times[:n] - times[0]) * 1e-9 / rate
    sched -= np.median(sched)
    return {"rate": rate, "received": n, "sent": len(times), "in_order": [s for _, s in arrivals] == list(range(n)),
            "median_err_ms": float(np.median(err) * 1e3), "p90_err_ms": float(np.percentile(err, 90) * 1e3),
            "median_sched_err_ms": float(np.median(np.abs(sched)) * 1e3),
            "end_drift_ms": float(np.median(sched[-20:]) * 1e3),
            "span_s": float((times[-1] - times[0]) * 1e-9 / rate)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", default="1,2")
    ap.add_argument("--count", type=int, default=300)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "timing.mcap"
        times = timing_recording(path, args.count)
        for r in args.rates.split(","):
            row = run_once(path, times, float(r))
            rows.append(row)
            print(f"rate {row['rate']:g}: {row['received']}/{row['sent']} received (in order: {row['in_order']}), "
                  f"inter-arrival error median {row['median_err_ms']:.3f} ms, p90 {row['p90_err_ms']:.3f} ms; "
                  f"schedule error median {row['median_sched_err_ms']:.3f} ms, end drift {row['end_drift_ms']:.3f} ms "
                  f"over {row['span_s']:.2f} s", flush=True)
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
