"""``lbcs info FILE``: what a recording holds (like ``mcap info`` / ``ros2 bag info``).

    lbcs info FILE [--json]

Prints the file's state (finished, cut, damaged), its time range and duration, message and
chunk counts, the metadata records, and one line per channel: topic, message type (schema
name), stored encoding, message count and mean rate over the recording. For a finished file
the figures come from its summary; otherwise the intact part is read through.

Exit codes: 0 ok, 2 bad input (one line, no traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from services.core.exit_codes import EXIT_OK, EXIT_USAGE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="MCAP recording")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.epilog = "examples:  lbcs info session.mcap   |   lbcs info session.mcap --json"


def recording_info(path: str | Path) -> dict[str, Any]:
    """Channels (topic, type, encoding, count, rate), time range, counts, metadata of a recording."""
    from mcap.reader import make_reader

    from interfaces.recording.reader import ReadStats, check_file, iter_records, read_metadata

    path = Path(path)
    check_file(path)
    summary = None
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception:
            summary = None
    stats = ReadStats()
    chans: dict[int, dict[str, Any]] = {}
    start: int | None
    end: int | None
    if summary is not None and summary.statistics is not None:
        st = summary.statistics
        start, end, total, chunks = st.message_start_time, st.message_end_time, st.message_count, st.chunk_count
        for cid, ch in summary.channels.items():
            schema = summary.schemas.get(ch.schema_id)
            chans[cid] = {"topic": ch.topic, "type": schema.name if schema else None,
                          "encoding": ch.message_encoding, "count": st.channel_message_counts.get(cid, 0)}
        state = "finished"
    else:
        start = end = None
        total = 0
        for schema, ch, msg in iter_records(path, stats=stats):
            c = chans.setdefault(ch.id, {"topic": ch.topic, "type": schema.name if schema else None,
                                         "encoding": ch.message_encoding, "count": 0})
            c["count"] += 1
            total += 1
            start = msg.log_time if start is None else min(start, msg.log_time)
            end = msg.log_time if end is None else max(end, msg.log_time)
        chunks = stats.chunks
        state = "not finished (cut or recorder killed): " + (stats.describe(path) or "nothing lost")
    duration = 0.0 if start is None or end is None else (end - start) * 1e-9
    channels = sorted(chans.values(), key=lambda c: c["topic"])
    for c in channels:
        c["rate_hz"] = c["count"] / duration if duration > 0 else None
    meta = read_metadata(path)
    return {"file": str(path), "bytes": path.stat().st_size, "state": state, "messages": total, "chunks": chunks,
            "start_ns": start, "end_ns": end, "duration_s": duration, "channels": channels,
            "metadata": meta}


def format_info(info: dict[str, Any]) -> str:
    from datetime import datetime, timezone

    def when(ns: int | None) -> str:
        if ns is None:
            return "-"
        return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).isoformat(timespec="milliseconds") + f" ({ns})"

    lines = [f"file:      {info['file']} ({info['bytes']:,} bytes, {info['state']})",
             f"messages:  {info['messages']:,} in {info['chunks']} chunks on {len(info['channels'])} channels",
             f"start:     {when(info['start_ns'])}", f"end:       {when(info['end_ns'])}",
             f"duration:  {info['duration_s']:.3f} s", "channels:"]
    width = max((len(c["topic"]) for c in info["channels"]), default=10)
    for c in info["channels"]:
        rate = "-" if c["rate_hz"] is None else f"{c['rate_hz']:.2f} Hz"
        lines.append(f"  {c['topic']:<{width}}  {c['count']:>9,} msgs  {rate:>11}  {c['encoding']:<7}  {c['type'] or '(no schema)'}")
    lines.append("metadata:")
    for name, md in info["metadata"].items():
        items = ", ".join(f"{k}={v if len(v) <= 60 else v[:57] + '...'}" for k, v in md.items())
        lines.append(f"  {name}: {items}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from interfaces.recording.reader import RecordingError

    try:
        info = recording_info(args.file)
    except RecordingError as exc:
        print(f"lbcs info: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"lbcs info: error: {args.file}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(info, indent=1) if args.json else format_info(info))
    return EXIT_OK
