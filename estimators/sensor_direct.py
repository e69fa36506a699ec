"""The sensor-direct estimator: each state from the sensor that measures it, no filtering.

- steer delta: the steer axis' encoder (``AxisFeedback`` "steer", position);
- front wheel omega_f and rear wheel omega_r: the wheel axes' encoder velocities;
- roll phi: the flight controller's own attitude estimate (``AttitudeSample``);
- roll rate and yaw rate: the gyro, through the attitude kinematics. The IMU's axes roll
  (and pitch) with the frame, the paper's body frame does not. For the attitude
  R = Rz(psi) Rx(phi) Ry(theta) the FRD gyro reads
      g_x = cos(theta) phidot - sin(theta) cos(phi) psidot
      g_y = sin(phi) psidot + thetadot
      g_z = sin(theta) phidot + cos(theta) cos(phi) psidot,
  so, without needing the pitch rate thetadot,
      phidot = cos(theta) g_x + sin(theta) g_z,   psidot = (cos(theta) g_z - sin(theta) g_x) / cos(phi).
  (With the paper's rigid frame, theta = 0: phidot = g_x and psidot = g_z / cos(phi).)

It is the baseline the EKF must beat, and it lets the stack drive a robot through its
frames with nothing but the sensors. With several IMUs it reads the one the vote selects
(:mod:`estimators.imu_vote`: a silent or stuck IMU is left; with three, a disagreeing one is voted
out; with two that disagree it has no model to ask and keeps the one it has). The newest sample
of each source wins; a source that has not been heard from within ``timeout_s`` makes the
estimate invalid (the loop then sends the controller's safe command).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from estimators.imu_vote import ImuVoter
from sttw_stack.core.config import table_from_mapping
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import (
    ESTIMATOR_SOURCE_PREFIX,
    AppliedCommand,
    AttitudeSample,
    AxisFeedback,
    ImuSample,
    SensorFrame,
    SourceHealth,
    StateEstimate,
)
from sttw_stack.loop.interfaces import Estimator


@dataclass(frozen=True)
class SensorEstimatorOptions:
    """``[estimator] name = "sensors"`` keys.

    Attributes:
        timeout_s: a source older than this (receive time, I/O clock) invalidates the estimate.
    """

    timeout_s: float = 0.1

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise UserError(f"timeout_s: expected a positive time in seconds, got {self.timeout_s!r}")


class SensorDirectEstimator(Estimator):
    """State straight from the sensors (module docstring); ``update`` returns None until every source
    reported."""

    name = "sensors"

    def __init__(self, options: SensorEstimatorOptions | None = None) -> None:
        self.options = options or SensorEstimatorOptions()
        self._timeout_ns = int(self.options.timeout_s * 1e9)
        #: the vote between the flight controller's IMUs (default keys: the EKF's are its own)
        self.imu_voter = ImuVoter()
        self.reset()

    @classmethod
    def from_config(cls, options: Mapping[str, Any]) -> SensorDirectEstimator:
        """``[estimator] name = "sensors"``; ``options``: its keys (:class:`SensorEstimatorOptions`)."""
        return cls(table_from_mapping(SensorEstimatorOptions, options, "estimator"))

    def reset(self) -> None:
        self._axes: dict[str, AxisFeedback] = {}
        self._imu: ImuSample | None = None
        self._attitude: AttitudeSample | None = None
        self.imu_voter.reset()

    def drain_messages(self) -> list[SourceHealth]:
        """One ``/health`` record per IMU selection and per IMU leaving or rejoining the vote."""
        source = ESTIMATOR_SOURCE_PREFIX + self.name
        return [SourceHealth(t, source, ok, detail=text) for t, ok, text in self.imu_voter.drain_records()]

    def health_summary(self) -> dict:
        """Which IMU was used from when (``imu_selection``)."""
        return {"imu_selection": [s.as_dict() for s in self.imu_voter.timeline]}

    def _take(self, frame: SensorFrame) -> None:
        for msg in frame.messages:
            if isinstance(msg, AxisFeedback):
                self._axes[msg.axis] = msg
            elif isinstance(msg, ImuSample):
                self._imu = msg
            elif isinstance(msg, AttitudeSample):
                self._attitude = msg

    def update(self, frame: SensorFrame, applied: AppliedCommand | None = None) -> StateEstimate | None:
        self._take(self.imu_voter.vote(frame))
        steer, front, rear = (self._axes.get(name) for name in ("steer", "front", "rear"))
        imu, attitude = self._imu, self._attitude
        sources = [steer, front, imu, attitude]
        if any(s is None for s in sources):
            return None
        roll, pitch = attitude.roll_rad, attitude.pitch_rad
        cp, sp = math.cos(pitch), math.sin(pitch)
        roll_rate = cp * imu.gyro_x_rad_s + sp * imu.gyro_z_rad_s
        yaw_rate = (cp * imu.gyro_z_rad_s - sp * imu.gyro_x_rad_s) / math.cos(roll)
        newest = max(s.t_ns for s in sources)
        oldest = min(s.t_ns for s in sources)
        values = (steer.position_rad, roll, roll_rate, yaw_rate, front.velocity_rad_s)
        valid = (
            newest - oldest <= self._timeout_ns
            and frame.t_ns - oldest <= self._timeout_ns
            and all(math.isfinite(v) for v in values)
        )
        return StateEstimate(
            newest, *values, rear_wheel_rad_s=rear.velocity_rad_s if rear else math.nan, valid=valid
        )
