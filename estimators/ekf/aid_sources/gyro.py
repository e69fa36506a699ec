"""The IMU's gyro (:class:`~sttw_stack.core.msgs.ImuSample`'s rates): 3 axes, FRD, rad/s.

Measurement (:func:`~estimators.ekf.process_model.gyro_model`): the body rates of the roll and
yaw rates through the attitude kinematics at the last ATTITUDE pitch, plus the gyro bias
state b_g. The pitch rate is not a state: ATTITUDE's body y rate minus the model's
sin(phi) psidot counts as noise on the y axis. A gyro sample and an ATTITUDE sample of the same
grid step are fused together instead (:mod:`estimators.ekf.aid_sources.imu_pair`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimators.ekf.aid_sources.base import AidSource, Context, Reading, axes_reading
from estimators.ekf.process_model import BIAS, ROLL, ROLL_RATE, YAW_RATE, SourceUpdate, gyro_model
from sttw_stack.core import sensor_noise
from sttw_stack.core.config import check_positive
from sttw_stack.core.msgs import ImuSample


@dataclass(frozen=True)
class GyroOptions:
    """The gyro's ``[estimator]`` keys (SI units).

    Attributes:
        gyro_std_rad_s: white noise per axis and sample (ICM-42688-P: 2.8 mdps/sqrt(Hz) at 500 Hz).
        gyro_y_extra_std_rad_s: added on the y axis for the pitch rate the model does not carry.
        gyro_range_rad_s: readings beyond this are refused as invalid (full scale, 2000 dps).
        gyro_bias_walk_rad_s2_sqrt_hz: the bias' random walk (a process noise density).
        initial_rate_std_rad_s: of roll and yaw rate before the first gyro sample (the rates
            start at 0 and the first gyro sample sets them).
        initial_gyro_bias_std_rad_s: of each bias axis (the datasheet's +-0.5 dps).
    """

    gyro_std_rad_s: float = sensor_noise.GYRO_STD_RAD_S
    gyro_y_extra_std_rad_s: float = 0.02
    gyro_range_rad_s: float = math.radians(2000.0)
    gyro_bias_walk_rad_s2_sqrt_hz: float = 1e-4
    initial_rate_std_rad_s: float = 3.0
    initial_gyro_bias_std_rad_s: float = math.radians(0.5)

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """UserError naming the first key out of range."""
        check_positive(self, GyroOptions)


class GyroSource(AidSource):
    """The gyro: 3 axes (FRD, rad/s) on the device's clock; the rates' friction score and quiet test."""

    name = "gyro"
    message_type = ImuSample
    order = 4
    device_clock = True
    starts_filter = True
    scores_friction = True
    quiet_nis = True

    def __init__(self, options: GyroOptions) -> None:
        self.options = options
        g = options.gyro_std_rad_s
        self.R = np.diag([g**2, g**2 + options.gyro_y_extra_std_rad_s**2, g**2])
        self.update = SourceUpdate("gyro")

    def read(self, msg: ImuSample) -> Reading:
        x, y, z = float(msg.gyro_x_rad_s), float(msg.gyro_y_rad_s), float(msg.gyro_z_rad_s)
        return axes_reading(x, y, z, self.options.gyro_range_rad_s)

    def measure(self, z: np.ndarray, context: Context) -> tuple[np.ndarray, np.ndarray]:
        return gyro_model(z, context.pitch_rad)

    def noise(self, z: np.ndarray, context: Context) -> np.ndarray:
        """State-dependent: the y axis reads the pitch rate, which the model does not carry (0, with
        ``gyro_y_extra_std_rad_s`` for a steady drift's). ATTITUDE's body y rate (bias-corrected)
        minus the model's sin(phi) psidot is the pitch rate of its last sample: counted as noise on
        y, so a transient's pitching (the front wheel lifting, +-0.3 rad/s) does not go into the y
        bias and, through it, into roll, e_att and mu (docs/ekf.md, "Transients")."""
        R = self.R.copy()
        R[1, 1] += pitch_rate_variance(z, context)
        return R

    def set_context(self, context: Context) -> None:
        self.update.c[:] = context.pitch_rad, context.body_y_rate_rad_s

    def recovery(self, y: np.ndarray) -> tuple[list[tuple[int, float]], np.ndarray | None]:
        """Its rates (x -> roll rate, z -> yaw rate); its y axis (the pitch rate the model does not
        carry, plus sin(phi) psidot) into this sample's R, not a state.

        A gyro that disagrees with the model for ``gate_recovery_s`` is most often right about
        the rates the model missed (a transient: the rear tyre gripping, the front wheel
        lifting), not a changed bias. Taking it as a bias (the bias inflated by y^2) put up to
        2 rad/s into the x bias and 0.1-0.2 rad/s into the y bias in the friction-mismatch
        transient, and mu_hat (which trades off with the roll) ended 17 % high (docs/ekf.md,
        "Transients")."""
        return [(ROLL_RATE, y[0] ** 2), (YAW_RATE, y[2] ** 2)], np.array([0.0, y[1] ** 2, 0.0])

    def initial(self, x: np.ndarray, std: np.ndarray, value: np.ndarray) -> None:
        """Rates 0 (the first sample sets them), bias 0."""
        o = self.options
        std[ROLL_RATE] = std[YAW_RATE] = o.initial_rate_std_rad_s
        std[BIAS] = o.initial_gyro_bias_std_rad_s


def pitch_rate_variance(z: np.ndarray, context: Context) -> float:
    """The square of the pitch rate the model leaves out of the gyro's y axis ((rad/s)^2): ATTITUDE's
    body y rate minus the model's sin(phi) psidot."""
    return (context.body_y_rate_rad_s - math.sin(z[ROLL]) * z[YAW_RATE]) ** 2
