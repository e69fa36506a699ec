"""What every measurement source of the EKF provides (:class:`AidSource`), and what they share.

A source turns the messages of one type (:attr:`AidSource.message_type`) into samples, and
gives the filter core what the generic gated update needs for each: the measurement function
h(z) with its Jacobian H (:mod:`estimators.ekf.process_model`), the noise R (which may depend on
the state), what a lasting disagreement inflates (:meth:`AidSource.recovery`), and its part of
the filter's initial state. The core (:mod:`estimators.ekf.filter`) gates, fuses, counts into
the source's health record and times the samples; a source knows nothing of the other sources
but what they leave in the shared :class:`Context`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from estimators.ekf.process_model import SourceUpdate


@dataclass
class Context:
    """What the sources leave for each other between samples (reset with the filter).

    Attributes:
        pitch_rad: the flight controller's last pitch (ATTITUDE; the rates' and the specific
            force's kinematics take it, minus the filter's pitch error state).
        body_y_rate_rad_s: ATTITUDE's last body y rate (its pitch rate is in it: the gyro's and
            the pair's y-axis noise).
        steer_rate_rad_s: the steer encoder's last rate (the process model's steer input and the
            accelerometer model's; None before any command or steer sample).
    """

    pitch_rad: float = 0.0
    body_y_rate_rad_s: float = 0.0
    steer_rate_rad_s: float | None = None


class Reading(NamedTuple):
    """One sample a source reads out of a message, before the gate.

    Attributes:
        value: the measurement (the source's dimension, its units).
        extra: what the source leaves in the :class:`Context` when the sample is used
            (:meth:`AidSource.note`), or NaN.
        ok: False: refused before the gate (non-finite, out of the sensor's range), counted invalid.
    """

    value: np.ndarray
    extra: Any
    ok: bool


def axes_reading(x: float, y: float, z: float, limit: float) -> Reading:
    """A three-axis IMU reading (gyro or accelerometer): ok when every axis is finite and within the
    sensor's range ``limit``. Checked on the floats: numpy's reductions on 3 values cost more than
    the filter's update."""
    ok = math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and max(abs(x), abs(y), abs(z)) <= limit
    return Reading(np.array((x, y, z)), math.nan, ok)


class AidSource:
    """One measurement source of the filter (subclasses: one module each in this package).

    Class attributes:
        name: the key of its health record (:attr:`EkfEstimator.health`) and of its samples.
        message_type: the message type it reads (the filter dispatches each message by type).
        order: among samples of the same grid step, lower first (ATTITUDE first, so the gyro
            uses its pitch; the steer before the accelerometer, whose model moves the steer at
            the steer's measured rate).
        device_clock: its messages carry the device's own sample time (mapped onto the I/O
            clock by the filter); False: only the receive time (the encoders).
        starts_filter: a sample of it may start the filter (once every source has reported):
            the IMU's.
        scores_friction: its innovations score a friction change (the rates).
        quiet_nis: its NIS is the friction detection's quiet test (the gyro's).
    Instance attributes: ``R``, the noise of one sample with nothing state-dependent added (its
    dimension square, its units squared); :attr:`health_names`; ``update``: None, or its whole
    update in one compiled call (:class:`~estimators.ekf.process_model.SourceUpdate`, the same
    maths as :meth:`measure` and :meth:`noise` followed by the generic update, which the filter
    then uses instead; :meth:`set_context` fills what it takes besides the state).

    The contract, per sample: the filter calls :meth:`read` for every message of
    :attr:`message_type`, then (if the sample is fused) :meth:`note`, :meth:`measure`,
    :meth:`noise`, and on a lasting rejection :meth:`recovery`; before the filter starts it keeps
    each source's latest value (:meth:`split`) and hands it to :meth:`initial` and
    :meth:`correlate`. A source keeps no state of its own between samples but in the
    :class:`Context`.
    """

    name: str = ""
    message_type: type = object
    order: int = 0
    device_clock: bool = False
    starts_filter: bool = False
    scores_friction: bool = False
    quiet_nis: bool = False

    R: np.ndarray
    update: SourceUpdate | None = None

    @property
    def health_names(self) -> tuple[str, ...]:
        """The health records a sample counts in (the first: its own, which also counts its late
        and skipped samples). Default: its own alone."""
        return (self.name,)

    def read(self, msg: Any) -> Reading | None:
        """The sample in ``msg`` (None: the message is not this source's, e.g. another axis)."""
        raise NotImplementedError

    def split(self, value: np.ndarray) -> dict[str, np.ndarray]:
        """A sample's value per source name (the filter's latest values before it starts). Default:
        its own."""
        return {self.name: value}

    def note(self, extra: Any, context: Context) -> None:
        """Leave ``extra`` of a used sample in ``context`` (before it is fused). Default: nothing."""

    def measure(self, z: np.ndarray, context: Context) -> tuple[np.ndarray, np.ndarray]:
        """(h(z), H = dh/dz) at filter state ``z``."""
        raise NotImplementedError

    def noise(self, z: np.ndarray, context: Context) -> np.ndarray:
        """R of this sample at state ``z``, called after :meth:`measure`. Default: :attr:`R`."""
        return self.R

    def set_context(self, context: Context) -> None:
        """Fill :attr:`update`'s context head (``update.c``) from ``context`` before its call. Default:
        nothing (no compiled update)."""

    def recovery(self, y: np.ndarray) -> tuple[list[tuple[int, float]], np.ndarray | None]:
        """What a lasting disagreement ``y`` (innovation) inflates: [(state index, added variance)],
        and the variance added to this sample's R (None: nothing)."""
        raise NotImplementedError

    def model_missed(self, y: np.ndarray, P: np.ndarray, gate_1dof: float) -> bool:
        """A rejected sample the sensors vouch for (taken at once). Default: never."""
        return False

    def initial(self, x: np.ndarray, std: np.ndarray, value: np.ndarray) -> None:
        """Its part of the filter's initial state ``x`` and standard deviations ``std`` from its
        latest ``value`` (in place). Default: nothing."""

    def correlate(self, P: np.ndarray) -> None:
        """Its part of the initial covariance beyond the diagonal (in place). Default: nothing."""
