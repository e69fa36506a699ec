"""A gyro sample and an ATTITUDE sample of the same grid step, fused as one 7-D measurement.

[gyro (3, rad/s), ATTITUDE (roll rad, roll and yaw rate rad/s), ATTITUDE's body y rate (rad/s)]
(:func:`~estimators.ekf.process_model.imu_pair_model`). Fused one after the other, ATTITUDE
pulled the rates to itself and the gyro sample of the same instant, disagreeing by a bias step,
was rejected while the gyro samples between ATTITUDE samples were accepted: the step went into
the rates, and the rejections never lasted long enough to count as a change. Fused together,
their difference is the gyro bias: a bias step trips one gate and its recovery moves the bias,
not the rates (docs/ekf.md). The pair counts in ATTITUDE's health record, and in the gyro's.
"""

from __future__ import annotations

import numpy as np

from estimators.ekf.aid_sources.attitude import AttitudeSource
from estimators.ekf.aid_sources.base import AidSource, Context, Reading
from estimators.ekf.aid_sources.gyro import GyroSource, pitch_rate_variance
from estimators.ekf.process_model import BIAS, ROLL, ROLL_RATE, YAW_RATE, SourceUpdate, imu_pair_model

_BIAS_X, _BIAS_Y, _BIAS_Z = range(BIAS.start, BIAS.stop)  # the gyro bias (FRD)

#: A sample as the filter sorts them: (grid step, order, source, value, extra).
Sample = tuple[int, int, AidSource, np.ndarray, object]


class ImuPairSource(AidSource):
    """The gyro + ATTITUDE pair (module docstring); made by :meth:`pair`, never read from a message."""

    name = "imu_pair"
    starts_filter = True
    scores_friction = True

    def __init__(self, gyro: GyroSource, attitude: AttitudeSource) -> None:
        self.gyro, self.attitude = gyro, attitude
        self.order = attitude.order
        # the two y rates share the model's missing pitch rate (gyro_y_extra_std_rad_s), so it
        # is their covariance too
        extra = gyro.options.gyro_y_extra_std_rad_s**2
        self.R = np.zeros((7, 7))
        self.R[:3, :3], self.R[3:6, 3:6] = gyro.R, attitude.R
        self.R[6, 6] = attitude.options.attitude_rate_std_rad_s**2 + extra
        self.R[1, 6] = self.R[6, 1] = extra
        self.update = SourceUpdate("imu_pair")

    @property
    def health_names(self) -> tuple[str, ...]:
        return (self.attitude.name, self.gyro.name)

    def read(self, msg: object) -> Reading | None:
        return None

    def pair(self, samples: list[Sample]) -> list[Sample]:
        """``samples`` (sorted) with each ATTITUDE sample and a gyro sample of the same grid step
        merged into one pair sample ([gyro, ATTITUDE, ATTITUDE's y rate], at ATTITUDE's place,
        with its extra)."""
        gyro_at: dict[int, int] = {}
        for i, s in enumerate(samples):
            if s[2] is self.gyro:
                gyro_at.setdefault(s[0], i)
        used: set[int] = set()
        out = []
        for i, s in enumerate(samples):
            if s[2] is self.attitude and gyro_at.get(s[0]) is not None and gyro_at[s[0]] not in used:
                j = gyro_at[s[0]]
                used.add(j)
                out.append((s[0], s[1], self, np.concatenate([samples[j][3], s[3], [s[4][1]]]), s[4]))
            elif i not in used:
                out.append(s)
        return out  # (a pair's gyro sample comes after its ATTITUDE sample: it is skipped above)

    def split(self, value: np.ndarray) -> dict[str, np.ndarray]:
        """The gyro's and ATTITUDE's values of a pair sample, by source name."""
        return {self.gyro.name: value[:3], self.attitude.name: value[3:6]}

    def note(self, extra: tuple[float, float], context: Context) -> None:
        self.attitude.note(extra, context)

    def measure(self, z: np.ndarray, context: Context) -> tuple[np.ndarray, np.ndarray]:
        return imu_pair_model(z, context.pitch_rad)

    def noise(self, z: np.ndarray, context: Context) -> np.ndarray:
        """The gyro's state-dependent y-axis noise (:meth:`GyroSource.noise`), on ATTITUDE's y rate
        too, which reads the same pitch rate."""
        pitch_rate2 = pitch_rate_variance(z, context)
        R = self.R.copy()
        R[1, 1] += pitch_rate2
        R[6, 6] += pitch_rate2
        R[1, 6] += pitch_rate2
        R[6, 1] += pitch_rate2
        return R

    def set_context(self, context: Context) -> None:
        self.update.c[:] = context.pitch_rad, context.body_y_rate_rad_s

    def recovery(self, y: np.ndarray) -> tuple[list[tuple[int, float]], np.ndarray | None]:
        """ATTITUDE (bias-corrected) and the gyro differ by the bias alone, so each bias axis grows
        by (gyro - ATTITUDE)^2 (a real bias step) and ATTITUDE's roll and rates by its innovation
        squared (a model error)."""
        return (
            [
                (_BIAS_X, (y[0] - y[4]) ** 2),
                (_BIAS_Y, (y[1] - y[6]) ** 2),
                (_BIAS_Z, (y[2] - y[5]) ** 2),
                (ROLL, y[3] ** 2),
                (ROLL_RATE, y[4] ** 2),
                (YAW_RATE, y[5] ** 2),
            ],
            None,
        )

    def model_missed(self, y: np.ndarray, P: np.ndarray, gate_1dof: float) -> bool:
        """A rejected pair whose two halves agree with each other (x and z rates within the gate of
        their difference, which is the bias alone): the sensors are right and the model missed a
        transient; it is taken at once (recovered), not after ``gate_recovery_s``."""
        R = self.R
        for g, a, b in ((0, 4, _BIAS_X), (1, 6, _BIAS_Y), (2, 5, _BIAS_Z)):
            if (y[g] - y[a]) ** 2 > gate_1dof * (R[g, g] + R[a, a] - 2.0 * R[g, a] + P[b, b]):
                return False
        return True
