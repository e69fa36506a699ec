"""ODrive CAN Simple codec and emulated node: cost per call, cantools against struct.

Run: PYTHONPATH=. python -m pytest benchmarks/bench_odrive.py --benchmark-enable
The struct variants are the baseline to compare with (the codec uses cantools, and a struct
derived from the DBC for byte-aligned messages; tests/drivers/test_odrive_vendor_layout.py checks the layout).
"""

from __future__ import annotations

import struct

import pytest

from drivers.odrive import cansimple as odrive
from drivers.odrive.cansimple import AxisState, ControlMode
from sim_bridge.bike.odrive_node import EmulatedOdrive, OdriveNodeConfig

ENCODER_FRAME = odrive.encode_encoder_estimates(1, 12.5, -3.25)
ENCODER_BYTES = bytes(ENCODER_FRAME.data)
_ESTIMATES = odrive.database().get_message_by_frame_id(odrive.Cmd.GET_ENCODER_ESTIMATES)
_INPUT_POS = odrive.database().get_message_by_frame_id(odrive.Cmd.SET_INPUT_POS)
_POS_STRUCT = struct.Struct("<fhh")


def _report(benchmark, name: str) -> None:
    stats = getattr(benchmark, "stats", None)
    if stats is not None:  # None under --benchmark-disable
        print(f"\n{name}: median {stats.stats.median * 1e6:.2f} us")


def test_decode_encoder_estimates_codec(benchmark) -> None:
    """The full codec path: checks, cantools decode, NaN check, dataclass."""
    result = benchmark(odrive.decode, ENCODER_FRAME)
    assert result == odrive.EncoderEstimates(1, 12.5, -3.25)
    _report(benchmark, "decode Get_Encoder_Estimates (codec)")


def test_decode_encoder_estimates_cantools_only(benchmark) -> None:
    result = benchmark(_ESTIMATES.decode, ENCODER_BYTES, decode_choices=False)
    assert result == {"Pos_Estimate": 12.5, "Vel_Estimate": -3.25}
    _report(benchmark, "decode Get_Encoder_Estimates (cantools message.decode)")


def test_decode_encoder_estimates_struct(benchmark) -> None:
    result = benchmark(struct.unpack_from, "<ff", ENCODER_BYTES)
    assert result == (12.5, -3.25)
    _report(benchmark, "decode Get_Encoder_Estimates (struct)")


def test_encode_set_input_pos_codec(benchmark) -> None:
    """The full codec path: quantise and clamp feed-forwards, cantools encode, can.Message."""
    frame, _ = benchmark(odrive.encode_set_input_pos, 1, 0.25, 1.5, 0.0)
    assert bytes(frame.data) == _POS_STRUCT.pack(0.25, 1500, 0)
    _report(benchmark, "encode Set_Input_Pos (codec)")


def test_encode_set_input_pos_cantools_only(benchmark) -> None:
    data = benchmark(_INPUT_POS.encode, {"Input_Pos": 0.25, "Vel_FF": 1500, "Torque_FF": 0}, scaling=False)
    assert bytes(data) == _POS_STRUCT.pack(0.25, 1500, 0)
    _report(benchmark, "encode Set_Input_Pos (cantools message.encode)")


def test_encode_set_input_pos_struct(benchmark) -> None:
    data = benchmark(_POS_STRUCT.pack, 0.25, 1500, 0)
    assert len(data) == 8
    _report(benchmark, "encode Set_Input_Pos (struct)")


@pytest.fixture
def armed_node() -> EmulatedOdrive:
    node = EmulatedOdrive(1, OdriveNodeConfig(watchdog_timeout_s=0.0))
    node.receive(odrive.encode_set_controller_mode(1, ControlMode.POSITION_CONTROL), 0)
    node.receive(odrive.encode_set_axis_state(1, AxisState.CLOSED_LOOP_CONTROL), 0)
    return node


def test_node_torque_step(benchmark, armed_node: EmulatedOdrive) -> None:
    """One physics-step call of the emulated cascade (the plant calls it every 1 ms)."""
    clock = iter(range(1, 10**9))
    benchmark(lambda: armed_node.torque_nm(0.1, 0.2, next(clock) * 1_000_000))
    _report(benchmark, "EmulatedOdrive.torque_nm")


def test_node_receive_set_input_pos(benchmark, armed_node: EmulatedOdrive) -> None:
    frame, _ = odrive.encode_set_input_pos(1, 0.5, 1.0, 0.0)
    benchmark(armed_node.receive, frame, 0)
    assert armed_node.input_pos == 0.5
    _report(benchmark, "EmulatedOdrive.receive(Set_Input_Pos)")


def test_node_poll_one_ms(benchmark, armed_node: EmulatedOdrive) -> None:
    """A 1 ms poll; one in ten sends an encoder frame, one in a hundred a heartbeat too."""
    clock = iter(range(1, 10**9))
    benchmark(lambda: armed_node.poll(next(clock) * 1_000_000))
    _report(benchmark, "EmulatedOdrive.poll (1 ms grid)")
