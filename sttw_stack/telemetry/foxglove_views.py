"""Foxglove's well-known schemas beside the log's own messages: the bike in 3D and the loop's events.

Foxglove's 3D panel draws ``foxglove.FrameTransform`` messages and its Log panel
``foxglove.Log`` messages without a user writing a panel or a script. :class:`FoxgloveViews`
turns the loop's messages into those (protobuf, from ``foxglove-schemas-protobuf``), which the
MCAP sink writes on topics of their own:

- :data:`TF_TOPIC` (``/tf``), ``foxglove.FrameTransform``:

  - once, ``map`` -> ``world``: a half turn about x, because the paper's world frame has z
    down and Foxglove's scene z up (pick ``map`` as the display frame and the bike stands up);
  - per :class:`~sttw_stack.core.msgs.GroundTruth`: ``world`` -> ``body``, the paper's body frame
    (origin at the rear contact ``x_m, y_m``, yawed by ``heading_rad`` about world z, not
    rolled), and ``body`` -> ``frame``, the bike's frame rolled by ``roll_rad`` about body x;
  - per :class:`~sttw_stack.core.msgs.StateEstimate`: ``body`` -> ``frame_estimate``, the
    estimate's roll about body x (an estimate has no position: it leans on the truth's body
    frame, so truth and estimate lean side by side).

- :data:`LOG_TOPIC` (``/log``), ``foxglove.Log``: each :class:`~sttw_stack.core.msgs.LoopEvent`
  as ``"<kind>: <detail>"`` (name ``sttw.loop``), WARNING for the kinds in
  :data:`~sttw_stack.telemetry.sinks.WARNING_EVENTS`, INFO otherwise.

These channels are views derived from the messages, not messages of the registry:
:func:`~sttw_stack.telemetry.log_reader.read_messages` skips them (schema names starting
with :data:`SCHEMA_PREFIX`), so a log still reads back as the run's record.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from google.protobuf import descriptor_pb2

from sttw_stack.core.msgs import GroundTruth, LoopEvent, StateEstimate
from sttw_stack.telemetry.sinks import WARNING_EVENTS

TF_TOPIC = "/tf"
LOG_TOPIC = "/log"
#: Schema names of the well-known types start with this; the log reader skips their channels.
SCHEMA_PREFIX = "foxglove."
#: Frame names.
MAP, WORLD, BODY, FRAME, FRAME_ESTIMATE = "map", "world", "body", "frame", "frame_estimate"


def file_descriptor_set(message_class: type) -> bytes:
    """The serialized ``FileDescriptorSet`` of a generated protobuf class and every file it imports."""
    files: list = []
    seen: set[str] = set()

    def add(file) -> None:
        if file.name in seen:
            return
        seen.add(file.name)
        for dependency in file.dependencies:
            add(dependency)
        proto = descriptor_pb2.FileDescriptorProto()
        file.CopyToProto(proto)
        files.append(proto)

    add(message_class.DESCRIPTOR.file)
    return descriptor_pb2.FileDescriptorSet(file=files).SerializeToString()


#: (topic, schema name, schema data) of each view.
CHANNELS: dict[str, tuple[str, bytes]] = {
    TF_TOPIC: (FrameTransform.DESCRIPTOR.full_name, file_descriptor_set(FrameTransform)),
    LOG_TOPIC: (Log.DESCRIPTOR.full_name, file_descriptor_set(Log)),
}


def _transform(t_ns: int, parent: str, child: str, xyz=(0.0, 0.0, 0.0), quat=(0.0, 0.0, 0.0, 1.0)) -> bytes:
    msg = FrameTransform(parent_frame_id=parent, child_frame_id=child)
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns), 1_000_000_000)
    msg.translation.x, msg.translation.y, msg.translation.z = xyz
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = quat
    return msg.SerializeToString()


def _about_x(angle: float) -> tuple[float, float, float, float]:
    return (math.sin(angle / 2), 0.0, 0.0, math.cos(angle / 2))


def _about_z(angle: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2))


def _finite(value: float) -> float:
    return value if math.isfinite(value) else 0.0


class FoxgloveViews:
    """Turns messages into (topic, t_ns, protobuf bytes) of the well-known views (see the module
    docstring)."""

    def __init__(self) -> None:
        self._world_sent = False

    def views(self, msg: Any) -> Iterator[tuple[str, int, bytes]]:
        """The view messages of ``msg`` (none for most message types)."""
        t_ns = int(msg.t_ns)
        if isinstance(msg, (GroundTruth, StateEstimate)) and not self._world_sent:
            self._world_sent = True
            yield TF_TOPIC, t_ns, _transform(t_ns, MAP, WORLD, quat=(1.0, 0.0, 0.0, 0.0))
        if isinstance(msg, GroundTruth):
            yield (
                TF_TOPIC,
                t_ns,
                _transform(
                    t_ns,
                    WORLD,
                    BODY,
                    (_finite(msg.x_m), _finite(msg.y_m), 0.0),
                    _about_z(_finite(msg.heading_rad)),
                ),
            )
            yield TF_TOPIC, t_ns, _transform(t_ns, BODY, FRAME, quat=_about_x(_finite(msg.roll_rad)))
        elif isinstance(msg, StateEstimate):
            yield TF_TOPIC, t_ns, _transform(t_ns, BODY, FRAME_ESTIMATE, quat=_about_x(_finite(msg.roll_rad)))
        elif isinstance(msg, LoopEvent):
            log = Log(
                level=Log.WARNING if msg.kind in WARNING_EVENTS else Log.INFO,
                message=f"{msg.kind}: {msg.detail}",
                name="sttw.loop",
            )
            log.timestamp.seconds, log.timestamp.nanos = divmod(t_ns, 1_000_000_000)
            yield LOG_TOPIC, t_ns, log.SerializeToString()
