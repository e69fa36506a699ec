"""Fuzz: >= 100 000 random, truncated and mangled CAN frames into the driver and the emulated node.

Every frame must be either decoded correctly (re-encoding the result reproduces every bit
its signals cover) or refused as a BadFrame and counted, never raise, and a refused frame
must change nothing else in the driver or the node.
"""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from drivers.odrive import cansimple as odrive
from drivers.odrive.axis import AxisConfig, OdriveAxes
from drivers.odrive.cansimple import BadFrame
from sim_bridge.bike.odrive_node import EmulatedOdrive, OdriveNodeConfig

MIN_FRAMES = 100_000
EXAMPLES = 200
NODES = (1, 2, 3)

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
f32_any = st.floats(width=32)  # NaN and inf included: the encoder's inputs are finite, the wire's need not be
node = st.sampled_from(NODES + (0, 9, 63))

#: Well-formed frames of every message, to be sent whole and truncated.
valid_frames = st.one_of(
    st.builds(
        odrive.encode_heartbeat,
        node,
        st.integers(0, 2**32 - 1),
        st.integers(0, 255),
        st.booleans(),
        st.booleans(),
        st.booleans(),
        st.booleans(),
    ),
    st.builds(odrive.encode_encoder_estimates, node, f32, f32),
    st.builds(odrive.encode_iq, node, f32, f32),
    st.builds(odrive.encode_bus_voltage_current, node, f32, f32),
    st.builds(odrive.encode_estop, node),
    st.builds(odrive.encode_clear_errors, node),
    st.builds(odrive.encode_set_axis_state, node, st.integers(0, 2**32 - 1)),
    st.builds(odrive.encode_set_controller_mode, node, st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
    st.builds(
        lambda *a: odrive.encode_set_input_pos(*a)[0], node, f32, st.floats(-40, 40), st.floats(-40, 40)
    ),
    st.builds(odrive.encode_set_input_vel, node, f32, f32),
    st.builds(odrive.encode_set_limits, node, f32, f32),
    st.builds(odrive.encode_request, node, st.sampled_from(sorted(odrive.REQUESTABLE))),
)


def _raw_frame(arb: int, extended: bool, rtr: bool, fd: bool, data: bytes) -> can.Message:
    # check=False (python-can's default): lengths past 8 and ids past 11 bits reach the decoder.
    msg = can.Message(arbitration_id=arb, is_extended_id=extended, is_remote_frame=rtr, is_fd=fd, data=data)
    if rtr and data:
        msg.data = bytearray(data)  # the constructor drops an RTR payload; a broken stack might not
    return msg


raw_frames = st.builds(
    _raw_frame,
    st.one_of(
        st.integers(0, 0x7FF),
        st.integers(0, 0x1FFFFFFF),
        st.builds(lambda n, c: n << 5 | c, st.sampled_from(NODES), st.integers(0, 31)),
    ),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.one_of(
        st.binary(max_size=8),
        st.binary(min_size=9, max_size=64),
        st.builds(
            lambda a, b: a + b,
            st.sampled_from([b"\x00\x00\xc0\x7f", b"\x00\x00\x80\x7f"]),
            st.binary(min_size=4, max_size=4),
        ),
    ),  # NaN / inf in a float slot
)


def variants(msg: can.Message) -> list[can.Message]:
    """The frame, every truncation of its payload, and its extended-id and RTR twins."""
    data = bytes(msg.data)
    out = [msg]
    out += [
        _raw_frame(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_fd, data[:k])
        for k in range(len(data))
    ]
    out.append(_raw_frame(msg.arbitration_id, not msg.is_extended_id, msg.is_remote_frame, msg.is_fd, data))
    out.append(_raw_frame(msg.arbitration_id, msg.is_extended_id, not msg.is_remote_frame, msg.is_fd, data))
    return out


def _signal_mask(cmd: int) -> bytes:
    """1-bits where ``cmd``'s signals live in its payload (little endian, as in the DBC)."""
    message = odrive.database().get_message_by_frame_id(cmd)
    mask = 0
    for s in message.signals:
        mask |= ((1 << s.length) - 1) << s.start
    return mask.to_bytes(8, "little")


#: decoded type -> the encoder that produced such a frame (the oracle re-encodes with it).
REENCODE = {
    odrive.Heartbeat: lambda m: odrive.encode_heartbeat(
        m.node_id,
        m.axis_error,
        m.axis_state,
        m.motor_error_flag,
        m.encoder_error_flag,
        m.controller_error_flag,
        m.trajectory_done,
    ),
    odrive.EncoderEstimates: lambda m: odrive.encode_encoder_estimates(m.node_id, m.pos_turns, m.vel_turns_s),
    odrive.Iq: lambda m: odrive.encode_iq(m.node_id, m.setpoint_a, m.measured_a),
    odrive.BusVoltageCurrent: lambda m: odrive.encode_bus_voltage_current(
        m.node_id, m.voltage_v, m.current_a
    ),
    odrive.Estop: lambda m: odrive.encode_estop(m.node_id),
    odrive.ClearErrors: lambda m: odrive.encode_clear_errors(m.node_id),
    odrive.SetAxisState: lambda m: odrive.encode_set_axis_state(m.node_id, m.requested_state),
    odrive.SetControllerMode: lambda m: odrive.encode_set_controller_mode(
        m.node_id, m.control_mode, m.input_mode
    ),
    odrive.SetInputPos: lambda m: odrive.encode_set_input_pos(
        m.node_id, m.pos_turns, m.vel_ff_turns_s, m.torque_ff_nm
    )[0],
    odrive.SetInputVel: lambda m: odrive.encode_set_input_vel(m.node_id, m.vel_turns_s, m.torque_ff_nm),
    odrive.SetLimits: lambda m: odrive.encode_set_limits(
        m.node_id, m.velocity_limit_turns_s, m.current_limit_a
    ),
    odrive.Request: lambda m: odrive.encode_request(m.node_id, m.cmd),
}


def assert_decoded_correctly(frame: can.Message, result) -> None:
    node_id, cmd = odrive.split_id(frame.arbitration_id)
    assert not frame.is_extended_id and not frame.is_fd and frame.arbitration_id <= 0x7FF
    assert result.node_id == node_id
    again = REENCODE[type(result)](result)
    assert again.arbitration_id == frame.arbitration_id and again.is_remote_frame == frame.is_remote_frame
    if isinstance(result, odrive.Request):
        assert result.cmd == cmd and not frame.data
        return
    assert len(frame.data) <= 8
    mask = _signal_mask(cmd)
    original = bytes(frame.data).ljust(8, b"\0")
    rebuilt = bytes(again.data).ljust(8, b"\0")
    assert bytes(a & m for a, m in zip(original, mask)) == bytes(b & m for b, m in zip(rebuilt, mask))
    for value in vars(result).values():
        assert not isinstance(value, float) or math.isfinite(value)


def driver_state(axes: OdriveAxes) -> tuple:
    per_axis = tuple(
        sorted(
            (
                name,
                tuple(
                    sorted((k, v.setpoint_rad if k == "setpoint" and v else v) for k, v in vars(d).items())
                ),
            )
            for name, d in axes.axes.items()
        )
    )
    return per_axis, axes.foreign_frames


def node_state(node: EmulatedOdrive) -> tuple:
    return node.state(), len(node.events), node.foreign_frames, node.pos_estimate, node.torque


class Totals:
    frames = 0
    decoded = 0
    bad = 0


def make_targets() -> tuple[OdriveAxes, EmulatedOdrive]:
    axes = OdriveAxes(
        [
            AxisConfig("steer", 1, 10.0, -1, "position", 5.0, 0.5),
            AxisConfig("rear", 2, 1.0, 1, "velocity", 50.0),
            AxisConfig("front", 3, 1.0, 1, "encoder"),
        ]
    )
    # The watchdog off: time advances per frame and must not change state on its own here.
    return axes, EmulatedOdrive(1, OdriveNodeConfig(watchdog_timeout_s=0.0))


@pytest.mark.slow  # 100 000 frames: ~17 s serially (measured), too long for the fast suite
def test_random_and_truncated_frames_are_decoded_or_counted_and_change_nothing() -> None:
    totals = Totals()

    # No shrink phase: shrinking a 400-frame batch takes minutes; instead every assertion
    # names the offending frame, which is the minimal example anyway.
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        database=None,
        derandomize=True,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(st.lists(st.one_of(valid_frames, raw_frames), min_size=60, max_size=80))
    def feed(batch: list[can.Message]) -> None:
        axes, node = make_targets()
        t_ns = 0
        for msg in (v for frame in batch for v in variants(frame)):
            t_ns += 1000
            result = odrive.decode(msg)
            d_before, n_before = driver_state(axes), node_state(node)
            d_bad, n_bad = axes.bad_frames, node.bad_frames
            axes.receive(msg, t_ns)
            node.receive(msg, t_ns)
            totals.frames += 1
            where = f"{msg!r} -> {result!r}"
            if isinstance(result, BadFrame):
                totals.bad += 1
                assert (axes.bad_frames, node.bad_frames) == (d_bad + 1, n_bad + 1), where
                assert driver_state(axes) == d_before and node_state(node) == n_before, where
            else:
                totals.decoded += 1
                assert (axes.bad_frames, node.bad_frames) == (d_bad, n_bad), where
                try:
                    assert_decoded_correctly(msg, result)
                except AssertionError as exc:
                    raise AssertionError(f"{where}: {exc}") from None
            if totals.frames % 97 == 0:
                node.poll(t_ns)  # drain RTR answers now and then, as a simulation would
        assert axes.frames == node.frames

    feed()
    assert totals.frames >= MIN_FRAMES, totals.frames
    # Both branches were exercised substantially.
    assert totals.decoded > 10_000 and totals.bad > 10_000, (totals.decoded, totals.bad)
    print(f"fuzz: {totals.frames} frames, {totals.decoded} decoded, {totals.bad} bad")
