"""The flight controller's ATTITUDE (:class:`~sttw_stack.core.msgs.AttitudeSample`): roll (rad) and
its bias-corrected body rates about x and z (rad/s).

Measurement (:func:`~estimators.ekf.process_model.attitude_model`): h = [phi + e_att, the gyro
kinematics' x and z rates without the bias]. PX4's ATTITUDE rates are its own bias-corrected
gyro, which is what makes the gyro bias observable at all in a steady drift. Its roll error
e_att and pitch error e_pitch are states of the filter (first-order Gauss-Markov, as the sensor
table models them). Each sample also leaves its pitch and body y rate for the other sources.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimators.ekf.aid_sources.base import AidSource, Context, Reading
from estimators.ekf.process_model import (
    ATTITUDE_ERROR,
    PITCH_ERROR,
    ROLL,
    ROLL_RATE,
    YAW_RATE,
    attitude_model,
)
from sttw_stack.core import sensor_noise
from sttw_stack.core.config import check_positive
from sttw_stack.core.msgs import AttitudeSample


@dataclass(frozen=True)
class AttitudeOptions:
    """ATTITUDE's ``[estimator]`` keys (SI units; defaults: the sensor table
    :mod:`sttw_stack.core.sensor_noise`, the virtual bike's own figures).

    Attributes:
        attitude_roll_std_rad: its roll's white noise (rad).
        attitude_wander_std_rad, attitude_wander_time_s: its slowly wandering roll and pitch
            error (a Gauss-Markov state of the filter: std, rad, and correlation time, s).
        attitude_rate_std_rad_s: its bias-corrected body rates' noise (rad/s).
    """

    attitude_roll_std_rad: float = sensor_noise.ATTITUDE_WHITE_STD_RAD
    attitude_wander_std_rad: float = sensor_noise.ATTITUDE_WANDER_STD_RAD
    attitude_wander_time_s: float = sensor_noise.ATTITUDE_WANDER_TIME_S
    attitude_rate_std_rad_s: float = sensor_noise.ATTITUDE_RATE_STD_RAD_S

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """UserError naming the first key out of range."""
        check_positive(self, AttitudeOptions)


class AttitudeSource(AidSource):
    """ATTITUDE: [roll (rad), roll rate, yaw rate (rad/s)] on the device's clock; it leaves
    (pitch, body y rate) in the context."""

    name = "attitude"
    message_type = AttitudeSample
    order = 0
    device_clock = True

    def __init__(self, options: AttitudeOptions) -> None:
        self.options = options
        self.R = np.diag([options.attitude_roll_std_rad**2] + [options.attitude_rate_std_rad_s**2] * 2)

    def read(self, msg: AttitudeSample) -> Reading:
        v = (float(msg.roll_rad), float(msg.roll_rate_rad_s), float(msg.yaw_rate_rad_s))
        pitch = float(msg.pitch_rad)
        y_rate = float(msg.pitch_rate_rad_s)
        ok = all(math.isfinite(x) for x in v) and math.isfinite(pitch) and abs(msg.roll_rad) < math.pi
        return Reading(np.array(v), (pitch, y_rate if math.isfinite(y_rate) else 0.0), ok)

    def note(self, extra: tuple[float, float], context: Context) -> None:
        context.pitch_rad, context.body_y_rate_rad_s = extra

    def measure(self, z: np.ndarray, context: Context) -> tuple[np.ndarray, np.ndarray]:
        return attitude_model(z, context.pitch_rad)

    def recovery(self, y: np.ndarray) -> tuple[list[tuple[int, float]], np.ndarray | None]:
        """Its roll and the rates it reads, by the innovation squared."""
        return [(index, y[i] ** 2) for i, index in enumerate((ROLL, ROLL_RATE, YAW_RATE))], None

    def initial(self, x: np.ndarray, std: np.ndarray, value: np.ndarray) -> None:
        """The roll starts at ATTITUDE's, off by its error (white and wandering); the errors at 0."""
        o = self.options
        wander = o.attitude_wander_std_rad
        x[ROLL] = value[0]
        std[ROLL] = math.hypot(o.attitude_roll_std_rad, wander)
        std[ATTITUDE_ERROR] = std[PITCH_ERROR] = wander

    def correlate(self, P: np.ndarray) -> None:
        """The roll starts at ATTITUDE's roll, off by its error: the two errors are correlated."""
        P[ROLL, ATTITUDE_ERROR] = P[ATTITUDE_ERROR, ROLL] = -(self.options.attitude_wander_std_rad**2)
