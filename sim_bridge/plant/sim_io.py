"""``PlantIO``: the MuJoCo plant as a lock-step :class:`~sttw_stack.loop.interfaces.VehicleIO` (``--io
direct``).

Each ``write`` applies a command for one control period and advances the plant; each
``read`` returns what the robot's sensors would have reported since the previous read,
exactly (no noise, no wire), once per period: the joint encoders as
:class:`~sttw_stack.core.msgs.AxisFeedback` ("steer", "rear", "front"), then one ideal
:class:`~sttw_stack.core.msgs.ImuSample` of the IMU (:meth:`~sim_bridge.plant.mujoco_plant.Plant.imu_sample`,
FRD) and the flight controller's :class:`~sttw_stack.core.msgs.AttitudeSample`
(:meth:`~sim_bridge.plant.mujoco_plant.Plant.attitude_sample`), all of the period's end state, device
:data:`IMU_DEVICE_ID`. The IMU is read once per period, never per physics step, and
reading it does not change the plant's trajectory.
Ground truth goes through the side channel
(:meth:`read_truth`, :meth:`latest_truth`), never through the frame. The clock is the
plant's own simulation time. The virtual bike that speaks the hardware's CAN/MAVLink
frames is a different back-end behind the same interface.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from sim_bridge.plant.mujoco_plant import Plant
from sim_bridge.plant.position import PositionEmulator, PositionSourceSettings
from sim_bridge.plant.sim_config import SimIoOptions, plant_from_config
from sttw_stack.core.clock import ManualClock
from sttw_stack.core.config import RunFacts, table_from_mapping
from sttw_stack.core.msgs import AppliedCommand, AxisFeedback, GroundTruth, MotorCommand, SensorFrame
from sttw_stack.loop.interfaces import TruthSideChannel, VehicleIO

#: ODrive's AxisState.CLOSED_LOOP_CONTROL: the direct plant's servos are always engaged.
CLOSED_LOOP_CONTROL = 8
#: ``device_id`` of the direct plant's IMU and attitude samples (MAVLink's first system id).
IMU_DEVICE_ID = 1


def encoder_messages(truth: GroundTruth) -> tuple[AxisFeedback, ...]:
    """Ideal encoder readings of the three axes at ``truth`` (paper units and signs).

    The wheels' angles are not part of the truth (nothing downstream uses them), so their
    positions are NaN; the steer axis reports its angle and rate.
    """
    t = truth.t_ns
    return (
        AxisFeedback(t, "steer", truth.steer_rad, truth.steer_rate_rad_s, CLOSED_LOOP_CONTROL),
        AxisFeedback(t, "rear", float("nan"), truth.rear_wheel_rad_s, CLOSED_LOOP_CONTROL),
        AxisFeedback(t, "front", float("nan"), truth.front_wheel_rad_s, CLOSED_LOOP_CONTROL),
    )


class PlantIO(TruthSideChannel, VehicleIO):
    """A :class:`~sim_bridge.plant.mujoco_plant.Plant` behind the VehicleIO contract (lock-step).

    Args:
        plant: an existing plant, or None to build one from ``plant_kwargs``
            (``params``, ``floor``, ``seed``, ``control_period_s``, ...).
    """

    def __init__(
        self, plant: Plant | None = None, position: PositionSourceSettings | None = None, **plant_kwargs: Any
    ) -> None:
        self._plant = plant
        self._plant_kwargs = plant_kwargs
        self.clock = ManualClock()
        self._pending: list[Any] = []
        self._position_settings = position
        self._position: PositionEmulator | None = None
        self.position_source = "none" if position is None else position.source
        self.position_latency_s = 0.0 if position is None else position.latency_s

    @classmethod
    def from_config(cls, options: Mapping[str, Any], facts: RunFacts) -> PlantIO:
        """The simulator its ``[io]`` table and the run's facts describe
        (:func:`sim_bridge.plant.sim_config.plant_from_config`), with its emulated position source
        (``[io] position``)."""
        position = table_from_mapping(SimIoOptions, options, "io").position_settings()
        return cls(plant_from_config(options, facts), position=position)

    @property
    def plant(self) -> Plant:
        if self._plant is None:
            raise RuntimeError("PlantIO: call open() first")
        return self._plant

    def _observe(self, truth: GroundTruth) -> None:
        self.record_truth(truth)
        self._pending.extend(encoder_messages(truth))
        # The truth is the plant's current state, so the IMU samples have the same t_ns.
        self._pending.append(self.plant.imu_sample(IMU_DEVICE_ID))
        self._pending.append(self.plant.attitude_sample(IMU_DEVICE_ID))
        if self._position is not None:
            self._position.observe(truth)

    def open(self) -> None:
        if self._plant is None:
            self._plant = Plant(**self._plant_kwargs)
        self.clock = ManualClock(self._plant.t_ns)
        self._pending = []
        if self._position_settings is not None:  # its own generator: the plant's draws stay as they were
            self._position = PositionEmulator(
                self._position_settings, np.random.default_rng([self._plant.seed, 7])
            )
        self.clear_truth()
        self._observe(self._plant.truth())

    def close(self) -> None:
        self._pending = []
        self.clear_truth()

    def reset_to_equilibrium(self, eq: Any) -> None:
        """Place the plant in the drift ``eq`` describes; the next read reports it."""
        truth = self.plant.reset_to_equilibrium(eq)
        self.clock = ManualClock(self.plant.t_ns)
        self._pending = []
        self.clear_truth()
        self._observe(truth)

    def read(self, timeout_s: float = 0.0) -> SensorFrame:
        # Lock-step: everything of this period is already here, so there is nothing to wait for.
        if self._position is not None:
            self._pending.extend(self._position.due(self.clock.now_ns()))
        messages, self._pending = tuple(self._pending), []
        return SensorFrame(t_ns=self.clock.now_ns(), messages=messages)

    def write(self, cmd: MotorCommand) -> AppliedCommand:
        started = time.thread_time_ns()
        truth = self.plant.step(cmd)
        self.simulation_cpu_ns += time.thread_time_ns() - started
        self.clock.set(truth.t_ns)
        self._observe(truth)
        return self.plant.last_command

    def safe_stop(self) -> None:
        """Hold the steer still and stop commanding the rear wheel (the simulated servos idle).

        The plant does not advance here: a lock-step simulator's time moves only with ``write``.
        """
        if self._plant is not None:
            self._plant.apply_command(MotorCommand(self.clock.now_ns(), 0.0, 0.0))
