"""Live message-path benchmark: pose-to-command latency, tick jitter and missed ticks.

Starts mission, plant and controller as separate processes on loopback Zenoh, in wall time,
for each configuration (default: n = 10 at 50 Hz and n = 100 at 20 Hz, 60 s each) and each pose
form (default both, one after the other in the same run: ``batch``, the plant's PoseBatch and
the controller's CommandBatch; ``vehicle``, one Pose and one Command per vehicle, the old path),
with an echo process beside them for the bare Zenoh round trip measured in the same run. Prints
a Markdown table. Latencies are measured at the plant: command receipt minus the stamp of the
pose it was computed from (total), and minus the controller tick it belongs to (tick -> plant);
on the batched path one figure per CommandBatch, from its oldest pose. Missed ticks are counted
from the statuses received here, not taken on the controller's word: tick indices missing in the
window (skipped, or their status lost) plus ticks that published after the next tick was due.
CPU is user + system time of the controller and plant processes (/proc/<pid>/stat, all their
threads) over the measured window, in % of one core.

    python benchmarks/bench_live.py [--duration 60] [--configs 10:50,100:20] [--forms batch,vehicle]
        [--controller-args "--rt-priority 10"] [--dump-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from interfaces.codec import RejectCounter  # noqa: E402
from interfaces.keys import Keys  # noqa: E402
from interfaces.messages import ControllerStatus  # noqa: E402
from interfaces.session import SessionConfig, open_session, subscribe_typed  # noqa: E402

SCENARIO = """
[meta]
name = "bench_n{n}"
[vehicles]
n = {n}
random = {{ seed = 3, center = [0.0, 0.0], spread_m = {spread}, min_gap_m = 0.5 }}
[[landmarks]]
x = 2000.0
y = 0.0
r = 4.0
[target]
x = 4000.0
y = 0.0
r = 4.0
[simulation]
t_end = 100000.0
[live]
controller_rate_hz = {rate}
plant_rate_hz = {pose_rate}
physics_rate_hz = 100.0
"""


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def echo(endpoint: str, prefix: str) -> None:
    """The far end of the bare round trip: answer every ping at once."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(SessionConfig(mode="peer", connect=(endpoint,))) as s:
        pong = s.declare_publisher(f"{prefix}/bench/pong", express=True)
        sub = s.declare_subscriber(f"{prefix}/bench/ping", lambda sample: pong.put(sample.payload))
        stop.wait()
        sub.undeclare()


def rss_of(pid: int) -> float:
    """Resident memory of a process, MB (Linux /proc)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process and all its threads so far, s (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    # After the command name: state is field 3 of stat(5), utime and stime are fields 14 and 15.
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def tick_counts(window: list[ControllerStatus], period_ns: float) -> dict:
    """What happened to the ticks due between the first and the last status of the window.

    ``skipped``: the controller's own count (its timer skipped them, never burst); ``gaps``: the
    tick indices missing from the statuses received here, i.e. skipped plus statuses lost on the
    way (equal to ``skipped`` when no status was lost); ``late``: ticks that ran but published
    after the next tick was due (start lateness + compute > one period). Missed = gaps + late.
    """
    if not window:
        return {"due": 0, "skipped": -1, "gaps": -1, "late": -1}
    due = window[-1].tick - window[0].tick + 1
    late = sum(1 for m in window if m.lateness_ns + m.compute_ns > period_ns)
    return {"due": due, "skipped": window[-1].missed_ticks - window[0].missed_ticks,
            "gaps": due - len(window), "late": late}


def pct(values, q) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


def run_config(n: int, rate: float, duration: float, workdir: Path, pose_rate: float = 50.0,
               form: str = "batch", dump: Path | None = None, controller_args: tuple[str, ...] = ()) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    prefix = f"lbcs/bench{n}{form}"
    keys = Keys(prefix)
    scn = workdir / f"bench_n{n}.toml"
    scn.write_text(SCENARIO.format(n=n, rate=rate, pose_rate=pose_rate,
                                   spread=max(20.0, 4.0 * np.sqrt(n) * 2.2)))
    lat_file = workdir / f"latency_n{n}_{form}.json"
    statuses: list[tuple[ControllerStatus, int]] = []
    rtts: list[int] = []
    pong_evt = threading.Event()
    procs: list[subprocess.Popen] = []
    common = ["--connect", endpoint, "--prefix", prefix, "--log-level", "WARNING"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def spawn(*argv: str) -> None:
        procs.append(subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=env))

    with open_session(SessionConfig(mode="peer", listen=(endpoint,))) as session:
        status_sub = subscribe_typed(session, keys.controller_status, ControllerStatus,
                                     lambda m, k, rx: statuses.append((m, rx)), RejectCounter())
        pong_sub = session.declare_subscriber(f"{prefix}/bench/pong", lambda s: pong_evt.set())
        ping = session.declare_publisher(f"{prefix}/bench/ping", express=True)
        spawn("-m", "services.cli", "mission", str(scn), *common)
        time.sleep(1.0)
        spawn("-m", "services.cli", "plant", *common, "--latency-out", str(lat_file), "--pose-form", form)
        spawn("-m", "services.cli", "controller", *common, "--rate-hz", str(rate), *controller_args)
        spawn(__file__, "--echo", endpoint, prefix)
        deadline = time.monotonic() + 60
        while not statuses and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(2.0)  # warm-up: first ticks, JIT, connections
        n0 = len(statuses)
        cpu0, wall0 = [cpu_seconds(p.pid) for p in procs[1:3]], time.monotonic()  # plant, controller
        t_end = time.monotonic() + duration
        while time.monotonic() < t_end:
            pong_evt.clear()
            t0 = time.perf_counter_ns()
            ping.put(b"x" * 70)
            if pong_evt.wait(1.0):
                rtts.append(time.perf_counter_ns() - t0)
            time.sleep(0.1)
        cpu = [(cpu_seconds(p.pid) - c0) / (time.monotonic() - wall0) for p, c0 in zip(procs[1:3], cpu0)]
        window = statuses[n0:]
        rss_mb = [rss_of(p.pid) for p in procs[:3]]  # mission, plant, controller
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(20)
        status_sub.undeclare()
        pong_sub.undeclare()
        ping.undeclare()
    lat = json.loads(lat_file.read_text())
    head = "batch_" if form == "batch" else ""
    total = lat[head + "pose_to_command_ns"][len(lat[head + "pose_to_command_ns"]) // 10:]
    tick = lat[head + "tick_to_plant_ns"][len(lat[head + "tick_to_plant_ns"]) // 10:]
    starts = np.array([m.stamp_ns + m.lateness_ns for m, _ in window], dtype=float)
    period = 1e9 / rate
    jitter = np.abs(np.diff(starts) - period) if len(starts) > 1 else np.array([np.nan])
    compute = [m.compute_ns for m, _ in window]
    ages = [a for m, _ in window for a in m.pose_age_ns if a >= 0]
    counts = tick_counts([m for m, _ in window], period)
    if dump is not None:  # per tick, for a closer look at what made ticks miss
        dump.parent.mkdir(parents=True, exist_ok=True)
        dump.write_text(json.dumps({k: [getattr(m, k) for m, _ in window] for k in
                                    ("tick", "stamp_ns", "lateness_ns", "compute_ns", "missed_ticks")}
                                   | {"rx_ns": [rx for _, rx in window]}))
    return {
        **counts, "missed": counts["gaps"] + counts["late"],
        "cpu_plant": 100.0 * cpu[0], "cpu_controller": 100.0 * cpu[1],
        "form": form, "age_p99": pct(ages, 99), "n": n, "rate_hz": rate, "pose_rate_hz": pose_rate, "ticks": len(window),
        "total_p50": pct(total, 50), "total_p99": pct(total, 99), "total_max": max(total, default=np.nan),
        "tick_p50": pct(tick, 50), "tick_p99": pct(tick, 99), "tick_max": max(tick, default=np.nan),
        "age_p50": pct(ages, 50), "compute_p50": pct(compute, 50), "compute_p99": pct(compute, 99),
        "jitter_p99": float(np.percentile(jitter, 99)), "jitter_max": float(np.max(jitter)),
        "rtt_p50": pct(rtts, 50), "rtt_p99": pct(rtts, 99),
        "rss_mission": rss_mb[0], "rss_plant": rss_mb[1], "rss_controller": rss_mb[2],
    }


def ms(ns: float) -> str:
    return f"{ns / 1e6:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds measured per configuration")
    ap.add_argument("--configs", default="10:50,100:20",
                    help="n:rate_hz[:pose_rate_hz] (pose rate default 50 Hz), comma-separated")
    ap.add_argument("--forms", default="batch,vehicle",
                    help="pose/command forms to run each configuration with: batch, vehicle")
    ap.add_argument("--dump-dir", type=Path, default=None,
                    help="write each row's per-tick statuses (tick, stamp, lateness, compute) here as JSON")
    ap.add_argument("--controller-args", default="",
                    help="extra arguments for the controller, e.g. \"--rt-priority 10\"")
    ap.add_argument("--echo", nargs=2, metavar=("ENDPOINT", "PREFIX"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo:
        echo(*args.echo)
        return
    rows = []
    load0 = Path("/proc/loadavg").read_text().split()[0]
    with tempfile.TemporaryDirectory() as tmp:
        for item in args.configs.split(","):
            n, rate, *pose = item.split(":")
            for form in args.forms.split(","):
                dump = args.dump_dir / f"ticks_n{n}_{rate}hz_{form}.json" if args.dump_dir else None
                rows.append(run_config(int(n), float(rate), args.duration, Path(tmp),
                                       float(pose[0]) if pose else 50.0, form, dump,
                                       tuple(args.controller_args.split())))
    print(f"## Live message path, {args.duration:.0f} s per configuration (ms unless noted), "
          f"load average {load0} -> {Path('/proc/loadavg').read_text().split()[0]}"
          f"{', controller ' + args.controller_args if args.controller_args else ''}\n")
    print("Missed = ticks skipped by the controller or whose status never arrived (gaps) + ticks "
          "that published after the next tick was due (late). CPU: user + system time over the "
          "measured window, % of one core.\n")
    print("| n | form | rate (poses) | ticks due | missed (gaps + late) | CPU % controller / plant | pose->cmd p50 / p99 / max | tick->plant p50 / p99 / max | "
          "pose age at tick p50 / p99 | compute p50 / p99 | tick jitter p99 / max | bare RTT p50 / p99 | "
          "RSS controller / plant / mission (MB) |")
    print("|---:|---|---:|---:|---:|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['form']} | {r['rate_hz']:.0f} Hz ({r['pose_rate_hz']:.0f} Hz) | {r['due']} | "
              f"{r['missed']} ({r['gaps']} + {r['late']}) | {r['cpu_controller']:.0f} / {r['cpu_plant']:.0f} | {ms(r['total_p50'])} / {ms(r['total_p99'])} / {ms(r['total_max'])} | "
              f"{ms(r['tick_p50'])} / {ms(r['tick_p99'])} / {ms(r['tick_max'])} | "
              f"{ms(r['age_p50'])} / {ms(r['age_p99'])} | "
              f"{ms(r['compute_p50'])} / {ms(r['compute_p99'])} | {ms(r['jitter_p99'])} / {ms(r['jitter_max'])} | "
              f"{ms(r['rtt_p50'])} / {ms(r['rtt_p99'])} | "
              f"{r['rss_controller']:.0f} / {r['rss_plant']:.0f} / {r['rss_mission']:.0f} |")


if __name__ == "__main__":
    main()
