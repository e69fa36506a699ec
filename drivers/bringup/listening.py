"""What a drive back-end hears in a listening window, and the checks of it (``sttw check``, pre-arm).

:func:`listen` reads a :class:`~drivers.hardware_io.HardwareIO` (nothing armed, nothing that
moves sent) into a :class:`Window`; :func:`axis_checks`, :func:`imu_checks` and
:func:`drift_pose_checks` judge it, each adding :class:`~sttw_stack.core.checks.CheckResult`
lines to a report (docs/deploy.md lists them). The bring-up check (:mod:`drivers.bringup.check`)
and the pre-arm checks (:mod:`drivers.bringup.prearm`) share them. The back-end is seen through
:class:`ListenedVehicle` (what these functions use of it), so the checks do not import the
back-end whose ``prearm`` runs them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from drivers.can_link import CanLink
from drivers.mavlink.imu import MavlinkImuLink
from drivers.odrive.axis import AxisConfig, OdriveAxes
from drivers.odrive.cansimple import Cmd, describe_axis_error, state_name
from sttw_stack.core.checks import CheckReport, CheckResult
from sttw_stack.core.clock import Clock
from sttw_stack.core.msgs import AttitudeSample, AxisFeedback, ImuSample, SensorFrame, SourceHealth

GRAVITY_M_S2 = 9.81
#: Pass thresholds (see the module docstring).
MIN_HEARTBEAT_HZ = 5.0
MIN_ENCODER_HZ = 50.0
RATE_TOLERANCE = 0.20
GRAVITY_TOLERANCE = 0.05
SIGN_ANGLE_RAD = math.radians(3.0)
SIGN_WHEEL_RAD_S = 1.0


class ListenedVehicle(Protocol):
    """What the checks use of a :class:`~drivers.hardware_io.HardwareIO` (open, not armed)."""

    clock: Clock
    options: Any  # its HardwareOptions
    axis_configs: list[AxisConfig]
    axes: OdriveAxes
    can: CanLink | None
    mavlink: MavlinkImuLink | None

    def read(self, timeout_s: float = 0.0) -> SensorFrame: ...

    def catch_up(self) -> list[Any]: ...

    def hold(self, messages: list[Any]) -> None: ...


@dataclass
class Window:
    """What arrived during one listening window (receive times on the HardwareIO's clock)."""

    t0_ns: int
    t1_ns: int = 0
    feedback: dict[str, list[AxisFeedback]] = field(default_factory=dict)
    heartbeats: dict[str, list[SourceHealth]] = field(default_factory=dict)
    imu: list[ImuSample] = field(default_factory=list)
    attitude: list[AttitudeSample] = field(default_factory=list)
    fc_heartbeats: list[SourceHealth] = field(default_factory=list)

    @property
    def span_s(self) -> float:
        return max(1e-9, (self.t1_ns - self.t0_ns) / 1e9)

    def add(self, msg: Any) -> None:
        if isinstance(msg, AxisFeedback):
            self.feedback.setdefault(msg.axis, []).append(msg)
        elif isinstance(msg, ImuSample):
            self.imu.append(msg)
        elif isinstance(msg, AttitudeSample):
            self.attitude.append(msg)
        elif isinstance(msg, SourceHealth):
            if msg.source.startswith("axis/") and not msg.detail.startswith("silent:"):
                self.heartbeats.setdefault(msg.source[5:], []).append(msg)
            elif msg.source == "imu" and msg.state != -1:
                self.fc_heartbeats.append(msg)

    def rate_hz(self, items: list[Any], settle_s: float = 0.0, device_time: bool = False) -> float:
        """Messages per second over the window, ignoring the first ``settle_s`` (a stream-rate change).

        ``device_time``: measure the spacing on the sender's own sample times (``sample_time_ns``)
        instead of the receive times, so a link (or a loaded simulator catching up with the wall
        clock) that delivers in bursts does not read as a fast sensor.
        """
        start = self.t0_ns + int(settle_s * 1e9)
        kept = [m for m in items if m.t_ns > start]
        times = [m.sample_time_ns if device_time else m.t_ns for m in kept]
        per_window = len(times) / max(1e-9, (self.t1_ns - start) / 1e9)
        if len(times) < 2 or times[-1] == times[0]:
            return per_window
        # first to last sample (no fence-post error); never more than the window's count allows,
        # so a source that fell silent part-way reads low
        return min(per_window, (len(times) - 1) / ((times[-1] - times[0]) / 1e9))


def listen(
    hw: ListenedVehicle,
    duration_s: float,
    wait: Callable[[], None] | None,
    on_start: Callable[[], None] | None = None,
    on_frame: Callable[[Any], None] | None = None,
) -> Window:
    """Read for ``duration_s`` of the HardwareIO's clock (bounded by wall time too).

    ``on_start()`` runs once the window is open; ``on_frame(frame)`` sees every SensorFrame read
    (the pre-arm check runs the estimator on them).
    """
    clock = hw.clock
    window = Window(clock.now_ns())
    end_ns = window.t0_ns + int(duration_s * 1e9)
    wall_deadline = time.monotonic() + duration_s + 10.0 + hw.options.lockstep_timeout_s
    if on_start is not None:
        on_start()
    while clock.now_ns() < end_ns and time.monotonic() < wall_deadline:
        if wait is not None:
            wait()
            frame = hw.read(0.0)
        else:
            frame = hw.read(0.02)
        if on_frame is not None:
            on_frame(frame)
        for msg in frame.messages:
            window.add(msg)
    window.t1_ns = max(clock.now_ns(), window.t0_ns + 1)
    return window


def ask_bus_voltage(hw: ListenedVehicle) -> None:
    """Get_Bus_Voltage_Current RTR requests to every axis (they move nothing); answers land in the drivers."""
    for frame in hw.axes.request_frames(Cmd.GET_BUS_VOLTAGE_CURRENT):
        hw.can.send(frame)


def mean_or_nan(values: list[float]) -> float:
    """The mean of ``values``; NaN for none (a quantity not measured in the window)."""
    return sum(values) / len(values) if values else math.nan


def axis_checks(
    report: CheckReport,
    hw: ListenedVehicle,
    w: Window,
    min_bus_voltage_v: float,
    require_bus_voltage: bool = False,
) -> None:
    """Per axis: heartbeat rate, state and error bits, encoder rate, bus voltage (see the module docstring).

    ``require_bus_voltage``: a live node that does not answer Get_Bus_Voltage_Current fails
    (the pre-arm check) instead of being skipped (the bring-up check).
    """
    for cfg in hw.axis_configs:
        name, driver = cfg.name, hw.axes.axes[cfg.name]
        where = f"node {cfg.node_id}"
        beats = w.heartbeats.get(name, [])
        hz = w.rate_hz(beats)
        report.add(
            f"{name}: heartbeat",
            hz >= MIN_HEARTBEAT_HZ,
            f"{hz:.1f} Hz from {where} (expect 10, pass >= {MIN_HEARTBEAT_HZ:g})"
            if beats
            else f"no heartbeat from {where} (check node_id, wiring, termination, bitrate)",
        )
        hb = driver.last_heartbeat
        if hb is None:
            report.add(f"{name}: state", False, f"unknown: no heartbeat from {where}")
        else:
            flags = [
                n
                for n, on in (
                    ("motor", hb.motor_error_flag),
                    ("encoder", hb.encoder_error_flag),
                    ("controller", hb.controller_error_flag),
                )
                if on
            ]
            problems = ([f"axis error {describe_axis_error(hb.axis_error)}"] if hb.axis_error else []) + (
                [f"{'/'.join(flags)} error flag"] if flags else []
            )
            report.add(
                f"{name}: state",
                not problems,
                f"{state_name(hb.axis_state)}, " + (", ".join(problems) if problems else "no errors"),
            )
        fb = w.feedback.get(name, [])
        hz = w.rate_hz(fb)
        report.add(
            f"{name}: encoder",
            hz >= MIN_ENCODER_HZ,
            f"{hz:.1f} Hz of encoder estimates (expect 100, pass >= {MIN_ENCODER_HZ:g}); "
            f"at {fb[-1].position_rad:+.3f} rad, {fb[-1].velocity_rad_s:+.3f} rad/s"
            if fb
            else f"no encoder estimates from {where}",
        )
        bus = driver.last_bus
        if bus is not None:
            report.add(
                f"{name}: bus voltage",
                bus.voltage_v > min_bus_voltage_v,
                f"{bus.voltage_v:.2f} V, {bus.current_a:+.2f} A (pass > {min_bus_voltage_v:g} V)",
            )
        elif beats:
            report.add(
                f"{name}: bus voltage",
                False if require_bus_voltage else None,
                "no answer to Get_Bus_Voltage_Current (firmware without RTR answers?)",
            )
        else:
            report.add(f"{name}: bus voltage", False, f"no answer: {where} is silent")


def imu_checks(
    report: CheckReport, hw: ListenedVehicle, w: Window, tolerance: float = RATE_TOLERANCE
) -> None:
    """The flight controller: HEARTBEAT, stream rates within ``tolerance`` of the requested ones (HIGHRES_IMU
    of each IMU: "imu" the primary, "imu 1", "imu 2" the others; a missing one that ``[io] imus`` expects
    is a warning), signing, gravity (the primary; each other IMU's agreement with it)."""
    opts = hw.options
    report.add(
        "imu: heartbeat",
        bool(w.fc_heartbeats),
        w.fc_heartbeats[-1].detail
        if w.fc_heartbeats
        else f"no flight-controller HEARTBEAT on {opts.mavlink}",
    )
    settle = min(0.5, w.span_s / 4)  # the flight controller changes its stream rates on our request
    by_imu: dict[int, list[ImuSample]] = {}
    for s in w.imu:
        by_imu.setdefault(s.imu_index, []).append(s)
    indices = sorted(set(range(opts.imus)) | set(by_imu))
    for index in indices:
        # IMU 0 (the primary, whose lane ATTITUDE is) keeps the single-IMU names
        name = "imu" if index == 0 else f"imu {index}"
        items = by_imu.get(index, [])
        if index > 0 and not items:
            report.warn(
                f"{name}: HIGHRES_IMU rate",
                f"no HIGHRES_IMU with id {index} ([io] imus = {opts.imus} expects it): the stack runs on "
                f"{len(by_imu)} IMU{'s' if len(by_imu) != 1 else ''}, without a spare for this one",
            )
            continue
        hz = w.rate_hz(items, settle, device_time=True)
        beyond = (
            "" if index < opts.imus else f"; not expected ([io] imus = {opts.imus}), decoded and voted on"
        )
        report.add(
            f"{name}: HIGHRES_IMU rate",
            abs(hz - opts.imu_rate_hz) <= tolerance * opts.imu_rate_hz,
            f"{hz:.1f} Hz, requested {opts.imu_rate_hz:g} Hz (pass within {tolerance:.0%}){beyond}",
        )
    hz = w.rate_hz(w.attitude, settle, device_time=True)
    report.add(
        "imu: ATTITUDE rate",
        abs(hz - opts.attitude_rate_hz) <= tolerance * opts.attitude_rate_hz,
        f"{hz:.1f} Hz, requested {opts.attitude_rate_hz:g} Hz (pass within {tolerance:.0%})",
    )
    stats = hw.mavlink.stats if hw.mavlink is not None else {}
    bad = stats.get("bad_frames", 0)
    if opts.mavlink_signing_key:
        ok = stats.get("frames_decoded", 0) > 0
        reason = hw.mavlink.decoder.last_bad_reason if hw.mavlink is not None else ""
        report.add(
            "imu: signing",
            ok,
            f"signed: {stats.get('frames_decoded', 0)} frames accepted, {bad} refused"
            if ok
            else (
                f"no signed frame accepted ({bad} refused{': ' + reason if reason else ''}); same key on "
                "both ends?"
            ),
        )
    else:
        report.add("imu: signing", True, "unsigned (no [io] mavlink_signing_key): info, not a failure")
    if not by_imu.get(0):
        report.add("imu: gravity", False, "no HIGHRES_IMU samples")
        return
    primary = gravity_check(report, "imu: gravity", by_imu[0])
    for index in indices[1:]:
        if by_imu.get(index):
            agreement_check(report, f"imu {index}: agreement", by_imu[index], primary)


def _mean_force(samples: list[ImuSample]) -> tuple[float, float, float]:
    ax, ay, az = (mean_or_nan([getattr(s, f"accel_{k}_m_s2") for s in samples]) for k in "xyz")
    return ax, ay, az


def agreement_check(
    report: CheckReport, name: str, samples: list[ImuSample], primary: tuple[float, float, float]
) -> None:
    """Another IMU's mean specific force within :data:`GRAVITY_TOLERANCE` of g of the primary's (the same
    board, the same motion): a wrongly mounted or flipped IMU differs by about 2 g, two biases by well
    under the tolerance (ICM-42688-P: +-20 mg per axis each)."""
    f = _mean_force(samples)
    d = math.dist(f, primary)
    report.add(
        name,
        d <= GRAVITY_TOLERANCE * GRAVITY_M_S2,
        f"f = ({f[0]:+.2f}, {f[1]:+.2f}, {f[2]:+.2f}) m/s^2, {d:.2f} m/s^2 from the primary's "
        f"(pass within {GRAVITY_TOLERANCE * GRAVITY_M_S2:.2f})",
    )


def skip_gravity(report: CheckReport, why: str) -> None:
    """Turn the gravity check of ``report`` into a skip saying ``why``: |f| = g only at rest, held in a
    drift the accelerometer also reads the turn's centripetal part (the IMUs' agreement still holds)."""
    report.checks = [
        CheckResult(c.name, "skip", f"{why}: {c.detail}") if c.name == "imu: gravity" else c
        for c in report.checks
    ]


def gravity_check(report: CheckReport, name: str, samples: list[ImuSample]) -> tuple[float, float, float]:
    """|mean specific force| = g within :data:`GRAVITY_TOLERANCE`, z negative (FRD), of one IMU's
    ``samples``; returns that mean (m/s^2)."""
    ax, ay, az = _mean_force(samples)
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    ok = abs(norm - GRAVITY_M_S2) <= GRAVITY_TOLERANCE * GRAVITY_M_S2 and az < 0
    hint = "" if az < 0 else " (z must be negative, FRD: is the IMU mounted upside down?)"
    report.add(
        name,
        ok,
        f"|f| = {norm:.2f} m/s^2 (pass within {GRAVITY_TOLERANCE:.0%} of 9.81), "
        f"f = ({ax:+.2f}, {ay:+.2f}, {az:+.2f}){hint}",
    )
    return ax, ay, az


def _named_axis(hw: ListenedVehicle, name: str) -> str | None:
    return name if name in hw.axes.axes else None


def _flip(axis: str) -> str:
    return f" (wrong sign: flip [io.axes.{axis}] direction)"


def drift_pose_checks(
    report: CheckReport, hw: ListenedVehicle, w: Window, yaw_rate_target_rad_s: float
) -> None:
    """``expect_pose="drift"``: the signs of the drift held at the start, turning with the sign of
    ``yaw_rate_target_rad_s`` (the schedule's first yaw-rate target; 0: nothing to compare with)."""
    yaw = float(yaw_rate_target_rad_s)
    if yaw == 0.0:
        for what in ("roll", "steer", "rear wheel", "front wheel"):
            report.add(f"pose: {what}", None, "no non-zero [targets] yaw_rate_rad_s to compare with")
        return
    s = 1.0 if yaw > 0 else -1.0
    turn = "right" if yaw > 0 else "left"
    roll = mean_or_nan([a.roll_rad for a in w.attitude])
    report.add(
        "pose: roll",
        bool(w.attitude) and s * roll > SIGN_ANGLE_RAD,
        f"{math.degrees(roll):+.1f} deg; drifting {turn} ({yaw:+g} rad/s) leans {turn}: expect "
        f"{'+' if s > 0 else '-'} beyond {math.degrees(SIGN_ANGLE_RAD):g} deg"
        if w.attitude
        else "no ATTITUDE",
    )
    steer = _named_axis(hw, "steer")
    fb = w.feedback.get(steer or "", [])
    delta = mean_or_nan([f.position_rad for f in fb])
    ok = bool(fb) and -s * delta > SIGN_ANGLE_RAD
    report.add(
        "pose: steer",
        ok,
        f"{math.degrees(delta):+.1f} deg; counter-steer: expect {'-' if s > 0 else '+'} beyond "
        f"{math.degrees(SIGN_ANGLE_RAD):g} deg" + ("" if ok else _flip("steer"))
        if fb
        else "no steer encoder estimates",
    )
    for what, axis in (("rear wheel", "rear"), ("front wheel", "front")):
        fb = w.feedback.get(_named_axis(hw, axis) or "", [])
        speed = mean_or_nan([f.velocity_rad_s for f in fb])
        ok = bool(fb) and speed < -SIGN_WHEEL_RAD_S
        report.add(
            f"pose: {what}",
            ok,
            f"{speed:+.2f} rad/s; rolling forward: expect < -{SIGN_WHEEL_RAD_S:g}"
            + ("" if ok else _flip(axis))
            if fb
            else f"no {axis} encoder estimates",
        )


#: The hand sign checks: (name, instruction, what must hold).
