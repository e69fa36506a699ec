"""IMU sensor errors for the virtual bike: a datasheet-like table and a seeded noise model.

Model per output sample k (each axis independently, SI units, FRD):

    gyro_k  = gyro_ideal_k  + b_g,k + n_g,k     n_g ~ N(0, sigma_g^2), sigma_g = N_g sqrt(f_s)
    accel_k = accel_ideal_k + b_a   + n_a,k     n_a ~ N(0, sigma_a^2), sigma_a = N_a sqrt(f_s)
    b_g,k   = b_g,k-1 + w_k                     w ~ N(0, K_g^2 dt)  (rate random walk)

with N the noise densities, f_s the sensor's sample rate, K_g the gyro bias random walk and
the initial biases b_g,0, b_a drawn once, uniformly within the datasheet's tolerance. The
conversion sigma = density * sqrt(rate) is the usual discrete-time one for a white-noise
density (as in Kalibr's IMU noise model and PX4's simulated IMUs).

The flight controller's ATTITUDE (its own estimate) per ATTITUDE sample j, roll and pitch
each, and its body rates:

    angle_j = angle_ideal_j + w_j + n_j       n ~ N(0, sigma_att^2)
    w_j     = a w_j-1 + sqrt(1 - a^2) sigma_w v_j,   a = exp(-dt / tau_w), v ~ N(0, 1), w_0 ~ N(0, sigma_w^2)
    rate_j  = rate_ideal_j + m_j              m ~ N(0, sigma_rate^2)

(a first-order Gauss-Markov wander, stationary from the first sample, plus white noise).
The default figures and their sources are in :mod:`sttw_stack.core.sensor_noise` (the EKF's
default noise table reads the same numbers).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from sim_bridge.errors import SimConfigError
from sttw_stack.core import sensor_noise as sn


class ImuNoiseError(SimConfigError):
    """A refused IMU noise table entry; the message names the field."""


@dataclass(frozen=True)
class NoiseTable:
    """IMU error figures (SI units), set from a run configuration's table.

    Defaults: TDK InvenSense ICM-42688-P datasheet, DS-000347 revision 1.7 -- gyroscope rate
    noise density 0.0028 dps/sqrt(Hz) (2.8 mdps/sqrt(Hz)) and accelerometer noise density
    70 ug/sqrt(Hz) (its feature list, low-noise mode); board-level initial zero-rate output
    tolerance +-0.5 dps and initial zero-g output tolerance +-20 mg (its gyroscope and
    accelerometer specification tables, Tables 1 and 2). The
    datasheet gives no bias random walk and no output latency: the random walk defaults to
    0 (set it from an Allan-variance measurement) and the latency to 1 ms, an assumption for
    the sensor's filter delay plus the flight controller's scheduling. The ATTITUDE figures:
    :mod:`sttw_stack.core.sensor_noise` (an assumed wander of 0.2 deg over 10 s plus 0.05 deg white).

    Attributes:
        gyro_noise_density_rad_s_sqrt_hz: gyro white-noise density, rad/s/sqrt(Hz).
        accel_noise_density_m_s2_sqrt_hz: accelerometer white-noise density, m/s^2/sqrt(Hz).
        gyro_initial_bias_rad_s: bound of each gyro axis' initial bias (drawn uniformly in
            +-bound per seed), rad/s.
        accel_initial_bias_m_s2: the same for the accelerometer, m/s^2.
        gyro_bias_random_walk_rad_s2_sqrt_hz: gyro bias random walk K_g, rad/s^2/sqrt(Hz)
            (rad/s per sqrt(s)).
        sample_rate_hz: the sensor's sample rate f_s that sets the white-noise sigma, Hz.
        latency_ns: fixed delay from a sample's time to its frame leaving the flight
            controller, integer ns.
        attitude_wander_std_rad: std of ATTITUDE's slowly wandering roll and pitch error, rad
            (0: none).
        attitude_wander_time_s: its correlation time, s.
        attitude_white_std_rad: ATTITUDE's white roll and pitch noise per sample, rad.
        attitude_rate_std_rad_s: ATTITUDE's white body-rate noise per sample, rad/s.
    """

    gyro_noise_density_rad_s_sqrt_hz: float = sn.GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ
    accel_noise_density_m_s2_sqrt_hz: float = sn.ACCEL_NOISE_DENSITY_M_S2_SQRT_HZ
    gyro_initial_bias_rad_s: float = sn.GYRO_INITIAL_BIAS_RAD_S
    accel_initial_bias_m_s2: float = sn.ACCEL_INITIAL_BIAS_M_S2
    gyro_bias_random_walk_rad_s2_sqrt_hz: float = 0.0
    sample_rate_hz: float = sn.IMU_RATE_HZ
    latency_ns: int = 1_000_000
    attitude_wander_std_rad: float = sn.ATTITUDE_WANDER_STD_RAD
    attitude_wander_time_s: float = sn.ATTITUDE_WANDER_TIME_S
    attitude_white_std_rad: float = sn.ATTITUDE_WHITE_STD_RAD
    attitude_rate_std_rad_s: float = sn.ATTITUDE_RATE_STD_RAD_S

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "latency_ns":
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise ImuNoiseError(f"imu noise {f.name}: expected an integer >= 0 (ns), got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ImuNoiseError(f"imu noise {f.name}: expected a finite number, got {value!r}")
            positive = f.name in ("sample_rate_hz", "attitude_wander_time_s")
            if value < 0 or (positive and value <= 0):
                bound = "> 0" if positive else ">= 0"
                raise ImuNoiseError(f"imu noise {f.name}: expected a number {bound}, got {value!r}")

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any]) -> NoiseTable:
        """A table from a configuration mapping (e.g. a TOML table); unset fields keep the
        defaults, unknown keys are refused by name."""
        known = {f.name for f in fields(cls)}
        for key in table:
            if key not in known:
                raise ImuNoiseError(f"imu noise: unknown field {key!r} (known: {', '.join(sorted(known))})")
        return cls(**dict(table))

    @property
    def gyro_sigma_rad_s(self) -> float:
        """Per-sample gyro white-noise standard deviation, rad/s."""
        return self.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(self.sample_rate_hz)

    @property
    def accel_sigma_m_s2(self) -> float:
        """Per-sample accelerometer white-noise standard deviation, m/s^2."""
        return self.accel_noise_density_m_s2_sqrt_hz * math.sqrt(self.sample_rate_hz)


class ImuNoise:
    """The seeded error state of one IMU (biases) and the noise it adds to ideal samples.

    Everything random comes from ``numpy.random.default_rng(seed)`` (HIGHRES_IMU) and
    ``default_rng([seed, 1])`` (ATTITUDE, its own stream so that either stream's rate leaves
    the other's numbers alone): the same seed and the same calls give the same numbers.
    """

    def __init__(self, table: NoiseTable, seed: int) -> None:
        self.table = table
        self._rng = np.random.default_rng(seed)
        self.gyro_bias_rad_s = self._rng.uniform(-1.0, 1.0, 3) * table.gyro_initial_bias_rad_s
        self.accel_bias_m_s2 = self._rng.uniform(-1.0, 1.0, 3) * table.accel_initial_bias_m_s2
        self._sigma = np.array([table.gyro_sigma_rad_s] * 3 + [table.accel_sigma_m_s2] * 3)
        self._sigma_values = tuple(self._sigma.tolist())
        self._attitude_rng = np.random.default_rng([seed, 1])
        #: ATTITUDE's wandering roll and pitch error now (rad), stationary from the start
        self.attitude_wander_rad = self._attitude_rng.standard_normal(2) * table.attitude_wander_std_rad

    def step_gyro_bias(self, delta_rad_s: Any) -> None:
        """Add ``delta_rad_s`` (3 values, rad/s, FRD) to the gyro bias from now on."""
        delta = np.asarray(delta_rad_s, dtype=float).reshape(3)
        if not np.all(np.isfinite(delta)):
            raise ImuNoiseError(f"gyro bias step: expected 3 finite values (rad/s), got {delta_rad_s!r}")
        self.gyro_bias_rad_s = self.gyro_bias_rad_s + delta

    def apply(self, gyro_rad_s: Any, accel_m_s2: Any, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The measured (gyro, accel) of ideal ones, ``dt_s`` seconds after the previous sample.

        ``dt_s`` drives the bias random walk (0 for the first sample).
        """
        values = self.apply_values(gyro_rad_s, accel_m_s2, dt_s)
        return np.array(values[:3]), np.array(values[3:])

    def apply_values(self, gyro_rad_s: Any, accel_m_s2: Any, dt_s: float) -> tuple[float, ...]:
        """:meth:`apply` as six floats (gyro x, y, z rad/s, then accel x, y, z m/s^2), the same
        numbers bit for bit: measured = (ideal + bias) + white noise, each in float64, from
        the same draws. Python floats, because for 3-vectors numpy's call overhead is most of
        the cost and this runs at the IMU's rate (500 Hz).
        """
        walk = self.table.gyro_bias_random_walk_rad_s2_sqrt_hz
        if walk > 0.0 and dt_s > 0.0:
            self.gyro_bias_rad_s = self.gyro_bias_rad_s + self._rng.standard_normal(3) * (
                walk * math.sqrt(dt_s)
            )
        d = self._rng.standard_normal(6).tolist()
        s = self._sigma_values
        gx, gy, gz = (float(v) for v in gyro_rad_s)
        ax, ay, az = (float(v) for v in accel_m_s2)
        bgx, bgy, bgz = self.gyro_bias_rad_s.tolist()
        bax, bay, baz = self.accel_bias_m_s2.tolist()
        return (
            (gx + bgx) + d[0] * s[0],
            (gy + bgy) + d[1] * s[1],
            (gz + bgz) + d[2] * s[2],
            (ax + bax) + d[3] * s[3],
            (ay + bay) + d[4] * s[4],
            (az + baz) + d[5] * s[5],
        )

    def apply_attitude(
        self, roll_pitch_rad: Any, rates_rad_s: Any, dt_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """ATTITUDE's (roll, pitch) and (roll, pitch, yaw) body rates of ideal ones, ``dt_s`` seconds
        after its previous sample (0 for the first): the wander moves on, then white noise is added."""
        t = self.table
        draw = self._attitude_rng.standard_normal(7)
        if dt_s > 0.0 and t.attitude_wander_std_rad > 0.0:
            a = math.exp(-dt_s / t.attitude_wander_time_s)
            self.attitude_wander_rad = (
                a * self.attitude_wander_rad + math.sqrt(1.0 - a * a) * t.attitude_wander_std_rad * draw[:2]
            )
        angles = (
            np.asarray(roll_pitch_rad, dtype=float)
            + self.attitude_wander_rad
            + draw[2:4] * t.attitude_white_std_rad
        )
        rates = np.asarray(rates_rad_s, dtype=float) + draw[4:] * t.attitude_rate_std_rad_s
        return angles, rates
