"""``lbcs recover IN OUT``: rewrite the intact part of a cut or damaged recording as a finished file.

    lbcs recover IN OUT [--compression zstd|lz4|none]

Like ``mcap recover``: every message that can still be read from IN (every complete chunk
of a file cut by kill -9 or a full disk; every chunk but the damaged ones of a finished
file) is written to OUT, a finished and indexed MCAP file, with the same schemas, channels,
message bytes, log and publish times and sequence numbers, and IN's metadata records; a
metadata record ``lbcs.recovered`` says from where and what was lost. IN is never modified.

Exit codes: 0 written (also when IN was intact), 2 bad input (one line, no traceback).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from services.core.exit_codes import EXIT_OK, EXIT_USAGE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="IN", help="MCAP recording, cut or damaged")
    parser.add_argument("output", metavar="OUT", help="new MCAP file to write (must not be IN)")
    parser.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd",
                        help="compression of OUT's chunks (default zstd)")
    parser.epilog = "example:  lbcs recover cut.mcap whole.mcap"


def recover(src: str | Path, dst: str | Path, compression: str = "zstd") -> dict[str, Any]:
    """Copy every intact message of ``src`` into a finished file ``dst``; returns the figures."""
    from mcap.writer import Writer

    from interfaces.recording.reader import ReadStats, iter_records, read_metadata
    from interfaces.recording.writer import COMPRESSIONS, PROFILE
    from interfaces.version import software_version

    src, dst = Path(src), Path(dst)
    meta = read_metadata(src)
    stats = ReadStats()
    with open(dst, "wb") as f:
        w = Writer(f, compression=COMPRESSIONS[compression])
        w.start(profile=PROFILE, library=f"lbcs-swarm {software_version()} / lbcs recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        n = 0
        for schema, ch, msg in iter_records(src, stats=stats):
            cid = channel_ids.get(ch.id)
            if cid is None:
                sid = 0
                if schema is not None and schema.id != 0:
                    sid = schema_ids.get(schema.id, 0)
                    if sid == 0:
                        sid = schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                cid = channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
            w.add_message(cid, msg.log_time, bytes(msg.data), msg.publish_time, msg.sequence)
            n += 1
        for name, md in meta.items():
            w.add_metadata(name, md)
        lost = "unknown" if stats.lost_messages is None else str(stats.lost_messages)
        w.add_metadata("lbcs.recovered", {
            "source": str(src), "messages": str(n), "source_finished": str(stats.finished).lower(),
            "damaged_chunks": str(stats.damaged_chunks), "lost_messages_in_damaged_chunks": lost,
            "bytes_after_cut": str(stats.bytes_after_cut)})
        w.finish()
    return {"messages": n, "channels": len(channel_ids), "finished_before": stats.finished,
            "damaged_chunks": stats.damaged_chunks, "chunks": stats.chunks,
            "lost_messages": stats.lost_messages, "bytes_after_cut": stats.bytes_after_cut,
            "summary": stats.describe(src) or f"{src}: intact"}


def run(args: argparse.Namespace) -> int:
    from interfaces.recording.reader import RecordingError

    src, dst = Path(args.input), Path(args.output)
    try:
        if dst.exists() and src.exists() and dst.resolve() == src.resolve():
            raise RecordingError(f"OUT = {dst} is IN: write the recovered file elsewhere")
        if not dst.parent.is_dir():
            raise RecordingError(f"OUT = {dst}: directory {dst.parent} does not exist")
        res = recover(src, dst, args.compression)
    except RecordingError as exc:
        print(f"lbcs recover: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"lbcs recover: error: {exc.filename or dst}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"{res['summary']}")
    print(f"wrote {res['messages']} messages on {res['channels']} channels into {dst} (finished, indexed)")
    return EXIT_OK
