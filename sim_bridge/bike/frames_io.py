"""``FramesIO`` (``[io] backend = "frames"``, ``sttw sim --io frames``): the stack through real frames, in one
process.

The virtual bike (:class:`~sim_bridge.bike.virtual_bike.VirtualBike`: the MuJoCo plant behind
emulated ODrive nodes and an emulated flight controller) and the robot-side
:class:`~drivers.hardware_io.HardwareIO` share a python-can ``virtual`` bus and an
in-memory MAVLink byte link. Everything the stack sees went through the real drivers, CAN
frames and MAVLink 2 bytes; only the wire is in memory.

Lock-step and deterministic: the clock is the bike's. ``write`` hands the command to the
HardwareIO (frames onto the bus), then advances the bike by one control period; ``read``
returns what arrived. Arming is the robot's own sequence (encoders, then closed loop),
with the bike advancing 1 ms between polls. Ground truth comes from the bike's plant on
the side channel, once per period, as with ``--io direct``.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import can

from drivers.can_link import CanLink
from drivers.hardware_io import HardwareIO, HardwareOptions
from drivers.mavlink.imu import ByteLink
from drivers.odrive.cansimple import AxisState
from sim_bridge.bike.virtual_bike import VirtualBike
from sim_bridge.plant.mjcf import imu_mount_m
from sim_bridge.plant.position import position_keys
from sttw_stack.core.checks import CheckReport
from sttw_stack.core.clock import ManualClock
from sttw_stack.core.config import RunFacts
from sttw_stack.core.msgs import AppliedCommand, MotorCommand, SensorFrame
from sttw_stack.core.params import VehicleParams
from sttw_stack.loop.interfaces import PrearmSpec, TruthSideChannel, VehicleIO

_channels = itertools.count()
#: One physics step: how far the bike moves between polls while arming.
_TICK_NS = 1_000_000
#: The longest a safe stop or Estop waits (bike time) for the axes to leave closed loop.
_STOP_WAIT_NS = 200_000_000


class FramesIO(TruthSideChannel, VehicleIO):
    """The in-process virtual bike behind HardwareIO (see the module docstring).

    Args:
        options: the ``[io]`` table: the simulator's floor keys, the bike's keys and ``[io.axes.*]``,
            ``[io.imu]``, ``[io.faults]`` (see VirtualBike.options_from_config).
        facts: the run's facts (the vehicle, the period, the seed, the start).
    """

    requires_arming = True
    supports_dry_run = True
    supports_steer_torque = True

    @property
    def start_pose(self) -> str:
        """``[safety] prearm_pose = "auto"``: the pose the in-process bike is held in
        (:attr:`VirtualBike.start_pose`: "drift" for a start in the drift, "upright" for the full
        run's start at rest); "drift" before :meth:`open`."""
        return self.bike.start_pose if self.bike is not None else "drift"

    def __init__(self, options: Mapping[str, Any], facts: RunFacts) -> None:
        # The [io] keys are checked now, not first in open(): a typo is refused before a run opens
        # its log (sttw_stack.app.run) or a sweep starts (sttw_stack.app.tune.check_trials).
        position = VirtualBike.options_from_config(options, facts).position
        #: the bike's emulated position source, as the stack side will decode it (known before open:
        #: the estimator is built on it)
        self.position_source = "none" if position is None else position.source
        self.position_latency_s = 0.0 if position is None else position.latency_s
        self.options = options
        self.facts = facts
        self.period_ns = int(round(facts.period_s * 1e9))
        self.clock = ManualClock()
        self.bike: VirtualBike | None = None
        self.hardware: HardwareIO | None = None
        self._buses: list[can.BusABC] = []
        self._dry_run = False

    @classmethod
    def from_config(cls, options: Mapping[str, Any], facts: RunFacts) -> FramesIO:
        return cls(options, facts)

    def open(self) -> None:
        channel = f"sttw-frames-{os.getpid()}-{next(_channels)}"
        bike_bus = can.Bus(interface="virtual", channel=channel)
        stack_bus = can.Bus(interface="virtual", channel=channel)
        self._buses = [bike_bus, stack_bus]
        link_stack, link_bike = ByteLink.pair()
        try:
            self.bike = VirtualBike.from_config(self.options, self.facts, bike_bus, link_bike)
            io = self.bike.options.io
            position = self.bike.options.position
            options = HardwareOptions(
                imu_rate_hz=io.imu_rate_hz,
                attitude_rate_hz=io.attitude_rate_hz,
                imus=io.imus,
                mavlink_signing_key=self.options.get("mavlink_signing_key", ""),
                # the bike's position source, as a robot's [io] would describe it
                **({} if position is None else position_keys(position, self.bike.options.mocap_message)),
            )
            self.clock = ManualClock(self.bike.t_ns)
            self.hardware = HardwareIO(
                options,
                list(self.bike.options.axes),
                self.period_ns / 1e9,
                self.clock,
                can_link=CanLink(stack_bus),
                mavlink_transport=link_stack,
            )
            self.command_resolution = self.hardware.command_resolution
            self.hardware.dry_run = self._dry_run
            self.hardware.open()
        except BaseException:
            self.close()
            raise
        self._observe()

    @classmethod
    def imu_mount_for(cls, vehicle: VehicleParams) -> tuple[float, float]:
        """Where the virtual bike of ``vehicle`` has its IMU: (ahead of the rear contact, above the
        ground) with the robot upright, m (the MJCF's ``imu`` site, at the frame body's COM). A
        replay of this back-end's log asks it too, so its EKF models the same mount."""
        return imu_mount_m(vehicle)

    @property
    def imu_mount_m(self) -> tuple[float, float]:
        """:meth:`imu_mount_for` this back-end's vehicle (m)."""
        return self.imu_mount_for(self.facts.vehicle)

    def _advance(self, t_ns: int) -> None:
        started = time.thread_time_ns()
        self.clock.set(self.bike.advance_to(t_ns))
        self.simulation_cpu_ns += time.thread_time_ns() - started

    def _observe(self) -> None:
        # the simulator's work (the plant's truth: ~0.1-0.2 ms a period), not the drivers': a robot has none
        started = time.thread_time_ns()
        self.record_truth(self.bike.truth())
        self.simulation_cpu_ns += time.thread_time_ns() - started

    def arm(self, timeout_s: float = 3.0) -> None:
        self.hardware.arm(timeout_s, wait=lambda: self._advance(self.clock.now_ns() + _TICK_NS))
        self._observe()  # the truth when the drives went live (the bike is still held)

    def _tick(self) -> None:
        self._advance(self.clock.now_ns() + _TICK_NS)

    def prearm(self, spec: PrearmSpec, on_frame: Callable[[SensorFrame], None] | None = None) -> CheckReport:
        """The HardwareIO's pre-arm checks, the bike advancing 1 ms between reads (pose "auto":
        :attr:`start_pose`)."""
        report = self.hardware.prearm(spec, on_frame, wait=self._tick, pose=self.start_pose)
        # The run's truth starts after the window, as it did at open before (the summary's times,
        # e.g. the friction estimate's settling, count from the first truth).
        self.clear_truth()
        self._observe()
        return report

    def confirm_idle(self, timeout_s: float = 1.0) -> dict[str, str]:
        return self.hardware.confirm_idle(timeout_s, wait=self._tick) if self.hardware is not None else {}

    @property
    def dry_run(self) -> bool:
        """No command frame reaches the bike (HardwareIO.dry_run; settable before open)."""
        return self._dry_run

    @dry_run.setter
    def dry_run(self, value: bool) -> None:
        self._dry_run = bool(value)
        if self.hardware is not None:
            self.hardware.dry_run = self._dry_run

    def read(self, timeout_s: float = 0.0) -> SensorFrame:
        return self.hardware.read(0.0)  # lock-step: the period's frames are all here already

    def write(self, cmd: MotorCommand) -> AppliedCommand:
        applied = self.hardware.write(cmd)
        self._advance(self.clock.now_ns() + self.period_ns)
        self._observe()
        return applied

    def write_steer_torque(self, cmd: MotorCommand, steer_torque_nm: float) -> AppliedCommand:
        applied = self.hardware.write_steer_torque(cmd, steer_torque_nm)
        self._advance(self.clock.now_ns() + self.period_ns)
        self._observe()
        return applied

    def safe_stop(self) -> None:
        """Disarm the drives, and let the bike receive it (see :meth:`_until_idle`)."""
        if self.hardware is None or self.bike is None:
            return
        self._until_idle(self.hardware.safe_stop)

    def estop(self) -> None:
        """Estop every axis, and let the bike receive it (see :meth:`_until_idle`)."""
        if self.hardware is None or self.bike is None:
            return
        self._until_idle(self.hardware.estop)

    def _until_idle(self, send) -> None:
        """``send()`` the stop frames, then advance the bike 1 ms at a time until no commanded
        axis is in closed loop, sending again every control period (a delayed link holds the
        frames back, a lossy one may drop them), for at most :data:`_STOP_WAIT_NS`."""
        send()
        start = self.clock.now_ns()
        commanded = [a.name for a in self.bike.options.axes if a.commanded]
        while (
            any(self.bike.nodes[n].axis_state == AxisState.CLOSED_LOOP_CONTROL for n in commanded)
            and self.clock.now_ns() - start < _STOP_WAIT_NS
        ):
            self._advance(self.clock.now_ns() + _TICK_NS)
            if (self.clock.now_ns() - start) % self.period_ns == 0:
                send()
        if self.clock.now_ns() == start:
            self._advance(start + _TICK_NS)  # the bike receives what was sent

    @property
    def drive_names(self) -> tuple[str, ...]:
        return self.hardware.drive_names if self.hardware is not None else ()

    @property
    def sim_events(self) -> list[str]:
        """The bike's event log (release, faults, node state changes), one line each, in time order."""
        return [
            f"{t_ns / 1e9:.3f} s [{source}] {text}"
            for t_ns, source, text in (self.bike.events if self.bike else [])
        ]

    @property
    def counters(self) -> dict[str, int]:
        """The stack side's frame counters and the bike's (sent, received, bad, dropped, corrupted)."""
        out = dict(self.hardware.counters) if self.hardware else {}
        if self.bike is not None:
            out.update(
                bike_frames_sent=self.bike.frames_sent,
                bike_frames_received=self.bike.frames_received,
                bike_bad_frames=self.bike.bad_frames,
                bike_frames_dropped=self.bike.frames_dropped,
                bike_frames_corrupted=self.bike.frames_corrupted,
            )
        return out

    def close(self) -> None:
        if self.hardware is not None and self.hardware.can is not None:
            self.hardware.close()  # shuts the stack's end of the bus down
            self._buses = self._buses[:1]
        self.hardware = None
        for bus in self._buses:
            bus.shutdown()
        self._buses = []
