"""MAVLink position fixes (drivers.mavlink.position): real pymavlink frames both ways."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink.position import (
    GPS_FIX_3D,
    GPS_FIX_RTK_FIXED,
    GeodeticOrigin,
    decode_att_pos_mocap,
    decode_gps_raw_int,
    encode_att_pos_mocap,
    encode_gps_raw_int,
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


@pytest.mark.parametrize("source", ["mocap", "gnss"])
def test_the_virtual_bikes_flight_controller_sends_fixes_the_driver_decodes(source):
    # the emulated source through the flight controller's MAVLink bytes into the robot side's decoder
    import numpy as np

    from drivers.mavlink.imu import MavlinkDecoder
    from drivers.mavlink.position import PositionDecoding
    from sim_bridge.bike.flight_controller import EmulatedFlightController
    from sim_bridge.plant.position import PositionEmulator, PositionSourceSettings
    from sttw_stack.core.msgs import GroundTruth, PositionFix

    settings = PositionSourceSettings.for_source(source)
    fc = EmulatedFlightController(seed=0, imu_rate_hz=0, attitude_rate_hz=0)
    fc.set_position_source(PositionEmulator(settings, np.random.default_rng(0)), ORIGIN)
    decoder = MavlinkDecoder(position=PositionDecoding(source, origin=ORIGIN))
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
    else:
        assert all(math.isnan(f.heading_rad) for f in fixes)
