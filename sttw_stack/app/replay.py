"""Offline replay of an MCAP log: ``ReplayIO`` (a VehicleIO) and the log-against-replay comparison.

A log written by :class:`~sttw_stack.telemetry.mcap_sink.McapSink` holds, per control
period and in the loop's order (:mod:`sttw_stack.loop.control_loop`), the sensor messages the loop read,
the simulator's truth (sim only), the estimate, reference, solver statistics, ``/command``
and ``/command/applied``. :class:`ReplayIO` hands those periods back to a new run, open
loop: every ``read()`` returns what the loop read in that period, ``write()`` returns the
command the recorded vehicle was given -- the recorded vehicle does not react to what the
new controller asks. So a replay answers "what would this estimator/controller have
computed on these measurements", not "what would the robot have done".

Periods are delimited by ``/command/applied`` (the last message of each period); a
period's frame time is its ``/command`` time (the loop stamps the command with the
frame's time). With raw frames in the log (``--io frames``, or ``log_raw`` on the robot)
and ``redecode`` on, the drivers (:class:`drivers.odrive.axis.OdriveAxes`,
:class:`drivers.mavlink.imu.MavlinkDecoder`, configured from the logged ``[io]`` axes) decode
the received frames again and their output replaces the logged decoded messages, so a
change in a driver can be tried on a recording.

The run configuration comes from the log (``sttw/run`` metadata, key ``document``:
:meth:`sttw_stack.app.config.RunConfig.to_document`); :func:`replay_config` turns it into a
replay run (``[io] backend = "replay"``) with overrides, and :func:`compare` measures the
new run against the log.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from sttw_stack.app.config import ConfigError, RunConfig, parse_config, table_from_mapping
from sttw_stack.app.plugins import io_class
from sttw_stack.core.clock import ManualClock
from sttw_stack.core.config import RunFacts
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import (
    AppliedCommand,
    AttitudeSample,
    AxisFeedback,
    CanFrame,
    GroundTruth,
    ImuSample,
    MavlinkBytes,
    MotorCommand,
    SensorFrame,
    SourceHealth,
    field_types,
    topic_of,
)
from sttw_stack.loop.interfaces import TruthSideChannel, VehicleIO
from sttw_stack.telemetry.log_reader import log_info, logged_document, read_messages
from sttw_stack.telemetry.sinks import Topics

#: The message types a VehicleIO puts into a frame (what the loop read): replayed as they are.
SENSOR_TYPES: tuple[type, ...] = (
    ImuSample,
    AttitudeSample,
    AxisFeedback,
    SourceHealth,
    CanFrame,
    MavlinkBytes,
)


def _estimators_record(msg: Any) -> bool:
    """An estimator's own health record (the EKF's "estimator/ekf": a friction change it detected).
    The loop published it; it is the recorded estimator's output, not anything the vehicle sent, so
    a replay, which reruns the estimator, does not replay it."""
    return isinstance(msg, SourceHealth) and msg.is_estimators


#: Topics of the loop's outputs that the comparison measures (in this order).
OUTPUT_TOPICS: tuple[str, ...] = (
    Topics.ESTIMATE,
    Topics.REFERENCE,
    Topics.SOLVER,
    Topics.COMMAND,
    Topics.APPLIED,
)
#: Fields not compared: wall time of a solve differs between any two runs by nature.
UNCOMPARED_FIELDS: frozenset[str] = frozenset({"t_ns", "solve_time_s"})
#: What a replay is not (said in every report).
OPEN_LOOP_NOTE = (
    "open loop: the sensor messages are the recorded run's and the recorded vehicle does not react "
    "to the replayed commands; differences show what the new estimator/controller computes on the "
    "same measurements, not how the robot would have moved"
)


class ReplayError(UserError):
    """A log that cannot be replayed as asked (no run configuration, no periods); one line."""


# ----------------------------------------------------------------------------------------
# The logged configuration


def logged_config(path: str | Path) -> RunConfig:
    """The run configuration the log was written by (validated as a file would be)."""
    return parse_config(logged_document(path), str(path))


# ----------------------------------------------------------------------------------------
# ReplayIO


@dataclass(frozen=True)
class ReplayOptions:
    """The ``[io]`` keys of ``backend = "replay"``.

    Attributes:
        path: the ``.mcap`` log to replay.
        redecode: rerun the drivers on the log's received raw frames (CAN, MAVLink) instead
            of replaying their decoded messages. Omitted: on when the log has raw frames.
    """

    path: str = ""
    redecode: bool | None = None

    def __post_init__(self) -> None:
        if not self.path:
            raise ConfigError("path: expected the .mcap log to replay")


@dataclass
class _Period:
    """One logged control period."""

    t_ns: int  # the frame time (the period's /command time)
    sensors: list[Any]
    truths: list[GroundTruth]
    applied: AppliedCommand


class _Redecoder:
    """The drivers, rerun on a log's received raw frames (see the module docstring).

    The decoded messages a driver produced in the recorded run are dropped and the driver's
    output for each received frame is put right after the frame, where the recorded run's
    HardwareIO put it; the axes' heartbeat supervision (``OdriveAxes.check``) runs at the
    end of every period. Sent frames and the MAVLink link's own records (its heartbeat-loss
    health) are replayed as logged: they are not decoded from anything received.
    """

    def __init__(self, config: RunConfig, can: bool, mavlink: bool) -> None:
        # The drivers are imported only when redecoding (python-can and pymavlink come with them).
        try:
            from drivers.mavlink.imu import MavlinkDecoder
            from drivers.odrive.axis import OdriveAxes, axes_from_tables
        except ModuleNotFoundError as exc:
            raise ConfigError(
                f"[io] redecode: cannot import the drivers ({exc}; install its dependencies)"
            ) from None
        options = config.io.options
        try:
            axes = axes_from_tables(options.get("axes"))
        except UserError as exc:
            raise ConfigError(f"[io] axes (of the logged run): {exc}") from None
        self.axes = OdriveAxes(axes, float(options.get("heartbeat_timeout_s", 0.3))) if can else None
        self.decoder = MavlinkDecoder() if mavlink else None
        # A frame never spans datagrams (UDP, the virtual bike's ByteLink); on a serial stream it may.
        url = str(options.get("mavlink", ""))
        self.datagram = config.io.name == "frames" or url.startswith(("udp", "mcast"))
        self.can_frames = 0
        self.mavlink_chunks = 0

    def _decoded(self, msg: Any) -> bool:
        """A message this redecoder regenerates (so the logged one is dropped)."""
        if self.axes is not None and (
            isinstance(msg, AxisFeedback) or isinstance(msg, SourceHealth) and msg.source.startswith("axis/")
        ):
            return True
        return self.decoder is not None and (
            isinstance(msg, (ImuSample, AttitudeSample))
            or isinstance(msg, SourceHealth)
            and msg.source == self.decoder.source
            and not msg.detail.startswith("no HEARTBEAT")
        )

    def period(self, messages: list[Any], t_ns: int) -> list[Any]:
        import can

        out: list[Any] = []
        for msg in messages:
            if self._decoded(msg):
                continue
            out.append(msg)
            if isinstance(msg, CanFrame) and msg.direction == "rx" and self.axes is not None:
                frame = can.Message(
                    arbitration_id=msg.arbitration_id,
                    data=msg.data,
                    is_remote_frame=msg.is_remote_frame,
                    is_extended_id=msg.is_extended_id,
                    timestamp=msg.t_ns / 1e9,
                )
                out.extend(self.axes.receive(frame, msg.t_ns))
                self.can_frames += 1
            elif isinstance(msg, MavlinkBytes) and msg.direction == "rx" and self.decoder is not None:
                out.extend(self.decoder.feed(msg.data, msg.t_ns, datagram=self.datagram))
                self.mavlink_chunks += 1
        if self.axes is not None:
            out.extend(self.axes.check(t_ns))
        return out


class ReplayIO(TruthSideChannel, VehicleIO):
    """A recorded log behind the VehicleIO contract, period by period, open loop.

    - ``read()`` returns the period's logged sensor messages (or the drivers' new decoding of
      its raw frames, with ``redecode``) in a frame stamped with the period's ``/command``
      time; the clock (a :class:`~sttw_stack.core.clock.ManualClock`) moves there.
    - ``write(cmd)`` ignores ``cmd`` for the vehicle's sake (a recording cannot react) and
      returns the period's logged applied command, so an estimator that uses the applied
      command sees what the recorded vehicle was given; the clock moves to the next period.
    - ``read_truth()``/``latest_truth()`` give the period's logged truth (sim logs), so the
      truth estimator, the survival check, summaries and plots work as in the recorded run.
    - A second ``read()`` in one period returns an empty frame (each message is read once).
    - Reading past the last period raises :class:`ReplayError`.

    Args:
        options: the ``[io]`` keys (:class:`ReplayOptions`).
    """

    def __init__(self, options: ReplayOptions) -> None:
        self.options = options
        self.path = Path(options.path)
        self.clock = ManualClock()
        self._periods: Iterator[_Period] | None = None
        self._current: _Period | None = None
        self._consumed = False  # the current period's messages were read
        self.period_ns = 0
        self.periods = 0  # periods the log holds
        self.periods_read = 0
        self.messages_replayed = 0
        self.redecoder: _Redecoder | None = None

    @classmethod
    def from_config(cls, options: Mapping[str, Any], facts: RunFacts) -> ReplayIO:
        """``[io] backend = "replay"``: the keys of :class:`ReplayOptions` (the run's facts are the log's)."""
        return cls(table_from_mapping(ReplayOptions, options, "io"))

    def open(self) -> None:
        """Check the log and its configuration; position before the first period (clock at its time)."""
        info = log_info(self.path)
        logged = logged_config(self.path)
        counts = {t.topic: t.count for t in info.topics}
        self.periods = counts.get(Topics.APPLIED, 0)
        if not self.periods:
            raise ReplayError(f"{self.path}: the log holds no control period (no {Topics.APPLIED} messages)")
        self.period_ns = int(round(logged.controller_mpc.dt_s * 1e9))
        raw = {"can": topic_of(CanFrame) in counts, "mavlink": topic_of(MavlinkBytes) in counts}
        redecode = self.options.redecode if self.options.redecode is not None else any(raw.values())
        if redecode and not any(raw.values()):
            raise ConfigError(f"[io] redecode: {self.path} holds no raw frames to decode again")
        self.redecoder = _Redecoder(logged, raw["can"], raw["mavlink"]) if redecode else None
        self._periods = self._read_periods()
        self._current = next(self._periods, None)
        if self._current is None:
            raise ReplayError(f"{self.path}: the log holds no complete control period")
        # The schedule starts at the first frame: build_run reads the clock here for the
        # controller's start_ns, as the recorded run did right before its first read.
        self.clock = ManualClock(self._current.t_ns)

    @property
    def imu_mount_m(self) -> tuple[float, float] | None:
        """The IMU mount (m) the recorded run's back-end gave its estimator, or None where it gave
        none (the estimator then used the model's COM, or its ``[estimator]`` keys, as here too).

        The mount is not a configuration key of the log, so without this a replayed EKF modelled
        the accelerometer at another point than the recorded one and its estimate differed from
        the first period (a frames log's roll by ~1e-5 rad), though every input was the same."""
        logged = logged_config(self.path)
        return io_class(logged.io.name).imu_mount_for(logged.vehicle)

    def _read_periods(self) -> Iterator[_Period]:
        """The log's periods in order (messages after the last /command/applied are not a period)."""
        sensors: list[Any] = []
        truths: list[GroundTruth] = []
        command_ns: int | None = None
        for topic, msg in read_messages(self.path):
            if topic == Topics.APPLIED:
                t_ns = command_ns if command_ns is not None else msg.t_ns
                yield _Period(t_ns, sensors, truths, msg)
                sensors, truths, command_ns = [], [], None
            elif topic == Topics.COMMAND:
                command_ns = msg.t_ns
            elif topic == Topics.TRUTH:
                truths.append(msg)
            elif isinstance(msg, SENSOR_TYPES) and not _estimators_record(msg):
                sensors.append(msg)

    def close(self) -> None:
        self._periods = None

    def read(self, timeout_s: float = 0.0) -> SensorFrame:
        """The period's sensor messages, in the recorded order, stamped with its frame time (no waiting)."""
        period = self._current
        if period is None:
            raise ReplayError(f"{self.path}: replayed past the log's last period ({self.periods} periods)")
        self.clock.set(max(self.clock.now_ns(), period.t_ns))
        if self._consumed:  # a second read in one period: nothing arrived since the first
            return SensorFrame(self.clock.now_ns(), ())
        self._consumed = True
        messages = period.sensors
        if self.redecoder is not None:
            messages = self.redecoder.period(messages, period.t_ns)
        self.clear_truth()
        for truth in period.truths:
            self.record_truth(truth)
        self.messages_replayed += len(messages) + len(period.truths)
        self.periods_read += 1
        return SensorFrame(period.t_ns, tuple(messages))

    def write(self, cmd: MotorCommand) -> AppliedCommand:
        """The logged applied command of this period (``cmd`` reaches no vehicle); time moves to the next
        period."""
        period = self._current
        if period is None:
            raise ReplayError(f"{self.path}: write past the log's last period")
        self._current = next(self._periods, None) if self._periods is not None else None
        self._consumed = False
        self.clock.set(
            max(self.clock.now_ns(), self._current.t_ns if self._current else period.t_ns + self.period_ns)
        )
        return period.applied

    def safe_stop(self) -> None:
        """Nothing to stop: a recording drives no motor (the recorded run ended in its own safe state)."""
        return None

    @property
    def counters(self) -> dict[str, int]:
        """Periods read of the log's total, messages handed out, raw frames decoded again."""
        out = {
            "periods": self.periods,
            "periods_replayed": self.periods_read,
            "messages_replayed": self.messages_replayed,
        }
        if self.redecoder is not None:
            out.update(
                {
                    "can_frames_redecoded": self.redecoder.can_frames,
                    "mavlink_chunks_redecoded": self.redecoder.mavlink_chunks,
                }
            )
        return out


# ----------------------------------------------------------------------------------------
# A replay run's configuration


def replay_config(
    path: str | Path, overrides: Mapping[str, Mapping[str, Any]] | None = None, log_path: str | None = None
) -> RunConfig:
    """The logged run as a replay: ``[io]`` the replay of ``path``, ``overrides`` applied.

    ``overrides``: table -> {key: value}, applied to the logged document as a file's keys
    would be (unknown keys and bad values refused by :func:`~sttw_stack.app.config.parse_config`
    with one line). ``[io]`` takes only the replay's ``redecode``. The run lasts as many
    periods as the log holds; the MPC's deadline is not enforced (a replay must not depend on
    the machine's load; ``controller.enforce_deadline = true`` restores it). Telemetry is
    only ``log_path`` (an MCAP log of the replay), never the recorded run's sinks: those
    would overwrite the recording.
    """
    document = logged_document(path)
    document = {name: dict(table) if isinstance(table, dict) else table for name, table in document.items()}
    logged = parse_config(document, str(path))
    document.setdefault("controller", {})["enforce_deadline"] = False
    io: dict[str, Any] = {"backend": "replay", "path": str(path)}
    for table, values in (overrides or {}).items():
        if table == "io":
            unknown = sorted(set(values) - {"redecode"})
            if unknown:
                raise ConfigError(
                    f"{path}: [io] {unknown[0]}: a replay's [io] is the log (only redecode may be set)"
                )
            io.update(values)
            continue
        document.setdefault(table, {})
        if not isinstance(document[table], dict):
            raise ConfigError(f"{path}: [{table}]: expected a table")
        document[table].update(values)
    document["io"] = io
    # "memory": the replay's record keeps every period (compare() sets it against the whole log;
    # a run's record would keep its last [telemetry] memory_history_s only)
    document["telemetry"] = (
        {"sinks": ["memory", "mcap"], "mcap_path": str(log_path)} if log_path else {"sinks": ["memory"]}
    )
    periods = {t.topic: t.count for t in log_info(path).topics}.get(Topics.APPLIED, 0)
    document.setdefault("run", {})["duration_s"] = max(periods, 1) * logged.controller_mpc.dt_s
    config = parse_config(document, str(path))
    if config.controller_mpc.dt_s != logged.controller_mpc.dt_s:
        raise ConfigError(
            f"{path}: [controller] dt_s: a replay keeps the log's period ({logged.controller_mpc.dt_s:g} s)"
        )
    return config


# ----------------------------------------------------------------------------------------
# Comparing a replay with the log


def _numeric_fields(cls: type) -> list[str]:
    return [name for name, kind in field_types(cls) if kind in (int, float) and name not in UNCOMPARED_FIELDS]


def _difference(old: list[Any], new: list[Any]) -> dict[str, Any]:
    """Per numeric field: rms and max |new - old| over the common periods (NaN on both sides: equal)."""
    n = min(len(old), len(new))
    out: dict[str, Any] = {"count_log": len(old), "count_replay": len(new), "fields": {}}
    if not n:
        return out
    for name in _numeric_fields(type(old[0])):
        diffs = []
        nan_mismatch = 0
        for a, b in zip(old[:n], new[:n]):
            x, y = float(getattr(a, name)), float(getattr(b, name))
            if math.isnan(x) and math.isnan(y):
                diffs.append(0.0)
            elif math.isfinite(x) and math.isfinite(y):
                diffs.append(abs(x - y))
            else:
                nan_mismatch += 1  # NaN or infinite on one side only: no number measures it
        entry: dict[str, Any] = {
            "rms": math.sqrt(sum(d * d for d in diffs) / len(diffs)) if diffs else 0.0,
            "max": max(diffs, default=0.0),
        }
        if nan_mismatch:
            entry["non_finite_mismatches"] = nan_mismatch
        out["fields"][name] = entry
    return out


def _bits(msg: Any) -> tuple:
    """A message's fields as exact values (repr of a float round-trips its bits, -0.0 included)."""
    return tuple(repr(getattr(msg, f.name)) for f in fields(msg))


def compare(path: str | Path, sink: Any) -> dict[str, Any]:
    """The replay's outputs (``sink``: its MemorySink) against the log's.

    Returns ``commands_identical`` (every ``/command`` bit for bit, same count) and, per
    topic of :data:`OUTPUT_TOPICS`, the message counts and each numeric field's ``rms`` and
    ``max`` absolute difference over the periods both have (``solve_time_s`` left out:
    wall time).
    """
    logged: dict[str, list[Any]] = {topic: [] for topic in OUTPUT_TOPICS}
    for topic, msg in read_messages(path, OUTPUT_TOPICS):
        logged[topic].append(msg)
    old_cmd, new_cmd = logged[Topics.COMMAND], sink.messages(Topics.COMMAND)
    identical = len(old_cmd) == len(new_cmd) and all(_bits(a) == _bits(b) for a, b in zip(old_cmd, new_cmd))
    first = next((i for i, (a, b) in enumerate(zip(old_cmd, new_cmd)) if _bits(a) != _bits(b)), None)
    return {
        "commands_identical": identical,
        "first_different_command": first,
        "differences": {topic: _difference(logged[topic], sink.messages(topic)) for topic in OUTPUT_TOPICS},
    }
