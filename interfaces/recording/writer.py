"""The MCAP writer of bus recordings: one channel per Zenoh key, typed messages as JSON.

Layout (documented in ``docs/recording.md``):

* one channel per Zenoh key, topic = the key itself (``lbcs/default/plant/ugv0/pose`` ...).
  With ``encoding="json"`` (the default) a message is stored as JSON (lossless, checked per
  message, see :mod:`interfaces.recording.wire_json`) on a ``json`` channel whose schema is the type's
  JSON Schema (``interfaces/schemas``, schema encoding ``jsonschema``, name = type name, e.g.
  ``Pose``), so Foxglove shows and plots every field. A payload that would not come back
  byte-exact (e.g. NaN, or not msgpack) goes, unchanged, to a sibling ``msgpack`` channel of
  the same topic. The swarm-wide batches are JSON too, their buffers as arrays of numbers.
  Keys of unknown type get a ``json`` channel with the open schema ``lbcs.Untyped`` (an
  object, any properties) when their payload is a msgpack map. Every bus channel
  carries the channel metadata ``lbcs.wire = msgpack`` (its payloads are msgpack on the bus).
  With ``encoding="msgpack"`` every payload is stored as its raw bytes (``msgpack`` channels).
* ``log_time`` = receive time (wall ns), ``publish_time`` = the message's ``stamp_ns`` when it
  is a plausible int64 >= 0, else the receive time.
* derived JSON channels for Foxglove (:mod:`interfaces.recording.foxglove`): ``/scene``
  (``foxglove.SceneUpdate``, official schema), ``/plot/lyapunov``, ``/plot/speeds``, each
  registered with its first message (its schema names the subsystems and vehicles seen).
* every schema keeps to Foxglove's parser rules (:mod:`interfaces.recording.schema_rules`).
* metadata records ``lbcs.recording`` (software version, start time, command line, prefix,
  encoding, scenario if known) and ``lbcs.mission`` (the first Mission seen).

Chunks are small (256 KiB) and flushed at least every second, so a killed recorder loses at
most about a second of data (see :mod:`interfaces.recording.reader` and ``lbcs recover``).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from interfaces.recording.foxglove import FoxgloveDerived
from interfaces.keys import DEFAULT_PREFIX, Keys
from interfaces.schemas import json_schema
from interfaces.version import software_version
from interfaces.recording.wire_json import to_json, unpack

LOG = logging.getLogger("lbcs.recording")
MSG_ENCODING = "msgpack"
JSON_ENCODING = "json"
ENCODINGS = (JSON_ENCODING, MSG_ENCODING)
WIRE_META = "lbcs.wire"
PROFILE = "lbcs"
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_FLUSH_S = 1.0
INT64_MAX = 2**63 - 1
# The schema of a JSON channel whose key has no known type: Foxglove opens no json channel
# without a schema, and an object with open properties is what its parser accepts.
UNTYPED_SCHEMA_NAME = "lbcs.Untyped"
UNTYPED_SCHEMA = {"title": UNTYPED_SCHEMA_NAME, "type": "object", "properties": {},
                  "description": "A msgpack map on a key of no known type, as JSON."}
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _stamp(obj: Any, fallback: int) -> int:
    """The payload's stamp_ns when it is a sane int64 >= 0, else ``fallback``."""
    stamp = obj.get("stamp_ns") if isinstance(obj, dict) else None
    if type(stamp) is int and 0 <= stamp <= INT64_MAX:
        return stamp
    return fallback


class McapRecorder:
    """Thread-safe MCAP writer of bus payloads, one channel per key (see module doc).

    ``write(key, payload, log_time_ns)`` stores one payload (as JSON or as its raw bytes, see
    ``encoding``). Chunks are finalised at ``chunk_size`` bytes and at least every
    ``flush_interval_s`` (checked on each write and by :meth:`maybe_flush`). ``close()``
    finishes the file (summary, indexes); it is idempotent.
    """

    def __init__(self, path: str | Path, *, prefix: str = DEFAULT_PREFIX, scenario: dict[str, Any] | None = None,
                 metadata: dict[str, str] | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = "zstd", flush_interval_s: float = DEFAULT_FLUSH_S,
                 foxglove: bool = True, scene_hz: float = 10.0, encoding: str = JSON_ENCODING) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression {compression!r}: must be one of {', '.join(COMPRESSIONS)}")
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding {encoding!r}: must be one of {', '.join(ENCODINGS)}")
        self.path = Path(path)
        self.keys = Keys(prefix)
        self.encoding = encoding
        self._lock = threading.Lock()
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=COMPRESSIONS[compression])
        self._writer.start(profile=PROFILE, library=f"lbcs-swarm {software_version()} / mcap")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._seq: dict[int, int] = {}
        self._flush_ns = round(flush_interval_s * 1e9)
        self._last_flush = time.monotonic_ns()
        self._closed = False
        self.written = 0
        self.raw_fallbacks = 0  # payloads stored as msgpack in JSON mode (not losslessly JSON)
        self.derived_errors = 0  # bus messages the Foxglove views could not use
        self.metadata_errors = 0  # lbcs.mission records that could not be written
        self._mission_seen = False
        self._derived = FoxgloveDerived(self.keys, scene_hz) if foxglove else None
        meta = {
            "software_version": software_version(),
            "start_time_ns": str(time.time_ns()),
            "start_time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command_line": " ".join(sys.argv),
            "prefix": prefix,
            "encoding": encoding,
            "host": os.uname().nodename if hasattr(os, "uname") else "",
        }
        if scenario is not None:
            meta["scenario"] = json.dumps(scenario)
            if self._derived is not None:
                self._derived.scenario = scenario
        meta.update(metadata or {})
        self._writer.add_metadata("lbcs.recording", {k: str(v) for k, v in meta.items()})
        self._writer.flush()  # type: ignore[no-untyped-call]  # mcap's writer is untyped

    # -- channels ------------------------------------------------------------------------------
    def _channel(self, topic: str, encoding: str, schema_name: str | None, schema: bytes | None,
                 metadata: dict[str, str] | None = None) -> int:
        cid = self._channels.get((topic, encoding))
        if cid is None:
            sid = 0
            if schema_name and schema is not None:
                sid = self._schemas.get(schema_name, 0)
                if sid == 0:
                    sid = self._schemas[schema_name] = self._writer.register_schema(schema_name, "jsonschema", schema)
            cid = self._writer.register_channel(topic, encoding, sid, metadata or {})
            self._channels[(topic, encoding)] = cid
            self._seq[cid] = 0
        return cid

    def _key_channel(self, key: str, encoding: str) -> int:
        cid = self._channels.get((key, encoding))
        if cid is not None:
            return cid
        cls = self.keys.message_type_for_key(key)
        meta = {"lbcs.type": "", WIRE_META: MSG_ENCODING}
        if cls is None and encoding == JSON_ENCODING:
            return self._channel(key, encoding, UNTYPED_SCHEMA_NAME, json.dumps(UNTYPED_SCHEMA).encode(), meta)
        if cls is None:
            return self._channel(key, encoding, None, None, meta)
        meta.update({"lbcs.type": cls.TYPE_NAME, "lbcs.version": str(cls.SCHEMA_VERSION)})
        return self._channel(key, encoding, cls.TYPE_NAME, json.dumps(json_schema(cls)).encode(), meta)

    # -- writing -------------------------------------------------------------------------------
    def write(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """Record one payload received on ``key`` at ``log_time_ns`` (default: now)."""
        log_time_ns = time.time_ns() if log_time_ns is None else int(log_time_ns)
        payload = bytes(payload)
        obj = unpack(payload)
        data, enc = payload, MSG_ENCODING
        if self.encoding == JSON_ENCODING:
            text = to_json(payload, obj) if isinstance(obj, dict) else None
            if text is not None:
                data, enc = text, JSON_ENCODING
        with self._lock:
            if self._closed:
                raise ValueError(f"recording {self.path} is closed")
            if enc != self.encoding:
                self.raw_fallbacks += 1
            self._add(self._key_channel(key, enc), log_time_ns, _stamp(obj, log_time_ns), data)
            self.written += 1
            if key == self.keys.mission and not self._mission_seen:
                self._mission_metadata(obj)
            if self._derived is not None:
                try:
                    extra = self._derived.feed(key, obj, log_time_ns)
                except Exception as exc:  # the derived channels must never cost a recorded message
                    self.derived_errors += 1
                    if self.derived_errors == 1:
                        print(f"lbcs record: Foxglove view skipped a message on {key}: {exc!r}", file=sys.stderr)
                    extra = []
                self._add_derived(extra)
            self._maybe_flush_locked()

    def _add_derived(self, extra: list[tuple[str, int, bytes]]) -> None:
        for topic, t_ns, data in extra:
            cid = self._channels.get((topic, JSON_ENCODING))
            if cid is None and self._derived is not None:
                name, schema = self._derived.schema(topic)
                cid = self._channel(topic, JSON_ENCODING, name, schema)
            if cid is not None:
                self._add(cid, t_ns, t_ns, data)

    def _add(self, cid: int, log_ns: int, pub_ns: int, data: bytes) -> None:
        seq = self._seq[cid]
        self._seq[cid] = (seq + 1) & 0xFFFFFFFF
        self._writer.add_message(channel_id=cid, log_time=log_ns, data=data, publish_time=pub_ns,
                                 sequence=seq)

    def _mission_metadata(self, obj: Any) -> None:
        if not isinstance(obj, dict):
            return
        try:
            self._writer.add_metadata("lbcs.mission", {
                "mission_id": str(obj.get("mission_id", "")), "stamp_ns": str(obj.get("stamp_ns", "")),
                "scenario": json.dumps(obj.get("scenario"))})
            self._mission_seen = True
        except Exception as exc:  # the message itself is recorded; only its metadata copy is lost
            self.metadata_errors += 1
            LOG.warning("%s: the lbcs.mission metadata record was not written (%d so far): %r",
                        self.path, self.metadata_errors, exc)

    def _maybe_flush_locked(self) -> None:
        now = time.monotonic_ns()
        if now - self._last_flush >= self._flush_ns:
            self._writer.flush()  # type: ignore[no-untyped-call]  # mcap's writer is untyped
            self._last_flush = now

    def maybe_flush(self) -> None:
        """Finalise the chunk in progress if the flush interval has passed (call when idle)."""
        with self._lock:
            if not self._closed:
                self._maybe_flush_locked()

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._writer.flush()  # type: ignore[no-untyped-call]  # mcap's writer is untyped
                self._last_flush = time.monotonic_ns()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._derived is not None:
                    try:
                        self._add_derived(self._derived.finish())
                    except Exception as exc:  # the file must still be finished
                        print(f"lbcs record: the last Foxglove scene was not written: {exc!r}", file=sys.stderr)
                self._writer.finish()  # type: ignore[no-untyped-call]
            finally:
                self._file.flush()
                try:
                    os.fsync(self._file.fileno())
                except OSError as exc:  # e.g. a pipe or a file system without fsync: finished, not synced
                    LOG.warning("%s: finished but not synced to disk: %s", self.path, exc)
                self._file.close()

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
