"""The MCAP log sink: every message of a run into one ``.mcap`` file, typed by the message registry.

Encoding: one channel per topic and one schema per message type, derived from the registry
(:mod:`sttw_stack.core.msgs`), so a new message type is logged without code here. ``protobuf``
(default): message encoding ``protobuf``, schema a ``FileDescriptorSet`` built at runtime from
the field types (:mod:`sttw_stack.telemetry.protobuf_codec`); Foxglove and Rerun's own MCAP
import (``rerun mcap convert``) both show it as typed fields. ``json``: message encoding
``json`` with a ``jsonschema`` schema (:func:`~sttw_stack.core.msgs.to_dict`,
:func:`~sttw_stack.core.msgs.schema`); Foxglove types it, Rerun's import keeps it as raw bytes.
See docs/telemetry.md for the measurements behind the choice.

Times: ``log_time`` and ``publish_time`` are the message's ``t_ns`` (the I/O source's clock,
non-negative nanoseconds); ``sequence`` counts each channel's messages from 0.

Crash safety: the mcap ``Writer`` keeps the open chunk in memory (1 MiB by default), so a
killed writer would leave an empty file. The sink closes the chunk and hands it to the OS
(``Writer.flush``) whenever :data:`FLUSH_INTERVAL_S` has passed since the last flush, in
message time or in wall time, whichever comes first: a ``kill -9`` of the process loses at most
that much (the OS keeps what was written even if the process dies). A truncated log is
readable with :func:`sttw_stack.telemetry.log_reader.read_messages` and rewritten whole by
:func:`~sttw_stack.telemetry.log_reader.recover`. A clean :meth:`McapSink.close` writes the
summary and index.

Metadata: record ``sttw/run`` holds the run's name, its configuration's source, the whole
resolved configuration as JSON and the software version (:func:`run_metadata`).
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import time
from pathlib import Path
from typing import IO, Any, Protocol

from mcap.writer import CompressionType, IndexType, Writer

from sttw_stack.core.errors import UserError
from sttw_stack.core.fileio import check_output_path
from sttw_stack.core.msgs import field_types, schema, to_dict
from sttw_stack.telemetry.sinks import Sink

#: The message encodings the sink writes: ``json`` (jsonschema schemas) and ``protobuf``
#: (descriptors built at runtime, :mod:`sttw_stack.telemetry.protobuf_codec`; needs ``protobuf``).
ENCODINGS = ("json", "protobuf")
#: The encoding when none is asked for (``[telemetry] mcap_encoding`` where the configuration has it):
#: protobuf, the one both Foxglove and Rerun's MCAP import read as typed fields (docs/telemetry.md).
DEFAULT_ENCODING = "protobuf"

#: Longest time (s, message time or wall time) between two flushes to the OS: the most a kill loses.
FLUSH_INTERVAL_S = 0.25
#: The summary's indexes: chunks, attachments, metadata; no per-chunk message index (each chunk
#: holds a quarter second of every topic, so a topic's index would select every chunk anyway).
CHUNK_INDEX_TYPES = IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA
#: The MCAP profile field; ours is not a standard profile (ROS, ...), so it stays empty.
PROFILE = ""
#: The library identifier written into the header.
LIBRARY = "sttw-drift-stack"
#: Schema names are the message class names under this prefix (the reader maps them back).
SCHEMA_PREFIX = "sttw."
#: Name of the metadata record describing the run.
RUN_METADATA = "sttw/run"
#: Package whose version the log records.
DISTRIBUTION = "sttw-drift-stack"


def software_version() -> str:
    """The installed version of the stack ("unknown" when it runs from a source tree that is not
    installed)."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _jsonable(obj: Any) -> Any:
    """``obj`` with dataclasses turned into dicts (recursively); anything JSON lacks becomes ``str``."""
    try:
        return dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj
    except TypeError:  # a field asdict cannot copy (e.g. a read-only mapping): describe it field by field
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}


class DescribedRun(Protocol):
    """What :func:`run_metadata` reads of a run configuration (:class:`~sttw_stack.app.config.RunConfig`)."""

    source: str

    def to_document(self) -> dict[str, Any]: ...


def run_metadata(config: DescribedRun) -> dict[str, str]:
    """The ``sttw/run`` metadata of a run configuration (a :class:`~sttw_stack.app.config.RunConfig`).

    Keys: ``name`` ([run] name), ``source`` (the file or shipped name it came from),
    ``config`` (the resolved configuration, every table, as JSON), ``document`` (the same as
    a run-configuration document, JSON), ``version`` (the software's)
    and ``created_utc`` (ISO 8601 wall-clock time the log was started).
    """
    document = config.to_document()
    return {
        "name": str(document["run"].get("name", "")),
        "source": str(config.source),
        "config": json.dumps(_jsonable(config), default=str, sort_keys=True),
        # The configuration as a document parse_config turns back into the same RunConfig
        # (``RunConfig.to_document``): what `sttw replay` rebuilds the run from.
        "document": json.dumps(document, sort_keys=True),
        "version": software_version(),
        "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _json_encode(msg: Any) -> bytes:
    # allow_nan=False: to_dict already spells non-finite floats as strings; a bare NaN here
    # would be invalid JSON that readers refuse, so it must fail loudly instead.
    return json.dumps(to_dict(msg), separators=(",", ":"), allow_nan=False).encode("utf-8")


class McapSink(Sink):
    """Writes every (topic, msg) to an MCAP file at ``path`` as it comes (see the module docstring).

    Args:
        path: the ``.mcap`` file; its folder must exist (:class:`~sttw_stack.core.errors.UserError`
            otherwise, before anything is written). An existing file is replaced.
        metadata: extra metadata records, name -> {key: value} (strings only), written at the start.
        flush_interval_s: the longest time between flushes (message or wall time, seconds).
        encoding: ``"json"`` (``json`` messages, ``jsonschema`` schemas) or ``"protobuf"``
            (``protobuf`` messages and schemas, typed in Rerun's MCAP import as well as in Foxglove).
        foxglove: also write Foxglove's well-known views (the bike's frames on ``/tf``, loop
            events on ``/log``; :mod:`sttw_stack.telemetry.foxglove_views`; needs
            ``foxglove-schemas-protobuf``). Default: with the protobuf encoding.

    Not thread-safe: one writer thread (the control loop's).
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]] | None = None,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        encoding: str = DEFAULT_ENCODING,
        foxglove: bool | None = None,
    ) -> None:
        if encoding not in ENCODINGS:
            raise UserError(f"mcap encoding {encoding!r}: expected one of {', '.join(ENCODINGS)}")
        self.encoding = encoding
        self._encoders: dict[type, Any] = {}
        if encoding == "protobuf":
            try:
                from sttw_stack.telemetry import protobuf_codec
            except ImportError as exc:
                raise UserError(
                    f"mcap encoding 'protobuf' needs the protobuf package ({exc}); "
                    "pip install protobuf, or use the json encoding"
                ) from None
            self._protobuf = protobuf_codec
        self._views = None
        if foxglove if foxglove is not None else encoding == "protobuf":
            try:
                from sttw_stack.telemetry.foxglove_views import FoxgloveViews
            except ImportError as exc:
                raise UserError(
                    f"the MCAP log's Foxglove views need foxglove-schemas-protobuf ({exc}); "
                    "pip install foxglove-schemas-protobuf"
                ) from None
            self._views = FoxgloveViews()
        self._view_channels: dict[str, int] = {}
        self.path = check_output_path(path)
        self.flush_interval_ns = int(flush_interval_s * 1e9)
        self._file: IO[bytes] | None = open(self.path, "wb")
        # No per-chunk message index (optional in MCAP: readers find a chunk's messages by
        # decompressing it): the writer keeps every chunk's index in memory until the summary, and
        # with the message index that is ~1.6 kB a chunk, 4 chunks a second (FLUSH_INTERVAL_S): the
        # only memory a long run grew by (0.3 MB a minute, a soak's RSS +4 % in 22 min); without it
        # ~0.4 kB a chunk (docs/telemetry.md, "What a run keeps in memory").
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, index_types=CHUNK_INDEX_TYPES)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        for name, record in (metadata or {}).items():
            self._writer.add_metadata(name, {str(k): str(v) for k, v in record.items()})
        self._schemas: dict[type, int] = {}
        self._channels: dict[tuple[str, type], int] = {}
        self._sequence: dict[int, int] = {}
        self._pending = 0  # messages written since the last flush
        self._flushed_msg_ns: int | None = None  # message time of the last flush (None: not yet known)
        self._flushed_wall_ns = time.monotonic_ns()
        self.messages_written = 0
        # Everything so far (header, metadata) reaches the file now: even a run killed in its first
        # period leaves a file the reader recognises.
        self._writer.flush()

    def _channel(self, topic: str, cls: type) -> int:
        key = (topic, cls)
        channel = self._channels.get(key)
        if channel is None:
            schema_id = self._schemas.get(cls)
            if schema_id is None:
                field_types(cls)  # raises for a type that is not a registered-style message
                if self.encoding == "protobuf":
                    data = self._protobuf.schema_data(cls)
                    self._encoders[cls] = self._protobuf.encoder(cls)
                else:
                    data = json.dumps(schema(cls)).encode("utf-8")
                    self._encoders[cls] = _json_encode
                schema_id = self._writer.register_schema(
                    name=SCHEMA_PREFIX + cls.__name__,
                    encoding="protobuf" if self.encoding == "protobuf" else "jsonschema",
                    data=data,
                )
                self._schemas[cls] = schema_id
            channel = self._writer.register_channel(
                topic=topic, message_encoding=self.encoding, schema_id=schema_id
            )
            self._channels[key] = channel
            self._sequence[channel] = 0
        return channel

    def write(self, topic: str, msg: Any) -> None:
        """Append ``msg`` (a registered message) to ``topic``'s channel; flush if one is due."""
        if self._file is None:
            raise RuntimeError(f"{self.path}: write after close")
        channel = self._channel(topic, type(msg))
        data = self._encoders[type(msg)](msg)
        t_ns = int(msg.t_ns)
        sequence = self._sequence[channel]
        self._sequence[channel] = sequence + 1
        self._writer.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence)
        if self._views is not None:
            for view_topic, view_ns, view_data in self._views.views(msg):
                self._write_view(view_topic, view_ns, view_data)
        self.messages_written += 1
        self._pending += 1
        if self._flushed_msg_ns is None:
            self._flushed_msg_ns = t_ns
        if (
            t_ns - self._flushed_msg_ns >= self.flush_interval_ns
            or time.monotonic_ns() - self._flushed_wall_ns >= self.flush_interval_ns
        ):
            self.flush()

    def _write_view(self, topic: str, t_ns: int, data: bytes) -> None:
        channel = self._view_channels.get(topic)
        if channel is None:
            from sttw_stack.telemetry.foxglove_views import CHANNELS

            name, schema_data = CHANNELS[topic]
            schema_id = self._writer.register_schema(name=name, encoding="protobuf", data=schema_data)
            channel = self._writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=schema_id
            )
            self._view_channels[topic] = channel
            self._sequence[channel] = 0
        sequence = self._sequence[channel]
        self._sequence[channel] = sequence + 1
        self._writer.add_message(channel, log_time=t_ns, data=data, publish_time=t_ns, sequence=sequence)

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the OS."""
        if self._file is None or not self._pending:
            return
        self._writer.flush()
        self._pending = 0
        self._flushed_wall_ns = time.monotonic_ns()
        self._flushed_msg_ns = None  # restart the message-time interval at the next message

    def close(self) -> None:
        """Write the summary and index and close the file (idempotent)."""
        if self._file is None:
            return
        file, self._file = self._file, None
        try:
            self._writer.finish()
        finally:
            file.close()

    def __enter__(self) -> McapSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
