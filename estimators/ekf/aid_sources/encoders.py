"""The motor controllers' encoders (:class:`~sttw_stack.core.msgs.AxisFeedback`): the steer's
position (rad) and the wheels' velocities (rad/s), each read directly as one state.

Measurement (:func:`~estimators.ekf.process_model.direct_model`): h = delta (steer), omega_f
(front), omega_r (rear). Encoder messages carry only their receive time (the filter dates a
batch of them ``encoder_period_s`` apart). The steer's sample also leaves its rate: the steer
moves at it in the process model and in the accelerometer's model from there on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimators.ekf.aid_sources.base import AidSource, Context, Reading
from estimators.ekf.process_model import FRONT, REAR, STEER, direct_model
from sttw_stack.core import sensor_noise
from sttw_stack.core.config import check_positive
from sttw_stack.core.msgs import AxisFeedback


@dataclass(frozen=True)
class EncoderOptions:
    """The encoders' ``[estimator]`` keys (SI units; defaults: the sensor table
    :mod:`sttw_stack.core.sensor_noise`, the virtual bike's own figures).

    Attributes:
        steer_std_rad: the steer encoder's position noise (ODrive PLL on 8192 counts/rev, gear 10).
        front_wheel_speed_std_rad_s, rear_wheel_speed_std_rad_s: the wheel encoders' velocity
            estimates' noise (the same PLL; gear 1 and 5).
        encoder_period_s: the motor controllers' encoder message period (s; ODrive
            encoder_msg_rate_ms = 10), which dates encoder samples read in a batch.
    """

    steer_std_rad: float = sensor_noise.encoder_std("steer")[0]
    front_wheel_speed_std_rad_s: float = sensor_noise.encoder_std("front")[1]
    rear_wheel_speed_std_rad_s: float = sensor_noise.encoder_std("rear")[1]
    encoder_period_s: float = 0.01

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """UserError naming the first key out of range."""
        check_positive(self, EncoderOptions)


class EncoderSource(AidSource):
    """One axis' encoder, read as the one state it measures (1-D; receive time only).

    Args:
        axis: "steer" (its position, rad), "front" or "rear" (the wheel's velocity, rad/s):
            :attr:`~sttw_stack.core.msgs.AxisFeedback.axis`, and the source's name.
        std: the reading's noise (rad or rad/s).
    """

    message_type = AxisFeedback
    #: (order, the state read) per axis
    _AXES = {"steer": (1, STEER), "front": (2, FRONT), "rear": (3, REAR)}

    def __init__(self, axis: str, std: float) -> None:
        self.name = axis
        self.order, self.index = self._AXES[axis]
        self.std = std
        self.R = np.array([[std**2]])

    def read(self, msg: AxisFeedback) -> Reading | None:
        if msg.axis != self.name:
            return None
        reading = msg.position_rad if self.index == STEER else msg.velocity_rad_s
        rate = float(msg.velocity_rad_s)
        ok = math.isfinite(reading) and math.isfinite(rate)
        return Reading(np.array([reading], dtype=float), rate, ok)

    def note(self, extra: float, context: Context) -> None:
        """The steer moves at its measured rate from here on (the wheels leave nothing)."""
        if self.index == STEER:
            context.steer_rate_rad_s = extra

    def measure(self, z: np.ndarray, context: Context) -> tuple[np.ndarray, np.ndarray]:
        return direct_model(z, self.index)

    def recovery(self, y: np.ndarray) -> tuple[list[tuple[int, float]], np.ndarray | None]:
        """The state it reads, by the innovation squared (an encoder re-zeroed)."""
        return [(self.index, y[0] ** 2)], None

    def initial(self, x: np.ndarray, std: np.ndarray, value: np.ndarray) -> None:
        """The state starts at the reading."""
        x[self.index] = value[0]
        std[self.index] = self.std


def encoder_sources(options: EncoderOptions) -> tuple[EncoderSource, EncoderSource, EncoderSource]:
    """The steer, front and rear encoders."""
    return (
        EncoderSource("steer", options.steer_std_rad),
        EncoderSource("front", options.front_wheel_speed_std_rad_s),
        EncoderSource("rear", options.rear_wheel_speed_std_rad_s),
    )


def encoder_times(messages: tuple[object, ...], period_ns: int) -> dict[int, int]:
    """The sample time of each encoder message in ``messages`` (a frame's, by ``id``): its receive
    time, but at least one encoder period (``period_ns``) before the same axis' next sample.

    Encoder frames carry no sample time. A bus read late (the lock-step virtual bike hands
    over a period's frames at its end) stamps several samples of an axis with one receive
    time, oldest first; the node sends them one ``encoder_period_s`` apart.
    """
    times: dict[int, int] = {}
    following: dict[str, int] = {}
    for msg in reversed(messages):
        if isinstance(msg, AxisFeedback):
            t_ns = msg.t_ns if msg.axis not in following else min(msg.t_ns, following[msg.axis] - period_ns)
            times[id(msg)] = following[msg.axis] = t_ns
    return times
