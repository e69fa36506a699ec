"""``PlantIO``: the MuJoCo plant as a lock-step :class:`~sttw_stack.io.VehicleIO`.

Each ``write`` applies a command for one control period and advances the plant; each
``read`` returns the frame of what the plant produced since the previous read (for now
its ground truth; the virtual bike that speaks the hardware's CAN/MAVLink frames comes in
a later issue behind this same interface). The clock is the plant's own simulation time.
"""

from __future__ import annotations

from typing import Any

from sttw_stack.clock import ManualClock
from sttw_stack.io import VehicleIO
from sttw_stack.msgs import GroundTruth, MotorCommand, SensorFrame

from sim_bridge.plant import Plant, PlantTruth


def ground_truth(truth: PlantTruth) -> GroundTruth:
    """The plant's truth as the project's ground-truth message (same names, SI, paper signs)."""
    return GroundTruth(
        t_ns=truth.t_ns,
        steer_rad=truth.steer_rad,
        roll_rad=truth.roll_rad,
        roll_rate_rad_s=truth.roll_rate_rad_s,
        yaw_rate_rad_s=truth.yaw_rate_rad_s,
        front_wheel_rad_s=truth.front_wheel_rad_s,
        rear_wheel_rad_s=truth.rear_wheel_rad_s,
        x_m=truth.x_m,
        y_m=truth.y_m,
        heading_rad=truth.heading_rad,
        rear_slip_angle_rad=truth.rear_slip_angle_rad,
        rear_normal_n=truth.rear_normal_n,
        front_normal_n=truth.front_normal_n,
        mu_rear=truth.mu_rear,
    )


class PlantIO(VehicleIO):
    """A :class:`~sim_bridge.plant.Plant` behind the VehicleIO contract (lock-step).

    Args:
        plant: an existing plant, or None to build one from ``plant_kwargs``
            (``params``, ``floor``, ``seed``, ``control_period_s``, ...).
    """

    def __init__(self, plant: Plant | None = None, **plant_kwargs: Any) -> None:
        self._plant = plant
        self._plant_kwargs = plant_kwargs
        self.clock = ManualClock()
        self._pending: list[Any] = []

    @property
    def plant(self) -> Plant:
        if self._plant is None:
            raise RuntimeError("PlantIO: call open() first")
        return self._plant

    def open(self) -> None:
        if self._plant is None:
            self._plant = Plant(**self._plant_kwargs)
        self.clock = ManualClock(self._plant.t_ns)
        self._pending = [ground_truth(self._plant.truth())]

    def close(self) -> None:
        self._pending = []

    def reset_to_equilibrium(self, eq: Any) -> None:
        """Place the plant in the drift ``eq`` describes; the next read reports it."""
        self._pending = [ground_truth(self.plant.reset_to_equilibrium(eq))]
        self.clock = ManualClock(self.plant.t_ns)

    def read(self) -> SensorFrame:
        messages, self._pending = tuple(self._pending), []
        return SensorFrame(t_ns=self.clock.now_ns(), messages=messages)

    def write(self, cmd: MotorCommand) -> MotorCommand:
        truth = self.plant.step(cmd)
        self.clock.set(truth.t_ns)
        self._pending.append(ground_truth(truth))
        return self.plant.last_command
