"""The virtual bike's flight controller: ideal IMU samples in, real MAVLink 2 bytes out.

:class:`EmulatedFlightController` speaks what a PX4 flight controller speaks to a companion
computer, so the robot-side driver (:class:`drivers.mavlink.imu.MavlinkImuLink`) runs
unchanged against it: HIGHRES_IMU (default 500 Hz), ATTITUDE (default 100 Hz) and HEARTBEAT
(1 Hz, MAV_TYPE_GROUND_ROVER / MAV_AUTOPILOT_PX4), stamped with its own boot clock, with
sensor errors from a :class:`~sim_bridge.bike.imu_noise.NoiseTable`; it answers
MAV_CMD_SET_MESSAGE_INTERVAL with COMMAND_ACK, signs its frames when given a key, and has
fault hooks (dropout, stuck sensor, gyro bias step) in the spirit of PX4 SITL's failure
injection.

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
    LOCKSTEP_MARKER,
    ByteTransport,
    MavlinkDecoder,
    MavlinkEncoder,
)
from sim_bridge.bike.imu_noise import ImuNoise, NoiseTable
from sim_bridge.errors import SimConfigError
from sttw_stack.core.msgs import AttitudeSample, ImuSample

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


class EmulatedFlightController:
    """An emulated PX4-like flight controller on a MAVLink 2 byte link.

    Inputs are ideal: an :class:`ImuSample` (FRD gyro in rad/s, specific force in m/s^2, at
    rest (0, 0, -9.81)) and an :class:`AttitudeSample` (paper signs), as the plant computes
    them at the MJCF's ``imu`` site. The sensor errors of ``noise`` are added to HIGHRES_IMU
    and to ATTITUDE (a real estimator's error: a slowly wandering roll and pitch error plus
    white noise, white noise on its rates; :mod:`sim_bridge.bike.imu_noise`). Yaw is passed ideal. Sample
    times go out on the controller's boot clock: ``time_usec`` and ``time_boot_ms`` count from
    ``boot_time_ns`` of the caller's clock.

    Faults (each change appends ``(t_ns, text)`` to :attr:`events`):
        ``dropout_until_ns``: no HIGHRES_IMU or ATTITUDE before this time (HEARTBEATs go on:
        the controller lives, its sensor stream does not);
        ``stuck``: HIGHRES_IMU and ATTITUDE repeat the last values sent (times advance);
        :meth:`gyro_bias_step`: the gyro bias jumps by a vector.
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
    ) -> None:
        """
        Args:
            noise: the IMU's error table (default: ICM-42688-P figures, see NoiseTable).
            seed: seeds every random draw (biases and noise).
            imu_rate_hz, attitude_rate_hz: default stream rates (0 disables a stream);
                SET_MESSAGE_INTERVAL changes them, interval 0 restores these.
            system_id, component_id: the controller's MAVLink address.
            boot_time_ns: the caller's time at which the controller booted (its clock's 0).
            signing_key: 32 bytes: frames are signed (as ``link_id``) and only signed
                commands are accepted.
            signing_timestamp: first signing timestamp (None: wall clock; fix it for
                deterministic bytes).
        """
        self.noise_table = noise if noise is not None else NoiseTable()
        self._noise = ImuNoise(self.noise_table, seed)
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
        self._last_imu_ns: int | None = None
        self._last_imu_values: tuple[float, ...] | None = None
        self._last_attitude_values: tuple[float, ...] | None = None
        self._last_attitude_ns: int | None = None
        self._dropout_until_ns: int | None = None
        self._stuck = False
        #: HIGHRES_IMU sends NaN gyro rates before this time (None: no NaN fault)
        self.nan_until_ns: int | None = None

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
    def gyro_bias_rad_s(self) -> np.ndarray:
        """The gyro bias now (3, rad/s, FRD)."""
        return self._noise.gyro_bias_rad_s.copy()

    @property
    def accel_bias_m_s2(self) -> np.ndarray:
        """The accelerometer bias (3, m/s^2, FRD)."""
        return self._noise.accel_bias_m_s2.copy()

    @property
    def dropout_until_ns(self) -> int | None:
        """No sensor stream before this time (None: no dropout)."""
        return self._dropout_until_ns

    @dropout_until_ns.setter
    def dropout_until_ns(self, t_ns: int | None) -> None:
        self._dropout_until_ns = None if t_ns is None else int(t_ns)
        self._event("dropout cleared" if t_ns is None else f"dropout: no IMU output until t_ns={int(t_ns)}")

    @property
    def stuck(self) -> bool:
        """HIGHRES_IMU and ATTITUDE repeat the last values sent."""
        return self._stuck

    @stuck.setter
    def stuck(self, value: bool) -> None:
        if bool(value) != self._stuck:
            self._stuck = bool(value)
            self._event("stuck: repeating the last sample" if value else "stuck cleared")

    def gyro_bias_step(self, delta_rad_s: Any) -> None:
        """Add ``delta_rad_s`` (3 values, rad/s, FRD) to the gyro bias from now on."""
        self._noise.step_gyro_bias(delta_rad_s)
        d = np.asarray(delta_rad_s, dtype=float).reshape(3)
        self._event(f"gyro bias step ({d[0]:.6g}, {d[1]:.6g}, {d[2]:.6g}) rad/s")

    # -- output --------------------------------------------------------------------------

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
        if self._dropout_until_ns is not None:
            if t_ns < self._dropout_until_ns:
                return
            self._event("dropout ended")
            self._dropout_until_ns = None
        release_ns = t_ns + self.noise_table.latency_ns
        if imu_due:
            self._sensor_msgs.append((release_ns, self._highres_imu_msg(t_ns, imu)))
        if attitude_due:
            self._sensor_msgs.append((release_ns, self._attitude_msg(t_ns, attitude)))

    def _highres_imu_msg(self, t_ns: int, imu: ImuSample) -> Any:
        if self._stuck and self._last_imu_values is not None:
            values = self._last_imu_values
        else:
            dt_s = 0.0 if self._last_imu_ns is None else (t_ns - self._last_imu_ns) * 1e-9
            gx, gy, gz, ax, ay, az = self._noise.apply_values(
                (imu.gyro_x_rad_s, imu.gyro_y_rad_s, imu.gyro_z_rad_s),
                (imu.accel_x_m_s2, imu.accel_y_m_s2, imu.accel_z_m_s2),
                dt_s,
            )
            values = (ax, ay, az, gx, gy, gz)
        self._last_imu_ns = t_ns
        self._last_imu_values = values
        ax, ay, az, gx, gy, gz = values
        if self.nan_until_ns is not None and t_ns < self.nan_until_ns:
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
            0,
        )

    def _attitude_msg(self, t_ns: int, a: AttitudeSample) -> Any:
        if self._stuck and self._last_attitude_values is not None:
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
        if self._now_msgs or (self._sensor_msgs and self._sensor_msgs[0][0] <= self._now_ns):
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
