"""The cost of the secure profile: pose-to-command latency and missed ticks, n = 10 at 50 Hz, for
the same services (mission, plant, controller as separate processes, wall time) connected three
ways, in one run:

- ``peer``: as ``lbcs up`` by default (an open loopback peer; services link directly by gossip);
- ``router``: every service a client of a plain ``lbcs router`` (tcp, no authentication);
- ``secure``: every service a client of ``lbcs router`` on a throwaway secure profile
  (services/launch/secure_profile.py: mutual TLS, user/password, access control), each with its role.

Latency is measured at the plant (command receipt minus the stamp of the pose it was computed
from); missed ticks from the controller's status. Prints a Markdown table.

    python benchmarks/bench_secure.py [--duration 30] [--n 10] [--rate 50] [--setups peer,router,secure]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_live import SCENARIO, free_port, pct  # noqa: E402
from interfaces.codec import RejectCounter  # noqa: E402
from interfaces.keys import Keys  # noqa: E402
from interfaces.messages import ControllerStatus  # noqa: E402
from interfaces.scenario import load_scenario  # noqa: E402
from interfaces.session import SessionConfig, open_session, subscribe_typed  # noqa: E402
from services.launch.secure_profile import create_secure_profile  # noqa: E402

SETUPS = ("peer", "router", "secure")


def wait_file_text(path: Path, text: bytes, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in (path.read_bytes() if path.exists() else b""):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"bench_secure: the router did not come up (see {path})")
        time.sleep(0.05)


def run_setup(setup: str, n: int, rate: float, duration: float, workdir: Path) -> dict[str, Any]:
    prefix = f"lbcs/bsec{setup}"
    keys = Keys(prefix)
    scn = workdir / f"{setup}.toml"
    scn.write_text(SCENARIO.format(n=n, rate=rate, pose_rate=50.0, spread=max(20.0, 4.0 * n ** 0.5 * 2.2)))
    lat_file = workdir / f"latency_{setup}.json"
    port = free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs: list[subprocess.Popen] = []
    router: subprocess.Popen | None = None
    profile = None
    if setup == "peer":
        endpoint = f"tcp/127.0.0.1:{port}"
        hub = SessionConfig(mode="peer", listen=(endpoint,))
        args = {s: ["--connect", endpoint] for s in ("mission", "plant", "controller")}
    else:
        log = workdir / f"router_{setup}.log"
        if setup == "router":
            endpoint = f"tcp/127.0.0.1:{port}"
            router_argv = [sys.executable, "-m", "services.cli", "router", "--listen", endpoint]
            hub = SessionConfig(mode="client", connect=(endpoint,))
            args = {s: ["--mode", "client", "--connect", endpoint] for s in ("mission", "plant", "controller")}
        else:
            profile = create_secure_profile(load_scenario(scn).vehicle_ids, port=port)
            router_argv = profile.router_argv()
            hub = SessionConfig(config_file=str(profile.config_for("observer")))
            args = {s: profile.service_args(s) for s in ("mission", "plant", "controller")}
        with open(log, "wb") as out:
            router = subprocess.Popen(router_argv, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)
        wait_file_text(log, b" up (listen", router, 30)
    statuses: list[ControllerStatus] = []
    common = ["--prefix", prefix, "--log-level", "WARNING"]

    def spawn(*argv: str) -> None:
        procs.append(subprocess.Popen([sys.executable, "-m", "services.cli", *argv], cwd=ROOT, env=env))

    try:
        with open_session(hub) as session:
            sub = subscribe_typed(session, keys.controller_status, ControllerStatus,
                                  lambda m, k, rx: statuses.append(m), RejectCounter())
            spawn("mission", str(scn), *common, *args["mission"])
            time.sleep(1.0)
            spawn("plant", *common, *args["plant"], "--latency-out", str(lat_file), "--pose-form", "vehicle")
            spawn("controller", *common, *args["controller"], "--rate-hz", str(rate))
            deadline = time.monotonic() + 60
            while not statuses and time.monotonic() < deadline:
                time.sleep(0.05)
            if not statuses:
                raise SystemExit(f"bench_secure: {setup}: no controller status within 60 s")
            time.sleep(2.0)  # warm-up: first ticks, connections
            n0 = len(statuses)
            time.sleep(duration)
            window = statuses[n0:]
            for p in reversed(procs):
                p.send_signal(signal.SIGTERM)
            for p in procs:
                p.wait(20)
            sub.undeclare()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        if router is not None:
            router.send_signal(signal.SIGTERM)
            router.wait(20)
        if profile is not None:
            profile.cleanup()
    lat = json.loads(lat_file.read_text())
    total = lat["pose_to_command_ns"][len(lat["pose_to_command_ns"]) // 10:]
    return {"setup": setup, "n": n, "rate_hz": rate, "ticks": len(window),
            "missed": (window[-1].missed_ticks - window[0].missed_ticks) if window else -1,
            "p50": pct(total, 50), "p99": pct(total, 99), "max": max(total, default=float("nan")),
            "samples": len(total)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds measured per setup")
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--setups", default=",".join(SETUPS))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for setup in args.setups.split(","):
            if setup not in SETUPS:
                raise SystemExit(f"bench_secure: unknown setup {setup!r} (one of {', '.join(SETUPS)})")
            rows.append(run_setup(setup, args.n, args.rate, args.duration, Path(tmp)))
    load = os.getloadavg()
    print(f"## Secure profile cost: n = {args.n} at {args.rate:.0f} Hz, {args.duration:.0f} s per setup "
          f"(load average {load[0]:.1f})\n")
    print("| setup | ticks | missed ticks | pose->cmd p50 / p99 / max (ms) |")
    print("|---|---:|---:|---|")
    for r in rows:
        print(f"| {r['setup']} | {r['ticks']} | {r['missed']} | "
              f"{r['p50'] / 1e6:.2f} / {r['p99'] / 1e6:.2f} / {r['max'] / 1e6:.2f} |")


if __name__ == "__main__":
    main()
