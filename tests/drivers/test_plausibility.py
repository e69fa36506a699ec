"""The CAN driver's plausibility checks (drivers.odrive.axis.Plausibility): decoded values a frame
corrupted past the CRC can carry, refused against the axis' own limits; real streams pass.

Frames are built with the real codec (cantools, the DBC) and fed to the real driver; values in
motor units on the wire, joint units in the checks (steer: gear 10, so 1 motor turn = 0.628 rad).
"""

from __future__ import annotations

import math

import pytest

from drivers.odrive import cansimple as odrive
from drivers.odrive.axis import IMPLAUSIBLE_SOURCE, AxisConfig, OdriveAxes, joint_to_motor
from drivers.odrive.cansimple import AxisError, AxisState
from sttw_stack.core.msgs import AxisFeedback, SourceHealth

MS = 1_000_000
STEER = AxisConfig(
    "steer", 0, 10.0, 1, "position", max_velocity_rad_s=6.0, max_angle_rad=0.785, max_accel_rad_s2=3000.0
)
REAR = AxisConfig("rear", 1, 5.0, -1, "velocity", max_velocity_rad_s=200.0, max_accel_rad_s2=2000.0)
FRONT = AxisConfig("front", 2, 1.0, -1, "encoder", max_accel_rad_s2=500.0)


def estimate(axes: OdriveAxes, cfg: AxisConfig, t_ms: float, pos_rad: float, vel_rad_s: float) -> list:
    frame = odrive.encode_encoder_estimates(
        cfg.node_id, joint_to_motor(cfg, pos_rad), joint_to_motor(cfg, vel_rad_s)
    )
    return axes.receive(frame, int(t_ms * MS))


def refused(out: list) -> str | None:
    """The refusal's detail, or None when the frame yielded its AxisFeedback."""
    if len(out) == 1 and isinstance(out[0], AxisFeedback):
        return None
    assert len(out) == 1 and isinstance(out[0], SourceHealth) and out[0].source == IMPLAUSIBLE_SOURCE
    assert not out[0].ok and out[0].detail.startswith("implausible axis/")
    return out[0].detail


def test_a_steer_stream_at_its_limits_passes_and_a_flipped_byte_jump_is_refused() -> None:
    axes = OdriveAxes([STEER, REAR, FRONT])
    # a steer swinging at its full 6 rad/s rate limit, 10 ms apart: every estimate is physical
    for k in range(20):
        assert refused(estimate(axes, STEER, 10 * k, -0.26 + 0.06 * k * 0.5, 3.0)) is None
    last = -0.26 + 0.06 * 19 * 0.5
    # the position byte flipped: 0.243 rad in 10 ms would need 24 rad/s (as measured: -0.387 -> 0 motor turns)
    detail = refused(estimate(axes, STEER, 200, last + 0.243, 3.0))
    assert "axis/steer encoder estimate: position jump" in detail
    assert refused(estimate(axes, STEER, 201, 1.25e21, 3.0)) is not None  # an exponent byte
    assert axes.implausible_frames == 2
    # the next real one is measured against the last accepted estimate: accepted
    assert refused(estimate(axes, STEER, 210, last + 0.03, 3.0)) is None


def test_a_velocity_beyond_the_drives_limit_or_a_jump_beyond_its_acceleration_is_refused() -> None:
    axes = OdriveAxes([STEER, REAR, FRONT])
    assert refused(estimate(axes, REAR, 0, 0.0, -23.0)) is None
    assert "velocity" in refused(estimate(axes, REAR, 10, -0.23, -3.3e11))  # 1.5 x 200 rad/s at most
    assert refused(estimate(axes, REAR, 20, -0.46, -23.5)) is None
    # the front wheel has no velocity limit: its acceleration bounds it (2 x 500 rad/s^2 x 10 ms + 1)
    assert refused(estimate(axes, FRONT, 0, 0.0, -16.8)) is None
    assert refused(estimate(axes, FRONT, 10, -0.17, -26.0)) is None  # 9.2 rad/s in 10 ms: within 11
    assert "velocity jump" in refused(
        estimate(axes, FRONT, 20, -0.43, -39.5)
    )  # 13.5 rad/s: a corrupted float
    # and its position jump is bounded by its measured speed
    assert "position jump" in refused(estimate(axes, FRONT, 30, 97.0, -26.2))


def test_a_wrong_reference_does_not_lock_the_stream_out() -> None:
    """Two estimates in a row that agree with each other but not with the reference: the reference was
    the corrupted one (the first estimate of a stream has nothing to be checked against)."""
    axes = OdriveAxes([STEER, REAR, FRONT])
    assert refused(estimate(axes, STEER, 0, 0.4, 0.0)) is None  # corrupted, but the first: accepted
    assert refused(estimate(axes, STEER, 10, -0.26, 0.0)) is not None
    assert refused(estimate(axes, STEER, 20, -0.26, 0.0)) is None  # agrees with the one before: re-seeded
    assert refused(estimate(axes, STEER, 30, -0.26, 0.0)) is None


def test_frames_that_sat_in_a_queue_are_forgotten_so_the_first_fresh_one_is_not_a_jump() -> None:
    # Measured against `sttw bike` in another process: the receive queue filled while the MPC was
    # built; the pre-arm's drain read its stale rear positions at once, and the first fresh estimate
    # then read "position jump -183.6 rad in 10 ms" (the wheel had turned for minutes).
    axes = OdriveAxes([STEER, REAR, FRONT])
    assert refused(estimate(axes, REAR, 0, 0.0, -25.0)) is None  # a stale frame, read now
    axes.forget_plausibility_references()
    assert refused(estimate(axes, REAR, 10, -183.6, -25.0)) is None
    assert refused(estimate(axes, REAR, 20, -183.85, -25.0)) is None  # and the stream is checked again
    assert refused(estimate(axes, REAR, 30, -150.0, -25.0)) is not None


@pytest.mark.parametrize(
    "axis_error, state, flags, why",
    [
        (0x96000000, AxisState.CLOSED_LOOP_CONTROL, {}, "axis error bits 0x96000000"),
        (0, 212, {}, "axis state 212"),
        (
            0,
            AxisState.CLOSED_LOOP_CONTROL,
            {"motor_error_flag": True},
            "error flag without an axis error bit",
        ),
    ],
)
def test_a_heartbeat_no_firmware_sends_is_refused(axis_error, state, flags, why) -> None:
    axes = OdriveAxes([STEER, REAR, FRONT])
    out = axes.receive(odrive.encode_heartbeat(0, axis_error, state, **flags), 0)
    assert why in refused(out)
    assert axes.axes["steer"].last_heartbeat is None  # nothing of it was taken


def test_a_real_drive_fault_is_still_reported_as_one() -> None:
    axes = OdriveAxes([STEER, REAR, FRONT])
    out = axes.receive(
        odrive.encode_heartbeat(0, AxisError.MOTOR_FAILED, AxisState.IDLE, motor_error_flag=True), 0
    )
    assert (
        len(out) == 1 and out[0].source == "axis/steer" and not out[0].ok and "MOTOR_FAILED" in out[0].detail
    )
    assert axes.implausible_frames == 0


def test_the_acceleration_key_is_validated() -> None:
    from drivers.odrive.axis import OdriveConfigError

    with pytest.raises(OdriveConfigError, match="max_accel_rad_s2 must be a number > 0"):
        AxisConfig("front", 2, 1.0, -1, "encoder", max_accel_rad_s2=0.0)
    assert math.isinf(AxisConfig("front", 2, 1.0, -1, "encoder").max_accel_rad_s2)  # off unless set
