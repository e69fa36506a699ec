"""MAVLink position fixes: motion capture's ATT_POS_MOCAP, VISION_POSITION_ESTIMATE or ODOMETRY, and
GNSS's GPS_RAW_INT, both ways.

The robot side decodes them into :class:`~sttw_stack.core.msgs.PositionFix` (``decode_*``); the
virtual bike encodes the simulator's truth into them (``encode_*``), so the two meet on the same
frames a real motion-capture bridge or GNSS receiver sends.

- **ATT_POS_MOCAP** (common.xml: "Motion capture attitude and position"): ``time_usec``, the
  attitude quaternion ``q`` (w, x, y, z; the zero rotation is [1, 0, 0, 0]) and ``x``, ``y``, ``z``
  in NED metres. The stack's world frame is the motion-capture frame: x and y as sent, the heading
  the quaternion's yaw (ZYX Euler), z ignored (the floor is flat).
- **VISION_POSITION_ESTIMATE** ("Local position/attitude estimate from a vision source", what PX4's
  and ArduPilot's external-vision input takes): ``usec``, ``x``, ``y``, ``z`` in the local frame and
  ``roll``, ``pitch``, ``yaw`` (rad): the heading is ``yaw``.
- **ODOMETRY** (REP 147 odometry, what a motion-capture or VIO bridge sends as PX4's external
  vision input): ``time_usec``, ``frame_id`` of the pose (MAV_FRAME_LOCAL_NED or MAV_FRAME_LOCAL_FRD,
  an earth-fixed frame: anything else, e.g. a body frame, is refused), ``x``, ``y``, ``z`` and the
  quaternion ``q`` (w, x, y, z) as ATT_POS_MOCAP's; ``quality`` -1 ("odometry has failed") is no fix.

  All three carry the pose's 6x6 covariance as its upper-right triangle, row-major (21 floats:
  x, y, z, roll, pitch, yaw; the first element NaN when unknown): x's and y's variances are
  elements 0 and 6, yaw's element 20. Where they are finite and positive, the fix's standard
  deviations are taken from them (the position's: the larger axis'); else the motion-capture
  system's configured ones.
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


#: MAV_FRAME values of an earth-fixed local frame (common.xml): the frames an ODOMETRY pose is taken in.
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_FRD = 20
ODOMETRY_POSE_FRAMES = frozenset({MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD})
#: Index of the (i, i) variances of x, y, z, roll, pitch, yaw (rows 0..5) in a pose covariance's
#: 21-float row-major upper-right triangle (common.xml).
_COV_DIAGONAL = (0, 6, 11, 15, 18, 20)
_COV_XX, _COV_YY, _COV_YAWYAW = _COV_DIAGONAL[0], _COV_DIAGONAL[1], _COV_DIAGONAL[5]
#: The motion-capture messages the stack decodes, by their ``[io] mocap_message`` name.
MOCAP_MESSAGES = {
    "att_pos_mocap": "ATT_POS_MOCAP",
    "vision_position_estimate": "VISION_POSITION_ESTIMATE",
    "odometry": "ODOMETRY",
}


def covariance_stds(covariance: Any, position_std_m: float, heading_std_rad: float) -> tuple[float, float]:
    """(position std m, heading std rad) from a pose covariance's upper-right triangle (21 floats,
    x, y, z, roll, pitch, yaw), each falling back on the given one where the covariance says nothing
    (missing, NaN first element as common.xml writes "unknown", or a non-finite or non-positive
    variance: a variance of 0 is no accuracy a sensor has, it is the field left at its default)."""
    cov = [float(v) for v in covariance] if covariance is not None else []
    if len(cov) != 21 or not math.isfinite(cov[0]):
        return position_std_m, heading_std_rad

    def usable(*variances: float) -> bool:
        return all(math.isfinite(v) and v > 0 for v in variances)

    xx, yy, yaw = cov[_COV_XX], cov[_COV_YY], cov[_COV_YAWYAW]
    position = math.sqrt(max(xx, yy)) if usable(xx, yy) else position_std_m
    heading = math.sqrt(yaw) if usable(yaw) else heading_std_rad
    return position, heading


def _usable_quaternion(q: list[float]) -> bool:
    """An attitude quaternion that is finite and not all zeros (a message's field left unset)."""
    return all(math.isfinite(v) for v in q) and any(q)


def _mocap_fix(
    t_ns: int,
    time_usec: int,
    xyz: tuple[float, float],
    heading_rad: float,
    covariance: Any,
    position_std_m: float,
    heading_std_rad: float,
) -> PositionFix | None:
    """The motion-capture fix of a decoded pose (None for a non-finite position or heading)."""
    if not all(math.isfinite(v) for v in (*xyz, heading_rad)):
        return None
    std, heading_std = covariance_stds(covariance, position_std_m, heading_std_rad)
    return PositionFix(
        t_ns, "mocap", int(time_usec) * 1000, float(xyz[0]), float(xyz[1]), heading_rad, std, heading_std
    )


def decode_att_pos_mocap(
    m: Any, t_ns: int, position_std_m: float, heading_std_rad: float
) -> PositionFix | None:
    """ATT_POS_MOCAP as a fix (None for a non-finite position or attitude); ``t_ns``: its receive time.
    ``position_std_m``, ``heading_std_rad``: the motion-capture system's (configured) accuracy, used
    where the message's covariance gives none."""
    q = list(m.q)
    if not _usable_quaternion(q):
        return None
    covariance = getattr(m, "covariance", None)
    return _mocap_fix(
        t_ns, m.time_usec, (m.x, m.y), quaternion_yaw(q), covariance, position_std_m, heading_std_rad
    )


def decode_vision_position_estimate(
    m: Any, t_ns: int, position_std_m: float, heading_std_rad: float
) -> PositionFix | None:
    """VISION_POSITION_ESTIMATE as a fix (None for a non-finite position or yaw); the accuracy as
    :func:`decode_att_pos_mocap`'s."""
    covariance = getattr(m, "covariance", None)
    heading = math.remainder(float(m.yaw), 2 * math.pi) if math.isfinite(m.yaw) else math.nan
    return _mocap_fix(t_ns, m.usec, (m.x, m.y), heading, covariance, position_std_m, heading_std_rad)


class OdometryFrameError(ValueError):
    """An ODOMETRY message whose pose is in a frame the stack does not take a position from."""


def decode_odometry(m: Any, t_ns: int, position_std_m: float, heading_std_rad: float) -> PositionFix | None:
    """ODOMETRY as a fix: None when its ``quality`` says the odometry failed (-1) or its pose is not
    finite; :class:`OdometryFrameError` for a pose in another frame than MAV_FRAME_LOCAL_NED or
    MAV_FRAME_LOCAL_FRD. The accuracy from ``pose_covariance`` as :func:`decode_att_pos_mocap`'s."""
    if m.frame_id not in ODOMETRY_POSE_FRAMES:
        raise OdometryFrameError(
            f"ODOMETRY pose in MAV_FRAME {m.frame_id} (expected LOCAL_NED {MAV_FRAME_LOCAL_NED} "
            f"or LOCAL_FRD {MAV_FRAME_LOCAL_FRD})"
        )
    q = list(m.q)
    if getattr(m, "quality", 0) == -1 or not _usable_quaternion(q):
        return None
    return _mocap_fix(
        t_ns, m.time_usec, (m.x, m.y), quaternion_yaw(q), m.pose_covariance, position_std_m, heading_std_rad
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


def _heading_quaternion(heading_rad: float) -> list[float]:
    """The quaternion (w, x, y, z) of a level attitude at ``heading_rad`` (about z down)."""
    half = 0.5 * heading_rad
    return [math.cos(half), 0.0, 0.0, math.sin(half)]


def pose_covariance(position_std_m: float, heading_std_rad: float) -> list[float]:
    """The 21-float upper-right triangle of a diagonal pose covariance: ``position_std_m`` on x, y and
    z, ``heading_std_rad`` on roll, pitch and yaw (a NaN ``position_std_m``: "unknown", NaN first)."""
    if not math.isfinite(position_std_m):
        return [math.nan] + [0.0] * 20
    cov = [0.0] * 21
    for k, index in enumerate(_COV_DIAGONAL):
        std = position_std_m if k < 3 else heading_std_rad
        cov[index] = std * std if math.isfinite(std) else math.nan
    return cov


def encode_att_pos_mocap(
    mav: Any,
    time_usec: int,
    x_m: float,
    y_m: float,
    heading_rad: float,
    position_std_m: float = math.nan,
    heading_std_rad: float = math.nan,
) -> Any:
    """The ATT_POS_MOCAP message of a pose (level: the quaternion of the heading alone), its covariance
    from the standard deviations (NaN: "unknown", as a bridge that knows none sends it)."""
    q = _heading_quaternion(heading_rad)
    cov = pose_covariance(position_std_m, heading_std_rad)
    return mav.att_pos_mocap_encode(int(time_usec), q, float(x_m), float(y_m), 0.0, cov)


def encode_vision_position_estimate(
    mav: Any,
    time_usec: int,
    x_m: float,
    y_m: float,
    heading_rad: float,
    position_std_m: float = math.nan,
    heading_std_rad: float = math.nan,
) -> Any:
    """The VISION_POSITION_ESTIMATE message of a level pose, its covariance as ATT_POS_MOCAP's."""
    cov = pose_covariance(position_std_m, heading_std_rad)
    return mav.vision_position_estimate_encode(
        int(time_usec), float(x_m), float(y_m), 0.0, 0.0, 0.0, float(heading_rad), cov
    )


#: MAV_FRAME_BODY_FRD and MAV_ESTIMATOR_TYPE_MOCAP (common.xml): the twist's frame and the estimator
#: an emulated motion-capture ODOMETRY names.
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_MOCAP = 6


def encode_odometry(
    mav: Any,
    time_usec: int,
    x_m: float,
    y_m: float,
    heading_rad: float,
    position_std_m: float = math.nan,
    heading_std_rad: float = math.nan,
    frame_id: int = MAV_FRAME_LOCAL_NED,
) -> Any:
    """The ODOMETRY message of a level pose in ``frame_id`` (a motion-capture system's: it measures no
    velocity, so the twist and its covariance are "unknown", NaN), the pose covariance as
    ATT_POS_MOCAP's, quality 0 ("unknown")."""
    nan = math.nan
    return mav.odometry_encode(
        int(time_usec),
        int(frame_id),
        MAV_FRAME_BODY_FRD,
        float(x_m),
        float(y_m),
        0.0,
        _heading_quaternion(heading_rad),
        nan,
        nan,
        nan,
        nan,
        nan,
        nan,
        pose_covariance(position_std_m, heading_std_rad),
        [nan] + [0.0] * 20,
        0,  # reset_counter
        MAV_ESTIMATOR_TYPE_MOCAP,
        0,  # quality: unknown
    )


#: The motion-capture encoders by ``mocap_message`` name (:data:`MOCAP_MESSAGES`).
MOCAP_ENCODERS = {
    "att_pos_mocap": encode_att_pos_mocap,
    "vision_position_estimate": encode_vision_position_estimate,
    "odometry": encode_odometry,
}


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
        source: "mocap" or "gnss" (GPS_RAW_INT); the other's frames are ignored.
        position_std_m, heading_std_rad: motion capture's accuracy where its frames' covariance gives
            none.
        origin: GNSS: the world frame's origin (None: the first RTK fix's position).
        mocap_message: which message carries motion capture (:data:`MOCAP_MESSAGES`: "att_pos_mocap",
            "vision_position_estimate" or "odometry"); the other two are ignored (a flight controller
            streams ODOMETRY of its own estimate too: taking it as a second fix would count the pose
            twice).
    """

    source: str
    position_std_m: float = 0.002
    heading_std_rad: float = math.radians(0.3)
    origin: GeodeticOrigin | None = None
    mocap_message: str = "att_pos_mocap"

    def __post_init__(self) -> None:
        if self.mocap_message not in MOCAP_MESSAGES:
            raise ValueError(
                f"mocap_message: expected one of {', '.join(MOCAP_MESSAGES)}, got {self.mocap_message!r}"
            )
