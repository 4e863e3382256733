"""``lbcs record``: record the bus into an MCAP file.

    lbcs record [--out FILE] [--keys EXPR ...] [--scenario-meta SCENARIO.toml] [--compression zstd|lz4]
                [--encoding json|msgpack] [Zenoh options]

Each raw Zenoh subscriber delivers into a FIFO channel (filled by Zenoh's receive thread without
Python, so the socket is drained at full speed even while Python is busy); one reader thread per
subscriber takes ``(key, payload bytes, receive ns)`` from it onto an unbounded queue, and one
writer thread drains that into :class:`interfaces.recording.McapRecorder` (one channel per key,
see ``docs/recording.md``). Nothing on the receive path waits for the file. The recorder
answers ``lbcs replay``'s end-of-replay sync query from Zenoh's receive thread: every sample
that came before the query is then in a FIFO, and is recorded (at stop the FIFOs are drained
after the subscribers are undeclared).
At start the recorder also queries the mission queryable, so a recording started after the
mission still holds the Mission. SIGINT/SIGTERM drain the queue, finish the file (summary,
indexes) and exit 0; the received and written counts are printed at the end.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from services.core.args import UsageError, integer, key_expression
from services.core.exit_codes import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from services.core.timing import RateMeter
LOG = logging.getLogger("lbcs.recorder")  # the Service's logger: same name
FIFO_CAPACITY = 200_000  # samples held per subscriber before Zenoh's receive thread waits (back-pressure)


@dataclass(frozen=True)
class RecorderOptions:
    """``lbcs record``'s options, built once from the command line."""

    out: Path
    keys: tuple[str, ...] | None = None  # None: the prefix's every key
    scenario_meta: str | None = None
    compression: str = "zstd"
    encoding: str = "json"
    chunk_kib: int = 256
    foxglove: bool = True
    mission_query: bool = True

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "RecorderOptions":
        return cls(out=args.out or Path(time.strftime("lbcs-%Y%m%d-%H%M%S.mcap")),
                   keys=tuple(args.keys) if args.keys else None, scenario_meta=args.scenario_meta,
                   compression=args.compression, encoding=args.encoding, chunk_kib=args.chunk_kib,
                   foxglove=not args.no_foxglove, mission_query=not args.no_mission_query)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from services.core.service import add_common_args

    parser.add_argument("--out", type=Path, default=None, metavar="FILE",
                        help="output file (default lbcs-YYYYmmdd-HHMMSS.mcap)")
    parser.add_argument("--keys", action="append", default=None, metavar="EXPR", type=key_expression,
                        help="key expression to record (repeatable; default {prefix}/**)")
    parser.add_argument("--scenario-meta", default=None, metavar="SCENARIO",
                        help="scenario TOML file to store in the recording's metadata")
    parser.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    parser.add_argument("--encoding", choices=["json", "msgpack"], default="json",
                        help="how bus messages are stored: json (default; Foxglove shows and plots every "
                             "channel, converted back to the exact msgpack bytes on replay) or msgpack (raw bytes)")
    parser.add_argument("--chunk-kib", type=integer(1, 1 << 20), default=256,
                        help="chunk size, KiB (default 256)")
    parser.add_argument("--no-foxglove", action="store_true",
                        help="do not write the derived /scene and /plot/* JSON channels")
    parser.add_argument("--no-mission-query", action="store_true",
                        help="do not query the mission queryable at start")
    add_common_args(parser)


class WriterThread:
    """Drains a deque into the recorder; the Zenoh callback only appends (never blocks)."""

    def __init__(self, recorder) -> None:
        self.recorder = recorder
        self.queue: collections.deque = collections.deque()
        self.written = 0
        self.errors = 0
        self.high_water = 0
        self._wake = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="recorder-writer", daemon=True)
        self._thread.start()

    def push(self, key: str, payload: bytes, rx_ns: int) -> None:
        self.queue.append((key, payload, rx_ns))  # deque.append is atomic: no lock needed
        if not self._wake.is_set():
            self._wake.set()

    def _loop(self) -> None:
        q, rec = self.queue, self.recorder
        while True:
            self._wake.wait(0.2)
            self._wake.clear()
            depth = len(q)
            if depth > self.high_water:
                self.high_water = depth
            while q:
                key, payload, rx_ns = q.popleft()
                try:
                    rec.write(key, payload, rx_ns)
                    self.written += 1
                except Exception as exc:  # one message lost, counted; the writer goes on
                    self.errors += 1
                    if self.errors == 1 or self.errors % 1000 == 0:
                        LOG.error("write error %d (message on %s lost): %r", self.errors, key, exc,
                                  exc_info=self.errors == 1)
            rec.maybe_flush()
            if self._done.is_set() and not q:
                return

    def stop(self, timeout_s: float = 30.0) -> None:
        self._done.set()
        self._wake.set()
        self._thread.join(timeout_s)


def run(args: argparse.Namespace) -> int:
    from interfaces.recording import McapRecorder
    from interfaces.scenario import ScenarioError, load_scenario, scenario_to_dict
    from interfaces.session import keys_from_args

    from services.core.service import Service, ServiceOptions

    options = RecorderOptions.from_args(args)
    out = options.out
    scenario = None
    if options.scenario_meta:
        try:
            scenario = scenario_to_dict(load_scenario(options.scenario_meta))
        except ScenarioError as exc:
            raise UsageError("--scenario-meta", str(exc)) from None
    from services.core.out_paths import check_outputs

    if not check_outputs("record", (out, "--out", False)):
        return EXIT_USAGE
    keys = keys_from_args(args)
    exprs = list(options.keys or [keys.everything])
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        recorder = McapRecorder(out, prefix=keys.prefix, scenario=scenario, compression=options.compression,
                                chunk_size=options.chunk_kib * 1024, foxglove=options.foxglove,
                                encoding=options.encoding,
                                metadata={"keys": json.dumps(exprs)})
    except OSError as exc:
        raise UsageError("--out", f"cannot write {out}: {exc.strerror or exc}") from None
    writer = WriterThread(recorder)
    counts_lock = threading.Lock()
    received = [0]
    subs: list = []
    readers: list[threading.Thread] = []
    closed = threading.Event()

    def finish() -> None:
        # Stop the inputs first, drain the FIFOs and the queue, then finish the file.
        for sub in subs:
            try:
                sub.undeclare()
            except Exception as exc:  # the session may be closing already: its readers end anyway
                LOG.warning("cannot undeclare a subscriber at stop: %r", exc)
        for t in readers:
            t.join(30.0)
        with counts_lock:
            closed.set()
        writer.stop()
        recorder.close()

    with Service("recorder", ServiceOptions.from_args(args)) as svc:
        svc.on_stop(finish)
        import zenoh

        push, now = writer.push, time.time_ns
        put_kind = zenoh.SampleKind.PUT

        def drain(fifo) -> None:
            """Take every sample of one subscriber's FIFO until it is undeclared and empty."""
            while True:
                try:
                    sample = fifo.recv()
                except zenoh.ZError:  # "channel is empty and closed": undeclared and drained
                    return
                except Exception as exc:  # not the end of the channel: say so, this reader stops
                    LOG.error("a subscriber's reader stopped: %r", exc, exc_info=True)
                    return
                rx = now()
                if sample.kind != put_kind:
                    continue
                with counts_lock:  # the readers of several subscribers run concurrently
                    received[0] += 1
                    push(str(sample.key_expr), sample.payload.to_bytes(), rx)

        for expr in exprs:
            sub = svc.session.declare_subscriber(expr, zenoh.handlers.FifoChannel(FIFO_CAPACITY))
            svc.announce("sub", expr)
            subs.append(sub)
            readers.append(threading.Thread(target=drain, args=(sub.handler,), name="recorder-reader", daemon=True))
            readers[-1].start()
        from services.nodes.replay import declare_sync_queryable

        sync = declare_sync_queryable(svc.session, keys.prefix, "recorder", lambda: f"received {received[0]}")
        subs.append(sync)  # undeclared with the subscribers
        if options.mission_query and any(_covers(e, keys.mission) for e in exprs):
            threading.Thread(target=_query_mission, args=(svc, push, received, counts_lock, closed),
                             daemon=True).start()
        svc.running()
        svc.log.info("recording %s into %s", ", ".join(exprs), out)
        meter = RateMeter()
        while not svc.stop.wait(1.0):
            svc.beat()
            n = received[0]
            rate = meter.update(n)
            svc.rate_hz = svc.rate_hz if rate is None else rate
            svc.received = n
            svc.detail = f"written {writer.written}, queue {len(writer.queue)}"
    # Service.__exit__ ran finish(): the queue is drained and the file finished.
    n_rx = received[0]
    text = (f"recorded {writer.written} of {n_rx} messages received into {out} "
            f"(lost {n_rx - writer.written}, write errors {writer.errors}, max queue {writer.high_water})")
    svc.log.info("%s", text)
    print(text, file=sys.stderr)
    return EXIT_OK if writer.written == n_rx else EXIT_FAILED


def _covers(expr: str, key: str) -> bool:
    from interfaces.recording import key_matches

    return key_matches(expr, key)


def _query_mission(svc, push, received, lock, closed) -> None:
    try:
        for reply in svc.session.get(svc.keys.mission, timeout=2.0):
            if reply.ok is not None:
                rx = time.time_ns()
                with lock:
                    if closed.is_set():
                        return
                    received[0] += 1
                    push(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), rx)
                return
    except Exception as exc:
        svc.log.debug("mission query failed: %s", exc)
