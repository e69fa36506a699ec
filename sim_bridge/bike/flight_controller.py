"""The virtual bike's flight controller: ideal IMU samples in, real MAVLink 2 bytes out.

:class:`EmulatedFlightController` speaks what a PX4 flight controller speaks to a companion
computer, so the robot-side driver (:class:`drivers.mavlink.imu.MavlinkImuLink`) runs
unchanged against it: HIGHRES_IMU (default 500 Hz, one stream per IMU, ``id`` = its index),
ATTITUDE (default 100 Hz, the primary IMU's lane) and HEARTBEAT
(1 Hz, MAV_TYPE_GROUND_ROVER / MAV_AUTOPILOT_PX4), stamped with its own boot clock, with
sensor errors from a :class:`~sim_bridge.bike.imu_noise.NoiseTable`; it answers
MAV_CMD_SET_MESSAGE_INTERVAL with COMMAND_ACK, signs its frames when given a key, and has
fault hooks (dropout, stuck sensor, gyro bias step) in the spirit of PX4 SITL's failure
injection, per IMU.

Driving it (lock-step, one process)::

    fc = EmulatedFlightController(seed=1)
    fc.sample(t_ns, imu, attitude)      # the plant's ideal samples, every physics/control step
    fc.exchange(byte_link, t_ns)        # frames out, commands in (ByteLink or PymavlinkTransport)

or without a transport: ``outgoing() -> bytes`` and ``incoming(bytes, t_ns)``. Over UDP the
transport is ``PymavlinkTransport("udpout:127.0.0.1:PORT", source_system=1,
source_component=1)``; nothing else here touches the network.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink.imu import (
    GYRO_ACCEL_UPDATED,
    IMU_COUNTS,
    LOCKSTEP_MARKER,
    ByteTransport,
    MavlinkDecoder,
    MavlinkEncoder,
)
from drivers.mavlink.position import MOCAP_ENCODERS, GeodeticOrigin, encode_gps_raw_int
from sim_bridge.bike.imu_noise import ImuNoise, NoiseTable
from sim_bridge.errors import SimConfigError
from sim_bridge.plant.position import PositionEmulator
from sttw_stack.core.msgs import AttitudeSample, GroundTruth, ImuSample

_STREAMS = {mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: "HIGHRES_IMU", mavlink2.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE"}
_HEARTBEAT_PERIOD_NS = 1_000_000_000


def _period_ns(rate_hz: float, name: str) -> int | None:
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz >= 0):
        raise SimConfigError(f"flight controller {name}: expected a rate >= 0 Hz, got {rate_hz!r}")
    return None if rate_hz == 0 else max(1, round(1e9 / rate_hz))


class _Stream:
    """A periodic output: fires on the first sample at or after each multiple of its period."""

    def __init__(self, period_ns: int | None, default_period_ns: int | None) -> None:
        self.period_ns = period_ns
        self.default_period_ns = default_period_ns
        self.next_ns: int | None = None

    def would_fire(self, t_ns: int) -> bool:
        """Whether :meth:`due` at ``t_ns`` would fire (without advancing the stream)."""
        return self.period_ns is not None and (self.next_ns is None or t_ns >= self.next_ns)

    def due(self, t_ns: int) -> bool:
        if self.would_fire(t_ns):
            nxt = (t_ns if self.next_ns is None else self.next_ns) + self.period_ns
            # Keep the phase when sampled on time; re-anchor after a gap (no bursts).
            self.next_ns = nxt if nxt > t_ns else t_ns + self.period_ns
            return True
        return False


def _unit_seed(seed: int, imu_index: int) -> int:
    """IMU ``imu_index``'s (> 0) own seed: independent of IMU 0's stream and of each other."""
    return int(np.random.SeedSequence([int(seed), int(imu_index)]).generate_state(1)[0])


class _ImuUnit:
    """One IMU of the controller: its noise and biases, its last output and its faults."""

    def __init__(self, noise: ImuNoise) -> None:
        self.noise = noise
        self.last_ns: int | None = None
        self.last_values: tuple[float, ...] | None = None
        self.dropout_until_ns: int | None = None
        self.stuck = False
        self.nan_until_ns: int | None = None


class EmulatedFlightController:
    """An emulated PX4-like flight controller on a MAVLink 2 byte link.

    Inputs are ideal: an :class:`ImuSample` (FRD gyro in rad/s, specific force in m/s^2, at
    rest (0, 0, -9.81)) and an :class:`AttitudeSample` (paper signs), as the plant computes
    them at the MJCF's ``imu`` site. The sensor errors of ``noise`` are added to HIGHRES_IMU
    and to ATTITUDE (a real estimator's error: a slowly wandering roll and pitch error plus
    white noise, white noise on its rates; :mod:`sim_bridge.bike.imu_noise`). Yaw is passed ideal. Sample
    times go out on the controller's boot clock: ``time_usec`` and ``time_boot_ms`` count from
    ``boot_time_ns`` of the caller's clock.

    Several IMUs (``imus``, 1-3, as Pixhawk-class boards carry): each has its own seeded noise
    and biases (:class:`~sim_bridge.bike.imu_noise.ImuNoise`) and its own faults, and streams
    its own HIGHRES_IMU with ``id`` = its index (MAVLink common.xml: "Ids are numbered from 0
    and map to IMUs numbered from 1"). All of them read the same ideal sample (one IMU site).
    ATTITUDE is the controller's own estimator's output on its primary IMU (index 0), as PX4's
    and ArduPilot's selected EKF lane: a fault of IMU 0 reaches ATTITUDE too (dropout: no
    ATTITUDE; stuck: ATTITUDE repeats), a fault of another IMU does not. The emulated
    controller does not switch lanes itself (the worst case for the stack, which then must not
    trust ATTITUDE once it voted IMU 0 out).

    Faults, per IMU (``imu_index``, default 0; each change appends ``(t_ns, text)`` to
    :attr:`events`):
        :meth:`set_dropout`: no HIGHRES_IMU (for IMU 0: nor ATTITUDE) before a time
        (HEARTBEATs go on: the controller lives, its sensor stream does not);
        :meth:`set_stuck`: HIGHRES_IMU (IMU 0: and ATTITUDE) repeat the last values sent
        (times advance);
        :meth:`set_nan`: HIGHRES_IMU carries NaN gyro rates before a time;
        :meth:`gyro_bias_step`: the gyro bias jumps by a vector.
    The properties :attr:`dropout_until_ns`, :attr:`stuck` and :attr:`nan_until_ns` are IMU 0's.
    """

    def __init__(
        self,
        *,
        noise: NoiseTable | None = None,
        seed: int = 0,
        imu_rate_hz: float = 500.0,
        attitude_rate_hz: float = 100.0,
        system_id: int = 1,
        component_id: int = mavlink2.MAV_COMP_ID_AUTOPILOT1,
        boot_time_ns: int = 0,
        signing_key: bytes | None = None,
        link_id: int = 0,
        signing_timestamp: int | None = None,
        imus: int = 1,
    ) -> None:
        """
        Args:
            noise: every IMU's error table (default: ICM-42688-P figures, see NoiseTable).
            seed: seeds every random draw (biases and noise): IMU 0 draws from ``seed`` itself
                (its numbers do not depend on ``imus``), IMU k > 0 from ``[seed, k]``.
            imu_rate_hz, attitude_rate_hz: default stream rates (0 disables a stream);
                SET_MESSAGE_INTERVAL changes them, interval 0 restores these.
            system_id, component_id: the controller's MAVLink address.
            boot_time_ns: the caller's time at which the controller booted (its clock's 0).
            signing_key: 32 bytes: frames are signed (as ``link_id``) and only signed
                commands are accepted.
            signing_timestamp: first signing timestamp (None: wall clock; fix it for
                deterministic bytes).
            imus: how many IMUs (1, 2 or 3).
        """
        if imus not in IMU_COUNTS or isinstance(imus, bool):
            raise SimConfigError(f"flight controller imus: expected 1, 2 or 3, got {imus!r}")
        self.noise_table = noise if noise is not None else NoiseTable()
        self._units = tuple(
            _ImuUnit(ImuNoise(self.noise_table, seed if k == 0 else _unit_seed(seed, k))) for k in range(imus)
        )
        self._noise = self._units[0].noise
        self.system_id = system_id
        self.component_id = component_id
        self.boot_time_ns = int(boot_time_ns)
        imu_period = _period_ns(imu_rate_hz, "imu_rate_hz")
        att_period = _period_ns(attitude_rate_hz, "attitude_rate_hz")
        self._imu = _Stream(imu_period, imu_period)
        self._attitude = _Stream(att_period, att_period)
        self._heartbeat = _Stream(_HEARTBEAT_PERIOD_NS, _HEARTBEAT_PERIOD_NS)
        self.encoder = MavlinkEncoder(system_id, component_id)
        self.decoder = MavlinkDecoder(
            handlers={"COMMAND_LONG": self._on_command_long, "HEARTBEAT": self._on_heartbeat},
            imu_instance=None,
            source="companion",
        )
        if signing_key is not None:
            self.encoder.setup_signing(signing_key, link_id=link_id, initial_timestamp=signing_timestamp)
            self.decoder.setup_signing(signing_key, initial_timestamp=signing_timestamp)
        self.events: list[tuple[int, str]] = []
        #: receive times of the companion computer's HEARTBEATs.
        self.companion_heartbeats_ns: list[int] = []
        self._now_ns: int | None = None
        # Messages are packed when they leave, not when they are made: the sequence number
        # and the signing timestamp must grow in the order frames go out (a signing
        # receiver rejects a timestamp older than the last), and latency reorders them.
        self._now_msgs: list[Any] = []  # heartbeats and acks: sent at once
        self._sensor_msgs: deque[tuple[int, Any]] = deque()  # (release t_ns, message): after the latency
        self._last_attitude_values: tuple[float, ...] | None = None
        self._last_attitude_ns: int | None = None
        #: the position source it forwards (set_position_source); its fixes wait in it for their release
        self._position: PositionEmulator | None = None
        self._gnss_origin: GeodeticOrigin | None = None

    # -- state and faults --------------------------------------------------------------------

    def _event(self, text: str, t_ns: int | None = None) -> None:
        self.events.append(((self._now_ns or 0) if t_ns is None else t_ns, text))

    @property
    def imu_rate_hz(self) -> float:
        """The HIGHRES_IMU rate now (Hz; 0 when disabled)."""
        return 0.0 if self._imu.period_ns is None else 1e9 / self._imu.period_ns

    @property
    def attitude_rate_hz(self) -> float:
        """The ATTITUDE rate now (Hz; 0 when disabled)."""
        return 0.0 if self._attitude.period_ns is None else 1e9 / self._attitude.period_ns

    @property
    def imus(self) -> int:
        """How many IMUs the controller has."""
        return len(self._units)

    def _unit(self, imu_index: int) -> _ImuUnit:
        if isinstance(imu_index, bool) or not isinstance(imu_index, int) or not 0 <= imu_index < self.imus:
            raise SimConfigError(
                f"flight controller imu_index: expected 0..{self.imus - 1} ({self.imus} IMUs), "
                f"got {imu_index!r}"
            )
        return self._units[imu_index]

    def _imu_event(self, imu_index: int, text: str) -> None:
        # one IMU: the event texts of a single-IMU controller; several: each names its IMU
        self._event(text if self.imus == 1 else f"IMU {imu_index}: {text}")

    def gyro_bias_of(self, imu_index: int = 0) -> np.ndarray:
        """IMU ``imu_index``'s gyro bias now (3, rad/s, FRD)."""
        return self._unit(imu_index).noise.gyro_bias_rad_s.copy()

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """The primary IMU's gyro bias now (3, rad/s, FRD)."""
        return self.gyro_bias_of(0)

    @property
    def accel_bias_m_s2(self) -> np.ndarray:
        """The primary IMU's accelerometer bias (3, m/s^2, FRD)."""
        return self._noise.accel_bias_m_s2.copy()

    def set_dropout(self, t_ns: int | None, imu_index: int = 0) -> None:
        """No HIGHRES_IMU of IMU ``imu_index`` (for IMU 0: nor ATTITUDE) before ``t_ns`` (None: clear)."""
        self._unit(imu_index).dropout_until_ns = None if t_ns is None else int(t_ns)
        self._imu_event(
            imu_index, "dropout cleared" if t_ns is None else f"dropout: no IMU output until t_ns={int(t_ns)}"
        )

    def set_stuck(self, value: bool, imu_index: int = 0) -> None:
        """IMU ``imu_index``'s HIGHRES_IMU (for IMU 0: and ATTITUDE) repeat the last values sent."""
        unit = self._unit(imu_index)
        if bool(value) != unit.stuck:
            unit.stuck = bool(value)
            self._imu_event(imu_index, "stuck: repeating the last sample" if value else "stuck cleared")

    def set_nan(self, t_ns: int | None, imu_index: int = 0) -> None:
        """IMU ``imu_index``'s HIGHRES_IMU carries NaN gyro rates before ``t_ns`` (None: clear)."""
        self._unit(imu_index).nan_until_ns = None if t_ns is None else int(t_ns)

    @property
    def dropout_until_ns(self) -> int | None:
        """No sensor stream of IMU 0 before this time (None: no dropout)."""
        return self._units[0].dropout_until_ns

    @dropout_until_ns.setter
    def dropout_until_ns(self, t_ns: int | None) -> None:
        self.set_dropout(t_ns)

    @property
    def stuck(self) -> bool:
        """IMU 0's HIGHRES_IMU and ATTITUDE repeat the last values sent."""
        return self._units[0].stuck

    @stuck.setter
    def stuck(self, value: bool) -> None:
        self.set_stuck(value)

    @property
    def nan_until_ns(self) -> int | None:
        """IMU 0's HIGHRES_IMU sends NaN gyro rates before this time (None: no NaN fault)."""
        return self._units[0].nan_until_ns

    @nan_until_ns.setter
    def nan_until_ns(self, t_ns: int | None) -> None:
        self.set_nan(t_ns)

    def gyro_bias_step(self, delta_rad_s: Any, imu_index: int = 0) -> None:
        """Add ``delta_rad_s`` (3 values, rad/s, FRD) to IMU ``imu_index``'s gyro bias from now on."""
        self._unit(imu_index).noise.step_gyro_bias(delta_rad_s)
        d = np.asarray(delta_rad_s, dtype=float).reshape(3)
        self._imu_event(imu_index, f"gyro bias step ({d[0]:.6g}, {d[1]:.6g}, {d[2]:.6g}) rad/s")

    # -- output --------------------------------------------------------------------------

    # -- the position source ---------------------------------------------------------------

    def set_position_source(
        self, emulator: PositionEmulator, gnss_origin: GeodeticOrigin, mocap_message: str = "att_pos_mocap"
    ) -> None:
        """Forward an emulated position source's fixes on this link: motion capture as
        ``mocap_message`` (ATT_POS_MOCAP, VISION_POSITION_ESTIMATE or ODOMETRY in MAV_FRAME_LOCAL_NED:
        the pose in the paper's world frame taken as the mocap's NED, the covariance from the source's
        noise), GNSS as GPS_RAW_INT (the world frame's X north and Y east of ``gnss_origin``), each
        ``time_usec`` the fix's sample time on this controller's boot clock, sent after the source's
        latency."""
        if mocap_message not in MOCAP_ENCODERS:
            raise SimConfigError(
                f"mocap_message: expected one of {', '.join(MOCAP_ENCODERS)}, got {mocap_message!r}"
            )
        self._position = emulator
        self._gnss_origin = gnss_origin
        self._mocap_encode = MOCAP_ENCODERS[mocap_message]
        #: whether ATT_POS_MOCAP carries its covariance: today's bytes (the message as a bridge that
        #: knows no accuracy sends it), the other two the source's noise
        self._mocap_covariance = mocap_message != "att_pos_mocap"

    @property
    def position_source(self) -> PositionEmulator | None:
        """The position source it forwards (None: none); its faults are the emulator's."""
        return self._position

    def position_due(self, t_ns: int) -> bool:
        """Whether the position source samples at ``t_ns`` (the caller then hands it the truth)."""
        return self._position is not None and self._position.wants(t_ns)

    def sample_position(self, truth: GroundTruth) -> None:
        """Hand the position source the truth at its sample time (:meth:`position_due`)."""
        if self._position is not None:
            self._position.observe(truth)  # released by outgoing() once its latency has passed

    def _position_frames(self, now_ns: int) -> list[bytes]:
        out = []
        for fix in self._position.due(now_ns):
            time_usec = self._boot_us(fix.sample_time_ns)
            if fix.source == "mocap":
                stds = (fix.position_std_m, fix.heading_std_rad) if self._mocap_covariance else ()
                msg = self._mocap_encode(
                    self.encoder.mav, time_usec, fix.x_m, fix.y_m, fix.heading_rad, *stds
                )
            else:
                msg = encode_gps_raw_int(
                    self.encoder.mav,
                    time_usec,
                    self._gnss_origin,
                    fix.x_m,
                    fix.y_m,
                    fix.position_std_m,
                    fix.fix_type,
                )
            out.append(self.encoder.pack(msg))
        return out

    def _boot_us(self, t_ns: int) -> int:
        return max(0, (t_ns - self.boot_time_ns) // 1000)

    def streams_due(self, t_ns: int) -> tuple[bool, bool]:
        """Whether a :meth:`sample` at ``t_ns`` would take its HIGHRES_IMU and its ATTITUDE
        sample (no side effects): a caller whose samples cost time computes only those and
        passes None for the other."""
        return self._imu.would_fire(int(t_ns)), self._attitude.would_fire(int(t_ns))

    def sample(self, t_ns: int, imu: ImuSample | None, attitude: AttitudeSample | None = None) -> None:
        """Take the plant's ideal samples at ``t_ns`` (call at least as often as the fastest
        stream, e.g. every 2 ms for 500 Hz); queues the frames that are due. A stream whose
        sample is None is not due (see :meth:`streams_due`)."""
        t_ns = int(t_ns)
        self._now_ns = t_ns
        if self._heartbeat.due(t_ns):
            self._now_msgs.append(
                self.encoder.mav.heartbeat_encode(
                    mavlink2.MAV_TYPE_GROUND_ROVER,
                    mavlink2.MAV_AUTOPILOT_PX4,
                    mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    0,
                    mavlink2.MAV_STATE_ACTIVE,
                )
            )
        imu_due = imu is not None and self._imu.due(t_ns)
        attitude_due = attitude is not None and self._attitude.due(t_ns)
        release_ns = t_ns + self.noise_table.latency_ns
        for k, unit in enumerate(self._units):
            if unit.dropout_until_ns is not None and t_ns >= unit.dropout_until_ns:
                self._imu_event(k, "dropout ended")
                unit.dropout_until_ns = None
            if imu_due and unit.dropout_until_ns is None:
                self._sensor_msgs.append((release_ns, self._highres_imu_msg(t_ns, imu, k)))
        # ATTITUDE: the estimator's lane on the primary IMU (class docstring)
        if attitude_due and self._units[0].dropout_until_ns is None:
            self._sensor_msgs.append((release_ns, self._attitude_msg(t_ns, attitude)))

    def _highres_imu_msg(self, t_ns: int, imu: ImuSample, imu_index: int) -> Any:
        unit = self._units[imu_index]
        if unit.stuck and unit.last_values is not None:
            values = unit.last_values
        else:
            dt_s = 0.0 if unit.last_ns is None else (t_ns - unit.last_ns) * 1e-9
            gx, gy, gz, ax, ay, az = unit.noise.apply_values(
                (imu.gyro_x_rad_s, imu.gyro_y_rad_s, imu.gyro_z_rad_s),
                (imu.accel_x_m_s2, imu.accel_y_m_s2, imu.accel_z_m_s2),
                dt_s,
            )
            values = (ax, ay, az, gx, gy, gz)
        unit.last_ns = t_ns
        unit.last_values = values
        ax, ay, az, gx, gy, gz = values
        if unit.nan_until_ns is not None and t_ns < unit.nan_until_ns:
            gx = gy = gz = math.nan  # a broken sensor: the frame is valid MAVLink, its values are not
        return self.encoder.mav.highres_imu_encode(
            self._boot_us(t_ns),
            ax,
            ay,
            az,
            gx,
            gy,
            gz,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            GYRO_ACCEL_UPDATED,
            imu_index,
        )

    def _attitude_msg(self, t_ns: int, a: AttitudeSample) -> Any:
        if self._units[0].stuck and self._last_attitude_values is not None:
            values = self._last_attitude_values
        else:
            dt_s = 0.0 if self._last_attitude_ns is None else (t_ns - self._last_attitude_ns) * 1e-9
            (roll, pitch), rates = self._noise.apply_attitude(
                (a.roll_rad, a.pitch_rad), (a.roll_rate_rad_s, a.pitch_rate_rad_s, a.yaw_rate_rad_s), dt_s
            )
            values = (float(roll), float(pitch), a.yaw_rad, *(float(r) for r in rates))
        self._last_attitude_ns = t_ns
        self._last_attitude_values = values
        return self.encoder.mav.attitude_encode(self._boot_us(t_ns) // 1000, *values)

    def step_marker(self, t_ns: int, index: int) -> None:
        """Announce the end of lock-step period ``index`` at ``t_ns`` (NAMED_VALUE_INT
        :data:`~drivers.mavlink.imu.LOCKSTEP_MARKER`), after every frame due by then."""
        self._now_ns = max(int(t_ns), self._now_ns or 0)
        self._now_msgs.append(
            self.encoder.mav.named_value_int_encode(
                self._boot_us(t_ns) // 1000, LOCKSTEP_MARKER.encode("ascii"), int(index)
            )
        )

    def outgoing(self) -> bytes:
        """The frames due by the latest ``sample``/``incoming`` time, concatenated (whole frames)."""
        out: list[bytes] = []
        now = self._now_ns
        while now is not None and self._sensor_msgs and self._sensor_msgs[0][0] <= now:
            out.append(self.encoder.pack(self._sensor_msgs.popleft()[1]))
        if now is not None and self._position is not None:
            out.extend(self._position_frames(now))
        out.extend(self.encoder.pack(m) for m in self._now_msgs)
        self._now_msgs.clear()
        return b"".join(out)

    # -- input ---------------------------------------------------------------------------

    def incoming(self, data: bytes, t_ns: int, *, datagram: bool = True) -> None:
        """Handle bytes from the companion computer received at ``t_ns`` (bad bytes are
        counted in ``decoder.bad_frames`` and otherwise ignored)."""
        self._now_ns = max(int(t_ns), self._now_ns or 0)
        self.decoder.feed(data, t_ns, datagram=datagram)

    def exchange(self, transport: ByteTransport, t_ns: int) -> None:
        """Send what is due on ``transport`` and handle everything it received (non-blocking)."""
        self._now_ns = max(int(t_ns), self._now_ns or 0)
        if (
            self._now_msgs
            or (self._sensor_msgs and self._sensor_msgs[0][0] <= self._now_ns)
            or (self._position is not None and self._position.next_release_ns <= self._now_ns)
        ):
            transport.write(self.outgoing())
        while True:
            chunk = transport.recv()
            if not chunk:
                break
            self.incoming(chunk, t_ns, datagram=transport.datagram)

    def _on_heartbeat(self, dec: MavlinkDecoder, m: Any, t_ns: int) -> list | None:
        if m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
            return None  # another autopilot's heartbeat: not our companion
        self.companion_heartbeats_ns.append(t_ns)
        return []

    def _on_command_long(self, dec: MavlinkDecoder, m: Any, t_ns: int) -> list | None:
        if m.target_system not in (0, self.system_id) or m.target_component not in (0, self.component_id):
            return None  # addressed to someone else
        result = mavlink2.MAV_RESULT_UNSUPPORTED
        if m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_message_interval(m.param1, m.param2, t_ns)
        self._now_msgs.append(
            self.encoder.mav.command_ack_encode(
                m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()
            )
        )
        return []

    def _set_message_interval(self, param1: float, param2: float, t_ns: int) -> int:
        # MAV_CMD_SET_MESSAGE_INTERVAL: param1 message id, param2 interval in us
        # (-1: disable the stream, 0: its default rate).
        if (
            not (math.isfinite(param1) and math.isfinite(param2))
            or int(param1) not in _STREAMS
            or param1 != int(param1)
        ):
            return mavlink2.MAV_RESULT_DENIED
        stream = self._imu if int(param1) == mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU else self._attitude
        if param2 == -1:
            stream.period_ns = None
        elif param2 == 0:
            stream.period_ns = stream.default_period_ns
        elif param2 > 0:
            stream.period_ns = max(1, round(param2 * 1000))
        else:
            return mavlink2.MAV_RESULT_DENIED
        stream.next_ns = None  # the new rate starts with the next sample
        rate = "disabled" if stream.period_ns is None else f"{1e9 / stream.period_ns:g} Hz"
        self._event(f"{_STREAMS[int(param1)]} rate {rate} (SET_MESSAGE_INTERVAL)", t_ns)
        return mavlink2.MAV_RESULT_ACCEPTED
