"""MAVLink 2 IMU: decode a flight controller's HIGHRES_IMU / ATTITUDE / HEARTBEAT into msgs.

The wire is pymavlink's: its ``common`` dialect (generated from the official MAVLink XML)
packs and parses every frame, so the protocol's truth is the vendor's definition. The v20
dialect module is imported directly, so MAVLink 2 is used whatever ``MAVLINK20`` says.

Pieces (all bytes pass through one decoder, whatever carried them):

- :class:`MavlinkDecoder`: bytes in (live, in-memory or replayed), messages of
  :mod:`sttw_stack.core.msgs` out; counts decoded, bad and ignored frames; optional signing.
- :class:`MavlinkEncoder`: pymavlink message objects to MAVLink 2 bytes (own sequence
  number, optional signing); used by the driver and by the emulated flight controller.
- :class:`ByteLink` (in memory, one process) and :class:`PymavlinkTransport` (a pymavlink
  connection string, used only to move raw bytes): the :class:`ByteTransport` protocol.
- :class:`MavlinkImuLink`: the robot side (companion computer): poll, request stream rates
  with MAV_CMD_SET_MESSAGE_INTERVAL, 1 Hz companion HEARTBEAT, heartbeat-loss health.
- :func:`load_signing_key`: a 32-byte signing key from a file.

Frames and units: HIGHRES_IMU is in the IMU's FRD body frame (x forward, y right, z down),
gyro in rad/s, specific force in m/s^2 (at rest (0, 0, -9.81)); ATTITUDE in rad and rad/s.
Times: ``t_ns`` of every emitted message is the receive time the caller passes (its
injected clock); the device's own clock goes to ``sample_time_ns``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink.position import (
    MOCAP_MESSAGES,
    USABLE_GNSS_FIXES,
    GeodeticOrigin,
    OdometryFrameError,
    PositionDecoding,
    decode_att_pos_mocap,
    decode_gps_raw_int,
    decode_odometry,
    decode_vision_position_estimate,
)
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AttitudeSample, ImuSample, MavlinkBytes, SourceHealth

#: What the decoder emits.
Message = ImuSample | AttitudeSample | SourceHealth | MavlinkBytes

#: HIGHRES_IMU fields_updated bits of the accelerometer and gyro axes (bits 0-5).
GYRO_ACCEL_UPDATED = (
    mavlink2.HIGHRES_IMU_UPDATED_XACC
    | mavlink2.HIGHRES_IMU_UPDATED_YACC
    | mavlink2.HIGHRES_IMU_UPDATED_ZACC
    | mavlink2.HIGHRES_IMU_UPDATED_XGYRO
    | mavlink2.HIGHRES_IMU_UPDATED_YGYRO
    | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO
)

#: How many IMUs a flight controller may stream (HIGHRES_IMU ``id`` 0..2; Pixhawk-class boards
#: carry two or three).
IMU_COUNTS = (1, 2, 3)

#: The signing timestamp's epoch (MAVLink 2 signing: 10 us units since 2015-01-01 UTC).
_SIGNING_EPOCH_S = 1420070400


class MavlinkConfigError(UserError):
    """A refused MAVLink option or signing key file; the message names the input."""


class BadFrame(Exception):
    """Raised by a frame handler: the frame is valid on the wire but its content is not."""


# ----------------------------------------------------------------------------------------
# Signing


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 signing key stored in ``path``.

    Formats: exactly 32 raw bytes, or 64 hexadecimal characters (surrounding whitespace,
    such as a trailing newline, is allowed). Raises :class:`MavlinkConfigError` (one line
    naming the file) for a missing/unreadable file or any other content.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise MavlinkConfigError(f"signing key file {path}: cannot read ({err.strerror or err})") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise MavlinkConfigError(
        f"signing key file {path}: expected 32 raw bytes or 64 hex characters, got {len(data)} bytes"
    )


def signing_timestamp_now() -> int:
    """The MAVLink 2 signing timestamp of the wall clock now (10 us units since 2015-01-01).

    The signing protocol ties its replay protection to real time, so this (and only this)
    reads the wall clock, once, when signing is set up; pass an explicit timestamp for
    deterministic runs.
    """
    return int(max(time.time() - _SIGNING_EPOCH_S, 0.0) * 100_000)


def _setup_signing(
    mav: mavlink2.MAVLink, key: bytes, *, sign_outgoing: bool, link_id: int, initial_timestamp: int | None
) -> None:
    # Mirrors mavutil.mavfile.setup_signing, for a bare MAVLink object (no connection).
    if not isinstance(key, (bytes, bytearray)) or len(key) != 32:
        got = f"{len(key)} bytes" if isinstance(key, (bytes, bytearray)) else type(key).__name__
        raise MavlinkConfigError(f"signing key: expected 32 bytes, got {got}")
    if not 0 <= link_id <= 255:
        raise MavlinkConfigError(f"signing link_id: expected 0..255, got {link_id}")
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.link_id = link_id
    mav.signing.allow_unsigned_callback = None  # unsigned frames are rejected (BAD_DATA)
    mav.signing.timestamp = signing_timestamp_now() if initial_timestamp is None else int(initial_timestamp)


# ----------------------------------------------------------------------------------------
# Encoder


class MavlinkEncoder:
    """pymavlink messages to MAVLink 2 bytes for one (system, component).

    ``encoder.mav`` is the pymavlink ``MAVLink`` object whose ``*_encode`` factories build
    messages; :meth:`pack` turns one into bytes and advances the sequence number (pymavlink's
    ``pack`` alone does not).
    """

    def __init__(self, source_system: int, source_component: int) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)

    def setup_signing(self, key: bytes, *, link_id: int, initial_timestamp: int | None = None) -> None:
        """Sign every frame from now on with ``key`` (32 bytes) as link ``link_id`` (0-255).

        ``initial_timestamp``: the first signing timestamp (10 us units since 2015-01-01);
        None takes the wall clock (the protocol's replay protection expects real time).
        """
        _setup_signing(
            self.mav, key, sign_outgoing=True, link_id=link_id, initial_timestamp=initial_timestamp
        )

    def pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        """The frame of ``msg`` (MAVLink 2, signed if signing is set up)."""
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf


# ----------------------------------------------------------------------------------------
# Decoder

#: A frame handler: (decoder, pymavlink message, receive t_ns) -> messages to emit, or None
#: when the frame is of no use (counted as ignored); raises BadFrame for unusable content.
Handler = Callable[["MavlinkDecoder", Any, int], "list[Message] | None"]


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _on_highres_imu(dec: MavlinkDecoder, m: Any, t_ns: int) -> list[Message] | None:
    if dec.imu_instance is not None and m.id != dec.imu_instance:
        return None
    # fields_updated says which fields hold a new reading; a frame that does not flag all
    # six gyro and accel axes carries no new IMU sample (e.g. a magnetometer-only update),
    # so it is ignored rather than emitted with stale values.
    if (m.fields_updated & GYRO_ACCEL_UPDATED) != GYRO_ACCEL_UPDATED:
        return None
    if not _finite(m.xgyro, m.ygyro, m.zgyro, m.xacc, m.yacc, m.zacc):
        raise BadFrame("HIGHRES_IMU with a non-finite gyro or accel value")
    # ``id`` (a MAVLink 2 extension; 0 in a MAVLink 1 frame) names the IMU: IMU1 sends id 0.
    return [
        ImuSample(
            t_ns,
            m.time_usec * 1000,
            m.get_srcSystem(),
            m.xgyro,
            m.ygyro,
            m.zgyro,
            m.xacc,
            m.yacc,
            m.zacc,
            int(m.id),
        )
    ]


def _on_attitude(dec: MavlinkDecoder, m: Any, t_ns: int) -> list[Message] | None:
    if not _finite(m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed):
        raise BadFrame("ATTITUDE with a non-finite value")
    return [
        AttitudeSample(
            t_ns,
            m.time_boot_ms * 1_000_000,
            m.get_srcSystem(),
            m.roll,
            m.pitch,
            m.yaw,
            m.rollspeed,
            m.pitchspeed,
            m.yawspeed,
        )
    ]


def _on_heartbeat(dec: MavlinkDecoder, m: Any, t_ns: int) -> list[Message] | None:
    if m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
        return None  # a GCS or companion computer, not a flight controller
    dec.flight_controller = (m.get_srcSystem(), m.get_srcComponent())
    dec.last_heartbeat_ns = t_ns
    ok = m.system_status in (mavlink2.MAV_STATE_STANDBY, mavlink2.MAV_STATE_ACTIVE)
    detail = (
        f"flight controller {m.get_srcSystem()}/{m.get_srcComponent()} type {m.type} system_status "
        f"{m.system_status}"
    )
    return [SourceHealth(t_ns, dec.source, ok, m.system_status, 0, detail)]


def _on_command_ack(dec: MavlinkDecoder, m: Any, t_ns: int) -> list[Message] | None:
    dec.acks[m.command] = (m.result, t_ns)
    if m.result == mavlink2.MAV_RESULT_ACCEPTED:
        return []
    return [
        SourceHealth(
            t_ns,
            dec.source,
            False,
            -1,
            0,
            f"flight controller refused command {m.command} (MAV_RESULT {m.result})",
        )
    ]


#: NAMED_VALUE_INT name with which the virtual bike in lock-step announces that it finished
#: a control period (value: the period's index; time_boot_ms: the period's end). Everything
#: the bike sent for the period went out before it, so a stack whose clock follows the
#: frames reads up to the marker and knows the period is complete.
LOCKSTEP_MARKER = "sttw_step"


def _on_named_value_int(dec: MavlinkDecoder, m: Any, t_ns: int) -> list[Message] | None:
    name = m.name.decode("ascii", "replace") if isinstance(m.name, bytes) else str(m.name)
    if name.rstrip("\x00") != LOCKSTEP_MARKER:
        return None
    dec.lockstep_ns = m.time_boot_ms * 1_000_000
    dec.lockstep_markers += 1
    return []


def _on_mocap(decode: Callable[..., Any], message: str) -> Handler:
    """The handler of one motion-capture message (``message``, its ``[io] mocap_message`` name):
    decoded only when motion capture is configured on that message."""

    def handler(dec: MavlinkDecoder, m: Any, t_ns: int) -> list[Message] | None:
        settings = dec.position
        if settings is None or settings.source != "mocap" or settings.mocap_message != message:
            return None  # no motion capture configured on this message: not ours to use
        try:
            fix = decode(m, t_ns, settings.position_std_m, settings.heading_std_rad)
        except OdometryFrameError as err:
            raise BadFrame(str(err)) from None
        if fix is None:
            if getattr(m, "quality", 0) == -1:
                return None  # the odometry says it failed: a valid frame without a pose
            raise BadFrame(f"{MOCAP_MESSAGES[message]} with a non-finite position or attitude")
        return [fix]

    return handler


def _on_gps_raw_int(dec: MavlinkDecoder, m: Any, t_ns: int) -> list[Message] | None:
    settings = dec.position
    if settings is None or settings.source != "gnss" or m.fix_type not in USABLE_GNSS_FIXES:
        return None  # no GNSS configured, or no RTK fix: no position a drift can use
    if settings.origin is None:  # the world frame's origin is the first fix's position
        settings = dec.position = replace(settings, origin=GeodeticOrigin(m.lat * 1e-7, m.lon * 1e-7))
    return [decode_gps_raw_int(m, t_ns, settings.origin)]


#: The robot side's handlers, by pymavlink message type name.
IMU_HANDLERS: Mapping[str, Handler] = {
    "HIGHRES_IMU": _on_highres_imu,
    "ATTITUDE": _on_attitude,
    "HEARTBEAT": _on_heartbeat,
    "COMMAND_ACK": _on_command_ack,
    "NAMED_VALUE_INT": _on_named_value_int,
    "ATT_POS_MOCAP": _on_mocap(decode_att_pos_mocap, "att_pos_mocap"),
    "VISION_POSITION_ESTIMATE": _on_mocap(decode_vision_position_estimate, "vision_position_estimate"),
    "ODOMETRY": _on_mocap(decode_odometry, "odometry"),
    "GPS_RAW_INT": _on_gps_raw_int,
}


class MavlinkDecoder:
    """MAVLink 2 bytes to messages of :mod:`sttw_stack.core.msgs`, never raising on bad bytes.

    Wraps pymavlink's parser (``common.MAVLink(None)``, robust parsing). Each frame is:

    - *decoded* (``frames_decoded``): a valid frame that a handler used (it may emit
      nothing, e.g. an accepted COMMAND_ACK);
    - *bad* (``bad_frames``, reason in ``last_bad_reason``): garbage before a frame start,
      a CRC, length or flag error, a missing or wrong signature (with signing on), a
      truncated frame at the end of a datagram, or a valid frame whose values are not
      finite (NaN/inf);
    - *ignored* (``ignored``): a valid frame of a message no handler uses, from another
      system (``system_id``), of another IMU instance, without fresh gyro+accel
      (``fields_updated``), a non-flight-controller HEARTBEAT, or an id the ``common``
      dialect does not know (its CRC cannot be checked).

    On a byte *stream* (serial), a corrupted frame can swallow the frame that follows it,
    as in every MAVLink parser: a damaged length field makes the parser count the next
    frame's bytes as its own. Datagram transports (UDP) pass ``datagram=True``: a frame never
    spans datagrams, so a partial frame left at a datagram's end is counted bad and dropped,
    and the next datagram starts clean.

    Handlers (``handlers``, default :data:`IMU_HANDLERS`) map message type names to
    functions; the emulated flight controller reuses the decoder with its own.
    """

    def __init__(
        self,
        *,
        handlers: Mapping[str, Handler] | None = None,
        system_id: int | None = None,
        imu_instance: int | None = None,
        source: str = "imu",
        position: PositionDecoding | None = None,
    ) -> None:
        """``system_id``: accept frames from this MAVLink system only (None: any);
        ``imu_instance``: the HIGHRES_IMU ``id`` to emit (None: every IMU, each sample with its
        ``imu_index``); ``source``: the name
        in the emitted :class:`SourceHealth` records; ``position``: the position source whose
        frames (ATT_POS_MOCAP, VISION_POSITION_ESTIMATE or ODOMETRY, or GPS_RAW_INT) are decoded into
        PositionFix (None: ignored)."""
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.handlers: dict[str, Handler] = dict(IMU_HANDLERS if handlers is None else handlers)
        self.system_id = system_id
        self.imu_instance = imu_instance
        self.source = source
        self.position = position
        self.frames_decoded = 0
        self.bad_frames = 0
        self.ignored = 0
        self.last_bad_reason = ""
        #: the newest lock-step marker's time (the bike's boot clock, ns) and how many arrived
        self.lockstep_ns: int | None = None
        self.lockstep_markers = 0
        #: (system, component) of the flight controller, from its last HEARTBEAT.
        self.flight_controller: tuple[int, int] | None = None
        #: receive time of that HEARTBEAT (None before the first).
        self.last_heartbeat_ns: int | None = None
        #: COMMAND_ACK results: command id -> (MAV_RESULT, receive t_ns).
        self.acks: dict[int, tuple[int, int]] = {}

    def setup_signing(self, key: bytes, *, initial_timestamp: int | None = None) -> None:
        """Accept only frames signed with ``key`` (32 bytes); others are bad frames.

        Replayed frames (a timestamp not newer than the last of the same link, system and
        component) are rejected too. A new stream is accepted if its timestamp is at most
        one minute behind ``initial_timestamp`` (10 us units since 2015-01-01; None: the
        wall clock now).
        """
        _setup_signing(self.mav, key, sign_outgoing=False, link_id=0, initial_timestamp=initial_timestamp)

    def _bad(self, reason: str) -> None:
        self.bad_frames += 1
        self.last_bad_reason = reason

    def feed(self, data: bytes, t_ns: int, *, datagram: bool = False) -> list[Message]:
        """Decode ``data`` (any bytes: whole, partial or broken frames) received at ``t_ns``.

        Returns the messages of every frame completed by these bytes, oldest first. Never
        raises on bad bytes; see the class docstring for what is counted how.
        """
        out: list[Message] = []
        try:
            frames = self._parse(data)
        except Exception as err:  # noqa: BLE001 -- pymavlink's robust parser should not raise; never let it crash the loop
            self._bad(f"parser error: {err}")
            self._reset_parser()
            frames = ()
        for m in frames:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self._bad(str(m.reason))
                continue
            handler = self.handlers.get(kind)
            if handler is None or (self.system_id is not None and m.get_srcSystem() != self.system_id):
                self.ignored += 1  # includes UNKNOWN_<id>: an id the dialect does not know
                continue
            try:
                emitted = handler(self, m, t_ns)
            except BadFrame as err:
                self._bad(str(err))
                continue
            if emitted is None:
                self.ignored += 1
            else:
                self.frames_decoded += 1
                out.extend(emitted)
        if datagram and self.mav.buf_len() > 0:
            self._bad(f"truncated frame ({self.mav.buf_len()} bytes) at the end of a datagram")
            self._reset_parser()
        return out

    def _parse(self, data: bytes) -> list[Any]:
        """pymavlink's ``parse_buffer(data)`` (its frames, or none), without its last call on an
        empty buffer: a datagram holds whole frames, so after the last the buffer is empty and
        that call (a quarter of a frame's parse) could only return None."""
        mav = self.mav
        m = mav.parse_char(data)
        if m is None:
            return []
        frames = [m]
        while mav.buf_len() > 0 and (m := mav.parse_char(b"")) is not None:
            frames.append(m)
        return frames

    def _reset_parser(self) -> None:
        # pymavlink keeps its parse state in these public attributes; this is the state of
        # a fresh MAVLink object (buffer empty, waiting for a header).
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2


# ----------------------------------------------------------------------------------------
# Transports: only move bytes


class ByteTransport(Protocol):
    """Moves raw bytes; never parses them.

    ``datagram``: True when every :meth:`recv` chunk holds whole frames (UDP, ByteLink), so
    a partial frame at a chunk's end is garbage; False for byte streams (serial, TCP).
    """

    datagram: bool

    def recv(self) -> bytes:
        """One chunk of received bytes, ``b""`` when nothing is waiting; never blocks."""
        ...

    def write(self, data: bytes) -> None:
        """Send ``data``."""
        ...

    def close(self) -> None:
        """Release the transport."""
        ...


class ByteLink:
    """One end of an in-memory byte link (one process, lock-step); make both with :meth:`pair`.

    ``send``/``write`` put one chunk into the peer's queue; ``recv`` takes the oldest chunk
    of this end's queue (``b""`` when empty). Each chunk is a datagram by default (the
    emulated flight controller only sends whole frames).
    """

    def __init__(self, *, datagram: bool = True) -> None:
        self.datagram = datagram
        self._queue: deque[bytes] = deque()
        self._peer: ByteLink | None = None
        self.closed = False

    @classmethod
    def pair(cls, *, datagram: bool = True) -> tuple[ByteLink, ByteLink]:
        """Two connected ends: what one sends, the other receives."""
        a, b = cls(datagram=datagram), cls(datagram=datagram)
        a._peer, b._peer = b, a
        return a, b

    def send(self, data: bytes) -> None:
        """Queue ``data`` for the peer (dropped when the peer is closed, like a dead link)."""
        if data and self._peer is not None and not self._peer.closed:
            self._peer._queue.append(bytes(data))

    write = send

    def recv(self) -> bytes:
        return self._queue.popleft() if self._queue else b""

    def close(self) -> None:
        self.closed = True
        self._queue.clear()


class PymavlinkTransport:
    """A pymavlink connection (``mavutil.mavlink_connection``) used only to move raw bytes.

    Reading raw bytes (``recv``) instead of pymavlink's ``recv_msg`` keeps one decode path
    for live, in-memory and replayed bytes. The connection's own parser is never used, so
    no dialect is selected (``set_dialect`` would change a process-wide pymavlink global);
    framing is always MAVLink 2 through :class:`MavlinkEncoder`/:class:`MavlinkDecoder`.
    """

    #: Bytes asked of a stream (serial) per recv; a UDP recv returns one whole datagram.
    CHUNK = 4096

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 1,
        source_component: int = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER,
    ) -> None:
        """``url``: as pymavlink takes it: ``udpin:127.0.0.1:14550``, ``udpout:HOST:PORT``,
        ``tcp:HOST:PORT``, ``/dev/ttyACM0,921600`` (serial needs pyserial)."""
        from pymavlink import mavutil  # imported here: the in-memory path needs no sockets

        try:
            self.conn = mavutil.mavlink_connection(
                url, source_system=source_system, source_component=source_component, autoreconnect=False
            )
        except Exception as err:  # noqa: BLE001 -- pymavlink raises many kinds; one line for the user
            raise MavlinkConfigError(f"MAVLink connection {url!r}: {err}") from None
        self.url = url
        self.datagram = isinstance(self.conn, (mavutil.mavudp, mavutil.mavmcast))

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) the UDP/TCP socket is bound to (None for serial)."""
        port = getattr(self.conn, "port", None)
        getsockname = getattr(port, "getsockname", None)
        return getsockname()[:2] if getsockname else None

    def recv(self) -> bytes:
        data = self.conn.recv(self.CHUNK)
        return bytes(data) if data else b""  # mavudp returns "" (a str) when nothing waits

    def write(self, data: bytes) -> None:
        self.conn.write(data)

    def close(self) -> None:
        self.conn.close()


# ----------------------------------------------------------------------------------------
# The robot side


class MavlinkImuLink:
    """The companion computer's MAVLink IMU link to the flight controller.

    Call :meth:`poll` every control period with the injected clock's time: it reads all
    waiting bytes, decodes them, sends the 1 Hz companion HEARTBEAT and (re)sends pending
    stream-rate requests. Nothing here reads the wall clock (except, once, signing's
    timestamp, see :func:`signing_timestamp_now`).
    """

    HEARTBEAT_PERIOD_NS = 1_000_000_000
    RATE_RETRY_NS = 1_000_000_000

    def __init__(
        self,
        transport: ByteTransport | str,
        *,
        source_system: int = 1,
        source_component: int = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int | None = None,
        target_component: int | None = None,
        signing_key: bytes | None = None,
        link_id: int = 1,
        signing_timestamp: int | None = None,
        heartbeat_timeout_s: float = 3.0,
        rate_attempts: int = 5,
        log_raw: bool = False,
        imu_instance: int | None = None,
        position: PositionDecoding | None = None,
    ) -> None:
        """
        Args:
            transport: a :class:`ByteTransport`, or a pymavlink connection string.
            source_system, source_component: this computer's MAVLink address (the same
                system as the flight controller, component MAV_COMP_ID_ONBOARD_COMPUTER).
            target_system, target_component: the flight controller; None: learned from its
                HEARTBEAT (frames from other systems are then still decoded).
            signing_key: 32-byte key: outgoing frames are signed (as ``link_id``) and
                incoming unsigned or wrongly signed frames are rejected and counted.
            signing_timestamp: first signing timestamp (None: wall clock), see
                :meth:`MavlinkEncoder.setup_signing`.
            heartbeat_timeout_s: no flight-controller HEARTBEAT for this long -> an
                ``ok=False`` :class:`SourceHealth` (once per loss).
            rate_attempts: SET_MESSAGE_INTERVAL sends per message before giving up on an ack.
            log_raw: :meth:`poll` also returns the bytes received and sent as
                :class:`MavlinkBytes` (for logs and replay).
            imu_instance: the HIGHRES_IMU ``id`` to use (None: every IMU, kept apart by
                ``ImuSample.imu_index``; the estimator votes between them).
            position: the position source decoded (motion capture's ATT_POS_MOCAP or GNSS's
                GPS_RAW_INT, :mod:`drivers.mavlink.position`); None: none.
        """
        if heartbeat_timeout_s <= 0 or not math.isfinite(heartbeat_timeout_s):
            raise MavlinkConfigError(
                f"heartbeat_timeout_s: expected a positive number, got {heartbeat_timeout_s}"
            )
        self.transport: ByteTransport = (
            PymavlinkTransport(transport, source_system=source_system, source_component=source_component)
            if isinstance(transport, str)
            else transport
        )
        self.decoder = MavlinkDecoder(system_id=target_system, imu_instance=imu_instance, position=position)
        self.encoder = MavlinkEncoder(source_system, source_component)
        if signing_key is not None:
            self.decoder.setup_signing(signing_key, initial_timestamp=signing_timestamp)
            self.encoder.setup_signing(signing_key, link_id=link_id, initial_timestamp=signing_timestamp)
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_timeout_ns = int(heartbeat_timeout_s * 1e9)
        self.rate_attempts = rate_attempts
        self.log_raw = log_raw
        self.heartbeats_sent = 0
        self._last_heartbeat_sent_ns: int | None = None
        self._heartbeat_lost = False
        #: message id -> [interval_us, attempts so far, t_ns of the last send or None]
        self._rate_requests: dict[int, list] = {}
        #: message ids whose rate request was never acknowledged (after rate_attempts sends).
        self.rates_unacknowledged: set[int] = set()
        self._tx_log: list[MavlinkBytes] = []

    # -- target ----------------------------------------------------------------------------

    @property
    def target(self) -> tuple[int, int] | None:
        """(system, component) the commands go to: configured, else from the last HEARTBEAT."""
        if self.target_system is not None:
            learned = self.decoder.flight_controller
            comp = (
                self.target_component
                if self.target_component is not None
                else (
                    learned[1]
                    if learned and learned[0] == self.target_system
                    else mavlink2.MAV_COMP_ID_AUTOPILOT1
                )
            )
            return self.target_system, comp
        return self.decoder.flight_controller

    # -- sending ---------------------------------------------------------------------------

    def _send(self, msg: Any, t_ns: int) -> None:
        data = self.encoder.pack(msg)
        self.transport.write(data)
        if self.log_raw:
            self._tx_log.append(MavlinkBytes(t_ns, data, "tx"))

    def heartbeat(self, t_ns: int) -> bool:
        """Send the companion HEARTBEAT if 1 s has passed since the last (or none was sent).

        Returns True when one was sent. MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID.
        """
        last = self._last_heartbeat_sent_ns
        if last is not None and t_ns - last < self.HEARTBEAT_PERIOD_NS:
            return False
        # Keep the 1 Hz phase when polled on time; re-anchor after a long gap.
        self._last_heartbeat_sent_ns = (
            t_ns
            if last is None or t_ns - last >= 2 * self.HEARTBEAT_PERIOD_NS
            else last + self.HEARTBEAT_PERIOD_NS
        )
        self._send(
            self.encoder.mav.heartbeat_encode(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink2.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink2.MAV_STATE_ACTIVE,
            ),
            t_ns,
        )
        self.heartbeats_sent += 1
        return True

    def request_rates(self, highres_imu_hz: float, attitude_hz: float) -> None:
        """Ask the flight controller for HIGHRES_IMU and ATTITUDE at these rates (Hz; 0 stops a stream).

        Sent as COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (param1 message id, param2 interval
        in microseconds, -1 to disable) by :meth:`poll` once the target is known, and resent
        every second until acknowledged (at most ``rate_attempts`` times each).
        """
        for msg_id, hz in (
            (mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, highres_imu_hz),
            (mavlink2.MAVLINK_MSG_ID_ATTITUDE, attitude_hz),
        ):
            if not math.isfinite(hz) or hz < 0:
                raise MavlinkConfigError(
                    f"stream rate of message {msg_id}: expected a rate >= 0 Hz, got {hz}"
                )
            interval_us = -1 if hz == 0 else max(1, round(1e6 / hz))
            self._rate_requests[msg_id] = [interval_us, 0, None]
            self.rates_unacknowledged.discard(msg_id)
        self.decoder.acks.pop(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, None)

    def rates_acknowledged(self) -> bool:
        """Every requested rate was acknowledged (accepted or refused: a refusal is reported
        as a SourceHealth); False while one is pending or after one went unanswered."""
        return not self._rate_requests and not self.rates_unacknowledged

    @property
    def rates_pending(self) -> bool:
        """A stream-rate request is still open: not yet sent (the flight controller's HEARTBEAT
        has not named it), or sent and neither acknowledged nor given up on after
        ``rate_attempts`` sends. Until then the streams may still change rate."""
        return bool(self._rate_requests)

    def restart_clock(self) -> None:
        """The caller's clock was replaced by one with another epoch (a HardwareIO that found a
        lock-step bike follows its time from now on): forget every time noted on the old clock,
        so that nothing waits for a time the new clock reaches only later. The companion
        HEARTBEAT and the open stream-rate requests go out again at the next poll (attempts
        kept; a flight controller takes a repeated SET_MESSAGE_INTERVAL as it took the first),
        and acknowledgements and the flight controller's HEARTBEAT count from then on. The
        flight controller's address, once learned, is kept."""
        self._last_heartbeat_sent_ns = None
        for request in self._rate_requests.values():
            request[2] = None
        self.decoder.acks.clear()
        self.decoder.last_heartbeat_ns = None
        self._heartbeat_lost = False

    def _service_rate_requests(self, t_ns: int) -> list[Message]:
        # One request is outstanding at a time: COMMAND_ACK names the command, not the
        # message id, so an ack received after the outstanding request was sent answers it.
        out: list[Message] = []
        for msg_id, (interval_us, attempts, last_ns) in list(self._rate_requests.items()):
            if last_ns is not None:  # sent, waiting for its ack
                ack = self.decoder.acks.get(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL)
                if ack is not None and ack[1] >= last_ns:
                    del self._rate_requests[msg_id]
                    del self.decoder.acks[mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL]
                    continue
                if t_ns - last_ns < self.RATE_RETRY_NS:
                    break
                if attempts >= self.rate_attempts:
                    del self._rate_requests[msg_id]
                    self.rates_unacknowledged.add(msg_id)
                    out.append(
                        SourceHealth(
                            t_ns,
                            self.decoder.source,
                            False,
                            -1,
                            0,
                            f"no COMMAND_ACK to SET_MESSAGE_INTERVAL of message {msg_id} "
                            f"after {attempts} attempts",
                        )
                    )
                    continue
            target = self.target
            if target is None:
                break
            self._send(
                self.encoder.mav.command_long_encode(
                    target[0],
                    target[1],
                    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                    attempts,
                    float(msg_id),
                    float(interval_us),
                    0,
                    0,
                    0,
                    0,
                    0,
                ),
                t_ns,
            )
            self._rate_requests[msg_id] = [interval_us, attempts + 1, t_ns]
            break
        return out

    # -- receiving -------------------------------------------------------------------------

    def poll(self, t_ns: int, *, max_chunks: int = 10_000) -> list[Message]:
        """Read and decode every waiting byte (at most ``max_chunks`` chunks), then service
        the link (heartbeat, rate requests, heartbeat-loss health). Never blocks.

        Returns the decoded messages with receive time ``t_ns``, oldest first, and with
        ``log_raw`` the :class:`MavlinkBytes` received (before what they decoded to) and sent.
        """
        out: list[Message] = []
        for _ in range(max_chunks):
            chunk = self.transport.recv()
            if not chunk:
                break
            if self.log_raw:
                out.append(MavlinkBytes(t_ns, chunk, "rx"))
            out.extend(self.decoder.feed(chunk, t_ns, datagram=self.transport.datagram))
        last = self.decoder.last_heartbeat_ns
        if last is not None:
            lost = t_ns - last > self.heartbeat_timeout_ns
            if lost and not self._heartbeat_lost:
                out.append(
                    SourceHealth(
                        t_ns,
                        self.decoder.source,
                        False,
                        -1,
                        0,
                        f"no HEARTBEAT from the flight controller for {(t_ns - last) / 1e9:.1f} s",
                    )
                )
            self._heartbeat_lost = lost
        self.heartbeat(t_ns)
        out.extend(self._service_rate_requests(t_ns))
        if self._tx_log:
            out.extend(self._tx_log)
            self._tx_log.clear()
        return out

    @property
    def stats(self) -> dict[str, int]:
        """Counters: frames decoded, bad frames, ignored frames, heartbeats sent."""
        d = self.decoder
        return {
            "frames_decoded": d.frames_decoded,
            "bad_frames": d.bad_frames,
            "ignored": d.ignored,
            "heartbeats_sent": self.heartbeats_sent,
        }

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()

    def __enter__(self) -> MavlinkImuLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
