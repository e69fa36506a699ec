"""The IMU's accelerometer (:class:`~sttw_stack.core.msgs.ImuSample`'s specific force): 3 axes, FRD, m/s^2.

Measurement (:class:`~estimators.ekf.process_model.AccelModel`): the specific force at the IMU's
mount from the model's quasi-steady kinematics, rotated into the rolled and pitched body, plus
the accelerometer bias state b_a. What the quasi-steady model leaves out (the model's own
accelerations, large in a transient) counts as noise, sample by sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimators.ekf.aid_sources.base import AidSource, Context, Reading, axes_reading
from estimators.ekf.process_model import ACCEL_BIAS, AccelModel, SourceUpdate
from sttw_stack.core import sensor_noise
from sttw_stack.core.config import check_positive
from sttw_stack.core.msgs import ImuSample
from sttw_stack.core.params import VehicleParams
from sttw_stack.model.drift import param_vector

_DIAG3 = np.diag_indices(3)  # R's diagonal


@dataclass(frozen=True)
class AccelOptions:
    """The accelerometer's ``[estimator]`` keys (SI units).

    Attributes:
        accel_std_m_s2: white noise per axis and sample (ICM-42688-P: 70 ug/sqrt(Hz) at 500 Hz).
        accel_model_std_m_s2: added per axis for the model's error in the specific force: the
            equivalent white std of an error correlated over 0.2-1 s (innovation std ~0.14
            m/s^2 x sqrt(100-200 samples), docs/ekf.md). On top, per sample, what the model's
            own accelerations would add to the quasi-steady prediction (large in a transient).
        accel_z_extra_std_m_s2: added on the z axis (the model has no tyre or frame
            compliance: the vertical specific force carries the contact's vibration).
        accel_range_m_s2: readings beyond this are refused as invalid (full scale, 16 g).
        accel_bias_walk_m_s3_sqrt_hz: the bias' random walk (a process noise density).
        initial_accel_bias_std_m_s2: of each bias axis (the std of a uniform +-20 mg, the
            datasheet's tolerance).
        imu_x_m, imu_height_m: the IMU's mount, ahead of the rear contact and above the ground
            with the robot upright (m); None: the I/O's figure (the virtual bike's frame COM)
            or, without one, the model's COM (a, h).
    """

    accel_std_m_s2: float = sensor_noise.ACCEL_STD_M_S2
    accel_model_std_m_s2: float = 2.0
    accel_z_extra_std_m_s2: float = 0.5
    accel_range_m_s2: float = 16.0 * sensor_noise.G0
    accel_bias_walk_m_s3_sqrt_hz: float = 1e-3
    initial_accel_bias_std_m_s2: float = sensor_noise.ACCEL_INITIAL_BIAS_M_S2 / math.sqrt(3.0)
    imu_x_m: float | None = None
    imu_height_m: float | None = None

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """UserError naming the first key out of range."""
        check_positive(self, AccelOptions)


class AccelSource(AidSource):
    """The accelerometer: 3 axes (FRD, m/s^2) on the device's clock.

    Args:
        options: its keys.
        params: the model's vehicle parameters.
        imu_mount_m: (ahead of the rear contact, above the ground) of the IMU (m), where
            ``imu_x_m`` / ``imu_height_m`` leave it open.
    """

    name = "accel"
    message_type = ImuSample
    order = 5
    device_clock = True
    starts_filter = True

    def __init__(
        self, options: AccelOptions, params: VehicleParams, imu_mount_m: tuple[float, float]
    ) -> None:
        self.options = options
        #: the IMU's mount the model uses (m ahead of the rear contact, m above the ground)
        self.imu_mount_m = (
            imu_mount_m[0] if options.imu_x_m is None else options.imu_x_m,
            imu_mount_m[1] if options.imu_height_m is None else options.imu_height_m,
        )
        self.model = AccelModel(params, *self.imu_mount_m)
        self.update = SourceUpdate("accel", np.concatenate([self.imu_mount_m, param_vector(params)]))
        var = options.accel_std_m_s2**2 + options.accel_model_std_m_s2**2
        self.R = np.diag([var, var, var + options.accel_z_extra_std_m_s2**2])

    def read(self, msg: ImuSample) -> Reading:
        x, y, z = float(msg.accel_x_m_s2), float(msg.accel_y_m_s2), float(msg.accel_z_m_s2)
        return axes_reading(x, y, z, self.options.accel_range_m_s2)

    def measure(self, z: np.ndarray, context: Context) -> tuple[np.ndarray, np.ndarray]:
        """The model with the steer moving at the steer encoder's last rate."""
        return self.model(z, context.steer_rate_rad_s, context.pitch_rad)

    def noise(self, z: np.ndarray, context: Context) -> np.ndarray:
        """State-dependent: what the quasi-steady model left out at the last :meth:`measure` (the
        model's own accelerations) counts as noise, so a transient's specific force does not pull
        the roll (docs/ekf.md, Accelerometer)."""
        R = self.R.copy()
        R[_DIAG3] += self.model.omitted_m_s2**2
        return R

    def set_context(self, context: Context) -> None:
        self.update.c[:] = context.steer_rate_rad_s, context.pitch_rad

    def recovery(self, y: np.ndarray) -> tuple[list[tuple[int, float]], np.ndarray | None]:
        """Its bias, by the innovation squared per axis."""
        return [(index, y[i] ** 2) for i, index in enumerate(range(ACCEL_BIAS.start, ACCEL_BIAS.stop))], None

    def initial(self, x: np.ndarray, std: np.ndarray, value: np.ndarray) -> None:
        """Bias 0."""
        std[ACCEL_BIAS] = self.options.initial_accel_bias_std_m_s2
