"""MCAP recordings of the bus: the façade over the writer, the reader and their helpers.

One module per concept: :mod:`interfaces.keymatch` (key expressions),
:mod:`interfaces.wire_json` (lossless msgpack <-> JSON), :mod:`interfaces.foxglove` (the
derived Foxglove views and the official schemas), :mod:`interfaces.mcap_writer` (the
recorder) and :mod:`interfaces.mcap_reader` (reading, including cut and damaged files).
The file layout is documented in ``docs/recording.md``.
"""

from __future__ import annotations

from interfaces.foxglove import (  # noqa: F401
    DERIVED_TOPICS, LYAPUNOV_SCHEMA, LYAPUNOV_TOPIC, SCENE_TOPIC, SPEEDS_SCHEMA, SPEEDS_TOPIC,
    scene_update_schema,
)
from interfaces.keymatch import key_matches  # noqa: F401
from interfaces.mcap_reader import (  # noqa: F401
    MCAP_MAGIC, ReadStats, RecordedMessage, RecordingError, channel_list, is_bus_channel,
    is_finished, iter_records, read_messages, read_metadata,
)
from interfaces.mcap_writer import (  # noqa: F401
    DEFAULT_CHUNK_SIZE, DEFAULT_FLUSH_S, ENCODINGS, JSON_ENCODING, MSG_ENCODING, PROFILE, McapRecorder,
    software_version,
)
