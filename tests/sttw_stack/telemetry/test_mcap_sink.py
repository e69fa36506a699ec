"""The MCAP sink against mcap's own reader, the message schemas and the run's in-memory record."""

from __future__ import annotations

import json
import math
from collections import Counter

import pytest
from mcap.reader import make_reader

from sttw_stack.core.msgs import REGISTRY, field_types, schema, to_dict
from sttw_stack.telemetry.log_reader import TYPES_BY_SCHEMA, log_info, read_messages
from sttw_stack.telemetry.mcap_sink import RUN_METADATA, McapSink, software_version

jsonschema = pytest.importorskip("jsonschema")


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_the_log_reads_back_exactly_what_the_memory_sink_recorded(logged_run, json_log, encoding):
    log = (
        logged_run.mcap if encoding == "protobuf" else json_log
    )  # the run's own log is protobuf (the default)
    expected = [(topic, type(msg), to_dict(msg)) for topic, msg in logged_run.outcome.sink.records]
    got = [(topic, type(msg), to_dict(msg)) for topic, msg in read_messages(log)]
    assert len(expected) > 1000  # every topic of a frames run, raw frames included
    assert got == expected  # same messages, same types, same values, same order


def test_every_json_message_validates_against_its_channel_schema_and_counts_match(logged_run, json_log):
    counts: Counter = Counter()
    validators = {}
    with open(json_log, "rb") as f:
        reader = make_reader(f)  # mcap's own indexed reader: the log is complete
        for sch, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and sch.encoding == "jsonschema"
            cls = REGISTRY[channel.topic]
            assert TYPES_BY_SCHEMA[sch.name] is cls
            assert json.loads(sch.data) == schema(cls)
            if sch.id not in validators:
                validators[sch.id] = jsonschema.Draft202012Validator(json.loads(sch.data))
            validators[sch.id].validate(json.loads(message.data))
            assert message.log_time == json.loads(message.data)["t_ns"]
            counts[channel.topic] += 1
    memory = Counter(topic for topic, _ in logged_run.outcome.sink.records)
    assert counts == memory
    assert {
        "/raw/can",
        "/raw/mavlink",
        "/sensors/imu",
        "/estimate",
        "/command/applied",
        "/loop/event",
    } <= set(counts)


def test_the_log_carries_the_resolved_configuration_and_the_version(logged_run):
    run = log_info(logged_run.mcap).metadata[RUN_METADATA]
    config = logged_run.outcome.config
    assert run["name"] == "steady-drift" and run["source"] == config.source
    assert run["version"] == software_version()
    described = json.loads(run["config"])
    assert described["io"]["name"] == "frames" and described["estimator"]["name"] == "sensors"
    assert described["run"]["duration_s"] == 1.0
    assert described["controller_mpc"]["horizon"] == config.controller_mpc.horizon
    assert described["telemetry"]["mcap_path"] == str(logged_run.mcap)


def _sample(cls: type, i: int):
    """An instance of ``cls`` with awkward values: non-finite floats, bytes with NULs, slashes."""
    values = {}
    for name, kind in field_types(cls):
        values[name] = {
            int: 10 * i + 3,
            float: (math.nan, math.inf, -math.inf, -1.25)[i % 4],
            bool: i % 2 == 0,
            str: f'a/b "{i}"',
            bytes: bytes([0, 255, i]),
            tuple[float, ...]: (1.0, math.nan, -0.5),
        }[kind]
    values["t_ns"] = i * 1_000_000
    return cls(**values)


@pytest.mark.parametrize("encoding", ["protobuf", "json"])
def test_every_registered_type_round_trips_through_a_log(tmp_path, encoding):
    written = [(topic, _sample(cls, i)) for i in range(4) for topic, cls in REGISTRY.items()]
    with McapSink(tmp_path / "all.mcap", encoding=encoding) as sink:
        for topic, msg in written:
            sink.write(topic, msg)
    back = list(read_messages(tmp_path / "all.mcap"))
    assert [(t, type(m), to_dict(m)) for t, m in back] == [(t, type(m), to_dict(m)) for t, m in written]
    only = list(read_messages(tmp_path / "all.mcap", topics=["/raw/can"]))
    assert [m.data for _, m in only] == [bytes([0, 255, i]) for i in range(4)]


def test_an_open_log_is_flushed_every_quarter_second_of_message_time(tmp_path):
    """While the writer is still running, the file already holds all but the last 0.25 s."""
    from sttw_stack.core.msgs import LoopEvent

    path = tmp_path / "open.mcap"
    sink = McapSink(path, flush_interval_s=0.25, foxglove=False)  # only the events: counts compare 1:1
    sink._flushed_wall_ns += 10**12  # only message time decides here (the wall-clock rule is the kill test's)
    try:
        for i in range(200):  # 2 s of messages, 10 ms apart
            sink.write("/loop/event", LoopEvent(i * 10_000_000, "tick", str(i)))
        on_disk = [m.t_ns for _, m in read_messages(path)]  # truncated: read by the forward scan
        assert on_disk == [i * 10_000_000 for i in range(len(on_disk))]
        assert 1.99e9 - on_disk[-1] <= 0.25e9
        assert not log_info(path).complete
    finally:
        sink.close()
    assert log_info(path).complete and log_info(path).message_count == 200


def test_write_after_close_is_refused(tmp_path):
    from sttw_stack.core.msgs import LoopEvent

    sink = McapSink(tmp_path / "x.mcap")
    sink.close()
    sink.close()  # idempotent
    with pytest.raises(RuntimeError, match="write after close"):
        sink.write("/loop/event", LoopEvent(0, "k", "d"))
