"""``lbcs mavsim``: N simulated ArduPilot Rovers speaking MAVLink 2, one process, one loop.

    lbcs mavsim [--vehicles N] [--base-port P] [--transport udp|tcp] [--speedup K] ...

What the rovers simulate is in :mod:`sim_plant.mavsim` (and the table in docs/mavlink.md); the
sockets in :mod:`services.mavlink.mavsim_server`. ``--base-port 0`` lets the OS pick free ports; the
chosen URLs are printed as one JSON ``ready`` line on stdout. Runs until SIGINT/SIGTERM (exit
0, one ``mavsim: stopped ...`` line on stderr); Ctrl-C before the ready line exits 130 quietly;
bad options exit 2 with ``mavsim: ...`` on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from interfaces import mavlink as mv
from sim_plant.mavsim import DEFAULT_ORIGIN, PARAM_NAMES, MavSwarm

from services.mavlink.mavsim_server import MavSimServer

from services.core.args import OneLineParser, finite, integer, non_negative, positive, positive_int, rate_hz, system_id
from services.core.exit_codes import EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE


def parse_poses(spec: str | None, n: int) -> np.ndarray | None:
    """Poses from a file (JSON [[x, y, theta], ...] or one 'x,y,theta' per line) or an inline
    list 'x,y,theta;x,y,theta' (ENU, m and rad). Fewer poses than vehicles is an error."""
    if not spec:
        return None
    path = Path(spec)
    text = path.read_text() if path.is_file() else spec
    text = text.strip()
    if text.startswith("["):
        rows = json.loads(text)
    else:
        rows = [[float(v) for v in chunk.replace(",", " ").split()]
                for chunk in text.replace(";", "\n").splitlines() if chunk.strip() and not chunk.strip().startswith("#")]
    arr = np.asarray(rows, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError("poses must be x,y,theta triples")
    if arr.shape[0] < n:
        raise ValueError(f"{arr.shape[0]} poses for {n} vehicles")
    return arr[:n]


def _origin(text: str) -> tuple[float, float, float]:
    parts = [float(p) for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError("origin is LAT,LON[,ALT]")
    lat, lon = parts[0], parts[1]
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise argparse.ArgumentTypeError("origin out of range")
    return lat, lon, parts[2] if len(parts) == 3 else 0.0


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or name.upper() not in PARAM_NAMES:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME in {', '.join(PARAM_NAMES)}")
    return name.upper(), float(value)


def _reboot(text: str) -> tuple[int, float]:
    index, sep, at = text.partition("@")
    try:
        i, t = int(index), float(at)
    except ValueError:
        i, t = -1, math.nan
    if not sep or i < 0 or not (math.isfinite(t) and t >= 0):
        raise argparse.ArgumentTypeError(f"--reboot-at {text!r}: expected INDEX@SECONDS, e.g. 1@12.5")
    return i, t


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicles", "-n", type=positive_int, default=1, help="number of rovers (default 1)")
    parser.add_argument("--base-port", type=integer(0, 65535), default=14550,
                        help="port of rover 0; rover i uses base + port-step*i (0: OS picks free ports)")
    parser.add_argument("--port-step", type=integer(1, 1000), default=10, help="port spacing (default 10, as SITL)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    parser.add_argument("--transport", choices=("udp", "tcp"), default="udp",
                        help="udp: the rover serves udpin:HOST:PORT; tcp: tcpin:HOST:PORT")
    parser.add_argument("--sysid-base", type=system_id, default=1, help="system id of rover 0 (default 1)")
    parser.add_argument("--speedup", type=positive, default=1.0, help="simulated seconds per wall second")
    parser.add_argument("--steering-limit", action="store_true",
                        help="front-steered limits (limit_steering): no turning in place")
    parser.add_argument("--eta", type=positive, default=2.0, help="car-like model eta, m (default 2)")
    parser.add_argument("--phi-max", type=positive, default=math.atan(2.0),
                        help="max steering angle, rad (default atan 2)")
    parser.add_argument("--v-turn-min", type=non_negative, default=0.05,
                        help="creep speed when asked to turn with no speed, m/s (steering limit)")
    parser.add_argument("--physics-hz", type=rate_hz, default=100.0, help="physics step rate, simulated Hz")
    parser.add_argument("--telemetry-hz", type=rate_hz, default=10.0,
                        help="default LOCAL_POSITION_NED/ATTITUDE/GLOBAL_POSITION_INT rate (default 10)")
    parser.add_argument("--lateral", choices=("ardupilot", "centre"), default="ardupilot",
                        help="how vy is read with a velocity+yaw-rate target (see sim_plant.mavsim)")
    parser.add_argument("--signing-key", default=None,
                        help="MAVLink 2 signing key: 64 hex digits (other text is SHA-256 hashed)")
    parser.add_argument("--origin", type=_origin, default=DEFAULT_ORIGIN,
                        help="LAT,LON[,ALT] of the world origin (default SITL's CMAC)")
    parser.add_argument("--poses", default=None,
                        help="initial ENU poses: FILE or 'x,y,theta;x,y,theta' (default 3 m apart along x)")
    parser.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                        help="initial parameter value, repeatable (e.g. GUID_TIMEOUT=0.5)")
    parser.add_argument("--link-delay-ms", type=non_negative, default=0.0, metavar="MS",
                        help="delay every packet by MS wall milliseconds each way (a slow radio; "
                             "TIMESYNC then measures a round trip of 2 MS)")
    parser.add_argument("--reboot-at", type=_reboot, action="append", default=[], metavar="INDEX@SECONDS",
                        help="test hook, repeatable: rover INDEX reboots at simulated time SECONDS, "
                             "armed or not (a power glitch); it comes back disarmed in INITIAL_MODE")


def build(args: argparse.Namespace) -> MavSimServer:
    if not 1 <= args.sysid_base <= 256 - args.vehicles:
        raise ValueError("system ids must stay within 1..255")
    swarm = MavSwarm(args.vehicles, sysid_base=args.sysid_base, poses=parse_poses(args.poses, args.vehicles),
                     eta=args.eta, steering_limit=args.steering_limit, phi_max=args.phi_max,
                     v_turn_min=args.v_turn_min, physics_hz=args.physics_hz, telemetry_hz=args.telemetry_hz,
                     origin=args.origin, lateral=args.lateral, params=dict(args.param))
    for i, t in args.reboot_at:
        swarm.schedule_reboot(i, t)
    return MavSimServer(swarm, transport=args.transport, host=args.host, base_port=args.base_port,
                        port_step=args.port_step, signing_key=mv.parse_key(args.signing_key),
                        speedup=args.speedup, link_delay_s=args.link_delay_ms * 1e-3)


def run(args: argparse.Namespace) -> int:
    """Run until SIGINT/SIGTERM; prints one JSON 'ready' line (the links) on stdout."""
    try:
        server = build(args)
    except (ValueError, OSError) as exc:
        print(f"mavsim: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:  # Ctrl-C while binding the links: nothing started, nothing to say
        return EXIT_INTERRUPTED

    def on_signal(signum: int, frame: Any) -> None:
        server.stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    cpu0, wall0 = time.process_time(), time.monotonic()
    try:
        server.run(lambda: print(json.dumps(ready_info(args, server)), flush=True))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if server.ready_sent:
            print(stopped_line(server, time.process_time() - cpu0, time.monotonic() - wall0),
                  file=sys.stderr, flush=True)
        server.close()
    return EXIT_OK if server.ready_sent else EXIT_INTERRUPTED


def ready_info(args: argparse.Namespace, server: MavSimServer) -> dict[str, Any]:
    """The 'ready' line: transport, speed-up, signing and every rover's link."""
    return {"event": "ready", "transport": args.transport, "speedup": args.speedup,
            "signing": args.signing_key is not None, "link_delay_ms": args.link_delay_ms,
            "vehicles": [{"index": l.index, "sysid": l.sysid, "url": l.url, "port": l.port,
                          "client_url": l.client_url()} for l in server.links]}


def stopped_line(server: MavSimServer, cpu_s: float, wall_s: float) -> str:
    rejected = sum(l.rejected for l in server.links)
    received = sum(l.received for l in server.links)
    return (f"mavsim: stopped after {wall_s:.1f} s wall, {server.swarm.t:.1f} s simulated, "
            f"cpu {100.0 * cpu_s / max(wall_s, 1e-9):.1f}%, {received} messages received, "
            f"{rejected} rejected (signature), {server.swarm.bad_values} with NaN/inf fields, "
            f"{server.errors} handling errors, {int(server.swarm.reboots.sum())} reboots")


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineParser(prog="lbcs mavsim", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    try:
        return run(parser.parse_args(argv))
    except KeyboardInterrupt:  # between binding the links and taking over SIGINT
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
