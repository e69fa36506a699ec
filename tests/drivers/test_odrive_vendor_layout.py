"""Our DBC, encoder and decoder against ODrive's PUBLISHED CAN Simple layout (firmware 0.5.6).

Not only against each other: the table below is written from the vendor's publications,
and frames are packed by hand with ``struct`` from that table alone.

Sources (odriverobotics/ODrive on GitHub):
- ``tools/odrive-cansimple.dbc`` (VERSION "0.5.6"): message names, cmd ids, signal start
  bits, lengths, byte order (@1 = little endian), signedness, scale/offset, and which
  signals are IEEE floats (SIG_VALTYPE_ ... : 1).
- ``docs/_static/can-protocol.csv`` and ``docs/can-protocol.rst`` (the docs of
  https://docs.odriverobotics.com/v/0.5.6/can-protocol.html): the same table as bytes
  ("Start byte", "Signal Type", "Bits", "Factor"), Estop 0x02 (absent from the vendor DBC)
  and "All multibyte values are little endian"; Get_* are answered to RTR requests.

Where the two disagree, the DBC wins: the csv calls Control_Mode / Input_Mode "Signed
Int", the DBC unsigned (the values 0..8 are the same bytes either way).
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

import can
import pytest

from drivers.odrive import cansimple as odrive
from drivers.odrive.cansimple import Cmd


class Sig(NamedTuple):
    name: str
    start_bit: int
    length: int
    kind: str  # "u" unsigned int, "s" signed int, "f" IEEE 754 float32
    scale: float = 1.0
    offset: float = 0.0


#: cmd id -> (vendor message name, payload length, signals). All little endian.
VENDOR: dict[int, tuple[str, int, tuple[Sig, ...]]] = {
    0x01: (
        "Axis0_Heartbeat",
        8,
        (
            Sig("Axis_Error", 0, 32, "u"),
            Sig("Axis_State", 32, 8, "u"),
            Sig("Motor_Error_Flag", 40, 1, "u"),
            Sig("Encoder_Error_Flag", 48, 1, "u"),
            Sig("Controller_Error_Flag", 56, 1, "u"),
            Sig("Trajectory_Done_Flag", 63, 1, "u"),
        ),
    ),
    0x02: ("Axis0_Estop", 0, ()),
    0x07: ("Axis0_Set_Axis_State", 8, (Sig("Axis_Requested_State", 0, 32, "u"),)),
    0x09: (
        "Axis0_Get_Encoder_Estimates",
        8,
        (Sig("Pos_Estimate", 0, 32, "f"), Sig("Vel_Estimate", 32, 32, "f")),
    ),
    0x0B: ("Axis0_Set_Controller_Mode", 8, (Sig("Control_Mode", 0, 32, "u"), Sig("Input_Mode", 32, 32, "u"))),
    0x0C: (
        "Axis0_Set_Input_Pos",
        8,
        (
            Sig("Input_Pos", 0, 32, "f"),
            Sig("Vel_FF", 32, 16, "s", 0.001),
            Sig("Torque_FF", 48, 16, "s", 0.001),
        ),
    ),
    0x0D: ("Axis0_Set_Input_Vel", 8, (Sig("Input_Vel", 0, 32, "f"), Sig("Input_Torque_FF", 32, 32, "f"))),
    0x0F: ("Axis0_Set_Limits", 8, (Sig("Velocity_Limit", 0, 32, "f"), Sig("Current_Limit", 32, 32, "f"))),
    0x14: ("Axis0_Get_Iq", 8, (Sig("Iq_Setpoint", 0, 32, "f"), Sig("Iq_Measured", 32, 32, "f"))),
    0x17: (
        "Axis0_Get_Bus_Voltage_Current",
        8,
        (Sig("Bus_Voltage", 0, 32, "f"), Sig("Bus_Current", 32, 32, "f")),
    ),
    0x18: ("Axis0_Clear_Errors", 0, ()),
}
#: The firmware answers these when they arrive as RTR frames.
VENDOR_RTR = {0x09, 0x14, 0x17}
#: Firmware 0.5.6 enum values the issue names (vendor DBC VAL_ tables).
VENDOR_AXIS_STATE = {
    0: "UNDEFINED",
    1: "IDLE",
    2: "STARTUP_SEQUENCE",
    3: "FULL_CALIBRATION_SEQUENCE",
    4: "MOTOR_CALIBRATION",
    6: "ENCODER_INDEX_SEARCH",
    7: "ENCODER_OFFSET_CALIBRATION",
    8: "CLOSED_LOOP_CONTROL",
}
VENDOR_CONTROL_MODE = {
    0: "VOLTAGE_CONTROL",
    1: "TORQUE_CONTROL",
    2: "VELOCITY_CONTROL",
    3: "POSITION_CONTROL",
}
VENDOR_INPUT_MODE = {1: "PASSTHROUGH", 2: "VEL_RAMP", 3: "POS_FILTER"}
VENDOR_AXIS_ERROR = {0x800: "WATCHDOG_TIMER_EXPIRED", 0x4000: "ESTOP_REQUESTED"}


def hand_pack(cmd: int, values: dict[str, float]) -> bytes:
    """The payload of ``cmd`` packed from the VENDOR table with struct and bit ops only."""
    _, length, sigs = VENDOR[cmd]
    data = bytearray(length)
    for sig in sigs:
        value = values[sig.name]
        if sig.kind == "f":
            struct.pack_into("<f", data, sig.start_bit // 8, value)
            continue
        raw = round((value - sig.offset) / sig.scale)
        if sig.length == 1:
            data[sig.start_bit // 8] |= (raw & 1) << (sig.start_bit % 8)
        else:
            fmt = {8: "b", 16: "h", 32: "i"}[sig.length]
            struct.pack_into("<" + (fmt if sig.kind == "s" else fmt.upper()), data, sig.start_bit // 8, raw)
    return bytes(data)


def test_our_dbc_has_exactly_the_vendor_messages_and_signals() -> None:
    db = odrive.database()
    assert {m.frame_id: m.name for m in db.messages} == {cmd: spec[0] for cmd, spec in VENDOR.items()}
    for cmd, (name, length, sigs) in VENDOR.items():
        message = db.get_message_by_frame_id(cmd)
        assert message.length == length and not message.is_extended_frame, name
        ours = {s.name: s for s in message.signals}
        assert set(ours) == {s.name for s in sigs}, name
        for sig in sigs:
            got = ours[sig.name]
            assert (got.start, got.length, got.byte_order) == (sig.start_bit, sig.length, "little_endian"), (
                sig
            )
            assert got.is_float is (sig.kind == "f"), sig
            if sig.kind != "f":  # a float's sign flag means nothing
                assert got.is_signed is (sig.kind == "s"), sig
            assert (got.scale, got.offset) == (sig.scale, sig.offset), sig


def test_our_dbc_value_tables_match_the_firmware_enums() -> None:
    db = odrive.database()
    heartbeat = db.get_message_by_name("Axis0_Heartbeat")
    states = {int(k): str(v) for k, v in heartbeat.get_signal_by_name("Axis_State").choices.items()}
    errors = {int(k): str(v) for k, v in heartbeat.get_signal_by_name("Axis_Error").choices.items()}
    modes = db.get_message_by_name("Axis0_Set_Controller_Mode")
    control = {int(k): str(v) for k, v in modes.get_signal_by_name("Control_Mode").choices.items()}
    inputs = {int(k): str(v) for k, v in modes.get_signal_by_name("Input_Mode").choices.items()}
    assert VENDOR_AXIS_STATE.items() <= states.items()
    assert VENDOR_AXIS_ERROR.items() <= errors.items()
    assert VENDOR_CONTROL_MODE == control
    assert VENDOR_INPUT_MODE.items() <= inputs.items()
    # And the codec's Python enums agree with them.
    assert all(odrive.AxisState(k).name == v for k, v in states.items())
    assert all(odrive.ControlMode(k).name == v for k, v in control.items())
    assert all(odrive.InputMode(k).name == v for k, v in inputs.items())
    assert all(odrive.AxisError(k).name == v for k, v in errors.items())


NODE = 5

#: (cmd, vendor signal values, our encoder for them, the decoded message we expect).
CASES = [
    (
        0x01,
        {
            "Axis_Error": 0x4800,
            "Axis_State": 8,
            "Motor_Error_Flag": 1,
            "Encoder_Error_Flag": 0,
            "Controller_Error_Flag": 1,
            "Trajectory_Done_Flag": 1,
        },
        lambda: odrive.encode_heartbeat(NODE, 0x4800, 8, True, False, True, True),
        odrive.Heartbeat(NODE, 0x4800, 8, True, False, True, True),
    ),
    (0x02, {}, lambda: odrive.encode_estop(NODE), odrive.Estop(NODE)),
    (
        0x07,
        {"Axis_Requested_State": 8},
        lambda: odrive.encode_set_axis_state(NODE, 8),
        odrive.SetAxisState(NODE, 8),
    ),
    (
        0x09,
        {"Pos_Estimate": -12.25, "Vel_Estimate": 3.5},
        lambda: odrive.encode_encoder_estimates(NODE, -12.25, 3.5),
        odrive.EncoderEstimates(NODE, -12.25, 3.5),
    ),
    (
        0x0B,
        {"Control_Mode": 2, "Input_Mode": 1},
        lambda: odrive.encode_set_controller_mode(NODE, 2, 1),
        odrive.SetControllerMode(NODE, 2, 1),
    ),
    (
        0x0C,
        {"Input_Pos": 1.5, "Vel_FF": -2.345, "Torque_FF": 0.125},
        lambda: odrive.encode_set_input_pos(NODE, 1.5, -2.345, 0.125)[0],
        odrive.SetInputPos(NODE, 1.5, -2.345, 0.125),
    ),
    (
        0x0D,
        {"Input_Vel": -7.75, "Input_Torque_FF": 0.5},
        lambda: odrive.encode_set_input_vel(NODE, -7.75, 0.5),
        odrive.SetInputVel(NODE, -7.75, 0.5),
    ),
    (
        0x0F,
        {"Velocity_Limit": 10.0, "Current_Limit": 20.0},
        lambda: odrive.encode_set_limits(NODE, 10.0, 20.0),
        odrive.SetLimits(NODE, 10.0, 20.0),
    ),
    (
        0x14,
        {"Iq_Setpoint": 3.25, "Iq_Measured": -0.5},
        lambda: odrive.encode_iq(NODE, 3.25, -0.5),
        odrive.Iq(NODE, 3.25, -0.5),
    ),
    (
        0x17,
        {"Bus_Voltage": 24.5, "Bus_Current": 1.25},
        lambda: odrive.encode_bus_voltage_current(NODE, 24.5, 1.25),
        odrive.BusVoltageCurrent(NODE, 24.5, 1.25),
    ),
    (0x18, {}, lambda: odrive.encode_clear_errors(NODE), odrive.ClearErrors(NODE)),
]


@pytest.mark.parametrize("cmd, values, encode, expected", CASES, ids=[VENDOR[c[0]][0] for c in CASES])
def test_hand_packed_frames_decode_and_our_frames_equal_them(cmd, values, encode, expected) -> None:
    assert {c for c, *_ in CASES} == set(VENDOR)  # every vendor message is exercised
    arb = NODE << 5 | cmd  # "can_id = axis_id << 5 | cmd_id"
    packed = hand_pack(cmd, values)
    decoded = odrive.decode(can.Message(arbitration_id=arb, is_extended_id=False, data=packed))
    assert decoded == expected
    ours = encode()
    assert (ours.arbitration_id, ours.is_extended_id, ours.is_remote_frame) == (arb, False, False)
    assert bytes(ours.data) == packed


def test_vel_ff_bytes_are_int16_milli_turns_per_second() -> None:
    # 0x0C byte 4..5: int16 x 0.001: 1.234 rev/s is 1234 = 0x04D2, little endian D2 04.
    frame, _ = odrive.encode_set_input_pos(0, 0.0, 1.234, -0.001)
    assert bytes(frame.data[4:8]) == b"\xd2\x04\xff\xff"
    # A value past +32.767 must not wrap to a negative int16.
    frame, sat = odrive.encode_set_input_pos(0, 0.0, 40.0, 0.0)
    assert struct.unpack_from("<h", frame.data, 4)[0] == 32767 and sat.vel_ff


@pytest.mark.parametrize("cmd", sorted(VENDOR_RTR))
def test_requests_are_rtr_frames_with_the_message_id(cmd: int) -> None:
    frame = odrive.encode_request(NODE, Cmd(cmd))
    assert frame.is_remote_frame and frame.arbitration_id == NODE << 5 | cmd and not frame.is_extended_id
    assert odrive.decode(frame) == odrive.Request(NODE, Cmd(cmd))
    assert odrive.REQUESTABLE == {Cmd(c) for c in VENDOR_RTR}


def test_float_fields_are_ieee_float32_at_the_vendor_offsets() -> None:
    frame = odrive.encode_encoder_estimates(NODE, math.pi, -math.e)
    assert struct.unpack("<ff", frame.data) == (
        struct.unpack("<f", struct.pack("<f", math.pi))[0],
        struct.unpack("<f", struct.pack("<f", -math.e))[0],
    )
