"""ODrive CAN Simple (firmware 0.5.6) codec: python-can frames <-> small frozen dataclasses.

The layout lives in ``drivers/odrive/odrive_cansimple.dbc`` (loaded once with cantools); this
module adds what a DBC cannot say:

- **Node ids.** The DBC defines every message for node 0. On the wire the 11-bit id is
  ``node_id << 5 | cmd_id`` (node ids 0..63), so :func:`arbitration_id` ORs the node in and
  :func:`decode` splits it off.
- **Requests.** The firmware answers a ``Get_*`` message only when it arrives as an RTR
  frame with the same id; :func:`encode_request` builds one, :func:`decode` returns a
  :class:`Request` for it.
- **Saturation.** Set_Input_Pos carries Vel_FF and Torque_FF as int16 x 0.001, so anything
  past +-32.767 would wrap; :func:`encode_set_input_pos` clamps them and reports it in
  :class:`Saturation`.
- **Bad frames.** :func:`decode` never raises. Extended or FD ids, error frames, unknown
  command ids, RTR frames for commands, frames too short for their signals and non-finite
  floats all come back as :class:`BadFrame` (with a reason); the consumer counts them and
  changes nothing else.

Units are the firmware's: motor turns, turns/s, Nm, A, V. Joint units and the paper's
signs are :mod:`drivers.odrive.axis`'s job, and nowhere else's.

Enums: cantools decodes signals with a value table into ``NamedSignalValue`` objects (not
ints, ``== 8`` is False), so this module always decodes with ``decode_choices=False``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from functools import lru_cache
from importlib import resources

import can
import cantools

#: Bits of the command id in the 11-bit arbitration id; the node id is above them.
CMD_BITS = 5
CMD_MASK = (1 << CMD_BITS) - 1
#: Highest 11-bit node id (6 bits).
MAX_NODE_ID = 0x3F
#: Set_Input_Pos's int16 feed-forwards: raw counts per unit and the raw range.
FF_SCALE = 0.001
FF_RAW_MIN, FF_RAW_MAX = -(1 << 15), (1 << 15) - 1
#: The largest magnitudes Vel_FF / Torque_FF can carry (turns/s, Nm).
FF_MAX = FF_RAW_MAX * FF_SCALE
FF_MIN = FF_RAW_MIN * FF_SCALE

DBC_FILE = "odrive_cansimple.dbc"


class Cmd(IntEnum):
    """CAN Simple command ids (the low 5 bits of the arbitration id) this stack uses."""

    HEARTBEAT = 0x01
    ESTOP = 0x02
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_POS = 0x0C
    SET_INPUT_VEL = 0x0D
    SET_LIMITS = 0x0F
    GET_IQ = 0x14
    GET_BUS_VOLTAGE_CURRENT = 0x17
    CLEAR_ERRORS = 0x18


#: Commands a master may request with an RTR frame (the firmware answers only those).
REQUESTABLE: frozenset[Cmd] = frozenset({Cmd.GET_ENCODER_ESTIMATES, Cmd.GET_IQ, Cmd.GET_BUS_VOLTAGE_CURRENT})


class AxisState(IntEnum):
    """ODrive firmware 0.5.6 ``AxisState`` (value 5 is unused there)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13


class ControlMode(IntEnum):
    """ODrive firmware 0.5.6 ``ControlMode``."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    """ODrive firmware 0.5.6 ``InputMode``."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class AxisError(IntFlag):
    """ODrive firmware 0.5.6 ``AxisError`` bits (the heartbeat's Axis_Error)."""

    NONE = 0
    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


def describe_axis_error(bits: int) -> str:
    """Names of the set AxisError bits, e.g. ``"WATCHDOG_TIMER_EXPIRED|ESTOP_REQUESTED"``
    (unknown bits as hex; ``"NONE"`` for 0)."""
    if bits == 0:
        return "NONE"
    names = [flag.name for flag in AxisError if flag.value and bits & flag.value]
    rest = bits & ~sum(flag.value for flag in AxisError)
    if rest:
        names.append(hex(rest))
    return "|".join(names)


def state_name(state: int) -> str:
    """The AxisState name of ``state`` (its number when unknown)."""
    try:
        return AxisState(state).name
    except ValueError:
        return str(state)


# ----------------------------------------------------------------------------------------
# Decoded messages (units of the wire: motor turns, turns/s, Nm, A, V)


@dataclass(frozen=True)
class Heartbeat:
    """Heartbeat (0x01), cyclic from the axis."""

    node_id: int
    axis_error: int
    axis_state: int
    motor_error_flag: bool
    encoder_error_flag: bool
    controller_error_flag: bool
    trajectory_done: bool


@dataclass(frozen=True)
class EncoderEstimates:
    """Get_Encoder_Estimates (0x09), cyclic from the axis: motor turns and turns/s."""

    node_id: int
    pos_turns: float
    vel_turns_s: float


@dataclass(frozen=True)
class BusVoltageCurrent:
    """Get_Bus_Voltage_Current (0x17), the answer to an RTR request."""

    node_id: int
    voltage_v: float
    current_a: float


@dataclass(frozen=True)
class Iq:
    """Get_Iq (0x14), the answer to an RTR request: q-axis current setpoint and measurement."""

    node_id: int
    setpoint_a: float
    measured_a: float


@dataclass(frozen=True)
class Estop:
    """Estop (0x02) from the master."""

    node_id: int


@dataclass(frozen=True)
class ClearErrors:
    """Clear_Errors (0x18) from the master."""

    node_id: int


@dataclass(frozen=True)
class SetAxisState:
    """Set_Axis_State (0x07): the requested AxisState (any int: the node judges it)."""

    node_id: int
    requested_state: int


@dataclass(frozen=True)
class SetControllerMode:
    """Set_Controller_Mode (0x0B): ControlMode and InputMode numbers."""

    node_id: int
    control_mode: int
    input_mode: int


@dataclass(frozen=True)
class SetInputPos:
    """Set_Input_Pos (0x0C): position setpoint (turns), feed-forwards to 0.001 (turns/s, Nm)."""

    node_id: int
    pos_turns: float
    vel_ff_turns_s: float
    torque_ff_nm: float


@dataclass(frozen=True)
class SetInputVel:
    """Set_Input_Vel (0x0D): velocity setpoint (turns/s) and torque feed-forward (Nm)."""

    node_id: int
    vel_turns_s: float
    torque_ff_nm: float


@dataclass(frozen=True)
class SetLimits:
    """Set_Limits (0x0F): controller velocity limit (turns/s) and motor current limit (A)."""

    node_id: int
    velocity_limit_turns_s: float
    current_limit_a: float


@dataclass(frozen=True)
class Request:
    """An RTR frame asking node ``node_id`` for message ``cmd`` (one of :data:`REQUESTABLE`)."""

    node_id: int
    cmd: Cmd


@dataclass(frozen=True)
class BadFrame:
    """A frame :func:`decode` refused; ``reason`` is one line for a log."""

    arbitration_id: int
    reason: str


Decoded = (
    Heartbeat
    | EncoderEstimates
    | BusVoltageCurrent
    | Iq
    | Estop
    | ClearErrors
    | SetAxisState
    | SetControllerMode
    | SetInputPos
    | SetInputVel
    | SetLimits
    | Request
)


@dataclass(frozen=True)
class Saturation:
    """Which Set_Input_Pos feed-forwards were clamped to the int16 range (+-32.767)."""

    vel_ff: bool = False
    torque_ff: bool = False

    @property
    def any(self) -> bool:
        """True when some value did not fit and was clamped."""
        return self.vel_ff or self.torque_ff


# ----------------------------------------------------------------------------------------
# The DBC


@lru_cache(maxsize=1)
def database() -> cantools.database.can.Database:
    """The cantools database of ``odrive_cansimple.dbc`` (loaded once, shipped as package data)."""
    text = resources.files("drivers.odrive").joinpath(DBC_FILE).read_text(encoding="utf-8")
    return cantools.database.load_string(text, database_format="dbc")


@dataclass(frozen=True)
class _Layout:
    cantools_message: object
    #: bytes the signals occupy: a shorter frame is truncated (a longer one is padded out
    #: by the firmware anyway: it reads signals at fixed offsets and ignores the rest).
    min_length: int
    float_signals: tuple[str, ...]
    #: the payload as one ``struct`` (see :func:`_struct_of`), None where cantools codes it
    packer: struct.Struct | None = None
    #: the packer's fields' signal names, in payload order
    names: tuple[str, ...] = ()
    #: every signal is unscaled (scale 1, offset 0, no value table): the packer also codes
    #: physical values; otherwise only raw ones (``scaling=False``)
    identity: bool = False


#: struct codes of the byte-aligned little-endian signal sizes: (bits, is_float, is_signed) -> code
_STRUCT_CODES = {
    (8, False, False): "B",
    (8, False, True): "b",
    (16, False, False): "H",
    (16, False, True): "h",
    (32, False, False): "I",
    (32, False, True): "i",
    (32, True, True): "f",
    (32, True, False): "f",
}


def _struct_of(message) -> tuple[struct.Struct, tuple[str, ...], bool] | None:
    """A ``struct`` that codes ``message``'s payload exactly as cantools does, derived from the DBC.

    Only for what struct says the same way: every signal little-endian, byte-aligned, 8, 16 or
    32 bits (float32 for floats), without range limits (cantools' strict encoding checks
    those); gaps between signals are pad bytes. The DBC stays the one source of the layout;
    this is a faster way of applying it (~0.3 us a frame against cantools' 1-3 us). None
    when the message does not qualify (e.g. the heartbeat's 1-bit flags): cantools codes it.
    """
    fmt, names, end = "<", [], 0
    for sig in sorted(message.signals, key=lambda sg: sg.start):
        code = _STRUCT_CODES.get((sig.length, bool(sig.is_float), bool(sig.is_signed)))
        if (
            code is None
            or sig.byte_order != "little_endian"
            or sig.start % 8
            or sig.start < end
            or sig.minimum is not None
            or sig.maximum is not None
            or sig.is_multiplexer
            or sig.multiplexer_ids
        ):
            return None
        fmt += "x" * ((sig.start - end) // 8) + code
        names.append(sig.name)
        end = sig.start + sig.length
    if not names or end > 8 * message.length:
        return None
    fmt += "x" * (message.length - end // 8)
    identity = all(type(sig.conversion).__name__ == "IdentityConversion" for sig in message.signals)
    return struct.Struct(fmt), tuple(names), identity


@lru_cache(maxsize=1)
def _layouts() -> dict[int, _Layout]:
    out = {}
    for message in database().messages:
        end_bits = [s.start + s.length for s in message.signals]
        fast = _struct_of(message)
        out[message.frame_id] = _Layout(
            message,
            (max(end_bits) + 7) // 8 if end_bits else 0,
            tuple(s.name for s in message.signals if s.is_float),
            *(fast if fast is not None else ()),
        )
    return out


def arbitration_id(node_id: int, cmd: int) -> int:
    """The 11-bit id ``node_id << 5 | cmd``; ValueError for a node id outside 0..63."""
    if not 0 <= node_id <= MAX_NODE_ID:
        raise ValueError(f"node_id must be 0..{MAX_NODE_ID}, got {node_id}")
    return (node_id << CMD_BITS) | int(cmd)


def split_id(arbitration_id_: int) -> tuple[int, int]:
    """(node_id, cmd_id) of an 11-bit CAN Simple id."""
    return arbitration_id_ >> CMD_BITS, arbitration_id_ & CMD_MASK


def _frame(node_id: int, cmd: Cmd, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id(node_id, cmd), is_extended_id=False, data=data)


def _encode(node_id: int, cmd: Cmd, signals: dict, scaling: bool = True) -> can.Message:
    layout = _layouts()[cmd]
    if layout.packer is not None and (layout.identity or not scaling) and len(signals) == len(layout.names):
        try:
            return _frame(node_id, cmd, layout.packer.pack(*[signals[name] for name in layout.names]))
        except (struct.error, OverflowError, KeyError, TypeError):
            # a value struct refuses (too large for float32, a float for an integer, ...): cantools decides
            pass
    return _frame(node_id, cmd, bytes(layout.cantools_message.encode(signals, scaling=scaling)))


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


# ----------------------------------------------------------------------------------------
# Encoding (master -> axis)


def encode_estop(node_id: int) -> can.Message:
    """Estop (0x02): the axis latches ESTOP_REQUESTED and goes IDLE."""
    return _frame(node_id, Cmd.ESTOP)


def encode_clear_errors(node_id: int) -> can.Message:
    """Clear_Errors (0x18)."""
    return _frame(node_id, Cmd.CLEAR_ERRORS)


def encode_set_axis_state(node_id: int, state: int) -> can.Message:
    """Set_Axis_State (0x07) requesting ``state`` (an :class:`AxisState`)."""
    return _encode(node_id, Cmd.SET_AXIS_STATE, {"Axis_Requested_State": int(state)})


def encode_set_controller_mode(
    node_id: int, control_mode: int, input_mode: int = InputMode.PASSTHROUGH
) -> can.Message:
    """Set_Controller_Mode (0x0B)."""
    return _encode(
        node_id, Cmd.SET_CONTROLLER_MODE, {"Control_Mode": int(control_mode), "Input_Mode": int(input_mode)}
    )


def quantize_ff(value: float) -> tuple[int, bool]:
    """Raw int16 counts of a Vel_FF/Torque_FF value (0.001 per count, rounded to nearest)
    and whether it had to be clamped to the int16 range instead of wrapping."""
    raw = round(_finite("feed-forward", value) / FF_SCALE)
    clamped = min(max(raw, FF_RAW_MIN), FF_RAW_MAX)
    return clamped, clamped != raw


def encode_set_input_pos(
    node_id: int, pos_turns: float, vel_ff_turns_s: float = 0.0, torque_ff_nm: float = 0.0
) -> tuple[can.Message, Saturation]:
    """Set_Input_Pos (0x0C) and which feed-forwards saturated.

    ``pos_turns`` travels as float32; the feed-forwards as int16 x 0.001, clamped to
    [-32.768, 32.767] (reported, never wrapped). ValueError for non-finite inputs.
    """
    vel_raw, vel_sat = quantize_ff(vel_ff_turns_s)
    torque_raw, torque_sat = quantize_ff(torque_ff_nm)
    # scaling=False: the raw counts go in exactly (the float signal has scale 1).
    frame = _encode(
        node_id,
        Cmd.SET_INPUT_POS,
        {"Input_Pos": _finite("pos_turns", pos_turns), "Vel_FF": vel_raw, "Torque_FF": torque_raw},
        scaling=False,
    )
    return frame, Saturation(vel_sat, torque_sat)


def encode_set_input_vel(node_id: int, vel_turns_s: float, torque_ff_nm: float = 0.0) -> can.Message:
    """Set_Input_Vel (0x0D): float32 velocity (turns/s) and torque feed-forward (Nm)."""
    return _encode(
        node_id,
        Cmd.SET_INPUT_VEL,
        {
            "Input_Vel": _finite("vel_turns_s", vel_turns_s),
            "Input_Torque_FF": _finite("torque_ff_nm", torque_ff_nm),
        },
    )


def encode_set_limits(node_id: int, velocity_limit_turns_s: float, current_limit_a: float) -> can.Message:
    """Set_Limits (0x0F)."""
    return _encode(
        node_id,
        Cmd.SET_LIMITS,
        {
            "Velocity_Limit": _finite("velocity_limit", velocity_limit_turns_s),
            "Current_Limit": _finite("current_limit", current_limit_a),
        },
    )


def encode_request(node_id: int, cmd: Cmd) -> can.Message:
    """An RTR frame requesting ``cmd`` (Get_Encoder_Estimates, Get_Iq, Get_Bus_Voltage_Current)."""
    if cmd not in REQUESTABLE:
        raise ValueError(
            f"cmd {Cmd(cmd).name} cannot be requested (requestable: {sorted(c.name for c in REQUESTABLE)})"
        )
    return can.Message(
        arbitration_id=arbitration_id(node_id, cmd),
        is_extended_id=False,
        is_remote_frame=True,
        dlc=_layouts()[cmd].cantools_message.length,
    )


# ----------------------------------------------------------------------------------------
# Encoding (axis -> master): used by the emulated node


def encode_heartbeat(
    node_id: int,
    axis_error: int,
    axis_state: int,
    motor_error_flag: bool = False,
    encoder_error_flag: bool = False,
    controller_error_flag: bool = False,
    trajectory_done: bool = False,
) -> can.Message:
    """Heartbeat (0x01)."""
    return _encode(
        node_id,
        Cmd.HEARTBEAT,
        {
            "Axis_Error": int(axis_error) & 0xFFFFFFFF,
            "Axis_State": int(axis_state) & 0xFF,
            "Motor_Error_Flag": int(motor_error_flag),
            "Encoder_Error_Flag": int(encoder_error_flag),
            "Controller_Error_Flag": int(controller_error_flag),
            "Trajectory_Done_Flag": int(trajectory_done),
        },
    )


def encode_encoder_estimates(node_id: int, pos_turns: float, vel_turns_s: float) -> can.Message:
    """Get_Encoder_Estimates (0x09) data frame."""
    return _encode(
        node_id, Cmd.GET_ENCODER_ESTIMATES, {"Pos_Estimate": pos_turns, "Vel_Estimate": vel_turns_s}
    )


def encode_iq(node_id: int, setpoint_a: float, measured_a: float) -> can.Message:
    """Get_Iq (0x14) data frame."""
    return _encode(node_id, Cmd.GET_IQ, {"Iq_Setpoint": setpoint_a, "Iq_Measured": measured_a})


def encode_bus_voltage_current(node_id: int, voltage_v: float, current_a: float) -> can.Message:
    """Get_Bus_Voltage_Current (0x17) data frame."""
    return _encode(node_id, Cmd.GET_BUS_VOLTAGE_CURRENT, {"Bus_Voltage": voltage_v, "Bus_Current": current_a})


# ----------------------------------------------------------------------------------------
# Decoding


def _heartbeat(n: int, s: dict) -> Heartbeat:
    return Heartbeat(
        n,
        int(s["Axis_Error"]),
        int(s["Axis_State"]),
        bool(s["Motor_Error_Flag"]),
        bool(s["Encoder_Error_Flag"]),
        bool(s["Controller_Error_Flag"]),
        bool(s["Trajectory_Done_Flag"]),
    )


#: cmd -> (signals dict -> message). Set_Input_Pos is decoded unscaled (raw counts) and
#: scaled here, so the feed-forwards are exactly raw * 0.001 like the firmware computes.
_BUILDERS = {
    Cmd.HEARTBEAT: _heartbeat,
    Cmd.ESTOP: lambda n, s: Estop(n),
    Cmd.CLEAR_ERRORS: lambda n, s: ClearErrors(n),
    Cmd.SET_AXIS_STATE: lambda n, s: SetAxisState(n, int(s["Axis_Requested_State"])),
    Cmd.GET_ENCODER_ESTIMATES: lambda n, s: EncoderEstimates(n, s["Pos_Estimate"], s["Vel_Estimate"]),
    Cmd.SET_CONTROLLER_MODE: lambda n, s: SetControllerMode(n, int(s["Control_Mode"]), int(s["Input_Mode"])),
    Cmd.SET_INPUT_POS: lambda n, s: SetInputPos(
        n, s["Input_Pos"], s["Vel_FF"] * FF_SCALE, s["Torque_FF"] * FF_SCALE
    ),
    Cmd.SET_INPUT_VEL: lambda n, s: SetInputVel(n, s["Input_Vel"], s["Input_Torque_FF"]),
    Cmd.SET_LIMITS: lambda n, s: SetLimits(n, s["Velocity_Limit"], s["Current_Limit"]),
    Cmd.GET_IQ: lambda n, s: Iq(n, s["Iq_Setpoint"], s["Iq_Measured"]),
    Cmd.GET_BUS_VOLTAGE_CURRENT: lambda n, s: BusVoltageCurrent(n, s["Bus_Voltage"], s["Bus_Current"]),
}


def decode(msg: can.Message) -> Decoded | BadFrame:
    """The message a frame carries, or a :class:`BadFrame` saying why not. Never raises.

    Accepted: classic 11-bit data frames of a known command whose payload covers all its
    signals (extra bytes are ignored, as the firmware does), with finite floats; and RTR
    frames (no payload) for a :data:`REQUESTABLE` command.
    """
    try:
        arb = int(msg.arbitration_id)
        if msg.is_extended_id:
            return BadFrame(arb, "extended id (CAN Simple uses 11-bit ids here)")
        if msg.is_error_frame:
            return BadFrame(arb, "error frame")
        if msg.is_fd:
            return BadFrame(arb, "CAN FD frame")
        if not 0 <= arb <= 0x7FF:
            return BadFrame(arb, "id out of the 11-bit range")
        node_id, cmd_id = split_id(arb)
        layout = _layouts().get(cmd_id)
        if layout is None:
            return BadFrame(arb, f"unknown cmd id 0x{cmd_id:02x}")
        cmd = Cmd(cmd_id)
        data = bytes(msg.data or b"")
        if msg.is_remote_frame:
            if cmd not in REQUESTABLE:
                return BadFrame(arb, f"RTR for {cmd.name}, which is not a Get_* message")
            if data:
                return BadFrame(arb, "RTR frame with a payload")
            return Request(node_id, cmd)
        if len(data) > 8:
            return BadFrame(arb, f"{len(data)} data bytes (classic CAN carries at most 8)")
        if len(data) < layout.min_length:
            return BadFrame(arb, f"{cmd.name}: {len(data)} bytes, its signals need {layout.min_length}")
        signals = {}
        if layout.min_length:
            message = layout.cantools_message
            padded = data[: message.length].ljust(message.length, b"\0")
            scaling = cmd is not Cmd.SET_INPUT_POS
            if layout.packer is not None and (layout.identity or not scaling):
                signals = dict(zip(layout.names, layout.packer.unpack(padded)))
            else:
                signals = message.decode(padded, decode_choices=False, scaling=scaling)
            for name in layout.float_signals:
                if not math.isfinite(signals[name]):
                    return BadFrame(arb, f"{cmd.name}: {name} is {signals[name]}")
        return _BUILDERS[cmd](node_id, signals)
    except Exception as exc:  # noqa: BLE001 - the contract: a bad frame is a result, never an exception
        return BadFrame(getattr(msg, "arbitration_id", -1), f"undecodable: {type(exc).__name__}: {exc}")
