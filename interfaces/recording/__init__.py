"""MCAP recordings of the bus: the façade over the writer, the reader and their helpers.

One module per concept: :mod:`interfaces.recording.keymatch` (key expressions),
:mod:`interfaces.recording.wire_json` (lossless msgpack <-> JSON), :mod:`interfaces.recording.scene` (the
swarm drawn as a Foxglove SceneUpdate), :mod:`interfaces.recording.foxglove` (the
derived Foxglove views and the official schemas), :mod:`interfaces.recording.schema_rules`
(what Foxglove's schema parser accepts), :mod:`interfaces.recording.writer` (the
recorder) and :mod:`interfaces.recording.reader` (reading, including cut and damaged files).
The file layout is documented in ``docs/recording.md``.
"""

from __future__ import annotations

from interfaces.recording.foxglove import (  # noqa: F401
    DERIVED_TOPICS, LYAPUNOV_SCHEMA, LYAPUNOV_TOPIC, SCENE_TOPIC, SPEEDS_SCHEMA, SPEEDS_TOPIC,
    lyapunov_schema, scene_update_schema, speeds_schema,
)
from interfaces.recording.keymatch import key_matches  # noqa: F401
from interfaces.recording.reader import (  # noqa: F401
    MCAP_MAGIC, ReadStats, RecordedMessage, RecordingError, channel_list, is_bus_channel,
    is_finished, iter_records, read_messages, read_metadata,
)
from interfaces.recording.writer import (  # noqa: F401
    DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_S, ENCODINGS, JSON_ENCODING, MSG_ENCODING, PROFILE, McapRecorder,
)
from interfaces.version import software_version  # noqa: F401
