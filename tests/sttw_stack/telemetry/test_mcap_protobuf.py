"""The MCAP sink's protobuf encoding: descriptors built from the registry, read back exactly, and typed
columns in Rerun's own MCAP import (where JSON payloads stay opaque bytes)."""

from __future__ import annotations

import math
import shutil
import subprocess

import pytest

pytest.importorskip("google.protobuf")

from mcap.reader import make_reader  # noqa: E402

from sttw_stack.core.msgs import REGISTRY, field_types, to_dict  # noqa: E402
from sttw_stack.telemetry import protobuf_codec  # noqa: E402
from sttw_stack.telemetry.log_reader import TYPES_BY_SCHEMA, LogError, log_info, read_messages  # noqa: E402
from sttw_stack.telemetry.mcap_sink import McapSink  # noqa: E402

from .test_mcap_sink import _sample  # noqa: E402

RERUN = shutil.which("rerun") or str(
    __import__("pathlib").Path(__import__("sys").executable).with_name("rerun")
)


@pytest.fixture(scope="module")
def protobuf_log(logged_run):
    """The 1 s frames run's own log (``--log``): protobuf is the default encoding."""
    return logged_run.mcap


def test_the_protobuf_log_reads_back_exactly_what_the_memory_sink_recorded(
    logged_run, protobuf_log, json_log
):
    expected = [(topic, type(msg), to_dict(msg)) for topic, msg in logged_run.outcome.sink.records]
    got = [(topic, type(msg), to_dict(msg)) for topic, msg in read_messages(protobuf_log)]
    assert len(expected) > 1000 and got == expected  # NaN included: to_dict spells it "NaN" on both sides
    with open(protobuf_log, "rb") as f:
        for sch, channel, _ in make_reader(f).iter_messages(log_time_order=False):
            assert channel.message_encoding == "protobuf" and sch.encoding == "protobuf"
            if channel.topic not in ("/tf", "/log"):  # Foxglove's views (test_foxglove_views.py)
                assert TYPES_BY_SCHEMA[sch.name] is REGISTRY[channel.topic]
    assert log_info(protobuf_log).run["name"] == "steady-drift"
    assert protobuf_log.stat().st_size < json_log.stat().st_size  # smaller than the JSON log


def test_every_registered_type_round_trips_through_a_protobuf_log_complete_and_truncated(tmp_path):
    written = [(topic, _sample(cls, i)) for i in range(4) for topic, cls in REGISTRY.items()]
    path = tmp_path / "all.pb.mcap"
    flushed = []  # file size after each flushed group of messages (one chunk each)
    with McapSink(path, encoding="protobuf") as sink:
        for k, (topic, msg) in enumerate(written, 1):
            sink.write(topic, msg)
            if k % len(REGISTRY) == 0:
                sink.flush()
                flushed.append(path.stat().st_size)
    back = list(read_messages(path))
    assert [(t, type(m), to_dict(m)) for t, m in back] == [(t, type(m), to_dict(m)) for t, m in written]
    nans = [
        m for _, m in back if isinstance(getattr(m, "steer_rad", None), float) and math.isnan(m.steer_rad)
    ]
    assert nans  # NaN survives as NaN (double), not as a string
    cut = tmp_path / "cut.pb.mcap"
    cut.write_bytes(path.read_bytes()[: flushed[1] + 20])  # two whole chunks and a bit of the third
    partial = list(read_messages(cut))  # the forward scan decodes protobuf too
    assert len(partial) == 2 * len(REGISTRY) and [to_dict(m) for _, m in partial] == [
        to_dict(m) for _, m in written[: len(partial)]
    ]


def test_the_descriptor_is_the_registry_s_field_types():
    from google.protobuf import descriptor_pb2

    FDP = descriptor_pb2.FieldDescriptorProto
    for cls in REGISTRY.values():
        files = descriptor_pb2.FileDescriptorSet.FromString(protobuf_codec.schema_data(cls))
        (message,) = files.file[0].message_type
        assert files.file[0].package == "sttw" and message.name == cls.__name__
        kinds = {
            int: FDP.TYPE_INT64,
            float: FDP.TYPE_DOUBLE,
            bool: FDP.TYPE_BOOL,
            str: FDP.TYPE_STRING,
            bytes: FDP.TYPE_BYTES,
            tuple[float, ...]: FDP.TYPE_DOUBLE,
        }
        assert [(f.name, f.number, f.type, f.label == FDP.LABEL_REPEATED) for f in message.field] == [
            (name, i, kinds[kind], kind == tuple[float, ...])
            for i, (name, kind) in enumerate(field_types(cls), 1)
        ]


def test_a_logged_schema_that_does_not_match_this_version_is_a_one_line_error(tmp_path):
    from google.protobuf import descriptor_pb2
    from mcap.writer import Writer

    from sttw_stack.core.msgs import MotorCommand

    other = protobuf_codec.file_descriptor(MotorCommand)  # a "LoopEvent" with a MotorCommand's fields
    other.message_type[0].name = "LoopEvent"
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(
            "sttw.LoopEvent", "protobuf", descriptor_pb2.FileDescriptorSet(file=[other]).SerializeToString()
        )
        cid = w.register_channel("/loop/event", "protobuf", sid)
        w.add_message(
            cid,
            log_time=0,
            publish_time=0,
            data=protobuf_codec.encoder(MotorCommand)(MotorCommand(0, 0.0, 0.0)),
        )
        w.finish()
    with pytest.raises(LogError, match="not those of LoopEvent") as err:
        list(read_messages(path))
    assert "\n" not in str(err.value)


def test_an_unknown_encoding_is_refused():
    from sttw_stack.core.errors import UserError

    with pytest.raises(UserError, match="expected one of json, protobuf"):
        McapSink("/tmp/never.mcap", encoding="cbor")


def _convert(mcap_path, rrd_path) -> None:
    done = subprocess.run(
        [RERUN, "mcap", "convert", str(mcap_path), "-o", str(rrd_path)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**__import__("os").environ, "RERUN_TELEMETRY_ENABLED": "false"},
    )
    assert done.returncode == 0, done.stderr[-2000:]


def _estimate_column(rrd_path, schema_name: str):
    """The data column of /estimate in a converted recording: (arrow type, its non-static chunks' batches)."""
    import rerun as rr

    batches = [
        c.to_record_batch()
        for c in rr.chunk.RrdReader(rrd_path).stream()
        if c.entity_path == "/estimate" and not c.is_static
    ]
    names = {n for b in batches for n in b.schema.names if n.startswith(schema_name)}
    assert len(names) == 1, names
    (name,) = names
    return batches[0].schema.field(name).type, [b.column(name) for b in batches if name in b.schema.names]


def test_rerun_mcap_convert_makes_the_protobuf_fields_typed_columns(logged_run, protobuf_log, tmp_path):
    import pyarrow as pa

    _convert(protobuf_log, tmp_path / "pb.rrd")
    kind, columns = _estimate_column(tmp_path / "pb.rrd", "sttw.StateEstimate")
    struct = kind.value_type  # a list (one per row) of the message struct
    assert pa.types.is_struct(struct)
    assert struct.field("roll_rad").type == pa.float64() and struct.field("t_ns").type == pa.int64()
    assert (
        struct.field("valid").type == pa.bool_()
        and struct.field("covariance").type.value_type == pa.float64()
    )
    rolls = [v for col in columns for v in col.flatten().field("roll_rad").to_pylist()]
    expected = [m.roll_rad for m in logged_run.outcome.sink.messages("/estimate")]
    assert len(rolls) == len(expected)
    assert sorted(rolls) == sorted(expected)  # the very values (chunks may come in any order)


def test_rerun_mcap_convert_keeps_the_json_log_as_opaque_bytes(json_log, tmp_path):
    """The contrast that motivates protobuf (docs/telemetry.md): JSON payloads stay bytes in Rerun."""
    import pyarrow as pa

    _convert(json_log, tmp_path / "json.rrd")
    import rerun as rr

    types = [
        b.schema.field(n).type
        for c in rr.chunk.RrdReader(tmp_path / "json.rrd").stream()
        if c.entity_path == "/estimate" and not c.is_static
        for b in [c.to_record_batch()]
        for n in b.schema.names
        if not n.startswith(("rerun.", "message_", "log_", "publish_"))
    ]
    assert types and not any(pa.types.is_struct(getattr(t, "value_type", t)) for t in types)


def test_a_log_written_before_a_defaulted_field_was_added_reads_it_as_its_default(tmp_path):
    """PhaseState gained ``rear_tyre_rolls`` (default False): a log whose schema predates it, its
    leading fields only, still reads; a field missing without a default is still refused."""
    from google.protobuf import descriptor_pb2
    from mcap.writer import Writer

    from sttw_stack.core.msgs import PhaseState

    old = protobuf_codec.file_descriptor(PhaseState)
    del old.message_type[0].field[-1]  # the schema as it was written before the field
    data = descriptor_pb2.FileDescriptorSet(file=[old]).SerializeToString()
    pb_class = protobuf_codec._message_class(data, "sttw.PhaseState")
    path = tmp_path / "old.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel("/phase", "protobuf", w.register_schema("sttw.PhaseState", "protobuf", data))
        payload = pb_class(t_ns=5, phase="exit", phase_time_s=0.5, speed_m_s=1.25).SerializeToString()
        w.add_message(cid, log_time=5, publish_time=5, data=payload)
        w.finish()
    assert [msg for _, msg in read_messages(path)] == [
        PhaseState(5, "exit", 0.5, 1.25, rear_tyre_rolls=False)
    ]
    del old.message_type[0].field[-1]  # speed_m_s too: not a defaulted field
    with pytest.raises(ValueError, match="not those of PhaseState"):
        protobuf_codec.decoder(
            PhaseState, descriptor_pb2.FileDescriptorSet(file=[old]).SerializeToString(), "sttw.PhaseState"
        )
