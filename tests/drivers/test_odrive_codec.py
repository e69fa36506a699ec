"""The ODrive codec, axis configuration, conversions, steer setpoint and axis driver."""

from __future__ import annotations

import math
import struct

import can
import pytest

from drivers.odrive import cansimple as odrive
from drivers.odrive.axis import (
    AxisConfig,
    OdriveAxes,
    OdriveAxisDriver,
    OdriveConfigError,
    SteerSetpoint,
    joint_to_motor,
    motor_to_joint,
)
from drivers.odrive.cansimple import AxisState, BadFrame, Cmd, ControlMode, InputMode
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AxisFeedback, MotorCommand, SourceHealth

STEER = AxisConfig("steer", 1, 10.0, -1, "position", max_velocity_rad_s=5.0, max_angle_rad=0.5)
REAR = AxisConfig("rear", 2, 2.0, 1, "velocity", max_velocity_rad_s=60.0)
FRONT = AxisConfig("front", 3, 1.0, -1, "encoder")


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


# ----------------------------------------------------------------------------------------
# Codec


@pytest.mark.parametrize("node_id", [0, 1, 37, 63])
def test_every_message_round_trips_through_its_frame(node_id: int) -> None:
    cases = [
        (
            odrive.encode_heartbeat(node_id, 0x4800, 8, True, False, True, True),
            odrive.Heartbeat(node_id, 0x4800, 8, True, False, True, True),
        ),
        (
            odrive.encode_encoder_estimates(node_id, 12.5, -3.25),
            odrive.EncoderEstimates(node_id, 12.5, -3.25),
        ),
        (odrive.encode_iq(node_id, 1.5, -0.5), odrive.Iq(node_id, 1.5, -0.5)),
        (
            odrive.encode_bus_voltage_current(node_id, 24.0, 0.75),
            odrive.BusVoltageCurrent(node_id, 24.0, 0.75),
        ),
        (odrive.encode_estop(node_id), odrive.Estop(node_id)),
        (odrive.encode_clear_errors(node_id), odrive.ClearErrors(node_id)),
        (
            odrive.encode_set_axis_state(node_id, AxisState.CLOSED_LOOP_CONTROL),
            odrive.SetAxisState(node_id, 8),
        ),
        (
            odrive.encode_set_controller_mode(node_id, ControlMode.VELOCITY_CONTROL, InputMode.VEL_RAMP),
            odrive.SetControllerMode(node_id, 2, 2),
        ),
        (
            odrive.encode_set_input_pos(node_id, 0.5, 1.234, -0.5)[0],
            odrive.SetInputPos(node_id, 0.5, 1.234, -0.5),
        ),
        (odrive.encode_set_input_vel(node_id, -7.5, 0.25), odrive.SetInputVel(node_id, -7.5, 0.25)),
        (odrive.encode_set_limits(node_id, 10.0, 20.0), odrive.SetLimits(node_id, 10.0, 20.0)),
        (odrive.encode_request(node_id, Cmd.GET_IQ), odrive.Request(node_id, Cmd.GET_IQ)),
    ]
    for frame, expected in cases:
        assert not frame.is_extended_id and frame.arbitration_id >> 5 == node_id
        assert odrive.decode(frame) == expected


def test_decoded_enums_and_flags_are_plain_ints_and_bools() -> None:
    # cantools returns NamedSignalValue for signals with a value table (== 8 is False).
    hb = odrive.decode(odrive.encode_heartbeat(0, 0x800, 8))
    assert type(hb.axis_state) is int and hb.axis_state == 8
    assert type(hb.axis_error) is int and hb.axis_error == 0x800
    assert type(hb.motor_error_flag) is bool
    mode = odrive.decode(odrive.encode_set_controller_mode(0, 3, 1))
    assert type(mode.control_mode) is int and type(mode.input_mode) is int


def test_floats_travel_as_float32() -> None:
    est = odrive.decode(odrive.encode_encoder_estimates(0, 0.1, 1 / 3))
    assert est.pos_turns == f32(0.1) != 0.1
    assert est.vel_turns_s == f32(1 / 3)


@pytest.mark.parametrize(
    "value, raw, saturated",
    [
        (32.767, 32767, False),
        (-32.768, -32768, False),
        (32.768, 32767, True),
        (40.0, 32767, True),
        (-40.0, -32768, True),
        (1e9, 32767, True),
        (0.0004, 0, False),
        (0.0006, 1, False),
        (-1.2345, -1234, False),
    ],
)
def test_feed_forwards_saturate_instead_of_wrapping(value: float, raw: int, saturated: bool) -> None:
    frame, sat = odrive.encode_set_input_pos(4, 1.0, value, -value)
    vel_raw, torque_raw = struct.unpack_from("<hh", frame.data, 4)
    assert vel_raw == raw and sat.vel_ff is saturated
    assert torque_raw == min(max(round(-value * 1000), -32768), 32767)
    assert sat.torque_ff is (
        abs(round(-value * 1000)) > 32767 + (value > 0)
    )  # -32.768 fits, +32.768 does not
    assert sat.any is (sat.vel_ff or sat.torque_ff)
    decoded = odrive.decode(frame)
    assert decoded.vel_ff_turns_s == pytest.approx(raw * 0.001)
    assert math.copysign(1, decoded.vel_ff_turns_s) == math.copysign(1, value) or raw == 0


def test_encoders_refuse_non_finite_values_and_bad_node_ids() -> None:
    with pytest.raises(ValueError, match="pos_turns"):
        odrive.encode_set_input_pos(0, math.nan)
    with pytest.raises(ValueError, match="feed-forward"):
        odrive.encode_set_input_pos(0, 0.0, math.inf)
    with pytest.raises(ValueError, match="vel_turns_s"):
        odrive.encode_set_input_vel(0, math.nan)
    with pytest.raises(ValueError, match="node_id"):
        odrive.encode_estop(64)
    with pytest.raises(ValueError, match="cannot be requested"):
        odrive.encode_request(0, Cmd.SET_INPUT_VEL)


def _msg(arb: int, data: bytes = b"", **kw) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


@pytest.mark.parametrize(
    "frame, reason",
    [
        (_msg(0x29, bytes(8), is_extended_id=True), "extended"),
        (_msg(0x23, bytes(8)), "unknown cmd"),  # 0x03 Get_Motor_Error is not in our subset
        (_msg(0x3F, bytes(8)), "unknown cmd"),
        (_msg(0x29, bytes(7)), "7 bytes"),
        (_msg(0x21, b""), "0 bytes"),
        (_msg(0x27, bytes(3)), "3 bytes"),
        (_msg(0x29, struct.pack("<ff", math.nan, 0.0)), "Pos_Estimate is nan"),
        (_msg(0x2D, struct.pack("<ff", 1.0, math.inf)), "Input_Torque_FF is inf"),
        (_msg(0x2D, bytes(8), is_remote_frame=True), "not a Get_"),
        (_msg(0x2D, bytes(12)), "at most 8"),
        (_msg(0x2D, bytes(12), is_fd=True), "FD"),
        (_msg(0x2D, bytes(8), is_error_frame=True), "error frame"),
    ],
)
def test_bad_frames_are_results_with_a_reason_never_exceptions(frame: can.Message, reason: str) -> None:
    result = odrive.decode(frame)
    assert isinstance(result, BadFrame) and reason in result.reason


def test_rtr_frame_with_a_payload_is_bad() -> None:
    frame = odrive.encode_request(1, Cmd.GET_IQ)
    frame.data = bytearray(8)  # python-can's constructor drops an RTR payload; assignment does not
    assert "payload" in odrive.decode(frame).reason


def test_short_commands_carrying_their_signals_are_accepted_like_the_firmware() -> None:
    # ODrive's newer docs send Set_Axis_State as struct.pack('<I', 8): 4 bytes.
    assert odrive.decode(_msg(0x27, struct.pack("<I", 8))) == odrive.SetAxisState(1, 8)
    assert odrive.decode(_msg(0x22, bytes(8))) == odrive.Estop(1)  # a payload on Estop is ignored


def test_describe_axis_error_names_bits() -> None:
    assert odrive.describe_axis_error(0) == "NONE"
    assert odrive.describe_axis_error(0x4800) == "WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED"
    assert odrive.describe_axis_error(0x10000001) == "INVALID_STATE|0x10000000"


# ----------------------------------------------------------------------------------------
# Axis configuration and conversions


@pytest.mark.parametrize(
    "change, field",
    [
        ({"node_id": 64}, "node_id"),
        ({"node_id": True}, "node_id"),
        ({"node_id": 1.0}, "node_id"),
        ({"gear_ratio": 0.0}, "gear_ratio"),
        ({"gear_ratio": math.inf}, "gear_ratio"),
        ({"gear_ratio": "10"}, "gear_ratio"),
        ({"direction": 0}, "direction"),
        ({"control_mode": "torque"}, "control_mode"),
        ({"max_velocity_rad_s": math.inf}, "max_velocity_rad_s"),
        ({"max_velocity_rad_s": -1.0}, "max_velocity_rad_s"),
        ({"max_angle_rad": math.nan}, "max_angle_rad"),
        ({"max_angle_rad": 0.0}, "max_angle_rad"),
        ({"command_field": "t_ns"}, "command_field"),
        ({"input_mode": 9}, "input_mode"),
        ({"name": ""}, "name"),
    ],
)
def test_axis_config_refusals_are_one_line_user_errors_naming_the_field(change: dict, field: str) -> None:
    base = dict(
        name="steer",
        node_id=1,
        gear_ratio=10.0,
        direction=-1,
        control_mode="position",
        max_velocity_rad_s=5.0,
        max_angle_rad=0.5,
    )
    with pytest.raises(OdriveConfigError) as err:
        AxisConfig(**{**base, **change})
    assert isinstance(err.value, UserError) and field in str(err.value) and "\n" not in str(err.value)


def test_axis_config_from_dict_and_role_defaults() -> None:
    cfg = AxisConfig.from_dict(
        "rear",
        {
            "node_id": 2,
            "gear_ratio": 2.0,
            "direction": 1,
            "control_mode": "velocity",
            "max_velocity_rad_s": 60.0,
        },
    )
    assert (
        cfg == REAR
        and cfg.command_field == "rear_wheel_rad_s"
        and cfg.odrive_control_mode == ControlMode.VELOCITY_CONTROL
    )
    assert STEER.command_field == "steer_rate_rad_s" and FRONT.command_field == "" and not FRONT.commanded
    with pytest.raises(OdriveConfigError, match="unknown key 'gear'"):
        AxisConfig.from_dict("rear", {"gear": 2})
    with pytest.raises(OdriveConfigError, match="axis 'rear'"):
        AxisConfig.from_dict("rear", {"node_id": 2})
    with pytest.raises(OdriveConfigError, match="encoder axis takes no command_field"):
        AxisConfig("front", 3, 1.0, 1, "encoder", command_field="rear_wheel_rad_s")


def test_conversions_apply_gear_ratio_and_direction_and_invert() -> None:
    # One joint turn is gear_ratio motor turns, with the configured sign.
    assert joint_to_motor(STEER, 2 * math.pi) == pytest.approx(-10.0)
    assert joint_to_motor(REAR, -math.pi) == pytest.approx(-1.0)  # forward rolling (negative spin)
    for cfg in (STEER, REAR, FRONT):
        for x in (-3.0, 0.0, 0.7):
            assert motor_to_joint(cfg, joint_to_motor(cfg, x)) == pytest.approx(x)


# ----------------------------------------------------------------------------------------
# Steer setpoint


def test_steer_setpoint_integrates_clamps_and_zeroes_feed_forward_at_the_limit() -> None:
    sp = SteerSetpoint(max_angle_rad=0.5, max_rate_rad_s=2.0)
    step = sp.step(1.0, 0.1)
    assert step.setpoint_rad == pytest.approx(0.1) and step.rate_rad_s == 1.0 and not step.clamped
    step = sp.step(10.0, 0.1)  # rate limited to 2 rad/s
    assert step.setpoint_rad == pytest.approx(0.3) and step.rate_rad_s == 2.0
    assert step.send_rad == pytest.approx(0.2)  # what goes on the wire: the period's midpoint
    step = sp.step(2.0, 0.2)  # would reach 0.7: held at 0.5, no feed-forward
    assert step.setpoint_rad == 0.5 and step.rate_rad_s == 0.0 and step.clamped
    step = sp.step(-1.0, 0.1)  # back inside: moves and feeds forward again
    assert step.setpoint_rad == pytest.approx(0.4) and step.rate_rad_s == -1.0 and not step.clamped
    sp.reset(-3.0)
    assert sp.setpoint_rad == -0.5
    with pytest.raises(ValueError):
        sp.step(math.nan, 0.01)


# ----------------------------------------------------------------------------------------
# The axis driver


def test_driver_turns_frames_into_feedback_and_health_in_joint_units() -> None:
    axes = OdriveAxes([STEER, REAR, FRONT])
    assert axes.receive(odrive.encode_encoder_estimates(2, 1.0, -4.0), 5) == [
        AxisFeedback(5, "rear", math.pi, -4 * math.pi, -1, 0)
    ]  # no heartbeat yet: state unknown
    [health] = axes.receive(odrive.encode_heartbeat(2, 0, AxisState.CLOSED_LOOP_CONTROL), 10)
    assert health == SourceHealth(10, "axis/rear", True, 8, 0, "CLOSED_LOOP_CONTROL")
    [fb] = axes.receive(odrive.encode_encoder_estimates(1, -2.5, 10.0), 20)
    assert fb.axis == "steer" and fb.position_rad == pytest.approx(0.5 * math.pi)  # -2.5 / (-10) turn
    assert fb.velocity_rad_s == pytest.approx(-2 * math.pi) and fb.axis_state == -1
    [health] = axes.receive(odrive.encode_heartbeat(3, 0x800, AxisState.IDLE, motor_error_flag=True), 30)
    assert not health.ok and health.error_flags == 0x800
    assert "WATCHDOG_TIMER_EXPIRED" in health.detail and "motor" in health.detail
    [fb] = axes.receive(odrive.encode_encoder_estimates(3, 1.0, 1.0), 40)
    assert (fb.axis, fb.axis_state, fb.axis_error) == ("front", 1, 0x800)
    axes.receive(odrive.encode_iq(1, 2.0, 1.5), 50)
    assert axes.axes["steer"].last_iq == odrive.Iq(1, 2.0, 1.5)
    assert axes.receive(odrive.encode_encoder_estimates(9, 1.0, 1.0), 60) == [] and axes.foreign_frames == 1
    assert (
        axes.receive(_msg(0x21, bytes(3)), 70) == []
        and axes.bad_frames == 1
        and "3 bytes" in axes.last_bad.reason
    )
    assert axes.frames == 8


def test_health_reports_leaving_closed_loop_after_arming_and_silence() -> None:
    driver = OdriveAxisDriver(REAR, heartbeat_timeout_s=0.3)
    driver.arm_frames()
    assert (
        driver.handle(odrive.Heartbeat(2, 0, 1, False, False, False, True), 0).pop().ok
    )  # not armed yet: fine
    assert driver.handle(odrive.Heartbeat(2, 0, 8, False, False, False, True), 100_000_000).pop().ok
    health = driver.handle(odrive.Heartbeat(2, 0, 1, False, False, False, True), 200_000_000).pop()
    assert not health.ok and "left closed loop" in health.detail
    assert driver.check(500_000_000) == []
    [silent] = driver.check(600_000_000)
    assert not silent.ok and "silent" in silent.detail and driver.check(700_000_000) == []  # once per silence
    assert (
        OdriveAxisDriver(FRONT).check(int(0.2e9)) == []
        and not OdriveAxisDriver(FRONT).check(int(0.4e9))[0].ok
    )


def test_after_the_clock_changes_its_epoch_silence_and_jumps_count_on_the_new_clock() -> None:
    """A heartbeat and an estimate stamped 5 s on a wall clock, then the clock becomes a bike's that
    reads 0.1 s: restart_clock(0.1 s) counts the node as heard now, and the next estimate is judged
    on its own (the wheel turned while the stack waited; against the old stamp it reads as a jump)."""
    axes = OdriveAxes([REAR], heartbeat_timeout_s=0.3)
    rear = axes.axes["rear"]
    axes.receive(odrive.encode_heartbeat(2, 0, 1), 5_000_000_000)
    axes.receive(odrive.encode_encoder_estimates(2, 0.0, -4.0), 5_000_000_000)
    axes.restart_clock(100_000_000)
    assert axes.check(350_000_000) == []  # heard 0.25 s ago on the new clock
    [out] = axes.receive(odrive.encode_encoder_estimates(2, -8.0, -4.0), 110_000_000)
    assert isinstance(out, AxisFeedback) and rear.implausible_frames == 0
    [silent] = axes.check(450_000_000)
    assert not silent.ok and "no heartbeat for 0.350 s" in silent.detail


def test_commands_become_frames_and_report_what_the_wire_carries() -> None:
    axes = OdriveAxes([STEER, REAR, FRONT])
    result = axes.command(MotorCommand(7, 1.0, -30.0), 0.01)
    pos, vel = (odrive.decode(f) for f in result.frames)
    assert isinstance(pos, odrive.SetInputPos) and pos.node_id == 1 and isinstance(vel, odrive.SetInputVel)
    assert pos.pos_turns == f32(
        joint_to_motor(STEER, 0.005)
    )  # the midpoint of the 0.01 rad step (SteerSetpoint)
    assert (
        pos.vel_ff_turns_s == pytest.approx(round(joint_to_motor(STEER, 1.0) * 1000) / 1000)
        and pos.torque_ff_nm == 0
    )
    # Applied: the rate as its 0.001-turn/s feed-forward carries it; the speed as float32.
    assert result.applied.t_ns == 7
    assert (
        result.applied.steer_rate_rad_s == pytest.approx(1.0, abs=1e-3)
        and result.applied.steer_rate_rad_s != 1.0
    )
    assert result.applied.rear_wheel_rad_s == motor_to_joint(REAR, f32(joint_to_motor(REAR, -30.0)))
    assert result.clamped == () and result.saturated == ()
    result = axes.command(MotorCommand(8, 9.0, -100.0), 0.01)  # both over their limits
    assert result.clamped == ("steer", "rear")
    assert result.applied.rear_wheel_rad_s == pytest.approx(-60.0)
    assert result.applied.steer_rate_rad_s == pytest.approx(5.0, abs=1e-3)
    nan = axes.command(MotorCommand(9, math.nan, math.nan), 0.01)
    assert nan.per_axis["rear"].substituted and nan.applied.rear_wheel_rad_s == 0.0
    assert nan.applied.steer_rate_rad_s == 0.0


def test_steer_feed_forward_saturation_is_reported() -> None:
    fast = AxisConfig("steer", 1, 50.0, 1, "position", max_velocity_rad_s=6.0, max_angle_rad=0.5)
    result = OdriveAxes([fast]).command(MotorCommand(0, 6.0, 0.0), 0.01)  # 47.7 motor turns/s > 32.767
    assert result.saturated == ("steer",)
    assert result.applied.steer_rate_rad_s == pytest.approx(motor_to_joint(fast, 32.767))
    assert math.isnan(result.applied.rear_wheel_rad_s)  # no axis drives it


def test_arm_disarm_and_service_frames() -> None:
    axes = OdriveAxes([STEER, REAR, FRONT])
    axes.receive(odrive.encode_encoder_estimates(1, -0.5, 0.0), 0)  # steer at +0.05 turn = 0.314 rad
    frames = [odrive.decode(f) for f in axes.arm_frames()]
    assert frames[0] == odrive.SetControllerMode(1, ControlMode.POSITION_CONTROL, InputMode.PASSTHROUGH)
    assert isinstance(frames[1], odrive.SetInputPos) and frames[1].pos_turns == pytest.approx(
        -0.5
    )  # hold, no snap
    assert frames[2] == odrive.SetAxisState(1, AxisState.CLOSED_LOOP_CONTROL)
    assert frames[3] == odrive.SetControllerMode(2, ControlMode.VELOCITY_CONTROL, InputMode.PASSTHROUGH)
    assert frames[4] == odrive.SetInputVel(2, 0.0, 0.0) and frames[5] == odrive.SetAxisState(2, 8)
    assert len(frames) == 6  # the encoder axis is never armed
    assert [odrive.decode(f) for f in axes.disarm_frames()] == [
        odrive.SetAxisState(1, 1),
        odrive.SetAxisState(2, 1),
    ]
    assert [odrive.decode(f) for f in axes.estop_frames()] == [odrive.Estop(n) for n in (1, 2, 3)]
    assert [odrive.decode(f) for f in axes.clear_errors_frames()] == [
        odrive.ClearErrors(n) for n in (1, 2, 3)
    ]
    requests = axes.request_frames(Cmd.GET_BUS_VOLTAGE_CURRENT)
    assert all(f.is_remote_frame and f.dlc == 8 for f in requests)
    with pytest.raises(ValueError, match="encoder axis"):
        axes.axes["front"].command(1.0, 0.01)


def test_axes_refuse_duplicates() -> None:
    with pytest.raises(OdriveConfigError, match="node id 1"):
        OdriveAxes([STEER, AxisConfig("rear", 1, 1.0, 1, "velocity", 10.0)])
    with pytest.raises(OdriveConfigError, match="name 'steer'"):
        OdriveAxes([STEER, AxisConfig("steer", 5, 1.0, 1, "encoder")])
    with pytest.raises(OdriveConfigError, match="command_field 'rear_wheel_rad_s'"):
        OdriveAxes([REAR, AxisConfig("rear2", 5, 1.0, 1, "velocity", 10.0)])
