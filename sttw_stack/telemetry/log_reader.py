"""Reading MCAP logs back into messages, describing them, and recovering truncated ones.

A log written by :class:`~sttw_stack.telemetry.mcap_sink.McapSink` is *complete* when it was
closed cleanly (it ends with the summary, the index and the closing magic bytes) and
*truncated* when its writer died (``kill -9``, power loss): it then ends somewhere inside a
record. Both are readable here:

- complete: mcap's indexed reader (:func:`mcap.reader.make_reader`), messages decoded here (json or protobuf);
- truncated: a forward scan of the records (mcap's ``StreamReader``, the engine of its
  ``NonSeekingReader``, CRCs checked) that yields every whole chunk before the cut and stops
  at the cut; mcap's indexed reader refuses such a file outright.

Messages come back in file order (the order the loop wrote them), decoded with
:func:`~sttw_stack.core.msgs.from_dict` into the registered message types; a channel's type is
found from its schema name (``sttw.<ClassName>``). :func:`recover` rewrites whatever a
truncated log holds into a complete, indexed one (written to a temporary file and renamed,
so a reader never sees half of it).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from sttw_stack.core.errors import UserError
from sttw_stack.core.fileio import atomic_write, check_output_path
from sttw_stack.core.msgs import REGISTRY, from_dict
from sttw_stack.telemetry.mcap_sink import LIBRARY, RUN_METADATA, SCHEMA_PREFIX

#: The bytes an MCAP file starts and (when complete) ends with.
MAGIC = b"\x89MCAP0\r\n"
#: Message type by schema name, for every registered message.
TYPES_BY_SCHEMA: dict[str, type] = {SCHEMA_PREFIX + cls.__name__: cls for cls in REGISTRY.values()}


class LogError(UserError):
    """A log that cannot be read as asked (missing, not MCAP, an unknown message type); one line."""


class JsonDecoderFactory(DecoderFactory):
    """mcap ships no JSON decoder: this one turns ``json`` messages into dicts (any schema)."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding != "json":
            return None
        return json.loads


def _check_log(path: str | Path) -> tuple[Path, bool]:
    """(path, complete) of an MCAP file; :class:`LogError` if it is missing or not MCAP."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            size = f.seek(0, 2)
            f.seek(max(0, size - len(MAGIC)))
            tail = f.read(len(MAGIC))
    except FileNotFoundError:
        raise LogError(f"{path}: log not found") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a folder, expected an .mcap file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read the log ({exc.strerror})") from None
    if head != MAGIC:
        raise LogError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
    return path, size >= 2 * len(MAGIC) and tail == MAGIC


@dataclass
class _Scan:
    """A forward scan's records, stopping at the cut of a truncated file."""

    cut: str = ""  # why the scan stopped before the end ("" if it reached the footer)

    def records(self, f) -> Iterator[Any]:
        reader = StreamReader(f, validate_crcs=True).records
        while True:
            try:
                record = next(reader)
            except StopIteration:
                return
            # The cut of a truncated file shows up as whatever the record parser trips over
            # (EndOfFile, a short struct, a bad length, a CRC mismatch, a cut zstd frame); a
            # whole chunk either decodes and passes its CRC or is not yielded at all.
            except Exception as exc:  # noqa: BLE001 - every such error means "the data ends here"
                kind = f"{type(exc).__module__}.{type(exc).__qualname__}"
                self.cut = f"{kind}: {exc}" if str(exc) else kind
                return
            yield record


def message_class(schema_name: str, topic: str, path: Path | str = "") -> type:
    """The registered message type a channel's schema names; :class:`LogError` for an unknown one."""
    cls = TYPES_BY_SCHEMA.get(schema_name)
    if cls is None:
        raise LogError(
            f"{path}: channel {topic}: schema {schema_name!r} is not a message type of this version "
            f"(known: {', '.join(sorted(TYPES_BY_SCHEMA))})"
        )
    return cls


#: Schema names of the views derived from the messages (Foxglove's well-known types on /tf, /log):
#: not messages of the registry, so :func:`read_messages` skips their channels.
VIEW_SCHEMA_PREFIX = "foxglove."


def _skip(*args: Any) -> None:
    return None


def _decoder(path: Path, schema: Schema | None, channel: Channel) -> Callable[[bytes, int], Any]:
    """A function (payload, sequence) -> message for one channel, by its message encoding
    (:func:`_skip` for a derived view's channel)."""
    schema_name = schema.name if schema else ""
    if schema_name.startswith(VIEW_SCHEMA_PREFIX):
        return _skip
    cls = message_class(schema_name, channel.topic, path)
    if channel.message_encoding == "json":

        def decode(data: bytes, sequence: int) -> Any:
            try:
                return from_dict(cls, json.loads(data))
            except ValueError as exc:  # json.JSONDecodeError included
                raise LogError(f"{path}: {channel.topic} message {sequence}: {exc}") from None

        return decode
    if channel.message_encoding == "protobuf":
        try:
            from sttw_stack.telemetry import protobuf_codec
        except ImportError as exc:
            raise LogError(
                f"{path}: channel {channel.topic} is protobuf-encoded; reading it needs the protobuf "
                f"package ({exc})"
            ) from None
        try:
            to_message = protobuf_codec.decoder(cls, bytes(schema.data), schema_name)
        except ValueError as exc:
            raise LogError(f"{path}: channel {channel.topic}: {exc}") from None

        def decode(data: bytes, sequence: int) -> Any:
            try:
                return to_message(data)
            except Exception as exc:  # noqa: BLE001 - protobuf's DecodeError and friends
                raise LogError(
                    f"{path}: {channel.topic} message {sequence}: not a valid {schema_name} "
                    f"protobuf message ({exc})"
                ) from None

        return decode
    raise LogError(
        f"{path}: channel {channel.topic}: message encoding {channel.message_encoding!r} is not one "
        "this version reads (json, protobuf)"
    )


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, Any]]:
    """Every (topic, message) of the log at ``path`` (only ``topics`` if given), in file order.

    Both encodings the sink writes (``json``, ``protobuf``) decode to the registered message
    types; the Foxglove views (``/tf``, ``/log``) are skipped. A truncated log yields what it holds up to the
    cut. Raises :class:`LogError` for a missing or non-MCAP file and for a message that does not decode.
    """
    path, complete = _check_log(path)
    wanted = None if topics is None else set(topics)
    decoders: dict[int, Callable[[bytes, int], Any]] = {}
    with open(path, "rb") as f:
        if complete:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages(
                topics=None if wanted is None else sorted(wanted), log_time_order=False
            ):
                decode = decoders.get(channel.id)
                if decode is None:
                    decode = decoders[channel.id] = _decoder(path, schema, channel)
                if decode is not _skip:
                    yield channel.topic, decode(message.data, message.sequence)
            return
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for record in _Scan().records(f):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels[record.channel_id]
                if wanted is not None and channel.topic not in wanted:
                    continue
                decode = decoders.get(channel.id)
                if decode is None:
                    decode = decoders[channel.id] = _decoder(path, schemas.get(channel.schema_id), channel)
                if decode is not _skip:
                    yield channel.topic, decode(record.data, record.sequence)


# ----------------------------------------------------------------------------------------
# Describing a log


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log: its schema, how many messages, first and last ``log_time`` (ns)."""

    topic: str
    schema: str
    count: int
    first_ns: int
    last_ns: int

    @property
    def rate_hz(self) -> float:
        """Messages per second over the topic's own span (0 for fewer than two messages)."""
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@dataclass(frozen=True)
class LogInfo:
    """What :func:`log_info` found.

    Attributes:
        path: the file.
        complete: closed cleanly (summary and index present); False for a truncated log.
        cut: why reading stopped before the end of a truncated log ("" when complete).
        message_count: messages in the log (up to the cut).
        start_ns, end_ns: first and last message ``log_time`` (0, 0 for an empty log).
        topics: per topic, sorted by topic name.
        metadata: metadata records, name -> {key: value}.
    """

    path: str
    complete: bool
    cut: str
    message_count: int
    start_ns: int
    end_ns: int
    topics: tuple[TopicInfo, ...]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def run(self) -> dict[str, str]:
        """The ``sttw/run`` metadata record (name, source, config, version, created_utc), or {}."""
        return self.metadata.get(RUN_METADATA, {})

    def to_dict(self) -> dict:
        """JSON-ready; the run's configuration JSON is parsed into an object."""
        run = dict(self.run)
        if "config" in run:
            try:
                run["config"] = json.loads(run["config"])
            except json.JSONDecodeError:
                pass  # keep the text as it was written
        return {
            "path": self.path,
            "complete": self.complete,
            "cut": self.cut,
            "message_count": self.message_count,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "duration_s": self.duration_s,
            "topics": [
                {
                    "topic": t.topic,
                    "schema": t.schema,
                    "count": t.count,
                    "first_ns": t.first_ns,
                    "last_ns": t.last_ns,
                    "rate_hz": t.rate_hz,
                }
                for t in self.topics
            ],
            "run": run,
            "metadata": {k: v for k, v in self.metadata.items() if k != RUN_METADATA},
        }


def log_info(path: str | Path) -> LogInfo:
    """Describe the log at ``path`` by one forward scan of its records (complete or truncated alike).

    The scan reads every record (a few microseconds per message, nothing decoded), so the
    per-topic rates are over each topic's own span and a truncated log is described up to its cut.
    """
    path, complete = _check_log(path)
    scan = _Scan()
    schema_names: dict[int, str] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    topics: dict[str, list] = {}  # topic -> [schema, count, first_ns, last_ns]
    with open(path, "rb") as f:
        for record in scan.records(f):
            if isinstance(record, Message):
                entry = topics[channels[record.channel_id].topic]
                entry[1] += 1
                entry[2] = min(entry[2], record.log_time)
                entry[3] = max(entry[3], record.log_time)
            elif isinstance(record, Schema):
                schema_names[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = record
                topics.setdefault(record.topic, [schema_names.get(record.schema_id, ""), 0, 2**64, 0])
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
    infos = tuple(
        TopicInfo(topic, schema, n, first, last)
        for topic, (schema, n, first, last) in sorted(topics.items())
        if n
    )
    total = sum(t.count for t in infos)
    start = min((t.first_ns for t in infos), default=0)
    end = max((t.last_ns for t in infos), default=0)
    return LogInfo(str(path), complete and not scan.cut, scan.cut, total, start, end, infos, metadata)


# ----------------------------------------------------------------------------------------
# Recovery


@dataclass(frozen=True)
class Recovery:
    """What :func:`recover` wrote: ``messages`` messages up to ``end_ns`` into ``dst``.

    ``cut`` says where the source ended early ("" when it was complete already).
    """

    src: str
    dst: str
    messages: int
    end_ns: int
    cut: str


def default_recovered_path(src: str | Path) -> Path:
    """``run.mcap`` -> ``run.recovered.mcap`` (beside the source)."""
    src = Path(src)
    return src.with_name(f"{src.stem}.recovered{src.suffix or '.mcap'}")


def recover(src: str | Path, dst: str | Path | None = None) -> Recovery:
    """Rewrite everything the log ``src`` holds (up to a cut) into a complete, indexed log ``dst``.

    Schemas, channels, messages (with their times and sequence numbers), metadata and
    attachments are copied as they are, in file order; any MCAP file works, not only ours.
    ``dst`` (default :func:`default_recovered_path`) must differ from ``src``; it is written
    through a temporary file and renamed at the end, so it is whole or absent. Raises
    :class:`LogError` for a missing or non-MCAP source or ``dst == src``.
    """
    src, _complete = _check_log(src)
    dst = check_output_path(default_recovered_path(src) if dst is None else dst)
    if dst.resolve() == src.resolve():
        raise LogError(f"{dst}: the recovered log must not replace its source (choose another --out)")
    scan = _Scan()
    messages = 0
    end_ns = 0
    with open(src, "rb") as f, atomic_write(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library=LIBRARY)
        schema_ids: dict[int, int] = {0: 0}
        channel_ids: dict[int, int] = {}
        for record in scan.records(f):
            if isinstance(record, Schema):
                if record.id not in schema_ids:  # a complete file repeats them in its summary
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    channel_ids[record.id] = writer.register_channel(
                        record.topic,
                        record.message_encoding,
                        schema_ids[record.schema_id],
                        dict(record.metadata),
                    )
            elif isinstance(record, Message):
                writer.add_message(
                    channel_ids[record.channel_id],
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                messages += 1
                end_ns = max(end_ns, record.log_time)
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                writer.add_attachment(
                    record.create_time, record.log_time, record.name, record.media_type, record.data
                )
        writer.finish()
    return Recovery(str(src), str(dst), messages, end_ns, scan.cut)


def logged_document(path: str | Path) -> dict[str, Any]:
    """The run-configuration document of the log's ``sttw/run`` metadata; :class:`LogError` without one."""
    text = log_info(path).run.get("document", "")
    if not text:
        raise LogError(
            f"{path}: the log holds no run configuration (metadata sttw/run document); "
            "it was not written by `--log` of this version"
        )
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LogError(f"{path}: the run configuration in the log is not valid JSON ({exc.msg})") from None
    if not isinstance(document, dict):
        raise LogError(f"{path}: the run configuration in the log is not a table")
    return document
