"""``lbcs foxglove``: the running system, live in Foxglove (the Foxglove WebSocket protocol).

    lbcs foxglove [--bind [HOST:]PORT] [--scene-hz HZ] [--max-hz HZ] [--vehicle-hz HZ] [Zenoh options]

A node like any other (liveliness token, health once a second, orderly stop on SIGINT/SIGTERM):
it subscribes to every key of its prefix and serves them with the Foxglove SDK's WebSocket
server (docs/foxglove.md): each key as a channel of typed JSON with its JSON Schema, the
per-vehicle poses and commands split out of the batches, ``/scene`` (``foxglove.SceneUpdate``)
and the ``/plot/*`` channels. In Foxglove: "Open connection", ``ws://HOST:PORT``, then import
``deploy/foxglove/lbcs-layout.json``.

It never slows the control path: it is its own process at a lower CPU priority (``--nice``);
Zenoh delivers into a bounded ring that drops its oldest samples when this node falls behind
(no Python on Zenoh's receive path, so a publisher never waits for it); the bridge keeps only
the latest message per key and sends each at a bounded rate; the SDK keeps a bounded backlog
per client and drops its oldest messages for a slow client.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

from services.core.args import finite, integer

DEFAULT_BIND = "127.0.0.1:8765"
RING_CAPACITY = 4096  # samples Zenoh holds for this node; the oldest go when it is full
ADD_ARGUMENTS_TAKES_NAME = False


def parse_bind(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); host defaults to loopback. ValueError naming the value."""
    host, sep, port_text = text.rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{text!r}: the port must be a number ([HOST:]PORT, e.g. 8765 or 0.0.0.0:8765)") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{text!r}: port {port} is outside 0..65535")
    if not host:
        raise ValueError(f"{text!r}: empty host ([HOST:]PORT)")
    return host, port


def _bind_arg(text: str) -> tuple[str, int]:
    try:
        return parse_bind(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_rate_arg = finite(0.0, 10_000.0, lo_open=True)  # Hz


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.core.service import add_common_args

    parser.add_argument("--bind", type=_bind_arg, default=parse_bind(DEFAULT_BIND), metavar="[HOST:]PORT",
                        help=f"where Foxglove connects (default {DEFAULT_BIND}; port 0: any free port, "
                             "printed; 0.0.0.0:PORT serves other machines). --listen is Zenoh's")
    parser.add_argument("--scene-hz", type=_rate_arg, default=20.0, metavar="HZ",
                        help="/scene updates per wall second (default 20)")
    parser.add_argument("--max-hz", type=_rate_arg, default=50.0, metavar="HZ",
                        help="at most this many messages per wall second on each channel; the latest is "
                             "sent, older ones between are dropped (default 50; a recording keeps all)")
    parser.add_argument("--vehicle-hz", type=_rate_arg, default=20.0, metavar="HZ",
                        help="per-vehicle messages split out of the batches, per wall second (default 20)")
    parser.add_argument("--nice", type=integer(0, 19), default=10, metavar="N",
                        help="lower this process's CPU priority by N (default 10: the control path first)")
    add_common_args(parser)


class SdkSink:
    """Channels of the Foxglove SDK on one context (what :class:`LiveBridge` logs into)."""

    def __init__(self, context: Any) -> None:
        self.context = context

    def channel(self, topic: str, schema_name: str, schema: bytes) -> Any:
        import foxglove

        return foxglove.Channel(topic, schema=foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema),
                                message_encoding="json", context=self.context)


def run(args: argparse.Namespace) -> int:
    try:
        import foxglove
    except ImportError as exc:
        print(f"lbcs foxglove: the Foxglove SDK is not installed ({exc}); pip install foxglove-sdk", file=sys.stderr)
        return 2
    from services.core.service import EXIT_OK, EXIT_USAGE, Service, ServiceOptions
    from services.nodes.foxglove.subprotocol import SubprotocolPort

    if args.nice:
        try:
            os.nice(args.nice)
        except OSError:
            pass  # not allowed here: run at the usual priority
    host, port = args.bind
    context = foxglove.Context()
    server = foxglove.start_server(name="lbcs-swarm", host="127.0.0.1", port=0, context=context)
    try:
        public = SubprotocolPort(host, port, server.port)
    except OSError as exc:
        server.stop()
        print(f"error: lbcs foxglove: cannot listen on {host}:{port}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        code = EXIT_OK
        with Service("foxglove", ServiceOptions.from_args(args)) as svc:
            code = _serve(svc, server, public, context, args)
    finally:
        public.close()
        server.stop()
    return code


def _serve(svc: Any, server: Any, public: Any, context: Any, args: argparse.Namespace) -> int:
    import zenoh

    from services.core.service import EXIT_OK
    from services.nodes.foxglove.bridge import LiveBridge

    shown: list[tuple[Any, Any]] = []

    def mission_status(obj: dict[str, Any]) -> None:
        now = (obj.get("state"), obj.get("reason"))
        if not shown or shown[-1] != now:  # only changes: the app keeps the last one shown
            shown.append(now)
            _publish_status(server, obj)

    bridge = LiveBridge(svc.keys, SdkSink(context), svc.rejects, scene_hz=args.scene_hz, max_hz=args.max_hz,
                        vehicle_hz=args.vehicle_hz, on_mission_status=mission_status)
    sub = svc.session.declare_subscriber(svc.keys.everything, zenoh.handlers.RingChannel(RING_CAPACITY))
    svc.on_close(sub.undeclare)
    _query_mission(svc, bridge)
    url = f"ws://{public.host}:{public.port}"
    print(f"lbcs foxglove: serving {svc.keys.prefix} on {url} (Foxglove: Open connection -> {url}; "
          f"layout deploy/foxglove/lbcs-layout.json)", flush=True)
    svc.log.info("foxglove websocket on %s (sdk on 127.0.0.1:%d)", url, server.port)
    svc.running()
    put = zenoh.SampleKind.PUT
    tick_s = min(0.005, 0.5 / args.max_hz, 0.5 / args.scene_hz)  # wake-ups well inside every period
    last_health = time.monotonic()
    while not svc.stop.is_set():
        now = time.time_ns()
        for _ in range(RING_CAPACITY):
            sample = sub.try_recv()
            if sample is None:
                break
            if sample.kind == put:
                svc.received += 1
                bridge.offer(str(sample.key_expr), sample.payload.to_bytes(), now)
        bridge.pump(now)
        if time.monotonic() - last_health >= 1.0:
            last_health = time.monotonic()
            st = bridge.stats
            svc.detail = (f"{url} clients {public.clients}, channels {len(bridge._channels)}, sent {st.sent}, "
                          f"scenes {st.scenes}, coalesced {st.coalesced}")
        svc.stop.wait(tick_s)
    return EXIT_OK


def _publish_status(server: Any, obj: dict[str, Any]) -> None:
    """The mission's state as a Foxglove status message (the app's problems list)."""
    from foxglove import StatusLevel

    state, reason = obj.get("state"), obj.get("reason") or ""
    level = StatusLevel.Info if state in ("running", "succeeded") else StatusLevel.Error
    try:
        server.publish_status(f"mission {state}{': ' + reason if reason else ''}", level, "mission")
    except Exception:  # a viewer's nicety: never a reason to stop serving
        pass


def _query_mission(svc: Any, bridge: Any) -> None:
    """The Mission (scenario) at start, for a viewer that joins a running system."""
    try:
        for reply in svc.session.get(svc.keys.mission, timeout=2.0):
            if reply.ok is not None:
                bridge.offer(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), time.time_ns())
                return
    except Exception as exc:
        svc.log.debug("mission query failed: %s", exc)

