"""Reading bus recordings, including cut (never finished) and damaged ones.

:func:`iter_records` yields every intact message of a file in log-time order, as MCAP
records, with a :class:`ReadStats` saying what could not be read:

* a finished file (summary present) is read chunk by chunk from its chunk index; a chunk that
  fails to decompress or fails its CRC is skipped and its messages (counted from its message
  index) reported as lost; the other chunks are read as usual.
* a file that was never finished (recorder killed, disk full) or whose summary is damaged is
  read front to back: every complete chunk is kept, a damaged chunk is skipped, and the read
  stops at the first record that cannot be parsed (the cut), which is reported with the
  number of bytes after it.

:func:`read_messages` gives :class:`RecordedMessage` objects whose ``payload`` is always the
wire form (msgpack) for a bus channel, whether it was stored as JSON or as raw msgpack, and
warns (``UserWarning``, one line) when anything was lost. ``lbcs recover`` rewrites the intact
part as a finished, indexed file.
"""

from __future__ import annotations

import heapq
import io
import logging
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator, Sequence

from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, ChunkIndex, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from interfaces.recording.keymatch import matcher
from interfaces.recording.writer import JSON_ENCODING, MSG_ENCODING, WIRE_META
from interfaces.recording.wire_json import to_wire

LOG = logging.getLogger("lbcs.recording")
MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(Exception):
    """A recording cannot be read (missing, not MCAP, or too damaged); the message says why."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    key: str  # the Zenoh key (the MCAP topic)
    payload: bytes  # bus channels: the wire bytes (msgpack); derived channels: the stored JSON
    log_time_ns: int
    publish_time_ns: int
    type_name: str | None  # schema name (message type), None when recorded without a schema
    encoding: str  # MCAP message encoding as stored: "json" or "msgpack"


@dataclass
class ReadStats:
    """What a read found: ``finished`` (summary usable), chunks read / damaged, messages lost."""

    finished: bool = True
    chunks: int = 0
    damaged_chunks: int = 0
    lost_messages: int | None = 0  # None: unknown (a damaged chunk whose index is damaged too)
    cut: str | None = None  # why a front-to-back read stopped early
    bytes_after_cut: int = 0
    messages: int = 0
    unconvertible: int = 0
    lost_ranges: list[tuple[int, int]] = field(default_factory=list)  # log-time spans of damaged chunks

    @property
    def lost_from_ns(self) -> int | None:
        """The earliest log time whose messages may be missing (None: nothing lost before the end)."""
        return min((a for a, _ in self.lost_ranges), default=None)

    @property
    def intact(self) -> bool:
        return self.finished and not self.damaged_chunks and not self.unconvertible and (
            self.cut is None or not self.bytes_after_cut)

    def describe(self, path: str | Path) -> str:
        """One line saying what was lost (empty when nothing was)."""
        if self.intact:
            return ""
        parts = []
        if not self.finished:
            parts.append("recording is truncated or was not finished (recorder killed?): no usable index")
        if self.damaged_chunks:
            lost = "an unknown number of" if self.lost_messages is None else f"{self.lost_messages}"
            parts.append(f"{self.damaged_chunks} of {self.chunks} chunks damaged, {lost} messages lost")
        if self.cut is not None and (self.finished or self.bytes_after_cut):
            parts.append(f"read stopped at an incomplete or damaged record ({self.cut}), "
                         f"{self.bytes_after_cut} bytes after it unread")
        if self.unconvertible:
            parts.append(f"{self.unconvertible} stored messages could not be converted to the wire form")
        return f"{path}: " + "; ".join(parts) + f"; recovered {self.messages} messages"


def check_file(path: Path) -> None:
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if not path.is_file():
        raise RecordingError(f"{path}: not a regular file")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if len(head) == 0:
        raise RecordingError(f"{path}: empty file, not an MCAP recording")
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (bad magic {head[:8]!r})")


def is_bus_channel(ch: Channel) -> bool:
    """A channel of bus messages (msgpack on the wire), as opposed to a derived Foxglove one."""
    return ch.message_encoding == MSG_ENCODING or ch.metadata.get(WIRE_META) == MSG_ENCODING


Record = tuple[Schema | None, Channel, Message]
ChannelFilter = Callable[[Channel], bool]


def iter_records(path: str | Path, want: ChannelFilter | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, stats: ReadStats | None = None) -> Iterator[Record]:
    """Every intact message (schema, channel, message) of the file in log-time order."""
    path = Path(path)
    check_file(path)
    stats = stats if stats is not None else ReadStats()
    keep = want or (lambda ch: True)
    with open(path, "rb") as f:
        summary = None
        try:
            summary = make_reader(f).get_summary()
        except Exception:
            summary = None
        if summary is not None and summary.chunk_indexes is not None and (
                summary.chunk_indexes or not summary.statistics or summary.statistics.message_count == 0):
            yield from _indexed(f, summary, keep, start_ns, end_ns, stats)
            return
        stats.finished = False
        f.seek(0)
        yield from _streamed(f, path, keep, start_ns, end_ns, stats)


def _in_range(t: int, start_ns: int | None, end_ns: int | None) -> bool:
    return (start_ns is None or t >= start_ns) and (end_ns is None or t < end_ns)


def _chunk_records(f: BinaryIO, ci: ChunkIndex) -> list[Any]:
    f.seek(ci.chunk_start_offset)
    data = f.read(ci.chunk_length)
    rec = next(iter(StreamReader(io.BytesIO(data), skip_magic=True, emit_chunks=True).records))
    if not isinstance(rec, Chunk):
        raise ValueError("no chunk at the indexed offset")
    return breakup_chunk(rec, validate_crc=True)


def _indexed_count(f: BinaryIO, ci: ChunkIndex) -> int | None:
    """Messages in a chunk, from its message index records (None if they cannot be read)."""
    if not ci.message_index_offsets:
        return None
    try:
        start = min(ci.message_index_offsets.values())
        f.seek(start)
        data = f.read(ci.message_index_length)
        n = 0
        try:
            for r in StreamReader(io.BytesIO(data), skip_magic=True).records:
                if isinstance(r, MessageIndex):
                    n += len(r.records)
        except EndOfFile:
            pass
        return n
    except Exception:
        return None


def _indexed(f: BinaryIO, summary: Any, keep: ChannelFilter, start_ns: int | None, end_ns: int | None,
             stats: ReadStats) -> Iterator[Record]:
    schemas, channels = summary.schemas, summary.channels
    wanted = {cid for cid, ch in channels.items() if keep(ch)}
    cis = sorted(summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
    stats.chunks = len(cis)
    todo = [ci for ci in cis
            if (not ci.message_index_offsets or wanted & set(ci.message_index_offsets))
            and (end_ns is None or ci.message_start_time < end_ns)
            and (start_ns is None or ci.message_end_time >= start_ns)]
    heap: list[tuple[int, int, Any]] = []
    order = 0
    i = 0
    while i < len(todo) or heap:
        while i < len(todo) and (not heap or todo[i].message_start_time <= heap[0][0]):
            ci = todo[i]
            i += 1
            try:
                records = _chunk_records(f, ci)
            except Exception:
                stats.damaged_chunks += 1
                stats.lost_ranges.append((ci.message_start_time, ci.message_end_time))
                n = _indexed_count(f, ci)
                stats.lost_messages = None if n is None or stats.lost_messages is None else stats.lost_messages + n
                continue
            for r in records:
                if isinstance(r, Message) and r.channel_id in wanted and _in_range(r.log_time, start_ns, end_ns):
                    heapq.heappush(heap, (r.log_time, order, r))
                    order += 1
        if heap:
            _, _, msg = heapq.heappop(heap)
            ch = channels[msg.channel_id]
            stats.messages += 1
            yield schemas.get(ch.schema_id), ch, msg


def _streamed(f: BinaryIO, path: Path, keep: ChannelFilter, start_ns: int | None, end_ns: int | None,
              stats: ReadStats) -> Iterator[Record]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out: list[tuple[int, int, Message]] = []
    size = os.fstat(f.fileno()).st_size
    good_end = 0

    def take(r: Any) -> None:
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            channels[r.id] = r
        elif isinstance(r, Message):
            ch = channels.get(r.channel_id)
            if ch is not None and keep(ch) and _in_range(r.log_time, start_ns, end_ns):
                out.append((r.log_time, len(out), r))

    try:
        for rec in StreamReader(f, skip_magic=False, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                stats.chunks += 1
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception:
                    stats.damaged_chunks += 1
                    stats.lost_messages = None
                    stats.lost_ranges.append((rec.message_start_time, rec.message_end_time))
                    inner = []
                for r in inner:
                    take(r)
            else:
                take(rec)
            good_end = f.tell()
    except Exception as exc:  # the end of a file cut mid-record: keep what came before
        stats.cut = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        stats.bytes_after_cut = max(size - good_end, 0)
    if not channels:
        raise RecordingError(f"{path}: MCAP file holds no readable channels (cut or damaged before any data)")
    out.sort(key=lambda x: (x[0], x[1]))
    for _, _, msg in out:
        ch = channels[msg.channel_id]
        stats.messages += 1
        yield schemas.get(ch.schema_id), ch, msg


def _recorded(schema: Schema | None, ch: Channel, msg: Message, bus: bool) -> RecordedMessage:
    data = bytes(msg.data)
    if bus and ch.message_encoding == JSON_ENCODING:
        data = to_wire(data)
    name = schema.name if schema is not None and schema.id != 0 else None
    if bus and ch.metadata.get("lbcs.type") == "":  # a key of no known type (an open schema at most)
        name = None
    return RecordedMessage(ch.topic, data, msg.log_time, msg.publish_time, name, ch.message_encoding)


def read_messages(path: str | Path, keys: str | Sequence[str] | None = None, start_ns: int | None = None,
                  end_ns: int | None = None, *, include_derived: bool = False,
                  stats: ReadStats | None = None) -> Iterator[RecordedMessage]:
    """The recorded messages in log-time order; ``keys``: key expression(s) to keep.

    ``start_ns``/``end_ns`` bound log_time (inclusive start, exclusive end, absolute ns). The
    derived Foxglove channels are skipped unless ``include_derived``. Bus payloads come back
    in their wire form (msgpack). The intact part of a cut or damaged file is returned and a
    one-line ``UserWarning`` says what was lost (also in ``stats`` if given). A file that is
    not MCAP raises :class:`RecordingError`.
    """
    match = matcher(keys)
    stats = stats if stats is not None else ReadStats()

    def want(ch: Channel) -> bool:
        if not include_derived and not is_bus_channel(ch):
            return False
        return match is None or match(ch.topic)

    for schema, ch, msg in iter_records(path, want, start_ns, end_ns, stats):
        bus = is_bus_channel(ch)
        try:
            yield _recorded(schema, ch, msg, bus)
        except (ValueError, TypeError):
            stats.unconvertible += 1
    if not stats.intact:
        warnings.warn(stats.describe(path), UserWarning, stacklevel=2)


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every metadata record by name (the last one wins); works on unfinished files too."""
    path = Path(path)
    check_file(path)
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            for md in reader.iter_metadata():
                out[md.name] = dict(md.metadata)
            return out
        except Exception:
            f.seek(0)
        try:
            for rec in StreamReader(f, emit_chunks=True).records:
                if isinstance(rec, Metadata):
                    out[rec.name] = dict(rec.metadata)
        except Exception as exc:  # a cut or damaged file: the records before the damage count
            LOG.debug("%s: metadata read stopped at a damaged record (%d read): %r", path, len(out), exc)
    return out


def is_finished(path: str | Path) -> bool:
    """True when the file has a valid summary (make_reader works and the footer is present)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:
        return False


def channel_list(path: str | Path) -> list[Any]:
    """The channels of a recording (from the summary, else by reading it)."""
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
            if summary is not None:
                return list(summary.channels.values())
        except Exception as exc:  # no usable summary: read the channels from the records instead
            LOG.debug("%s: no usable summary (%r): reading the channels front to back", path, exc)
    seen: dict[int, Channel] = {}
    for _, ch, _ in iter_records(path):
        seen.setdefault(ch.id, ch)
    return list(seen.values())
