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
