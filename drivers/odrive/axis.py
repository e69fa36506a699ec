"""ODrive axes in the paper's units: configuration, conversions, the steer setpoint, the driver.

This is the one place where motor turns become joint radians. Per axis (an
:class:`AxisConfig`): ``motor_turns = joint_rad / (2 pi) * gear_ratio * direction``, the
same factor for positions and velocities. Joint units follow the paper: the steer angle
delta (positive turns the front wheel right) and wheel spins about body +y (forward
rolling is negative); ``direction`` is whatever sign makes the motor's positive turn match.

Roles are data, not axis names: ``control_mode`` says how the axis is driven
("position": the driver integrates a commanded rate into a clamped position setpoint and
sends the rate as velocity feed-forward; "velocity": Set_Input_Vel; "encoder": only read),
and ``command_field`` says which :class:`~sttw_stack.core.msgs.MotorCommand` field drives it.

Time is always the caller's ``t_ns`` (the I/O source's injected clock), never the wall clock.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from typing import Any

import can

from drivers.odrive import cansimple as odrive
from drivers.odrive.cansimple import AxisError, AxisState, BadFrame, Cmd, ControlMode, InputMode
from sttw_stack.core.actuators import ActuatorLimits
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import (
    IMPLAUSIBLE_SOURCE,
    AppliedCommand,
    AxisFeedback,
    BusVoltage,
    MotorCommand,
    SourceHealth,
)

TAU = 2.0 * math.pi

#: control_mode -> (ODrive ControlMode, the MotorCommand field that drives it by default).
CONTROL_MODES: dict[str, tuple[ControlMode | None, str]] = {
    "position": (ControlMode.POSITION_CONTROL, "steer_rate_rad_s"),
    "velocity": (ControlMode.VELOCITY_CONTROL, "rear_wheel_rad_s"),
    "encoder": (None, ""),
}
_COMMAND_FIELDS = tuple(f.name for f in fields(MotorCommand) if f.name != "t_ns")


class OdriveConfigError(UserError):
    """A refused ODrive axis configuration; the one-line message names the axis and field."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclass(frozen=True)
class AxisConfig:
    """One ODrive axis of the robot.

    Attributes:
        name: the axis name in messages ("steer", "rear", "front"); AxisFeedback.axis.
        node_id: CAN Simple node id, 0..63.
        gear_ratio: motor turns per joint turn (wheel turn or steer turn), > 0.
        direction: +1 or -1, the sign from the joint's paper-signed angle to motor turns.
        control_mode: "position", "velocity" or "encoder" (reports only, never commanded).
        max_velocity_rad_s: joint velocity limit (rad/s): the commanded rate (position) or
            speed (velocity) is clamped to it; required finite for commanded axes.
        max_angle_rad: joint angle limit of a position axis (the setpoint stays within +-it).
        command_field: the MotorCommand field that drives the axis ("" for encoder axes);
            defaults by control_mode: position -> steer_rate_rad_s, velocity -> rear_wheel_rad_s.
        input_mode: the ODrive InputMode sent when arming (default PASSTHROUGH).
        max_accel_rad_s2: plausibility only: the fastest the joint's measured velocity can
            change (rad/s^2); an encoder estimate whose velocity jumped faster is refused as
            corrupted (:class:`Plausibility`). ``inf`` (the default of a new axis) turns the check off.
    """

    name: str
    node_id: int
    gear_ratio: float
    direction: int
    control_mode: str
    max_velocity_rad_s: float = math.inf
    max_angle_rad: float = math.nan
    command_field: str | None = None
    input_mode: int = int(InputMode.PASSTHROUGH)
    max_accel_rad_s2: float = math.inf

    def __post_init__(self) -> None:
        where = f"axis {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise OdriveConfigError(f"axis name must be a non-empty string, got {self.name!r}")
        if (
            not isinstance(self.node_id, int)
            or isinstance(self.node_id, bool)
            or not 0 <= self.node_id <= odrive.MAX_NODE_ID
        ):
            raise OdriveConfigError(
                f"{where}: node_id must be an integer 0..{odrive.MAX_NODE_ID}, got {self.node_id!r}"
            )
        if not _is_number(self.gear_ratio) or not math.isfinite(self.gear_ratio) or self.gear_ratio <= 0:
            raise OdriveConfigError(
                f"{where}: gear_ratio must be a finite number > 0 (motor turns per joint turn), got "
                f"{self.gear_ratio!r}"
            )
        if self.direction not in (1, -1) or isinstance(self.direction, bool):
            raise OdriveConfigError(f"{where}: direction must be +1 or -1, got {self.direction!r}")
        if self.control_mode not in CONTROL_MODES:
            raise OdriveConfigError(
                f"{where}: control_mode must be one of {', '.join(CONTROL_MODES)}, got {self.control_mode!r}"
            )
        commanded = self.control_mode != "encoder"
        if (
            not _is_number(self.max_velocity_rad_s)
            or not self.max_velocity_rad_s > 0
            or (commanded and not math.isfinite(self.max_velocity_rad_s))
        ):
            need = "a finite number > 0" if commanded else "a number > 0"
            raise OdriveConfigError(
                f"{where}: max_velocity_rad_s must be {need}, got {self.max_velocity_rad_s!r}"
            )
        if self.control_mode == "position":
            if (
                not _is_number(self.max_angle_rad)
                or not math.isfinite(self.max_angle_rad)
                or self.max_angle_rad <= 0
            ):
                raise OdriveConfigError(
                    f"{where}: max_angle_rad must be a finite number > 0 for a position axis, got "
                    f"{self.max_angle_rad!r}"
                )
        field_ = CONTROL_MODES[self.control_mode][1] if self.command_field is None else self.command_field
        if commanded and field_ not in _COMMAND_FIELDS:
            raise OdriveConfigError(
                f"{where}: command_field must be one of {', '.join(_COMMAND_FIELDS)}, got {field_!r}"
            )
        if not commanded and field_:
            raise OdriveConfigError(f"{where}: an encoder axis takes no command_field, got {field_!r}")
        object.__setattr__(self, "command_field", field_)
        if not _is_number(self.max_accel_rad_s2) or not self.max_accel_rad_s2 > 0:
            raise OdriveConfigError(
                f"{where}: max_accel_rad_s2 must be a number > 0 (inf: no check), got "
                f"{self.max_accel_rad_s2!r}"
            )
        if self.input_mode not in tuple(InputMode) or isinstance(self.input_mode, bool):
            raise OdriveConfigError(
                f"{where}: input_mode must be an ODrive InputMode 0..8, got {self.input_mode!r}"
            )

    @classmethod
    def from_dict(cls, name: str, table: dict) -> AxisConfig:
        """Build from a configuration table (e.g. TOML ``[io.axes.steer]``); unknown keys are refused."""
        known = {f.name for f in fields(cls)} - {"name"}
        unknown = sorted(set(table) - known)
        if unknown:
            raise OdriveConfigError(
                f"axis {name!r}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})"
            )
        try:
            return cls(name=name, **table)
        except TypeError as exc:  # a missing required key
            raise OdriveConfigError(f"axis {name!r}: {exc}") from None

    @property
    def odrive_control_mode(self) -> ControlMode | None:
        """The ODrive ControlMode this axis is armed in (None for an encoder axis)."""
        return CONTROL_MODES[self.control_mode][0]

    @property
    def commanded(self) -> bool:
        """The axis is driven by a MotorCommand field (not encoder-only)."""
        return self.control_mode != "encoder"


def joint_to_motor(config: AxisConfig, joint: float) -> float:
    """Joint rad (or rad/s) -> motor turns (or turns/s): ``joint / 2pi * gear_ratio * direction``."""
    return joint / TAU * config.gear_ratio * config.direction


def motor_to_joint(config: AxisConfig, motor: float) -> float:
    """Motor turns (or turns/s) -> joint rad (or rad/s); the inverse of :func:`joint_to_motor`."""
    return motor * TAU / (config.gear_ratio * config.direction)


def _clamp(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)


# ----------------------------------------------------------------------------------------
# The steer setpoint


@dataclass(frozen=True)
class SetpointStep:
    """One :meth:`SteerSetpoint.step`: the new setpoint (rad, end of the period), the position
    to send (rad, the period's midpoint), the rate to feed forward (rad/s; 0 when the setpoint
    is held at its limit) and whether the limit clamped it."""

    setpoint_rad: float
    send_rad: float
    rate_rad_s: float
    clamped: bool


class SteerSetpoint:
    """Integrates a commanded steer rate into a position setpoint within +-max_angle_rad.

    The MPC commands the rate deltadot; a position-controlled servo wants a position. The
    setpoint integrates the rate (clamped to +-max_rate_rad_s) over each period and stays
    within the angle limit; at the limit the feed-forward is 0, so the servo is not pushed
    into the end stop by a rate it cannot follow.

    What is sent is the period's midpoint, not its end: an ODrive in passthrough input mode
    jumps to a new setpoint at once, so sending the end position makes the steer lead the
    MPC's planned ramp by half a period and overshoot it; on the virtual bike that lead
    made the drift MPC oscillate and the robot fall within 3 s. The midpoint centres the
    staircase of setpoints on the ramp (the rate goes along as velocity feed-forward).
    """

    def __init__(self, max_angle_rad: float, max_rate_rad_s: float, initial_rad: float = 0.0) -> None:
        self.max_angle_rad = float(max_angle_rad)
        self.max_rate_rad_s = float(max_rate_rad_s)
        self._setpoint = 0.0
        self.reset(initial_rad)

    @property
    def setpoint_rad(self) -> float:
        """The current setpoint (rad)."""
        return self._setpoint

    def reset(self, rad: float) -> None:
        """Restart from ``rad`` (clamped to the limit), e.g. the measured angle when arming."""
        self._setpoint = _clamp(float(rad), self.max_angle_rad) if math.isfinite(rad) else 0.0

    def step(self, rate_rad_s: float, dt_s: float) -> SetpointStep:
        """Advance by ``dt_s`` seconds at ``rate_rad_s``; ValueError for non-finite inputs or dt < 0."""
        if not math.isfinite(rate_rad_s) or not math.isfinite(dt_s) or dt_s < 0:
            raise ValueError(
                f"SteerSetpoint.step: rate {rate_rad_s!r} and dt {dt_s!r} must be finite, dt >= 0"
            )
        rate = _clamp(rate_rad_s, self.max_rate_rad_s)
        start = self._setpoint
        target = start + rate * dt_s
        self._setpoint = _clamp(target, self.max_angle_rad)
        clamped = self._setpoint != target
        return SetpointStep(self._setpoint, 0.5 * (start + self._setpoint), 0.0 if clamped else rate, clamped)


# ----------------------------------------------------------------------------------------
# Plausibility of decoded values


#: A measured velocity beyond this many times the axis' limit is refused (the firmware's own
#: overspeed check trips at vel_limit_tolerance = 1.2; the margin covers the encoder's noise).
VELOCITY_FACTOR = 1.5
#: Jump bounds allow this many times the limit x the elapsed time: frames drained in one read
#: share its time stamp (so the elapsed time is taken as at least ``sample_period_s``), and a
#: frame lost between two that arrive together doubles their real spacing.
JUMP_FACTOR = 2.0
#: Absolute slack of the jump bounds: position (rad) and velocity (rad/s), above the encoder's noise.
POSITION_SLACK_RAD = 0.02
VELOCITY_SLACK_RAD_S = 1.0
#: Every AxisError bit firmware 0.5.6 defines; any other bit cannot come from a drive.
KNOWN_AXIS_ERRORS = sum(int(flag) for flag in AxisError)


class Plausibility:
    """Refuses decoded values that cannot be physical: a frame corrupted past the CRC (a buggy node).

    CAN's 15-bit CRC catches line errors; a node that garbles its own payload (or a gateway that
    does) gets its frames through. This is the check on what such a frame decodes to, in joint
    units, against the axis' own limits (:class:`AxisConfig`):

    - encoder estimate: ``|velocity| > VELOCITY_FACTOR * max_velocity_rad_s``; a position jump
      from the last accepted estimate beyond ``JUMP_FACTOR * v * dt + POSITION_SLACK_RAD``
      (``v`` the axis' velocity limit, or for an axis without one the larger of the two
      measured speeds); a velocity jump beyond ``JUMP_FACTOR * max_accel_rad_s2 * dt +
      VELOCITY_SLACK_RAD_S``. ``dt`` is the elapsed time, at least ``sample_period_s``.
      Two estimates in a row that agree with each other but not with the reference mean the
      reference was the bad one: the newer is accepted and becomes the reference (no lock-out).
    - heartbeat: AxisError bits that firmware 0.5.6 does not define, an AxisState it does not
      have, or a motor / encoder / controller error flag with no axis error bit (the firmware
      sets its axis' aggregate bit, MOTOR_FAILED / ENCODER_FAILED / CONTROLLER_FAILED, with the
      component's error in the same call).

    Values a byte flip can produce inside those bounds (the low mantissa bytes of a float) are
    indistinguishable from a real reading and pass: physics cannot tell them apart either.
    """

    def __init__(self, config: AxisConfig, sample_period_s: float = 0.01) -> None:
        self.config = config
        self.sample_period_ns = int(round(sample_period_s * 1e9))
        self._ref: tuple[int, float, float] | None = None  # (t_ns, pos rad, vel rad/s) last accepted
        self._candidate: tuple[int, float, float] | None = None  # the last refused one

    def _problem(self, ref: tuple[int, float, float], t_ns: int, pos: float, vel: float) -> str | None:
        cfg = self.config
        dt = max(t_ns - ref[0], self.sample_period_ns) / 1e9
        speed = (
            cfg.max_velocity_rad_s if math.isfinite(cfg.max_velocity_rad_s) else max(abs(vel), abs(ref[2]))
        )
        limit = JUMP_FACTOR * speed * dt + POSITION_SLACK_RAD
        if math.isfinite(pos) and math.isfinite(ref[1]) and abs(pos - ref[1]) > limit:
            return f"position jump {pos - ref[1]:+.4g} rad in {dt * 1e3:.0f} ms (plausible {limit:.3g})"
        limit = JUMP_FACTOR * cfg.max_accel_rad_s2 * dt + VELOCITY_SLACK_RAD_S
        if abs(vel - ref[2]) > limit:
            return f"velocity jump {vel - ref[2]:+.4g} rad/s in {dt * 1e3:.0f} ms (plausible {limit:.3g})"
        return None

    def forget(self) -> None:
        """Drop the reference: the next estimate is judged on its own (after frames that sat in a
        receive queue while nobody read it, e.g. the MPC's build: their positions are stale, and
        the elapsed time between two frames read at once says nothing about when they were sent)."""
        self._ref = self._candidate = None

    def encoder(self, t_ns: int, pos: float, vel: float) -> str | None:
        """Why the estimate (joint rad, rad/s at ``t_ns``) cannot be physical, else None (accepted)."""
        vmax = VELOCITY_FACTOR * self.config.max_velocity_rad_s
        if abs(vel) > vmax:
            return f"velocity {vel:.4g} rad/s beyond {vmax:.4g} ({VELOCITY_FACTOR:g} x max_velocity_rad_s)"
        problem = None if self._ref is None else self._problem(self._ref, t_ns, pos, vel)
        if (
            problem is not None
            and self._candidate is not None
            and self._problem(self._candidate, t_ns, pos, vel) is None
        ):
            problem = None  # two in a row agree: the reference was the corrupted one
        if problem is None:
            self._ref, self._candidate = (t_ns, pos, vel), None
        else:
            self._candidate = (t_ns, pos, vel)
        return problem

    @staticmethod
    def heartbeat(hb: odrive.Heartbeat) -> str | None:
        """Why the heartbeat cannot come from a firmware 0.5.6 drive, else None."""
        unknown = hb.axis_error & ~KNOWN_AXIS_ERRORS
        if unknown:
            return f"axis error bits 0x{unknown:x} that the firmware does not define"
        if hb.axis_state not in tuple(AxisState):
            return f"axis state {hb.axis_state}, which the firmware does not have"
        if not hb.axis_error and (hb.motor_error_flag or hb.encoder_error_flag or hb.controller_error_flag):
            return "an error flag without an axis error bit"
        return None


# ----------------------------------------------------------------------------------------
# One axis


@dataclass(frozen=True)
class AxisCommand:
    """What :meth:`OdriveAxisDriver.command` sent and what the wire carries.

    Attributes:
        frames: the frames to send (one Set_Input_Pos or Set_Input_Vel).
        applied: the commanded quantity as applied, in joint units (the steer rate fed
            forward, or the wheel speed), decoded back from the frame (float32 / 0.001
            rounding, clamping and saturation included).
        setpoint_rad: a position axis's setpoint as the wire carries it (NaN otherwise).
        clamped: a limit (velocity, angle) changed the command.
        saturated: a Set_Input_Pos feed-forward exceeded the int16 range and was clamped.
        substituted: the command was not finite and was replaced by 0 (hold / stop).
    """

    frames: tuple[can.Message, ...]
    applied: float
    setpoint_rad: float = math.nan
    clamped: bool = False
    saturated: bool = False
    substituted: bool = False


class OdriveAxisDriver:
    """One ODrive axis: decoded frames in -> AxisFeedback / SourceHealth; commands -> frames.

    Feed it the decoded messages addressed to its node (:class:`OdriveAxes` does the
    dispatch). Each Get_Encoder_Estimates becomes an AxisFeedback in joint units carrying
    the latest heartbeat's axis state and error; each heartbeat becomes a SourceHealth.
    """

    def __init__(
        self, config: AxisConfig, heartbeat_timeout_s: float = 0.3, sample_period_s: float = 0.01
    ) -> None:
        self.config = config
        self.heartbeat_timeout_ns = int(heartbeat_timeout_s * 1e9)
        self.plausibility = Plausibility(config, sample_period_s)
        #: decoded frames refused as implausible (:class:`Plausibility`)
        self.implausible_frames = 0
        self.source = f"axis/{config.name}"
        self.last_heartbeat: odrive.Heartbeat | None = None
        self.last_heartbeat_t_ns: int | None = None
        self.last_feedback: AxisFeedback | None = None
        self.last_iq: odrive.Iq | None = None
        self.last_bus: odrive.BusVoltageCurrent | None = None
        self.ignored_frames = 0
        self._stale = False
        #: set once a heartbeat shows closed loop after arm_frames(); leaving it is a fault.
        self._expect_closed_loop = False
        self._armed_requested = False
        #: the drive was switched to TORQUE_CONTROL by :meth:`torque_command` (until armed again)
        self.torque_mode = False
        self.setpoint: SteerSetpoint | None = None
        if config.control_mode == "position":
            self.setpoint = SteerSetpoint(config.max_angle_rad, config.max_velocity_rad_s)

    # -- receiving ----------------------------------------------------------------------

    def handle(self, msg: odrive.Decoded, t_ns: int) -> list[AxisFeedback | SourceHealth | BusVoltage]:
        """The stack messages one decoded frame of this node yields (stamped ``t_ns``): an encoder
        estimate, a heartbeat's health, a Get_Bus_Voltage_Current answer's BusVoltage."""
        if isinstance(msg, odrive.EncoderEstimates):
            hb = self.last_heartbeat
            pos, vel = (
                motor_to_joint(self.config, msg.pos_turns),
                motor_to_joint(self.config, msg.vel_turns_s),
            )
            problem = self.plausibility.encoder(t_ns, pos, vel)
            if problem is not None:
                return [self._implausible(t_ns, "encoder estimate", problem)]
            feedback = AxisFeedback(
                t_ns, self.config.name, pos, vel, hb.axis_state if hb else -1, hb.axis_error if hb else 0
            )
            self.last_feedback = feedback
            return [feedback]
        if isinstance(msg, odrive.Heartbeat):
            problem = self.plausibility.heartbeat(msg)
            if problem is not None:
                return [self._implausible(t_ns, "heartbeat", problem)]
            return [self._health(msg, t_ns)]
        if isinstance(msg, odrive.Iq):
            self.last_iq = msg
        elif isinstance(msg, odrive.BusVoltageCurrent):
            self.last_bus = msg
            return [BusVoltage(t_ns, self.source, msg.voltage_v, msg.current_a)]
        else:  # master -> axis commands (another master, or our own frames looped back)
            self.ignored_frames += 1
        return []

    def _implausible(self, t_ns: int, what: str, problem: str) -> SourceHealth:
        """The record of a refused frame: source ``"can"``, not ok, detail ``"implausible axis/steer
        ..."``."""
        self.implausible_frames += 1
        return SourceHealth(
            t_ns, IMPLAUSIBLE_SOURCE, False, -1, 0, f"implausible {self.source} {what}: {problem}"
        )

    def _health(self, hb: odrive.Heartbeat, t_ns: int) -> SourceHealth:
        self.last_heartbeat, self.last_heartbeat_t_ns, self._stale = hb, t_ns, False
        closed = hb.axis_state == AxisState.CLOSED_LOOP_CONTROL
        if closed and self._armed_requested:
            self._expect_closed_loop = True
        flags = [
            name
            for name, on in (
                ("motor", hb.motor_error_flag),
                ("encoder", hb.encoder_error_flag),
                ("controller", hb.controller_error_flag),
            )
            if on
        ]
        problems = []
        if hb.axis_error:
            problems.append(f"axis error {odrive.describe_axis_error(hb.axis_error)}")
        if flags:
            problems.append(f"{'/'.join(flags)} error flag")
        if self._expect_closed_loop and not closed:
            problems.append("left closed loop")
        detail = odrive.state_name(hb.axis_state) + ("" if not problems else ": " + ", ".join(problems))
        return SourceHealth(t_ns, self.source, not problems, hb.axis_state, hb.axis_error, detail)

    def restart_clock(self, t_ns: int) -> None:
        """The caller's clock was replaced by one with another epoch (a HardwareIO that found a
        lock-step bike follows its time from now on): a node heard before counts as heard at
        ``t_ns`` of the new clock, so its silence timeout runs from now and not from a time the
        new clock reaches only later, and the plausibility reference (a time on the old clock) is
        dropped."""
        if self.last_heartbeat_t_ns is not None:
            self.last_heartbeat_t_ns = t_ns
        self._stale = False
        self.plausibility.forget()

    def check(self, t_ns: int) -> list[SourceHealth]:
        """A not-ok SourceHealth when the heartbeat has been silent longer than the timeout
        (once per silence; a new heartbeat ends it)."""
        last = self.last_heartbeat_t_ns
        if self._stale or (last is not None and t_ns - last <= self.heartbeat_timeout_ns):
            return []
        if last is None and t_ns <= self.heartbeat_timeout_ns:
            return []  # not started yet: give the node one timeout from t = 0
        self._stale = True
        since = "never heard" if last is None else f"no heartbeat for {(t_ns - last) / 1e9:.3f} s"
        state = self.last_heartbeat.axis_state if self.last_heartbeat else -1
        return [SourceHealth(t_ns, self.source, False, state, 0, f"silent: {since}")]

    # -- commanding ---------------------------------------------------------------------

    def command(self, value: float, dt_s: float) -> AxisCommand:
        """Frames for one period's command ``value`` (joint units of ``command_field``).

        Position axis: ``value`` is the joint rate (rad/s) integrated over ``dt_s`` into the
        setpoint, sent as Set_Input_Pos(setpoint, vel_ff=rate, torque_ff=0). Velocity axis:
        ``value`` is the joint speed (rad/s), clamped, sent as Set_Input_Vel. A non-finite
        value becomes 0 (hold the setpoint / stop) and is reported as ``substituted``.
        """
        cfg = self.config
        if not cfg.commanded:
            raise ValueError(f"axis {cfg.name!r} is an encoder axis and takes no command")
        substituted = not math.isfinite(value)
        value = 0.0 if substituted else float(value)
        if self.setpoint is not None:
            step = self.setpoint.step(value, dt_s)
            frame, sat = odrive.encode_set_input_pos(
                cfg.node_id, joint_to_motor(cfg, step.send_rad), joint_to_motor(cfg, step.rate_rad_s), 0.0
            )
            wire = odrive.decode(frame)
            return AxisCommand(
                (frame,),
                motor_to_joint(cfg, wire.vel_ff_turns_s),
                motor_to_joint(cfg, wire.pos_turns),
                clamped=step.clamped or abs(value) > cfg.max_velocity_rad_s,
                saturated=sat.any,
                substituted=substituted,
            )
        speed = _clamp(value, cfg.max_velocity_rad_s)
        frame = odrive.encode_set_input_vel(cfg.node_id, joint_to_motor(cfg, speed), 0.0)
        wire = odrive.decode(frame)
        return AxisCommand(
            (frame,), motor_to_joint(cfg, wire.vel_turns_s), clamped=speed != value, substituted=substituted
        )

    def torque_command(self, joint_torque_nm: float) -> AxisCommand:
        """Frames for one period of torque control at ``joint_torque_nm`` (N m on the joint, paper signs).

        The first call switches the drive to TORQUE_CONTROL (Set_Controller_Mode, PASSTHROUGH); every
        call sends Set_Input_Vel(0, torque_ff = the motor torque): in TORQUE_CONTROL firmware 0.5.6 takes
        the torque setpoint from ``input_torque``, which Set_Input_Vel's float32 Torque_FF sets (as
        Set_Input_Pos's int16 one does, 1 mN m steps). The drive stays in torque control until it is
        armed again (:meth:`arm_frames` sends the configured mode). ``applied`` is the joint torque as
        the wire carries it (float32); a non-finite torque becomes 0 (the steer free) and is reported as
        ``substituted``.
        """
        cfg = self.config
        if not cfg.commanded:
            raise ValueError(f"axis {cfg.name!r} is an encoder axis and takes no command")
        substituted = not math.isfinite(joint_torque_nm)
        torque = 0.0 if substituted else float(joint_torque_nm)
        frames = []
        if not self.torque_mode:
            frames.append(
                odrive.encode_set_controller_mode(
                    cfg.node_id, ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH
                )
            )
            self.torque_mode = True
        frame = odrive.encode_set_input_vel(cfg.node_id, 0.0, torque / (cfg.gear_ratio * cfg.direction))
        frames.append(frame)
        wire = odrive.decode(frame)
        return AxisCommand(
            tuple(frames), wire.torque_ff_nm * cfg.gear_ratio * cfg.direction, substituted=substituted
        )

    def arm_frames(self) -> list[can.Message]:
        """Set_Controller_Mode, a zero/hold setpoint, then Set_Axis_State CLOSED_LOOP_CONTROL.

        A position axis restarts its setpoint from the last measured angle, so arming
        never snaps the steering. Encoder axes are never armed ([]).
        """
        cfg = self.config
        if not cfg.commanded:
            return []
        self._armed_requested, self._expect_closed_loop = True, False
        self.torque_mode = False
        frames = [odrive.encode_set_controller_mode(cfg.node_id, cfg.odrive_control_mode, cfg.input_mode)]
        if self.setpoint is not None:
            self.setpoint.reset(self.last_feedback.position_rad if self.last_feedback else 0.0)
        frames.extend(self.command(0.0, 0.0).frames)
        frames.append(odrive.encode_set_axis_state(cfg.node_id, AxisState.CLOSED_LOOP_CONTROL))
        return frames

    def rearm_frames(self, since_ns: int) -> list[can.Message]:
        """Arming again while the drive has not confirmed closed loop (a frame of the first attempt
        read wrong by the drive, or lost), once a heartbeat received after ``since_ns`` (when the
        arming was last sent) says so: :meth:`arm_frames`, after Clear_Errors when that heartbeat's
        only error is INVALID_STATE (what a Set_Axis_State whose requested state the drive read
        garbled latches in firmware 0.5.6; no other error is cleared: a drive fault stays latched
        and the arming fails). An axis whose heartbeat shows closed loop, or that has not sent one
        since (a drive is not asked twice before it answered), gets its hold setpoint again (it
        feeds the drive's watchdog while the others arm); [] for encoder axes."""
        if not self.config.commanded:
            return []
        hb = self.last_heartbeat
        told = hb is not None and self.last_heartbeat_t_ns is not None and self.last_heartbeat_t_ns > since_ns
        if not told or hb.axis_state == AxisState.CLOSED_LOOP_CONTROL:
            return list(self.command(0.0, 0.0).frames)
        clear = (
            [self.clear_errors_frame()] if hb is not None and hb.axis_error == AxisError.INVALID_STATE else []
        )
        return clear + self.arm_frames()

    def disarm_frames(self) -> list[can.Message]:
        """Set_Axis_State IDLE (the motor stops driving); [] for encoder axes."""
        self._armed_requested = self._expect_closed_loop = False
        if not self.config.commanded:
            return []
        return [odrive.encode_set_axis_state(self.config.node_id, AxisState.IDLE)]

    def estop_frame(self) -> can.Message:
        """Estop for this node."""
        self._armed_requested = self._expect_closed_loop = False
        return odrive.encode_estop(self.config.node_id)

    def clear_errors_frame(self) -> can.Message:
        """Clear_Errors for this node."""
        return odrive.encode_clear_errors(self.config.node_id)

    def request_frame(self, cmd: Cmd) -> can.Message:
        """An RTR request (Get_Encoder_Estimates, Get_Iq, Get_Bus_Voltage_Current) for this node."""
        return odrive.encode_request(self.config.node_id, cmd)


# ----------------------------------------------------------------------------------------
# All axes on one bus


@dataclass(frozen=True)
class CommandFrames:
    """What :meth:`OdriveAxes.command` sends for one MotorCommand.

    Attributes:
        frames: the frames, in axis order.
        applied: the command as the wire carries it (NaN for a field no axis drives).
        per_axis: each commanded axis's :class:`AxisCommand`.
    """

    frames: tuple[can.Message, ...]
    applied: AppliedCommand
    per_axis: dict[str, AxisCommand] = field(default_factory=dict)

    @property
    def saturated(self) -> tuple[str, ...]:
        """Names of the axes whose feed-forward saturated."""
        return tuple(name for name, c in self.per_axis.items() if c.saturated)

    @property
    def clamped(self) -> tuple[str, ...]:
        """Names of the axes a limit clamped."""
        return tuple(name for name, c in self.per_axis.items() if c.clamped)


class OdriveAxes:
    """Every ODrive axis of the robot on one bus: frames in, messages out; commands in, frames out.

    Counters: ``frames`` (all received), ``bad_frames`` (refused by the codec; nothing else
    changes), ``foreign_frames`` (valid, but for a node id no axis has), ``last_bad``,
    :attr:`implausible_frames` (decoded, refused by an axis' :class:`Plausibility`; each is a
    not-ok SourceHealth of source ``"can"`` instead of its message). ``sample_period_s``: the
    drives' ``encoder_rate_ms`` (the plausibility bounds' shortest elapsed time).
    """

    def __init__(
        self, configs: Iterable[AxisConfig], heartbeat_timeout_s: float = 0.3, sample_period_s: float = 0.01
    ) -> None:
        configs = list(configs)
        for attr, what in (("name", "name"), ("node_id", "node id")):
            values = [getattr(c, attr) for c in configs]
            dupes = sorted({v for v in values if values.count(v) > 1}, key=str)
            if dupes:
                raise OdriveConfigError(f"axes: {what} {dupes[0]!r} is used by more than one axis")
        fields_ = [c.command_field for c in configs if c.commanded]
        dupes = sorted({f for f in fields_ if fields_.count(f) > 1})
        if dupes:
            raise OdriveConfigError(f"axes: command_field {dupes[0]!r} drives more than one axis")
        self.axes: dict[str, OdriveAxisDriver] = {
            c.name: OdriveAxisDriver(c, heartbeat_timeout_s, sample_period_s) for c in configs
        }
        self._by_node = {d.config.node_id: d for d in self.axes.values()}
        self.frames = 0
        self.bad_frames = 0
        self.foreign_frames = 0
        self.last_bad: BadFrame | None = None

    def receive(self, msg: can.Message, t_ns: int) -> list[AxisFeedback | SourceHealth]:
        """Decode one received frame and return what it yields (never raises)."""
        self.frames += 1
        decoded = odrive.decode(msg)
        if isinstance(decoded, BadFrame):
            self.bad_frames += 1
            self.last_bad = decoded
            return []
        axis = self._by_node.get(decoded.node_id)
        if axis is None:
            self.foreign_frames += 1
            return []
        return axis.handle(decoded, t_ns)

    def forget_plausibility_references(self) -> None:
        """Every axis' :meth:`Plausibility.forget` (call after draining a queue of stale frames)."""
        for axis in self.axes.values():
            axis.plausibility.forget()

    def restart_clock(self, t_ns: int) -> None:
        """Every axis' :meth:`OdriveAxisDriver.restart_clock` (the clock changed its epoch)."""
        for axis in self.axes.values():
            axis.restart_clock(t_ns)

    @property
    def implausible_frames(self) -> int:
        """Decoded frames refused as implausible, all axes."""
        return sum(axis.implausible_frames for axis in self.axes.values())

    def check(self, t_ns: int) -> list[SourceHealth]:
        """Heartbeat-timeout health records of every axis (see :meth:`OdriveAxisDriver.check`)."""
        return [h for axis in self.axes.values() for h in axis.check(t_ns)]

    def command(self, cmd: MotorCommand, dt_s: float, steer_torque_nm: float | None = None) -> CommandFrames:
        """Frames for ``cmd`` over one period of ``dt_s`` seconds and the command as applied.

        ``steer_torque_nm`` (N m on the steer joint): the axis that takes the steer rate is driven in
        torque control at that torque instead (:meth:`OdriveAxisDriver.torque_command`); its field of
        the applied command is then NaN (no rate goes on the wire)."""
        applied = {name: math.nan for name in _COMMAND_FIELDS}
        per_axis, frames = {}, []
        for axis in self.axes.values():
            if axis.config.commanded:
                if steer_torque_nm is not None and axis.config.command_field == "steer_rate_rad_s":
                    result = axis.torque_command(steer_torque_nm)
                    per_axis[axis.config.name] = result
                    frames.extend(result.frames)
                    continue
                result = axis.command(getattr(cmd, axis.config.command_field), dt_s)
                per_axis[axis.config.name] = result
                frames.extend(result.frames)
                applied[axis.config.command_field] = result.applied
        return CommandFrames(tuple(frames), AppliedCommand(cmd.t_ns, **applied), per_axis)

    def arm_frames(self) -> list[can.Message]:
        """Arm every commanded axis (see :meth:`OdriveAxisDriver.arm_frames`)."""
        return [f for axis in self.axes.values() for f in axis.arm_frames()]

    def rearm_frames(self, since_ns: int) -> list[can.Message]:
        """Arm again every commanded axis not yet in closed loop (:meth:`OdriveAxisDriver.rearm_frames`)."""
        return [f for axis in self.axes.values() for f in axis.rearm_frames(since_ns)]

    def disarm_frames(self) -> list[can.Message]:
        """Every commanded axis to IDLE: the safe stop."""
        return [f for axis in self.axes.values() for f in axis.disarm_frames()]

    def estop_frames(self) -> list[can.Message]:
        """Estop to every axis."""
        return [axis.estop_frame() for axis in self.axes.values()]

    def clear_errors_frames(self) -> list[can.Message]:
        """Clear_Errors to every axis."""
        return [axis.clear_errors_frame() for axis in self.axes.values()]

    def request_frames(self, cmd: Cmd) -> list[can.Message]:
        """The same RTR request to every axis."""
        return [axis.request_frame(cmd) for axis in self.axes.values()]


# ----------------------------------------------------------------------------------------
# The robot's axes from configuration


#: The axes of the paper's robot, and the virtual bike's mechanics (node ids 0, 1, 2; limits
#: as the bike's servos: 6 rad/s and 45 deg of steer, 200 rad/s of rear wheel, which are
#: :data:`sttw_stack.core.actuators.TABLE_ONE_ACTUATORS`; another robot's come from
#: :func:`default_axis_tables`). ``max_accel_rad_s2`` (plausibility only) is about 4x (steer),
#: 6x (rear) and 8x (front) the fastest change measured on the virtual bike's drift, exit
#: manoeuvre and braking (760, 350 and 66 rad/s^2 from one 10 ms estimate to the next).
DEFAULT_AXES: dict[str, dict[str, Any]] = {
    "steer": {
        "node_id": 0,
        "gear_ratio": 10.0,
        "direction": 1,
        "control_mode": "position",
        "max_velocity_rad_s": 6.0,
        "max_angle_rad": math.radians(45.0),
        "max_accel_rad_s2": 3000.0,
    },
    "rear": {
        "node_id": 1,
        "gear_ratio": 5.0,
        "direction": -1,
        "control_mode": "velocity",
        "max_velocity_rad_s": 200.0,
        "max_accel_rad_s2": 2000.0,
    },
    "front": {
        "node_id": 2,
        "gear_ratio": 1.0,
        "direction": -1,
        "control_mode": "encoder",
        "max_accel_rad_s2": 500.0,
    },
}


def default_axis_tables(limits: ActuatorLimits | None = None) -> dict[str, dict[str, Any]]:
    """:data:`DEFAULT_AXES` with the joint limits of ``limits`` (None: the paper's robot's).

    The steer axis' ``max_velocity_rad_s`` / ``max_angle_rad`` are the steering servo's rate
    and angle limits, the rear axis' ``max_velocity_rad_s`` the rear wheel's speed limit, so
    a robot whose actuators are derived from its vehicle parameters
    (:func:`sttw_stack.core.actuators.derive_actuator_limits`) gets axes that clamp alike.
    """
    tables = {name: dict(values) for name, values in DEFAULT_AXES.items()}
    if limits is not None:
        tables["steer"].update(
            max_velocity_rad_s=limits.steer_rate_max_rad_s, max_angle_rad=limits.steer_max_rad
        )
        tables["rear"].update(max_velocity_rad_s=limits.rear_wheel_max_rad_s)
    return tables


def axes_from_tables(
    tables: dict[str, Any] | None,
    allowed: tuple[str, ...] | None = None,
    limits: ActuatorLimits | None = None,
) -> list[AxisConfig]:
    """``[io.axes.NAME]`` tables, each laid over :func:`default_axis_tables` of ``limits`` (None:
    :data:`DEFAULT_AXES`, the paper's robot) of that name, as AxisConfigs.

    ``allowed``: the only axis names accepted (None: any name, a new one needing every key).
    Raises :class:`OdriveConfigError` whose message starts ``[io.axes...]`` and names the key.
    """
    tables = dict(tables or {})
    if allowed is not None:
        unknown = sorted(set(tables) - set(allowed))
        if unknown:
            raise OdriveConfigError(f"[io.axes] {unknown[0]}: unknown axis (expected {', '.join(allowed)})")
    merged = default_axis_tables(limits)
    for name, values in tables.items():
        if not isinstance(values, dict):
            raise OdriveConfigError(f"[io.axes] {name}: expected a table of axis keys, got {values!r}")
        merged[name] = {**merged.get(name, {}), **values}
    axes = []
    for name, values in merged.items():
        try:
            axes.append(AxisConfig.from_dict(name, values))
        except OdriveConfigError as exc:
            raise OdriveConfigError(f"[io.axes.{name}] {exc}") from None
    return axes
