"""MAVLink position fixes (drivers.mavlink.position): real pymavlink frames both ways."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink.position import (
    GPS_FIX_3D,
    GPS_FIX_RTK_FIXED,
    MAV_FRAME_LOCAL_FRD,
    MAV_FRAME_LOCAL_NED,
    MOCAP_ENCODERS,
    GeodeticOrigin,
    OdometryFrameError,
    PositionDecoding,
    decode_att_pos_mocap,
    decode_gps_raw_int,
    decode_odometry,
    decode_vision_position_estimate,
    encode_att_pos_mocap,
    encode_gps_raw_int,
    encode_odometry,
    encode_vision_position_estimate,
)

ORIGIN = GeodeticOrigin(47.397742, 8.545594)  # PX4 SITL's default home


def _wire(msg):
    """The message through its MAVLink 2 bytes and pymavlink's parser, as the drivers receive it."""
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    data = msg.pack(sender)
    receiver = mavlink2.MAVLink(None)
    (parsed,) = receiver.parse_buffer(data)
    return parsed


def test_a_motion_capture_pose_survives_the_wire():
    mav = mavlink2.MAVLink(None)
    m = _wire(encode_att_pos_mocap(mav, 1_234_567, 0.81, -1.25, 2.9))
    fix = decode_att_pos_mocap(m, 5_000, position_std_m=0.002, heading_std_rad=0.005)
    assert (fix.source, fix.sample_time_ns, fix.t_ns) == ("mocap", 1_234_567_000, 5_000)
    assert (fix.x_m, fix.y_m) == pytest.approx((0.81, -1.25), abs=1e-6)  # float32 on the wire
    assert fix.heading_rad == pytest.approx(2.9, abs=1e-6)


def test_a_vision_position_estimate_survives_the_wire_with_its_covariance():
    mav = mavlink2.MAVLink(None)
    m = _wire(encode_vision_position_estimate(mav, 2_000_000, 1.5, 0.25, -3.0, 0.004, 0.01))
    assert m.get_type() == "VISION_POSITION_ESTIMATE"
    fix = decode_vision_position_estimate(m, 7_000, position_std_m=0.002, heading_std_rad=0.005)
    assert (fix.source, fix.sample_time_ns, fix.t_ns) == ("mocap", 2_000_000_000, 7_000)
    assert (fix.x_m, fix.y_m, fix.heading_rad) == pytest.approx((1.5, 0.25, -3.0), abs=1e-6)
    # the covariance's x/y and yaw variances, not the configured accuracy
    assert (fix.position_std_m, fix.heading_std_rad) == pytest.approx((0.004, 0.01), rel=1e-5)


@pytest.mark.parametrize("frame_id", [MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD])
def test_odometry_in_a_local_frame_survives_the_wire_with_its_covariance(frame_id):
    mav = mavlink2.MAVLink(None)
    msg = encode_odometry(mav, 3_000_000, -0.4, 2.2, 1.1, 0.003, 0.008, frame_id=frame_id)
    m = _wire(msg)
    assert (m.get_type(), m.frame_id) == ("ODOMETRY", frame_id)
    fix = decode_odometry(m, 9_000, position_std_m=0.002, heading_std_rad=0.005)
    assert (fix.source, fix.sample_time_ns) == ("mocap", 3_000_000_000)
    assert (fix.x_m, fix.y_m, fix.heading_rad) == pytest.approx((-0.4, 2.2, 1.1), abs=1e-6)
    assert (fix.position_std_m, fix.heading_std_rad) == pytest.approx((0.003, 0.008), rel=1e-5)


def test_a_covariance_marked_unknown_leaves_the_configured_accuracy():
    # common.xml: "If unknown, assign NaN value to the first element"; ATT_POS_MOCAP's default zeros
    # are no accuracy either
    mav = mavlink2.MAVLink(None)
    unknown = [
        _wire(encode_att_pos_mocap(mav, 0, 0.0, 0.0, 0.0)),
        _wire(encode_vision_position_estimate(mav, 0, 0.0, 0.0, 0.0)),
        _wire(encode_odometry(mav, 0, 0.0, 0.0, 0.0)),
        _wire(mav.att_pos_mocap_encode(0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)),
    ]
    decoders = [decode_att_pos_mocap, decode_vision_position_estimate, decode_odometry, decode_att_pos_mocap]
    for m, decode in zip(unknown, decoders, strict=True):
        fix = decode(m, 0, position_std_m=0.002, heading_std_rad=0.005)
        assert (fix.position_std_m, fix.heading_std_rad) == (0.002, 0.005), m.get_type()


def test_odometry_in_a_body_frame_or_failed_is_no_fix():
    mav = mavlink2.MAVLink(None)
    body = _wire(encode_odometry(mav, 0, 1.0, 1.0, 0.0, frame_id=mavlink2.MAV_FRAME_BODY_FRD))
    with pytest.raises(OdometryFrameError, match="MAV_FRAME 12"):
        decode_odometry(body, 0, 0.002, 0.005)
    failed = encode_odometry(mav, 0, 1.0, 1.0, 0.0)
    failed.quality = -1  # "odometry has failed"
    assert decode_odometry(_wire(failed), 0, 0.002, 0.005) is None


@pytest.mark.parametrize("message", sorted(MOCAP_ENCODERS))
def test_the_decoder_takes_motion_capture_only_from_the_configured_message(message):
    from drivers.mavlink.imu import MavlinkDecoder
    from sttw_stack.core.msgs import PositionFix

    decoder = MavlinkDecoder(position=PositionDecoding("mocap", mocap_message=message))
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    data = b"".join(encode(sender, 1_000, 0.5, -0.5, 0.3).pack(sender) for encode in MOCAP_ENCODERS.values())
    fixes = [m for m in decoder.feed(data, 0) if isinstance(m, PositionFix)]
    assert len(fixes) == 1 and (fixes[0].x_m, fixes[0].y_m) == pytest.approx((0.5, -0.5), abs=1e-6)
    assert decoder.ignored == 2 and decoder.bad_frames == 0
    # a body-frame ODOMETRY is a bad frame, named, when ODOMETRY is the configured message
    if message == "odometry":
        body = encode_odometry(sender, 0, 1.0, 1.0, 0.0, frame_id=mavlink2.MAV_FRAME_BODY_FRD)
        assert not [m for m in decoder.feed(body.pack(sender), 0) if isinstance(m, PositionFix)]
        assert decoder.bad_frames == 1 and "MAV_FRAME 12" in decoder.last_bad_reason


def test_a_gnss_position_survives_the_wire_to_a_millimetre():
    mav = mavlink2.MAVLink(None)
    m = _wire(encode_gps_raw_int(mav, 9_000_000, ORIGIN, 12.345, -6.789, 0.02, GPS_FIX_RTK_FIXED))
    fix = decode_gps_raw_int(m, 0, ORIGIN)
    # 1e-7 deg of latitude is 1.1 cm: the wire's resolution, not the conversion's
    assert (fix.x_m, fix.y_m) == pytest.approx((12.345, -6.789), abs=0.012)
    assert fix.position_std_m == pytest.approx(0.02, abs=1e-3) and math.isnan(fix.heading_rad)
    assert fix.fix_type == GPS_FIX_RTK_FIXED


def test_without_an_rtk_fix_there_is_no_position():
    mav = mavlink2.MAVLink(None)
    m = _wire(encode_gps_raw_int(mav, 0, ORIGIN, 1.0, 1.0, 2.0, GPS_FIX_3D))
    assert decode_gps_raw_int(m, 0, ORIGIN) is None


def test_the_local_plane_is_the_ellipsoids_at_the_origin():
    # one degree of latitude at 47.4 deg is 111.2 km (WGS-84), of longitude 75.4 km
    north, _ = ORIGIN.to_local(ORIGIN.lat_deg + 1e-3, ORIGIN.lon_deg)
    _, east = ORIGIN.to_local(ORIGIN.lat_deg, ORIGIN.lon_deg + 1e-3)
    assert north == pytest.approx(111.2, abs=0.1) and east == pytest.approx(75.4, abs=0.1)
    assert ORIGIN.to_local(*ORIGIN.to_geodetic(30.0, -40.0)) == pytest.approx((30.0, -40.0), abs=1e-9)
    with pytest.raises(ValueError, match="gnss origin"):
        GeodeticOrigin(95.0, 0.0)


@pytest.mark.parametrize(
    ("source", "message"),
    [("mocap", "att_pos_mocap"), ("mocap", "vision_position_estimate"), ("mocap", "odometry"), ("gnss", "")],
)
def test_the_virtual_bikes_flight_controller_sends_fixes_the_driver_decodes(source, message):
    # the emulated source through the flight controller's MAVLink bytes into the robot side's decoder
    import numpy as np

    from drivers.mavlink.imu import MavlinkDecoder
    from sim_bridge.bike.flight_controller import EmulatedFlightController
    from sim_bridge.plant.position import PositionEmulator, PositionSourceSettings
    from sttw_stack.core.msgs import GroundTruth, PositionFix

    settings = PositionSourceSettings.for_source(source)
    fc = EmulatedFlightController(seed=0, imu_rate_hz=0, attitude_rate_hz=0)
    message = message or "att_pos_mocap"
    fc.set_position_source(PositionEmulator(settings, np.random.default_rng(0)), ORIGIN, message)
    decoder = MavlinkDecoder(position=PositionDecoding(source, origin=ORIGIN, mocap_message=message))
    fixes = []
    for k in range(1000):  # 1 s at the bike's 1 kHz physics
        t_ns = k * 1_000_000
        if fc.position_due(t_ns):
            fc.sample_position(
                GroundTruth(t_ns, 0.0, 0.0, 0.0, 1.5, -17.0, -23.0, x_m=1.0, y_m=-2.0, heading_rad=0.4)
            )
        fc.sample(t_ns, None, None)
        fixes += [m for m in decoder.feed(fc.outgoing(), t_ns) if isinstance(m, PositionFix)]
    expected = settings.rate_hz * (1.0 - settings.latency_s)
    assert len(fixes) == pytest.approx(expected, abs=1.5)
    assert all(
        f.source == source and f.t_ns - f.sample_time_ns >= settings.latency_s * 1e9 - 1 for f in fixes
    )
    xy = np.array([(f.x_m, f.y_m) for f in fixes])
    assert xy.mean(axis=0) == pytest.approx((1.0, -2.0), abs=4 * settings.position_std_m)
    if source == "mocap":
        assert np.mean([f.heading_rad for f in fixes]) == pytest.approx(0.4, abs=0.003)
        # the emulated source's own accuracy, whether the message carries it (covariance) or not
        stds = np.array([(f.position_std_m, f.heading_std_rad) for f in fixes])
        assert stds == pytest.approx(np.tile((settings.position_std_m, math.radians(0.3)), (len(fixes), 1)))
    else:
        assert all(math.isnan(f.heading_rad) for f in fixes)
