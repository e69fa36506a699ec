"""Foxglove's well-known schemas in the run's log: the bike's frames on /tf, the loop's events on /log."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("foxglove_schemas_protobuf")

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform  # noqa: E402
from foxglove_schemas_protobuf.Log_pb2 import Log  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from sttw_stack.telemetry.log_reader import read_messages  # noqa: E402
from sttw_stack.telemetry.sinks import WARNING_EVENTS  # noqa: E402

from .test_mcap_protobuf import _convert  # noqa: E402


def _views(path):
    out = {"/tf": [], "/log": []}
    with open(path, "rb") as f:
        for sch, channel, message in make_reader(f).iter_messages(
            topics=["/tf", "/log"], log_time_order=False
        ):
            cls = {"foxglove.FrameTransform": FrameTransform, "foxglove.Log": Log}[sch.name]
            assert sch.encoding == "protobuf" and channel.message_encoding == "protobuf"
            out[channel.topic].append((message.log_time, cls.FromString(message.data)))
    return out


def _angle(q, axis: str) -> float:
    """The rotation angle of a quaternion that turns about one axis only."""
    other = {"x": (q.y, q.z), "z": (q.x, q.y)}[axis]
    assert other == (0.0, 0.0)
    return 2 * math.atan2(getattr(q, axis), q.w)


def test_the_bike_s_frames_follow_the_truth_and_the_estimate(logged_run):
    views = _views(logged_run.mcap)
    truths = logged_run.outcome.sink.messages("/sim/truth")
    estimates = logged_run.outcome.sink.messages("/estimate")
    by_child: dict[str, list] = {}
    for t_ns, tf in views["/tf"]:
        assert t_ns == tf.timestamp.seconds * 10**9 + tf.timestamp.nanos
        by_child.setdefault(tf.child_frame_id, []).append((t_ns, tf))
    assert {k: len(v) for k, v in by_child.items()} == {
        "world": 1,
        "body": len(truths),
        "frame": len(truths),
        "frame_estimate": len(estimates),
    }
    ((_, world),) = by_child["world"]
    assert world.parent_frame_id == "map" and (world.rotation.x, world.rotation.w) == (
        1.0,
        0.0,
    )  # z down -> z up
    for truth, (t_ns, body), (_, frame) in zip(truths, by_child["body"], by_child["frame"]):
        assert t_ns == truth.t_ns and body.parent_frame_id == "world" and frame.parent_frame_id == "body"
        assert (body.translation.x, body.translation.y, body.translation.z) == (truth.x_m, truth.y_m, 0.0)
        assert _angle(body.rotation, "z") == pytest.approx(
            math.remainder(truth.heading_rad, 2 * math.pi), abs=1e-12
        )
        assert _angle(frame.rotation, "x") == pytest.approx(truth.roll_rad, abs=1e-12)
    for est, (t_ns, frame) in zip(estimates, by_child["frame_estimate"]):
        assert t_ns == est.t_ns and frame.parent_frame_id == "body"
        assert _angle(frame.rotation, "x") == pytest.approx(est.roll_rad, abs=1e-12)


def test_loop_events_are_foxglove_logs_and_the_reader_skips_the_views(logged_run):
    views = _views(logged_run.mcap)
    events = logged_run.outcome.sink.messages("/loop/event")
    assert len(views["/log"]) == len(events) > 0
    for event, (t_ns, log) in zip(events, views["/log"]):
        assert (
            t_ns == event.t_ns and log.message == f"{event.kind}: {event.detail}" and log.name == "sttw.loop"
        )
        assert log.level == (Log.WARNING if event.kind in WARNING_EVENTS else Log.INFO)
    assert {t for t, _ in read_messages(logged_run.mcap)} == set(
        logged_run.outcome.sink.topics()
    )  # no /tf, /log


def test_rerun_mcap_convert_reads_the_views_as_transforms_and_text_logs(logged_run, tmp_path):
    import rerun as rr

    _convert(logged_run.mcap, tmp_path / "views.rrd")
    columns: dict[str, set] = {}
    for chunk in rr.chunk.RrdReader(tmp_path / "views.rrd").stream():
        columns.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    tf = {n for path, names in columns.items() if path.startswith("/tf") for n in names}
    log = {n for path, names in columns.items() if path.startswith("/log") for n in names}
    assert any(n.startswith("Transform3D:") for n in tf), sorted(tf)
    assert any(n.startswith("TextLog:") for n in log), sorted(log)
