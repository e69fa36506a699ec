"""``HardwareIO``: the robot (or the virtual bike) over CAN motor controllers and a MAVLink IMU.

One :class:`~sttw_stack.loop.interfaces.VehicleIO` back-end (``[io] backend = "hardware"``), the same
class and code path on the robot and against the virtual bike: only the configuration
differs. It composes

- a python-can bus (:mod:`drivers.can_link`: ``socketcan`` on the robot, ``udp_multicast``
  to a virtual bike in another process, ``virtual`` in one process) with the ODrive axes
  on it (:mod:`drivers.odrive.axis`: frames <-> :class:`~sttw_stack.core.msgs.AxisFeedback`,
  :class:`~sttw_stack.core.msgs.SourceHealth`, commands -> frames), and
- a MAVLink link to the flight controller (:mod:`drivers.mavlink.imu`: HIGHRES_IMU and
  ATTITUDE -> :class:`~sttw_stack.core.msgs.ImuSample`, :class:`~sttw_stack.core.msgs.AttitudeSample`;
  stream rates requested, a companion heartbeat at 1 Hz, optional signing).

Every message is stamped with the receive time on the injected clock (the wall clock's
monotonic time on hardware; the virtual bike's time in lock-step). With ``log_raw`` the
frames also carry the raw CAN frames and MAVLink bytes, received and sent
(:class:`~sttw_stack.core.msgs.CanFrame`, :class:`~sttw_stack.core.msgs.MavlinkBytes`), for logs and
replay.

Start-up, whichever of the vehicle and the stack starts first (clock "auto" or "frames"):
:meth:`HardwareIO.open` waits for the vehicle's first frames (one progress line, bounded by
``[io] vehicle_timeout_s``, then an error naming the silent link), chooses the clock, and
waits until the flight controller answered the stream-rate requests. Before its streams are
measured (the pre-arm checks, ``sttw check``), :meth:`HardwareIO.catch_up` discards what
queued meanwhile and, in lock-step, brings the clock to the vehicle's present.

``[io]`` keys (SI; see :class:`HardwareOptions`) and one ``[io.axes.NAME]`` table per axis
(:class:`~drivers.odrive.axis.AxisConfig`).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from drivers.bringup.prearm import hardware_prearm
from drivers.can_link import CanBusOptions, CanLink, open_can_link
from drivers.mavlink.imu import IMU_COUNTS, MavlinkImuLink, load_signing_key
from drivers.mavlink.position import MOCAP_MESSAGES, GeodeticOrigin, PositionDecoding
from drivers.odrive.axis import AxisConfig, OdriveAxes, axes_from_tables
from drivers.odrive.cansimple import AxisState, Cmd, state_name
from sttw_stack.core.checks import CheckReport
from sttw_stack.core.clock import Clock, ManualClock, WallClock
from sttw_stack.core.config import ConfigError, RunFacts, check_positive, table_from_mapping
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AppliedCommand, CanFrame, ImuSample, MotorCommand, SensorFrame, SourceHealth
from sttw_stack.loop.interfaces import PrearmSpec, VehicleIO

#: IMUs a flight controller of the Pixhawk class streams by default (``[io] imus``).
DEFAULT_IMUS = 2
#: With clock = "auto": IMU samples flowing this long (wall s) without a lock-step marker mean wall time.
_MARKER_WINDOW_S = 0.2
#: How long a read waits between polls when it is asked to wait (s).
_POLL_S = 0.0005
#: open() says it is waiting for the vehicle only when nothing came this long (wall s): a vehicle
#: already running is heard within a few ms, and its start must not print a line.
_QUIET_WAIT_S = 0.5
#: Arming is sent again this often (I/O clock s) while an axis has not confirmed closed loop: well
#: inside the drives' watchdog (0.5 s by default), so the axes already armed keep being fed.
ARM_RETRY_S = 0.2


class ArmError(UserError):
    """The robot could not be armed; the message names the axis or device that did not answer."""


class VehicleSilentError(ArmError):
    """open() heard nothing from the vehicle within ``[io] vehicle_timeout_s``; the message names
    the link(s) that stayed silent."""


def _to_stderr(text: str) -> None:
    print(f"sttw: {text}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class HardwareOptions:
    """The ``[io]`` keys of ``backend = "hardware"`` (axes are the ``[io.axes.NAME]`` tables).

    Attributes:
        can_interface, can_channel, can_bitrate, can_port: the bus (:class:`~drivers.can_link.CanBusOptions`).
        mavlink: a pymavlink connection string to the flight controller
            ("udpin:127.0.0.1:14550", "/dev/ttyACM0,921600").
        mavlink_signing_key: a MAVLink 2 signing key file (32 raw bytes or 64 hex digits);
            "" for an unsigned link. Unsigned or wrongly signed frames are then refused.
        mavlink_system_id: this companion computer's MAVLink system id.
        imu_rate_hz, attitude_rate_hz: stream rates requested with MAV_CMD_SET_MESSAGE_INTERVAL.
        imus: how many IMUs the flight controller streams (1-3; HIGHRES_IMU ``id`` 0..imus-1):
            every one is decoded, each sample with its ``imu_index``; ``sttw check`` reports each and
            warns about one that is missing. The same key tells the virtual bike how many to emulate.
        heartbeat_timeout_s: an axis whose heartbeat is silent this long is reported unhealthy.
        log_raw: put the raw CAN frames and MAVLink bytes into the frames (for logs and replay).
        clock: "wall" (the robot: the monotonic clock), "frames" (a lock-step virtual bike:
            time is the bike's, read from its period markers, and a read waits for the next
            marker), or "auto" (frames if a lock-step marker arrives within
            ``lockstep_timeout_s`` of the vehicle's first frames, else wall).
        lockstep_timeout_s: how long (wall time) a frames-clock read waits for the next
            period marker before it returns what it has.
        vehicle_timeout_s: with clock "auto" or "frames", how long (wall s) :meth:`HardwareIO.open`
            waits for the vehicle's first frames (MAVLink from the flight controller and CAN
            from a configured axis) before it gives up naming what stayed silent: the stack
            may start before the robot or ``sttw bike``.
        bus_voltage_period_s: while commanding, ask every axis for its bus voltage
            (Get_Bus_Voltage_Current RTR) this often, for the failsafe's bus-voltage watchdog
            (0: never).
        position: the position source on the MAVLink link: "mocap" (a motion-capture bridge's NED
            metres and attitude, on ``mocap_message``), "gnss" (GPS_RAW_INT, RTK fixes: metres north and east
            of ``gnss_origin_deg``) or "none" (:mod:`drivers.mavlink.position`). Its fixes are the
            world frame of ``[targets] centre_m``.
        position_latency_s: that source's own latency (s: capture to send).
        mocap_message: the message motion capture arrives on: "att_pos_mocap" (ATT_POS_MOCAP),
            "vision_position_estimate" (VISION_POSITION_ESTIMATE) or "odometry" (ODOMETRY, pose in
            MAV_FRAME_LOCAL_NED or LOCAL_FRD); the other two are ignored.
        mocap_std_m, mocap_heading_std_deg: motion capture's accuracy where its frames' covariance
            gives none.
        gnss_origin_deg: [lat, lon] of the GNSS world frame's origin (degrees, WGS-84); omitted: the
            first RTK fix.
    """

    can_interface: str = "socketcan"
    can_channel: str = "can0"
    can_bitrate: int | None = None
    can_port: int = 43113
    mavlink: str = "udpin:127.0.0.1:14550"
    mavlink_signing_key: str = ""
    mavlink_system_id: int = 1
    imu_rate_hz: float = 500.0
    attitude_rate_hz: float = 100.0
    imus: int = DEFAULT_IMUS
    heartbeat_timeout_s: float = 0.3
    log_raw: bool = True
    clock: Literal["auto", "wall", "frames"] = "auto"
    lockstep_timeout_s: float = 2.0
    vehicle_timeout_s: float = 30.0
    bus_voltage_period_s: float = 0.5
    position: Literal["none", "mocap", "gnss"] = "none"
    position_latency_s: float = 0.0
    mocap_message: Literal["att_pos_mocap", "vision_position_estimate", "odometry"] = "att_pos_mocap"
    mocap_std_m: float = 0.002
    mocap_heading_std_deg: float = 0.3
    gnss_origin_deg: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        check_positive(
            self,
            HardwareOptions,
            {"position_latency_s": "a time >= 0 (s)"},
            ("position_latency_s", "mocap_std_m", "mocap_heading_std_deg"),
        )
        if self.mocap_message not in MOCAP_MESSAGES:
            raise ConfigError(
                f"mocap_message: expected one of {', '.join(MOCAP_MESSAGES)}, got {self.mocap_message!r}"
            )
        try:
            self.position_decoding()
        except ValueError as exc:
            raise ConfigError(f"gnss_origin_deg: {exc}") from None
        for key in (
            "imu_rate_hz",
            "attitude_rate_hz",
            "heartbeat_timeout_s",
            "lockstep_timeout_s",
            "vehicle_timeout_s",
        ):
            if not getattr(self, key) > 0:
                raise ConfigError(f"{key}: expected a positive number, got {getattr(self, key)!r}")
        if not (math.isfinite(self.bus_voltage_period_s) and self.bus_voltage_period_s >= 0):
            raise ConfigError(
                f"bus_voltage_period_s: expected a number >= 0 (0: never), got {self.bus_voltage_period_s!r}"
            )
        if isinstance(self.imus, bool) or self.imus not in IMU_COUNTS:
            raise ConfigError(f"imus: expected 1, 2 or 3 (IMUs on the flight controller), got {self.imus!r}")
        if not 1 <= self.mavlink_system_id <= 255:
            raise ConfigError(f"mavlink_system_id: expected 1-255, got {self.mavlink_system_id!r}")

    def position_decoding(self) -> PositionDecoding | None:
        """What the MAVLink driver decodes of the position source (None: none)."""
        if self.position == "none":
            return None
        origin = None if self.gnss_origin_deg is None else GeodeticOrigin(*self.gnss_origin_deg)
        return PositionDecoding(
            self.position,
            self.mocap_std_m,
            math.radians(self.mocap_heading_std_deg),
            origin,
            self.mocap_message,
        )

    @property
    def can(self) -> CanBusOptions:
        return CanBusOptions(self.can_interface, self.can_channel, self.can_bitrate, self.can_port)


class HardwareIO(VehicleIO):
    """CAN motor controllers and a MAVLink IMU behind the VehicleIO contract (see the module docstring).

    Args:
        options: the ``[io]`` keys.
        axes: the axis configurations (default :data:`DEFAULT_AXES`).
        period_s: the control period (the steer setpoint integrates the rate over it).
        clock: the time base (default: the monotonic wall clock).
        can_link: an open bus to use instead of opening ``options.can`` (the in-process
            virtual bike hands its own).
        mavlink_transport: a byte transport to use instead of connecting to ``options.mavlink``.
        announce: hears progress lines (one while :meth:`open` waits for a silent vehicle);
            default: printed on stderr as "sttw: ...".
    """

    #: The motors stay off until :meth:`arm` (an explicit step: ``sttw run --arm`` or a prompt).
    requires_arming = True
    supports_dry_run = True
    supports_steer_torque = True

    def __init__(
        self,
        options: HardwareOptions | None = None,
        axes: list[AxisConfig] | None = None,
        period_s: float = 0.02,
        clock: Clock | None = None,
        can_link: CanLink | None = None,
        mavlink_transport: Any = None,
        announce: Callable[[str], None] | None = None,
    ) -> None:
        self.options = options or HardwareOptions()
        self.position_source = self.options.position
        self.position_latency_s = self.options.position_latency_s
        self.axis_configs = axes if axes is not None else axes_from_tables(None)
        self.period_s = float(period_s)
        self._given_clock = clock
        self.clock = clock or WallClock()
        #: the clock follows a lock-step virtual bike's period markers (see HardwareOptions.clock)
        self.lockstep = False
        self._given_can = can_link
        self._given_mavlink = mavlink_transport
        self.announce = announce or _to_stderr
        self.can: CanLink | None = None
        self.mavlink: MavlinkImuLink | None = None
        self.axes = OdriveAxes(self.axis_configs, self.options.heartbeat_timeout_s)
        self.axis_states: dict[str, int] = {}
        self.frames_sent = 0
        #: ``sttw run --dry-run``: only RTR requests (queries that move nothing) reach the bus
        self.dry_run = False
        #: command frames a dry run kept off the bus
        self.frames_withheld = 0
        self._tx_log: list[CanFrame] = []  # frames sent since the last read (log_raw)
        self._held: list[Any] = []  # messages that arrived while arming, for the next read
        self._next_bus_request_ns: int | None = None
        self.command_resolution = self._resolution()

    def _resolution(self) -> tuple[float, float]:
        """Set_Input_Pos carries the steer rate as Vel_FF in 0.001 motor turn/s steps; Set_Input_Vel a
        float32."""
        out = {"steer_rate_rad_s": 0.0, "rear_wheel_rad_s": 0.0}
        for c in self.axis_configs:
            if c.control_mode == "position":
                out[c.command_field] = 2.0 * math.pi * 0.001 / c.gear_ratio
            elif c.control_mode == "velocity":
                out[c.command_field] = 1e-6 * c.max_velocity_rad_s  # float32: ~6e-8 relative
        return out["steer_rate_rad_s"], out["rear_wheel_rad_s"]

    @classmethod
    def from_config(cls, options: Mapping[str, Any], facts: RunFacts) -> HardwareIO:
        """``[io] backend = "hardware"``: the keys of :class:`HardwareOptions` plus ``[io.axes.NAME]``
        tables; commands every ``facts.period_s``."""
        table = dict(options)
        try:
            # The axes' joint limits default to the robot's actuators ([vehicle], [actuators]).
            axes = axes_from_tables(table.pop("axes", None), limits=facts.limits)
        except UserError as exc:
            raise ConfigError(str(exc)) from None
        return cls(table_from_mapping(HardwareOptions, table, "io"), axes, facts.period_s)

    # -- life cycle -----------------------------------------------------------------------

    def open(self) -> None:
        """Open the bus and the link and ask for the stream rates; with clock "auto" or "frames"
        (and no clock given) also wait for the vehicle, choose the clock and wait for the rate
        requests' answers (:meth:`_choose_clock`). Raises :class:`VehicleSilentError` when the
        vehicle stays silent for ``vehicle_timeout_s``; the bus and the link are then closed."""
        self.can = self._given_can or open_can_link(self.options.can)
        try:
            key = (
                load_signing_key(self.options.mavlink_signing_key)
                if self.options.mavlink_signing_key
                else None
            )
            self.mavlink = MavlinkImuLink(
                self._given_mavlink or self.options.mavlink,
                source_system=self.options.mavlink_system_id,
                signing_key=key,
                log_raw=self.options.log_raw,
                position=self.options.position_decoding(),
            )
            self.mavlink.request_rates(self.options.imu_rate_hz, self.options.attitude_rate_hz)
            if self._given_clock is None and self.options.clock != "wall":
                self._choose_clock()
        except BaseException:
            self.close()
            raise

    def _choose_clock(self) -> None:
        """Wait for the vehicle (:meth:`_await_vehicle`), follow a lock-step bike's period markers
        when there are any (see ``HardwareOptions.clock``), then wait until the flight controller
        answered the stream-rate requests (:meth:`_await_rates`)."""
        self._await_vehicle()
        deadline = time.monotonic() + self.options.lockstep_timeout_s
        decoder = self.mavlink.decoder
        first_imu: float | None = None
        while decoder.lockstep_ns is None and time.monotonic() < deadline:
            self._held = self._collect(self.clock.now_ns())
            if first_imu is None and any(isinstance(m, ImuSample) for m in self._held):
                first_imu = time.monotonic()
            if (
                self.options.clock == "auto"
                and first_imu is not None
                and time.monotonic() - first_imu > _MARKER_WINDOW_S
            ):
                break  # sensors flow without period markers: a real robot (or a bike in real time)
            time.sleep(_POLL_S)
        if decoder.lockstep_ns is not None:
            self.clock = ManualClock(decoder.lockstep_ns)
            self.lockstep = True
            # Until now everything was stamped on the wall clock, whose epoch is this object's
            # creation: seconds ahead of a bike that started after the stack. Start the drivers'
            # timing over on the bike's clock, and drop what was read only to choose the clock
            # (its stamps would run backwards into the bike's).
            self._held = []
            self.mavlink.restart_clock()
            self.axes.restart_clock(self.clock.now_ns())
        elif self.options.clock == "frames":
            raise ArmError(
                f'clock = "frames": no lock-step marker from the virtual bike within '
                f"{self.options.lockstep_timeout_s:g} s (is `sttw bike --lockstep` running?)"
            )
        self._await_rates()

    def _silent_links(self) -> list[str]:
        """What the vehicle has not been heard on yet: the MAVLink link, the CAN axes (one text each)."""
        silent = []
        if self.mavlink.decoder.frames_decoded == 0:
            silent.append(f"no MAVLink frame from the flight controller on {self.options.mavlink}")
        drivers = self.axes.axes
        if all(
            drivers[c.name].last_heartbeat is None and drivers[c.name].last_feedback is None
            for c in self.axis_configs
        ):
            silent.append(
                "no CAN frame from "
                + ", ".join(f"{c.name} (node {c.node_id})" for c in self.axis_configs)
                + f" on {self._can_where()}"
            )
        return silent

    def _can_where(self) -> str:
        """The bus as a person finds it: interface and channel (and the port of udp_multicast)."""
        bus = self.options.can
        return f"{bus.interface} {bus.channel}" + (
            f" port {bus.port}" if bus.interface == "udp_multicast" else ""
        )

    def _await_vehicle(self) -> None:
        """Read (wall clock) until the vehicle is heard on both links: a decoded MAVLink frame and a
        CAN frame of a configured axis. Whichever starts first, the robot (or ``sttw bike``) or the
        stack, the stack then measures a running vehicle. After :data:`_QUIET_WAIT_S` of silence
        one progress line goes to :attr:`announce`; after ``vehicle_timeout_s`` (wall s)
        :class:`VehicleSilentError` names the silent link(s). What arrives is kept for the next read."""
        start = time.monotonic()
        timeout = self.options.vehicle_timeout_s
        announced = False
        while True:
            self._held = self._collect(self.clock.now_ns())
            silent = self._silent_links()
            if not silent:
                break
            waited = time.monotonic() - start
            if waited > timeout:
                raise VehicleSilentError(
                    f"no frames from the vehicle within {timeout:g} s ([io] vehicle_timeout_s): "
                    + "; ".join(silent)
                    + " (is `sttw bike` running, the robot powered?)"
                )
            if not announced and waited > _QUIET_WAIT_S:
                announced = True
                self.announce(
                    f"waiting for the vehicle's frames (MAVLink {self.options.mavlink}, CAN "
                    f"{self._can_where()}; up to {timeout:g} s) ..."
                )
            time.sleep(_POLL_S)
        if announced:
            self.announce(f"the vehicle's frames arrive (after {time.monotonic() - start:.1f} s of waiting)")

    def _await_rates(self) -> None:
        """Read until the flight controller answered the stream-rate requests (acknowledged, refused,
        or unanswered after ``rate_attempts`` sends, which the checks report), so that nothing is
        measured before the streams run at the rates asked for. The requests go out once the
        flight controller's 1 Hz HEARTBEAT names it, and are resent every second of the I/O
        clock: in lock-step the reads follow the period markers so that clock moves. Bounded
        by wall time (the requests' own attempts, plus the lock-step wait for a marker)."""
        link = self.mavlink
        deadline = (
            time.monotonic()
            + (link.rate_attempts + 1) * link.RATE_RETRY_NS / 1e9
            + self.options.lockstep_timeout_s
        )
        while link.rates_pending and time.monotonic() < deadline:
            if self.lockstep:
                self._held = list(self._read_period().messages)  # the held messages come back in it
            else:
                self._held = self._collect(self.clock.now_ns())
                time.sleep(_POLL_S)

    def catch_up(self) -> list[Any]:
        """Bring the reads up to the vehicle's present before its streams are measured; returns what
        was read (stale: for the record, not for measuring).

        While nobody reads (the MPC is built between :meth:`open` and the pre-arm checks) the
        receive buffers fill and the kernel drops whatever no longer fits: udp_multicast and UDP
        keep the oldest ~0.5 s of frames and lose the seconds after. A wall clock does not care.
        A lock-step clock does: it follows the queued period markers, so the first read after
        the stale ones would jump it across the lost seconds in one go, and a listening window
        opened on the stale time would close after that single read, its frames all stamped
        with its start (measured rates of 0-4 Hz for a 10 Hz heartbeat). So: read everything
        queued; then, in lock-step, read to the first period marker sent after the queue was
        emptied, so the clock stands at the vehicle's time and the next read is one live period.
        No CAN estimate read here is judged against the one before it (``stale``), and the first
        one after is judged on its own: somewhere between the queue's oldest frames and the live
        ones lies the lost stretch, and a wheel's travel over it is no jump.
        """
        messages = self._collect(self.clock.now_ns(), stale=True)
        if self.lockstep:
            messages.extend(self._read_period(stale=True).messages)
        self.axes.forget_plausibility_references()
        return messages

    def close(self) -> None:
        if self.mavlink is not None:
            self.mavlink.close()
            self.mavlink = None
        if self.can is not None:
            self.can.shutdown()
            self.can = None

    # -- frames in ------------------------------------------------------------------------

    def _collect(self, t_ns: int, stale: bool = False) -> list[Any]:
        """Everything held and received since the last collect, read at ``t_ns`` (this I/O's clock).

        On the wall clock a CAN frame is stamped with its arrival: the kernel's receive time
        (python-can's ``timestamp``) on this clock, at most ``t_ns``. Stamping it at the read
        instead would date every encoder sample up to a period late (the loop reads once a
        period), while the IMU's samples carry their own sample times: the EKF then fused the
        encoders too late and took IMU samples arriving after them as late ones. In lock-step
        the clock is the bike's period markers, which the kernel's time knows nothing of: there
        the read time stands.

        ``stale``: the queue sat unread (see :meth:`catch_up`): its frames are read at once and
        the kernel dropped an unknown stretch among them, so no CAN estimate is judged against
        the one before it (the plausibility references are dropped before each frame; the
        absolute bounds still hold)."""
        out: list[Any] = self._held + self._tx_log
        self._held, self._tx_log = [], []
        clock = self.clock if isinstance(self.clock, WallClock) else None
        offset = clock.system_offset_ns() if clock is not None else 0
        for frame in self.can.drain():
            stamp = t_ns
            if clock is not None and frame.timestamp:
                stamp = min(t_ns, clock.from_system_time_s(frame.timestamp, offset))
            if stale:
                self.axes.forget_plausibility_references()
            if self.options.log_raw:
                out.append(
                    CanFrame(
                        stamp,
                        frame.arbitration_id,
                        bytes(frame.data),
                        frame.is_remote_frame,
                        frame.is_extended_id,
                        "rx",
                    )
                )
            for msg in self.axes.receive(frame, stamp):
                if isinstance(msg, SourceHealth) and msg.source.startswith("axis/"):
                    self.axis_states[msg.source[5:]] = msg.state
                out.append(msg)
        out.extend(self.mavlink.poll(t_ns))
        out.extend(self.axes.check(t_ns))
        return out

    def read(self, timeout_s: float = 0.0) -> SensorFrame:
        """Everything received since the last read; waits at most ``timeout_s`` (wall time) for the first."""
        if self.can is None:
            raise RuntimeError("HardwareIO: call open() first")
        if self.lockstep:
            return self._read_period()
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            t_ns = self.clock.now_ns()
            messages = self._collect(t_ns)
            if messages or time.monotonic() >= deadline:
                return SensorFrame(t_ns, tuple(messages))
            time.sleep(_POLL_S)

    def _read_period(self, stale: bool = False) -> SensorFrame:
        """Lock-step: everything up to the bike's next period marker; the clock moves to the marker's
        time. ``stale``: as for :meth:`_collect`."""
        decoder = self.mavlink.decoder
        seen = decoder.lockstep_markers
        deadline = time.monotonic() + self.options.lockstep_timeout_s
        messages: list[Any] = []
        while decoder.lockstep_markers == seen and time.monotonic() < deadline:
            messages.extend(self._collect(self.clock.now_ns(), stale))
            if decoder.lockstep_markers == seen:
                time.sleep(_POLL_S)
        if decoder.lockstep_markers != seen:
            # The marker went out after the period's CAN frames: take those that arrived meanwhile.
            self.clock.set(max(self.clock.now_ns(), decoder.lockstep_ns))
            messages.extend(self._collect(self.clock.now_ns(), stale))
        return SensorFrame(self.clock.now_ns(), tuple(messages))

    # -- frames out -----------------------------------------------------------------------

    def _send(self, frames) -> None:
        t_ns = self.clock.now_ns()
        for frame in frames:
            if self.dry_run and not frame.is_remote_frame:
                self.frames_withheld += 1  # a dry run: nothing that can move a motor leaves
                continue
            self.can.send(frame)
            self.frames_sent += 1
            if self.options.log_raw:
                self._tx_log.append(
                    CanFrame(
                        t_ns,
                        frame.arbitration_id,
                        bytes(frame.data),
                        frame.is_remote_frame,
                        frame.is_extended_id,
                        "tx",
                    )
                )

    def write(self, cmd: MotorCommand) -> AppliedCommand:
        """Send ``cmd`` as the axes' setpoints; return it as the wire carries it (clamped, float32,
        0.001 steps)."""
        frames = self.axes.command(cmd, self.period_s)
        self._send(frames.frames)
        self._request_bus_voltage()
        return frames.applied

    def write_steer_torque(self, cmd: MotorCommand, steer_torque_nm: float) -> AppliedCommand:
        """Send ``cmd`` with the steer axis in torque control at ``steer_torque_nm`` (N m on the joint;
        see :meth:`drivers.odrive.axis.OdriveAxes.command`); the applied steer rate is NaN."""
        frames = self.axes.command(cmd, self.period_s, steer_torque_nm)
        self._send(frames.frames)
        self._request_bus_voltage()
        return frames.applied

    def _request_bus_voltage(self) -> None:
        """Get_Bus_Voltage_Current to every axis every ``bus_voltage_period_s`` (answers become
        BusVoltage)."""
        period = self.options.bus_voltage_period_s
        now = self.clock.now_ns()
        if period <= 0 or (self._next_bus_request_ns is not None and now < self._next_bus_request_ns):
            return
        self._next_bus_request_ns = now + int(round(period * 1e9))
        self._send(self.axes.request_frames(Cmd.GET_BUS_VOLTAGE_CURRENT))

    def hold(self, messages: list[Any]) -> None:
        """Return ``messages`` (already read) again, first, at the next :meth:`read` (what arming and the
        pre-arm checks saw reaches the run's log)."""
        self._held = list(messages) + self._held

    def send_arm_frames(self) -> None:
        """Controller mode, a hold setpoint and CLOSED_LOOP_CONTROL to every commanded axis (sends only)."""
        self._send(self.axes.arm_frames())

    def arm(self, timeout_s: float = 3.0, wait: Callable[[], None] | None = None) -> None:
        """Arm and wait until every commanded axis' heartbeat confirms closed-loop control.

        First waits for an encoder estimate of every axis (so the steer setpoint starts at the
        measured angle and arming never snaps the steering). ``wait()`` is called between
        polls (default: sleep 1 ms of wall time; a lock-step simulator advances itself there).
        What arrives meanwhile is kept for the next :meth:`read`. Raises :class:`ArmError`
        naming what did not answer within ``timeout_s`` (wall time).
        """
        wait = wait or (lambda: time.sleep(0.001))
        deadline = time.monotonic() + timeout_s

        def until(done: Callable[[], bool], what: Callable[[], str]) -> None:
            while not done():
                if time.monotonic() > deadline:
                    raise ArmError(f"arming: {what()} within {timeout_s:g} s")
                wait()
                arrived = self._collect(self.clock.now_ns())  # takes (and empties) what was held
                self._held = arrived

        until(
            self.has_encoders,
            lambda: (
                "no encoder estimates from "
                + ", ".join(
                    f"axis {c.name!r} (node {c.node_id})"
                    for c in self.axis_configs
                    if self.axes.axes[c.name].last_feedback is None
                )
            ),
        )
        self.send_arm_frames()
        # A bus that garbles frames past the CRC can turn Set_Axis_State(CLOSED_LOOP_CONTROL) into a
        # state the drive refuses (INVALID_STATE latched, the axis stays IDLE): arm again every
        # ARM_RETRY_S (on the I/O clock) each axis whose heartbeat since the last attempt shows it
        # not in closed loop, until the heartbeats confirm it or the time is up.
        retry_ns = int(ARM_RETRY_S * 1e9)
        sent_ns = self.clock.now_ns()

        def armed_or_retry() -> bool:
            nonlocal sent_ns
            if self.armed:
                return True
            now = self.clock.now_ns()
            if now >= sent_ns + retry_ns:
                self._send(self.axes.rearm_frames(sent_ns))
                sent_ns = now
            return False

        until(
            armed_or_retry,
            lambda: (
                "not in closed-loop control: "
                + ", ".join(
                    f"axis {c.name!r} (state {self.axis_states.get(c.name, 'unknown')})"
                    for c in self.axis_configs
                    if c.commanded and self.axis_states.get(c.name) != AxisState.CLOSED_LOOP_CONTROL
                )
            ),
        )

    @property
    def armed(self) -> bool:
        """Every commanded axis' last heartbeat reports closed-loop control."""
        return all(
            self.axis_states.get(c.name) == AxisState.CLOSED_LOOP_CONTROL
            for c in self.axis_configs
            if c.commanded
        )

    def has_encoders(self) -> bool:
        """Every axis has reported an encoder estimate (arm only then: the steer holds its angle)."""
        return all(self.axes.axes[c.name].last_feedback is not None for c in self.axis_configs)

    def safe_stop(self) -> None:
        """Every commanded axis to IDLE (the motors stop driving); quiet if the bus is gone."""
        if self.can is None:
            return
        try:
            self._send(self.axes.disarm_frames())
        except Exception:  # noqa: BLE001 -- a lost bus must not hide the reason the run ended
            pass

    def estop(self) -> None:
        """Estop to every axis (latched on the drives until Clear_Errors); quiet if the bus is gone.

        Callable from a signal handler: it only sends (one frame per axis, commanded or not).
        """
        if self.can is None:
            return
        try:
            self._send(self.axes.estop_frames())
        except Exception:  # noqa: BLE001 -- a lost bus must not hide the reason for the stop
            pass

    def confirm_idle(self, timeout_s: float = 1.0, wait: Callable[[], None] | None = None) -> dict[str, str]:
        """After a disarm or an Estop: wait (wall ``timeout_s``) until every axis' heartbeat reports IDLE.

        Returns axis name -> the state its last heartbeat reported ("IDLE" for each, when
        confirmed; "unknown" for a silent axis). What arrives meanwhile is kept for the next read.
        """
        wait = wait or (lambda: time.sleep(0.001))
        if self.can is None:
            return {}
        if self.lockstep:
            # a lock-step bike without commands advances one period per its command timeout (0.5 s):
            # a heartbeat (every 5 periods) takes seconds of wall time to come
            timeout_s = max(timeout_s, 4.0)
        seen: dict[str, int] = {}

        def idle() -> bool:
            return all(seen.get(c.name) == AxisState.IDLE for c in self.axis_configs)

        deadline = time.monotonic() + timeout_s
        while not idle() and time.monotonic() < deadline:
            wait()
            arrived = self._collect(self.clock.now_ns())
            for msg in arrived:
                if (
                    isinstance(msg, SourceHealth)
                    and msg.source.startswith("axis/")
                    and not msg.detail.startswith("silent:")
                ):  # a heartbeat, not a timeout
                    seen[msg.source[5:]] = msg.state
            self._held = arrived
        return {c.name: state_name(seen[c.name]) if c.name in seen else "unknown" for c in self.axis_configs}

    def prearm(
        self,
        spec: PrearmSpec,
        on_frame: Callable[[SensorFrame], None] | None = None,
        wait: Callable[[], None] | None = None,
        pose: str | None = None,
    ) -> CheckReport:
        """The pre-arm checks (:func:`drivers.bringup.prearm.hardware_prearm`): listen, then a CheckReport."""
        return hardware_prearm(self, spec, on_frame=on_frame, wait=wait, pose=pose)

    @property
    def drive_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.axis_configs)

    @property
    def counters(self) -> dict[str, int]:
        """Frames received / bad / implausible (decoded, refused by the plausibility checks) / sent on
        CAN, and the MAVLink link's counters."""
        out = {
            "can_frames": self.axes.frames,
            "can_bad_frames": self.axes.bad_frames,
            "can_implausible_frames": self.axes.implausible_frames,
            "can_foreign_frames": self.axes.foreign_frames,
            "can_frames_sent": self.frames_sent,
            "can_frames_withheld": self.frames_withheld,
        }
        if self.mavlink is not None:
            out.update({f"mavlink_{k}": v for k, v in self.mavlink.stats.items()})
        return out
