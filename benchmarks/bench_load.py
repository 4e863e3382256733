"""`lbcs up` on a quiet and on a busy machine, and with a service killed under it.

Prints, per condition: runs, successes, speed-up asked and achieved (median, min), wall time,
missed ticks; for the kill -9 runs the time from the kill to the restarted service's first tick
and to the end. Busy = N CPU-bound processes beside the run (3 by default, as
shared/tools/loaded.sh does on these 2-core machines).

    .venv/bin/python benchmarks/bench_load.py [--runs 3] [--hogs 3] [--speedup 5]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHORT = str(ROOT / "scenarios" / "short_mission.toml")


def run_up(scenario: str | None, speedup: float, prefix: str, kill: str | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        summary = Path(tmp) / "s.json"
        cmd = [sys.executable, "-m", "services.cli", "up", *([scenario] if scenario else []),
               "--speedup", str(speedup), "--quiet", "--prefix", prefix, "--log-dir", tmp,
               "--json", str(summary)]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        killed_at = None
        if kill:
            log = Path(tmp) / "controller.log"
            while proc.poll() is None and not (log.exists() and b"mission " in log.read_bytes()):
                time.sleep(0.1)
            time.sleep(3.0)
            pid = subprocess.run(["pgrep", "-f", f"services.cli {kill} .*--prefix {prefix}( |$)"],
                                 capture_output=True, text=True).stdout.split()
            if pid:
                os.kill(int(pid[0]), signal.SIGKILL)
                killed_at = time.time()
        out, err = proc.communicate(timeout=1800)
        wall = time.monotonic() - t0
        data = json.loads(summary.read_text()) if summary.exists() else {"state": "no summary"}
        data["wall_s"] = wall
        if killed_at is not None:
            text = (Path(tmp) / f"{kill}.log").read_text(errors="replace")
            # The restarted controller logs its start line again (local time = the epoch's here).
            starts = [m for m in re.finditer(r"^(\d\d\d\d-\d\d-\d\d \d\d:\d\d:\d\d,\d+) \w+ INFO mission \S+: \d+ vehicles",
                                             text, re.M)]
            data["restarted_tick_after_kill_s"] = None
            if len(starts) >= 2:
                from datetime import datetime
                t = datetime.strptime(starts[-1].group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
                data["restarted_tick_after_kill_s"] = t - killed_at
        return data


class Hogs:
    def __init__(self, n: int) -> None:
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]

    def close(self) -> None:
        for p in self.procs:
            p.kill()
            p.wait()


def row(name: str, results: list[dict]) -> str:
    ok = [r for r in results if r.get("state") == "succeeded"]
    ach = [r["speedup_achieved"] for r in results if r.get("speedup_achieved")]
    walls = [r["wall_s"] for r in results]
    missed = [r.get("missed_ticks") or 0 for r in results]
    extra = ""
    resumes = [r["restarted_tick_after_kill_s"] for r in results if r.get("restarted_tick_after_kill_s")]
    if resumes:
        extra = f" | kill -> restarted controller ticking: median {statistics.median(resumes):.1f} s"
    fails = "; ".join(sorted({r.get("reason", "")[:80] for r in results if r.get("state") != "succeeded"}))
    return (f"| {name} | {len(ok)}/{len(results)} | "
            f"{statistics.median(ach):.2f}x (min {min(ach):.2f}x) | " if ach else f"| {name} | {len(ok)}/{len(results)} | - | ") + \
        f"{statistics.median(walls):.1f} s | {max(missed)} |{extra}" + (f" failures: {fails}" if fails else "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--hogs", type=int, default=3)
    ap.add_argument("--speedup", type=float, default=5.0)
    a = ap.parse_args()
    print(f"| condition | succeeded | achieved (asked {a.speedup:g}x) | wall p50 | missed ticks max |")
    print("|---|---:|---|---:|---:|")
    for scen, label in ((SHORT, "short_mission"), (None, "run.sh default")):
        for busy in (False, True):
            hogs = Hogs(a.hogs) if busy else None
            try:
                res = [run_up(scen, a.speedup, f"lbcs/bench{k}") for k in range(a.runs)]
            finally:
                if hogs:
                    hogs.close()
            print(row(f"{label}, {'busy (' + str(a.hogs) + ' loops)' if busy else 'quiet'}", res), flush=True)
    hogs = Hogs(a.hogs)
    try:
        res = [run_up(SHORT, a.speedup, f"lbcs/benchk{k}", kill="controller") for k in range(a.runs)]
    finally:
        hogs.close()
    print(row(f"short_mission, busy, controller kill -9", res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
