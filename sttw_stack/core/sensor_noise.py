"""The sensors' noise figures, once: the virtual bike's sensor models and the EKF's default noise table read
them here.

SI units, per sample unless a name says density. Each figure is the default of a key a user
can change on either side (the bike: ``[io.imu]`` and ``[io]`` encoder keys; the EKF:
``[estimator]``): a robot's own figures go there, and both sides then disagree on purpose.

IMU (TDK InvenSense ICM-42688-P, datasheet DS-000347 rev 1.7; see
:class:`sim_bridge.bike.imu_noise.NoiseTable`): gyro rate noise density 2.8 mdps/sqrt(Hz), accel
noise density 70 ug/sqrt(Hz), initial biases within +-0.5 dps and +-20 mg, sampled at 500 Hz.

ATTITUDE (the flight controller's own attitude estimate). A real estimator's roll and pitch
are not white: the tilt is corrected slowly from the accelerometer, so its error wanders
(PX4's EKF2 maintainers call an attitude error "almost constant (really slow drift)",
PX4-Autopilot pull request 21791) with a few tenths of a degree in a run, plus the gyro's
white noise on top. Modelled as a first-order Gauss-Markov error (std
:data:`ATTITUDE_WANDER_STD_RAD`, correlation time :data:`ATTITUDE_WANDER_TIME_S`) plus
white noise (:data:`ATTITUDE_WHITE_STD_RAD`). The figures (0.2 deg, 10 s, 0.05 deg) are an
assumption within the 0.1-0.5 deg such estimators show, not a datasheet's: no primary
figure for PX4's tilt error in a drift was found; set them from a robot's own log
(ATTITUDE against a reference). ATTITUDE's body rates are the bias-corrected gyro: white,
with the gyro's per-sample std.

Encoders (ODrive 0.5.x incremental encoder, CUI AMT102-class, 8192 counts/rev after x4
decoding; the firmware's ``encoder.config.cpr`` default 2048 * 4, ``bandwidth`` 1000 rad/s).
The firmware's estimates come from a PLL run every current-loop tick (8 kHz):
``pos += dt vel; e = count - pos; pos += dt kp e; vel += dt ki e`` with ``kp = 2 bw``,
``ki = kp^2 / 4`` (critically damped). The count's quantisation error (uniform, variance
1/12 count^2, white at the loop rate while the rotor turns) passes through that loop into
both estimates: :func:`encoder_noise_covariance` solves the loop's discrete Lyapunov
equation for their joint covariance. Its correlation time (~1/bw = 1 ms) is far below the
10 ms between CAN encoder messages, so samples are independent draws.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

DEG = math.pi / 180.0
G0 = 9.80665  # standard gravity, m/s^2 (the datasheet's "g")

#: ICM-42688-P (module docstring).
GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ = 0.0028 * DEG
ACCEL_NOISE_DENSITY_M_S2_SQRT_HZ = 70e-6 * G0
GYRO_INITIAL_BIAS_RAD_S = 0.5 * DEG
ACCEL_INITIAL_BIAS_M_S2 = 20e-3 * G0
IMU_RATE_HZ = 500.0
#: Per-sample white-noise std at IMU_RATE_HZ.
GYRO_STD_RAD_S = GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ * math.sqrt(IMU_RATE_HZ)
ACCEL_STD_M_S2 = ACCEL_NOISE_DENSITY_M_S2_SQRT_HZ * math.sqrt(IMU_RATE_HZ)

#: ATTITUDE roll/pitch error (module docstring): Gauss-Markov wander plus white noise.
ATTITUDE_WANDER_STD_RAD = 0.2 * DEG
ATTITUDE_WANDER_TIME_S = 10.0
ATTITUDE_WHITE_STD_RAD = 0.05 * DEG
#: ATTITUDE's body rates (the bias-corrected gyro): white, the gyro's per-sample std.
ATTITUDE_RATE_STD_RAD_S = GYRO_STD_RAD_S

#: ODrive incremental encoder and its PLL (module docstring).
ENCODER_CPR = 8192
ENCODER_BANDWIDTH_RAD_S = 1000.0
ENCODER_LOOP_RATE_HZ = 8000.0
#: The robot's gear ratios (motor turns per joint turn) the EKF's default encoder noise assumes
#: (drivers.odrive.axis' default axes: steer 10, rear 5, front 1).
DEFAULT_GEAR_RATIOS = {"steer": 10.0, "rear": 5.0, "front": 1.0}


@lru_cache(maxsize=32)
def _pll_covariance(cpr: int, bandwidth_rad_s: float, loop_rate_hz: float) -> tuple[float, float, float]:
    dt = 1.0 / loop_rate_hz
    kp = 2.0 * bandwidth_rad_s
    ki = 0.25 * kp * kp
    # error e = [pos_est - pos, vel_est - vel] (turns, turns/s) at constant speed, per tick:
    # predict e_p += dt e_v; correct with the innovation n - e_p (n: the quantisation error)
    A = np.array([[1.0 - dt * kp, dt * (1.0 - dt * kp)], [-dt * ki, 1.0 - dt * dt * ki]])
    B = np.array([dt * kp, dt * ki])
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1.0:
        raise ValueError(f"encoder PLL: bandwidth {bandwidth_rad_s} rad/s is unstable at {loop_rate_hz} Hz")
    var_n = (1.0 / cpr) ** 2 / 12.0
    S = solve_discrete_lyapunov(A, np.outer(B, B) * var_n)  # Sigma = A Sigma A' + B B' var_n
    return float(S[0, 0]), float(S[0, 1]), float(S[1, 1])


def encoder_noise_covariance(
    cpr: int = ENCODER_CPR,
    bandwidth_rad_s: float = ENCODER_BANDWIDTH_RAD_S,
    loop_rate_hz: float = ENCODER_LOOP_RATE_HZ,
    gear_ratio: float = 1.0,
) -> np.ndarray:
    """The joint covariance (2x2) of an ODrive encoder's [position, velocity] estimate errors,
    in **joint** units (rad, rad/s) behind ``gear_ratio`` motor turns per joint turn.

    From the PLL's discrete Lyapunov equation (module docstring). Raises ValueError for a
    bandwidth the loop rate cannot run (|eigenvalue| >= 1).
    """
    if not (isinstance(cpr, int) and cpr > 0 and bandwidth_rad_s > 0 and loop_rate_hz > 0 and gear_ratio > 0):
        raise ValueError(
            f"encoder noise: expected cpr > 0 (integer), bandwidth, loop rate and gear ratio > 0, "
            f"got {cpr!r}, {bandwidth_rad_s!r}, {loop_rate_hz!r}, {gear_ratio!r}"
        )
    pp, pv, vv = _pll_covariance(cpr, float(bandwidth_rad_s), float(loop_rate_hz))
    scale = 2.0 * math.pi / gear_ratio  # motor turns -> joint rad
    return np.array([[pp, pv], [pv, vv]]) * scale**2


def encoder_std(
    axis: str, cpr: int = ENCODER_CPR, bandwidth_rad_s: float = ENCODER_BANDWIDTH_RAD_S
) -> tuple[float, float]:
    """(position std rad, velocity std rad/s) of the default robot's ``axis`` ("steer", "rear", "front")."""
    c = encoder_noise_covariance(cpr, bandwidth_rad_s, gear_ratio=DEFAULT_GEAR_RATIOS[axis])
    return math.sqrt(c[0, 0]), math.sqrt(c[1, 1])
