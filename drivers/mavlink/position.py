"""MAVLink position fixes: motion capture's ATT_POS_MOCAP and GNSS's GPS_RAW_INT, both ways.

The robot side decodes them into :class:`~sttw_stack.core.msgs.PositionFix` (``decode_*``); the
virtual bike encodes the simulator's truth into them (``encode_*``), so the two meet on the same
frames a real motion-capture bridge or GNSS receiver sends.

- **ATT_POS_MOCAP** (common.xml: "Motion capture attitude and position"): ``time_usec``, the
  attitude quaternion ``q`` (w, x, y, z; the zero rotation is [1, 0, 0, 0]) and ``x``, ``y``, ``z``
  in NED metres. The stack's world frame is the motion-capture frame: x and y as sent, the heading
  the quaternion's yaw (ZYX Euler), z ignored (the floor is flat).
- **GPS_RAW_INT**: ``lat``, ``lon`` in 1e-7 degrees, ``fix_type`` (GPS_FIX_TYPE: 3 is 3D, 5 RTK
  float, 6 RTK fixed), ``h_acc`` (mm, 0 if unknown; else ``eph``, the HDOP x 100, times a nominal
  metre of user range error). The stack's world frame is north (x) and east (y) of a geodetic
  origin, on the local tangent plane of the WGS-84 ellipsoid (the meridian and prime-vertical radii
  of curvature at the origin: exact to a millimetre over a few hundred metres). GNSS has no heading:
  ``heading_rad`` is NaN (the ``yaw`` field of dual-antenna receivers is not used).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sttw_stack.core.msgs import PositionFix

#: WGS-84 semi-major axis (m) and first eccentricity squared.
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3
#: GPS_FIX_TYPE values (MAVLink common.xml).
GPS_FIX_3D = 3
GPS_FIX_RTK_FLOAT = 5
GPS_FIX_RTK_FIXED = 6
#: The fix types whose position the stack uses (a plain 3D fix's metres of error are no drift circle).
USABLE_GNSS_FIXES = frozenset({GPS_FIX_RTK_FLOAT, GPS_FIX_RTK_FIXED})
#: The position standard deviation assumed when a fix says nothing of its accuracy (m), per fix type.
DEFAULT_GNSS_STD_M = {GPS_FIX_RTK_FLOAT: 0.3, GPS_FIX_RTK_FIXED: 0.02}


@dataclass(frozen=True)
class GeodeticOrigin:
    """The point (degrees, WGS-84) whose local tangent plane is the world frame of GNSS fixes."""

    lat_deg: float
    lon_deg: float

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat_deg < 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(
                f"gnss origin: expected [lat, lon] in degrees, got [{self.lat_deg}, {self.lon_deg}]"
            )

    def _radii(self) -> tuple[float, float]:
        """(meridian, prime-vertical x cos(lat)) radii: metres per radian of latitude and longitude."""
        phi = math.radians(self.lat_deg)
        w = 1.0 - WGS84_E2 * math.sin(phi) ** 2
        meridian = WGS84_A_M * (1.0 - WGS84_E2) / w**1.5
        prime = WGS84_A_M / math.sqrt(w)
        return meridian, prime * math.cos(phi)

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north, east) metres of a point from the origin."""
        north, east = self._radii()
        return north * math.radians(lat_deg - self.lat_deg), east * math.radians(lon_deg - self.lon_deg)

    def to_geodetic(self, north_m: float, east_m: float) -> tuple[float, float]:
        """(lat, lon) degrees of the point ``north_m``, ``east_m`` from the origin."""
        north, east = self._radii()
        return self.lat_deg + math.degrees(north_m / north), self.lon_deg + math.degrees(east_m / east)


def quaternion_yaw(q: Any) -> float:
    """The yaw (rad) of the attitude quaternion (w, x, y, z): ZYX Euler, about z down in NED."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def decode_att_pos_mocap(
    m: Any, t_ns: int, position_std_m: float, heading_std_rad: float
) -> PositionFix | None:
    """ATT_POS_MOCAP as a fix (None for a non-finite position or attitude); ``t_ns``: its receive time.
    The message carries no accuracy: the motion-capture system's (configured) is used."""
    q = list(m.q)
    if not all(math.isfinite(v) for v in (m.x, m.y, *q)) or not any(q):
        return None
    return PositionFix(
        t_ns,
        "mocap",
        int(m.time_usec) * 1000,
        float(m.x),
        float(m.y),
        quaternion_yaw(q),
        position_std_m,
        heading_std_rad,
    )


def decode_gps_raw_int(m: Any, t_ns: int, origin: GeodeticOrigin) -> PositionFix | None:
    """GPS_RAW_INT as a fix in metres north and east of ``origin`` (None without an RTK fix)."""
    if m.fix_type not in USABLE_GNSS_FIXES:
        return None
    north, east = origin.to_local(m.lat * 1e-7, m.lon * 1e-7)
    h_acc = getattr(m, "h_acc", 0) or 0
    # h_acc is the receiver's horizontal accuracy (1 sigma, mm); per axis: / sqrt(2)
    std = h_acc / 1000.0 / math.sqrt(2.0) if h_acc > 0 else DEFAULT_GNSS_STD_M[m.fix_type]
    return PositionFix(
        t_ns, "gnss", int(m.time_usec) * 1000, north, east, math.nan, std, math.nan, int(m.fix_type)
    )


def encode_att_pos_mocap(mav: Any, time_usec: int, x_m: float, y_m: float, heading_rad: float) -> Any:
    """The ATT_POS_MOCAP message of a pose (level: the quaternion of the heading alone)."""
    half = 0.5 * heading_rad
    q = [math.cos(half), 0.0, 0.0, math.sin(half)]
    return mav.att_pos_mocap_encode(int(time_usec), q, float(x_m), float(y_m), 0.0)


def encode_gps_raw_int(
    mav: Any,
    time_usec: int,
    origin: GeodeticOrigin,
    north_m: float,
    east_m: float,
    std_m: float,
    fix_type: int,
) -> Any:
    """The GPS_RAW_INT message of a position ``north_m``, ``east_m`` from ``origin`` (h_acc from the
    per-axis ``std_m``; the fields the stack does not read are the "unknown" values of common.xml)."""
    lat, lon = origin.to_geodetic(north_m, east_m)
    return mav.gps_raw_int_encode(
        int(time_usec),
        int(fix_type),
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        0,  # alt (mm, MSL)
        65535,  # eph: unknown
        65535,  # epv: unknown
        65535,  # vel: unknown
        65535,  # cog: unknown
        255,  # satellites_visible: unknown
        h_acc=int(round(std_m * math.sqrt(2.0) * 1000)),
    )


@dataclass(frozen=True)
class PositionDecoding:
    """What the robot side decodes of a position source.

    Attributes:
        source: "mocap" (ATT_POS_MOCAP) or "gnss" (GPS_RAW_INT); the other's frames are ignored.
        position_std_m, heading_std_rad: motion capture's accuracy (its frames carry none).
        origin: GNSS: the world frame's origin (None: the first RTK fix's position).
    """

    source: str
    position_std_m: float = 0.002
    heading_std_rad: float = math.radians(0.3)
    origin: GeodeticOrigin | None = None
