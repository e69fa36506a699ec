"""The extended Kalman filter (``[estimator] name = "ekf"``): the drift model, the gyro, the accelerometer, the encoders, ATTITUDE.

State, process and measurement models: :mod:`estimators.ekf.process_model` (the equations and
their tuning are in ``docs/ekf.md``). The filter is filterpy's
:class:`~filterpy.kalman.ExtendedKalmanFilter` with its (linear) predict replaced by the
project's drift model, discretised by the model's own RK4 on a fixed time grid of
``predict_step_s``: every measurement is fused at the grid point nearest its sample time,
in time order, the filter predicted to it step by step with the command applied since the
previous update.

Times: encoder messages carry only their receive time ``t_ns``; IMU and ATTITUDE samples
carry the flight controller's own clock, mapped onto the I/O clock by the smallest delay
seen so far (which removes receive jitter and batching) minus ``imu_latency_s`` (the
sensor's filter delay, which no receive time can reveal). A sample older than the filter's
time (it arrived late) is fused at the filter's time and counted as late.

Robustness (the PX4 EKF2 ideas):

- every sample is gated on its normalised innovation squared (NIS) against the chi-square
  quantile of ``gate_sigma`` standard deviations; a rejected sample changes nothing and is
  counted. A sensor rejected without a break for ``gate_recovery_s`` is taken to have
  changed (a gyro bias step, an encoder re-zeroed): the covariance of what it measures
  (the gyro's bias, or the state the sensor reads) is inflated by the innovation squared
  and the sample fused, so the filter follows instead of ignoring the sensor forever;
- non-finite values and gyro (accelerometer) readings beyond ``gyro_range_rad_s``
  (``accel_range_m_s2``) are refused before the
  gate (counted as invalid);
- a source (gyro, accel, attitude, steer, front, rear) with no accepted sample for ``timeout_s``
  makes the estimate invalid (the loop then sends the safe command);
- the covariance is updated in Joseph form (one compiled call per update:
  :class:`~estimators.ekf.process_model.UpdateModel`), symmetrised after every
  predict and update, and repaired (eigenvalues clipped) if it ever stops being positive
  definite; a non-finite state resets the filter, which re-initialises from the sensors.

The health record is :attr:`EkfEstimator.health` (per sensor: accepted, rejected, invalid,
recovered, late counts, the last and mean NIS), plus :attr:`EkfEstimator.resets`,
:attr:`EkfEstimator.covariance_repairs` and :attr:`EkfEstimator.friction_changes` (each also a
:class:`~sttw_stack.core.msgs.SourceHealth` record through :meth:`EkfEstimator.drain_messages`, which
the loop publishes; :meth:`EkfEstimator.health_summary` for a run's summary). The estimate
carries the 5x5 covariance of the paper's x, and the friction coefficient mu with its standard
deviation (a state: a random walk while the rear tyre slides, held otherwise, clipped to its
physical range; with
``friction_change_sigma`` set, a step of it is detected from the rates' innovations and mu jumps
to the window's estimate of it: :meth:`EkfEstimator._friction_changed`).

A gyro sample and an ATTITUDE sample of the same grid step are fused as one 6-D measurement
(the "imu pair"): their difference is the gyro bias, so a bias step trips one gate and its
recovery moves the bias, not the rates (docs/ekf.md).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from estimators.ekf.process_model import (
    ACCEL_BIAS,
    ATTITUDE_ERROR,
    BIAS,
    FRONT,
    MU,
    MU_BOUNDS,
    N_STATES,
    REAR,
    ROLL,
    ROLL_RATE,
    STEER,
    YAW_RATE,
    AccelModel,
    ProcessModel,
    UpdateModel,
    attitude_model,
    direct_model,
    gyro_model,
    imu_pair_model,
)
from sttw_stack.app.config import table_from_mapping
from sttw_stack.core import sensor_noise
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import (
    ESTIMATOR_SOURCE_PREFIX,
    FRICTION_CHANGE_DETAIL,
    AppliedCommand,
    AttitudeSample,
    AxisFeedback,
    ImuSample,
    PhaseState,
    SensorFrame,
    SourceHealth,
    StateEstimate,
)
from sttw_stack.core.params import VehicleParams

#: The sensors the filter fuses, by the names its health record and options use.
SENSORS: tuple[str, ...] = ("gyro", "accel", "attitude", "steer", "front", "rear")
#: The state each direct sensor reads (the gyro's reading is the kinematics of several).
_DIRECT_INDEX = {"steer": STEER, "front": FRONT, "rear": REAR}
#: What a sensor's lasting disagreement inflates (in its measurement's order): ATTITUDE's
#: roll and the rates it reads; the accelerometer's bias; a direct sensor, the state it reads.
#: The gyro and the gyro + ATTITUDE pair: see :func:`_recovery`.
_RECOVERY_STATES = {
    "attitude": (ROLL, ROLL_RATE, YAW_RATE),
    "accel": tuple(range(ACCEL_BIAS.start, ACCEL_BIAS.stop)),
}
_BIAS_X, _BIAS_Y, _BIAS_Z = range(BIAS.start, BIAS.stop)  # the gyro bias (FRD)
#: The full-run supervisor's phases (sttw_stack.control.full_run.supervisor) in which the rear tyre rolls by
#: design: mu is held there whatever the estimated slip (docs/ekf.md, "Rolling").
ROLLING_PHASES = frozenset({"upright", "exit", "braking", "stopped"})


def _recovery(sensor: str, y: np.ndarray) -> tuple[list[tuple[int, float]], np.ndarray | None]:
    """What a lasting disagreement ``y`` (innovation) of ``sensor`` inflates: [(state index, added
    variance)], and the variance added to this sample's R (None: nothing).

    A gyro that disagrees with the model for ``gate_recovery_s`` is most often right about
    the rates the model missed (a transient: the rear tyre gripping, the front wheel
    lifting), not a changed bias. Taking it as a bias (before this fix: the bias inflated by
    y^2) put up to 2 rad/s into the x bias and 0.1-0.2 rad/s into the y bias in the
    friction-mismatch transient; the y bias was seen only through the model (the pair did not
    use ATTITUDE's y rate then), so it stayed off by 0.03 rad/s, balanced by a 1.5 deg roll
    error and an equal ATTITUDE-error state, and mu_hat (which trades off with the roll) ended
    17 % high (docs/ekf.md, "Transients"). So:

    - gyro alone: its rates (x -> roll rate, z -> yaw rate); its y axis (the pitch rate the
      model does not carry, plus sin(phi) psidot) goes into this sample's R, not a state;
    - the pair [gyro (3), ATTITUDE (3), ATTITUDE's y rate]: ATTITUDE (bias-corrected) and the
      gyro differ by the bias alone, so each bias axis grows by (gyro - ATTITUDE)^2 (a real
      bias step) and ATTITUDE's roll and rates by its innovation squared (a model error).
    """
    if sensor == "gyro":
        return [(ROLL_RATE, y[0] ** 2), (YAW_RATE, y[2] ** 2)], np.array([0.0, y[1] ** 2, 0.0])
    if sensor == "imu_pair":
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
    indices = _RECOVERY_STATES.get(sensor) or (_DIRECT_INDEX[sensor],)
    return [(index, y[i] ** 2) for i, index in enumerate(indices)], None


#: The order of samples at the same grid time: ATTITUDE first, so the gyro uses its pitch;
#: the steer before the accelerometer, whose model moves the steer at the steer's measured rate.
_ORDER = {"attitude": 0, "steer": 1, "front": 2, "rear": 3, "gyro": 4, "accel": 5}
# How fast the device-clock offset may creep upwards (s per s): the two clocks drift apart
# by some ppm, and a minimum that could only fall would then lag the true offset forever.
_CLOCK_CREEP = 1e-4


@dataclass(frozen=True)
class EkfOptions:
    """``[estimator] name = "ekf"`` keys (SI units; noise densities are per sqrt(Hz), i.e.
    a variance of density^2 * h per step of h seconds).

    Filter:
        predict_step_s: the fixed step h of the process model (s); measurements are fused at
            the nearest multiple of it (1 ms: exact for the virtual bike's 1 kHz physics).
        timeout_s: a source with no accepted sample this long invalidates the estimate (s).
        gate_sigma: the innovation gate, in standard deviations (the chi-square quantile of
            the same tail probability for a 3-axis gyro sample).
        gate_recovery_s: a sensor rejected without a break this long is taken to have changed
            (module docstring); must be below ``timeout_s``.
        imu_latency_s: the IMU's delay from sampling to sending (s; the virtual bike's 1 ms).
        max_backlog_s: samples older than this before the frame's time are not fused (counted
            as skipped): a loop that fell behind (a long period on a loaded computer, the first
            period after arming with what arrived meanwhile) fuses the newest data and predicts
            over the rest, instead of fusing every old sample, which costs more than the time
            it spans and so makes the next period longer still. A frame of one period never
            has any (s; keep it above the control period; default ``timeout_s``).
        encoder_period_s: the motor controllers' encoder message period (s; ODrive
            encoder_msg_rate_ms = 10), which dates encoder samples read in a batch.
        rear_wheel_time_constant_s: tau_r of the rear wheel's first-order lag to its command (s).
        gyro_range_rad_s: gyro readings beyond this are refused as invalid (ICM-42688-P full
            scale, 2000 dps).
        accel_range_m_s2: accelerometer readings beyond this are refused (full scale, 16 g).
        imu_x_m, imu_height_m: the IMU's mount, ahead of the rear contact and above the ground
            with the robot upright (m); None: the I/O's figure (the virtual bike's frame COM)
            or, without one, the model's COM (a, h).
    Process noise densities (model error, the servos' imperfection):
        steer_rate_noise_rad_s_sqrt_hz: the steer servo's rate error against its command.
        roll_noise_rad_s_sqrt_hz: directly on the roll angle (its kinematics are exact: small).
        roll_accel_noise_rad_s2_sqrt_hz, yaw_accel_noise_rad_s2_sqrt_hz,
        front_wheel_accel_noise_rad_s2_sqrt_hz: the drift model's acceleration errors (the
            roll and yaw ones: right after a new command, see below).
        command_noise_hold_s, command_noise_time_s, command_noise_floor: the roll and yaw
            acceleration noise's variance is held ``hold`` after each new command, then decays
            as floor + (1 - floor) exp(-(t - hold) / time):
            the model's rate error comes from the servos' response to the command (the
            gyro's innovations: 0.03 rad/s per 2 ms in the first 5 ms of a 20 ms period,
            0.002-0.004 in its last 3 ms; docs/ekf.md, "The rates' process noise").
        rear_wheel_accel_noise_rad_s2_sqrt_hz: the rear servo's error against its lag model.
        gyro_bias_walk_rad_s2_sqrt_hz: the gyro bias' random walk.
        accel_bias_walk_m_s3_sqrt_hz: the accelerometer bias' random walk.
        friction_walk_per_sqrt_s: mu's random walk (1/sqrt(s)), only while the rear tyre slides.
        sliding_threshold_m_s: the rear slip speed above which the tyre counts as sliding
            (m/s): below it mu is held (no random walk, no update), as the data does not
            inform it.
        rolling_slip_m_s: v_eps of the rear tyre's law while it rolls (slip below
            ``sliding_threshold_m_s``, or a rolling phase), f = -mu N_r s / sqrt(|s|^2 + v_eps^2)
            (m/s): a stiff damper (the rolling constraint) below v_eps, so the filter runs through
            upright riding as well as the drift (docs/ekf.md, "Rolling"; estimators.ekf.process_model);
            while it slides, the drift model's Coulomb law exactly; 0: the Coulomb law always.
    Measurement noise (standard deviation per sample; defaults: the sensor table
    :mod:`sttw_stack.core.sensor_noise`, the virtual bike's own figures):
        gyro_std_rad_s: white noise per axis (ICM-42688-P: 2.8 mdps/sqrt(Hz) at 500 Hz).
        gyro_y_extra_std_rad_s: added on the y axis for the pitch rate the model does not carry.
        accel_std_m_s2: the accelerometer's white noise per axis (ICM-42688-P: 70 ug/sqrt(Hz)
            at 500 Hz).
        accel_model_std_m_s2: added per axis for the model's error in the specific force: the
            equivalent white std of an error correlated over 0.2-1 s (innovation std ~0.14
            m/s^2 x sqrt(100-200 samples), docs/ekf.md). On top, per sample, what the model's
            own accelerations would add to the quasi-steady prediction (large in a transient).
        accel_z_extra_std_m_s2: added on the z axis (the model has no tyre or frame
            compliance: the vertical specific force carries the contact's vibration).
        attitude_roll_std_rad: the flight controller's roll (ATTITUDE), its white noise.
        attitude_wander_std_rad, attitude_wander_time_s: its slowly wandering error (a
            Gauss-Markov state of the filter: std, rad, and correlation time, s).
        attitude_rate_std_rad_s: its bias-corrected body rates (ATTITUDE).
        steer_std_rad: the steer encoder's position (ODrive PLL on 8192 counts/rev, gear 10).
        front_wheel_speed_std_rad_s, rear_wheel_speed_std_rad_s: the wheel encoders' velocity
            estimates (the same PLL; gear 1 and 5).
    Initial uncertainty:
        initial_rate_std_rad_s: of roll and yaw rate before the first gyro sample (the rates
            start at 0 and the first gyro sample sets them).
        initial_gyro_bias_std_rad_s: of each gyro bias axis (the datasheet's +-0.5 dps).
        initial_accel_bias_std_m_s2: of each accelerometer bias axis (the std of a uniform
            +-20 mg, the datasheet's tolerance).
        initial_friction_coefficient: mu's prior (None: the model parameters' mu).
        initial_friction_std: its standard deviation.
    Friction change detection (docs/ekf.md, "Friction changes"; off by default):
        friction_change_sigma: the threshold on the friction score T, in T's standard deviations
            (0: no detection). T = sum(dmu) / sqrt(sum(v)) over the gyro's and the gyro + ATTITUDE
            pair's samples of the last ``friction_change_window_s`` while the rear tyre slides:
            dmu the mu update each sample's innovation asks for (gated or not), v its variance
            if mu were right. Beyond the threshold mu jumps by the window's own estimate of the
            change, P_mu sum(dmu) / sum(v), and its variance grows by that estimate's,
            P_mu^2 / sum(v); the detection goes into the health record.
        friction_change_window_s: the score's window (s).
        friction_change_holdoff_s: after a detection the score restarts only this long after it
            (s): the transient a step sets off, and the controller's answer to the new mu, are
            model errors of their own, not friction changes (scored, they swung mu 0.05-0.40).
        friction_change_max_std: a window whose estimate of the change is less certain than this
            (its std, P_mu / sqrt(sum(v))) does not count: the rear tyre's force then says little
            about mu (measured while a drift was lost: a jump to the 1.5 bound with std 1.45; a
            steady drift's window: 0.02).
        friction_change_quiet_nis, friction_change_quiet_s: a change counts only if the gyro's mean
            NIS over the ``quiet_s`` before the window is at most ``quiet_nis`` (0: no such test):
            a step from a steady drift (NIS 0.05 there), not the model error of a transient (1.8-37
            after the 0.30 -> 0.20 step, where it set off false detections: mu 0.22 -> 0.39).
    """

    predict_step_s: float = 0.001
    timeout_s: float = 0.1
    gate_sigma: float = 5.0
    gate_recovery_s: float = 0.05
    imu_latency_s: float = 0.001
    max_backlog_s: float = 0.1
    encoder_period_s: float = 0.01
    rear_wheel_time_constant_s: float = 0.05
    gyro_range_rad_s: float = math.radians(2000.0)
    accel_range_m_s2: float = 16.0 * sensor_noise.G0
    imu_x_m: float | None = None
    imu_height_m: float | None = None
    steer_rate_noise_rad_s_sqrt_hz: float = 0.02
    roll_noise_rad_s_sqrt_hz: float = 1.28e-3
    roll_accel_noise_rad_s2_sqrt_hz: float = 0.66
    yaw_accel_noise_rad_s2_sqrt_hz: float = 0.38
    command_noise_hold_s: float = 0.016
    command_noise_time_s: float = 0.001
    command_noise_floor: float = 0.02
    front_wheel_accel_noise_rad_s2_sqrt_hz: float = 0.5
    rear_wheel_accel_noise_rad_s2_sqrt_hz: float = 5.0
    gyro_bias_walk_rad_s2_sqrt_hz: float = 1e-4
    accel_bias_walk_m_s3_sqrt_hz: float = 1e-3
    friction_walk_per_sqrt_s: float = 0.01
    sliding_threshold_m_s: float = 0.05
    rolling_slip_m_s: float = 0.01
    gyro_std_rad_s: float = sensor_noise.GYRO_STD_RAD_S
    gyro_y_extra_std_rad_s: float = 0.02
    accel_std_m_s2: float = sensor_noise.ACCEL_STD_M_S2
    accel_model_std_m_s2: float = 2.0
    accel_z_extra_std_m_s2: float = 0.5
    attitude_roll_std_rad: float = sensor_noise.ATTITUDE_WHITE_STD_RAD
    attitude_wander_std_rad: float = sensor_noise.ATTITUDE_WANDER_STD_RAD
    attitude_wander_time_s: float = sensor_noise.ATTITUDE_WANDER_TIME_S
    attitude_rate_std_rad_s: float = sensor_noise.ATTITUDE_RATE_STD_RAD_S
    steer_std_rad: float = sensor_noise.encoder_std("steer")[0]
    front_wheel_speed_std_rad_s: float = sensor_noise.encoder_std("front")[1]
    rear_wheel_speed_std_rad_s: float = sensor_noise.encoder_std("rear")[1]
    initial_rate_std_rad_s: float = 3.0
    initial_gyro_bias_std_rad_s: float = math.radians(0.5)
    initial_accel_bias_std_m_s2: float = sensor_noise.ACCEL_INITIAL_BIAS_M_S2 / math.sqrt(3.0)
    initial_friction_coefficient: float | None = None
    initial_friction_std: float = 0.1
    friction_change_sigma: float = 0.0
    friction_change_window_s: float = 0.02
    friction_change_holdoff_s: float = 0.5
    friction_change_max_std: float = 0.05
    friction_change_quiet_nis: float = 0.5
    friction_change_quiet_s: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name in ("initial_friction_coefficient", "imu_x_m", "imu_height_m"):
                continue
            zero_means = {
                "rolling_slip_m_s": "0 (the Coulomb tyre) or a positive slip speed (m/s)",
                "friction_change_sigma": "0 (no friction change detection) or a positive threshold",
                "friction_change_quiet_nis": "0 (no quiet test) or a positive mean NIS",
            }
            if f.name in zero_means:  # 0 is a choice: the Coulomb tyre, no detection, no quiet test
                if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                    raise UserError(f"{f.name}: expected {zero_means[f.name]}, got {value!r}")
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise UserError(f"{f.name}: expected a positive number, got {value!r}")
        if self.gate_recovery_s >= self.timeout_s:
            raise UserError(
                f"gate_recovery_s: expected less than timeout_s ({self.timeout_s!r}), "
                f"got {self.gate_recovery_s!r}"
            )
        mu0 = self.initial_friction_coefficient
        if mu0 is not None and not MU_BOUNDS[0] <= mu0 <= MU_BOUNDS[1]:
            raise UserError(f"initial_friction_coefficient: expected within {MU_BOUNDS}, got {mu0!r}")
        if self.command_noise_floor > 1.0:
            raise UserError(
                f"command_noise_floor: expected at most 1 (a fraction), got {self.command_noise_floor!r}"
            )
        if self.friction_change_window_s > 1.0:
            raise UserError(
                f"friction_change_window_s: expected at most 1 s, got {self.friction_change_window_s!r}"
            )
        if self.predict_step_s > 0.02:
            raise UserError(
                f"predict_step_s: expected at most 0.02 s (one control period), got {self.predict_step_s!r}"
            )

    def process_noise(self) -> np.ndarray:
        """Q per step (N x N, diagonal; mu's entry applies only while the rear tyre slides): density^2 * h of each state (module docstring of ekf_model)."""
        d = (
            [
                self.steer_rate_noise_rad_s_sqrt_hz,
                self.roll_noise_rad_s_sqrt_hz,
                self.roll_accel_noise_rad_s2_sqrt_hz,
                self.yaw_accel_noise_rad_s2_sqrt_hz,
                self.front_wheel_accel_noise_rad_s2_sqrt_hz,
                self.rear_wheel_accel_noise_rad_s2_sqrt_hz,
            ]
            + [self.gyro_bias_walk_rad_s2_sqrt_hz] * 3
            + [self.friction_walk_per_sqrt_s]
            + [self.accel_bias_walk_m_s3_sqrt_hz] * 3
        )
        q = np.square(d) * self.predict_step_s
        # ATTITUDE's roll and pitch errors, stationary: (1 - a^2) sigma^2 per step, a = exp(-h / tau)
        a = math.exp(-self.predict_step_s / self.attitude_wander_time_s)
        q = np.append(q, [(1.0 - a * a) * self.attitude_wander_std_rad**2] * 2)
        return np.diag(q)

    def measurement_noise(self, sensor: str) -> np.ndarray:
        """R of ``sensor`` (one of :data:`SENSORS`)."""
        if sensor == "gyro":
            g = self.gyro_std_rad_s
            return np.diag([g**2, g**2 + self.gyro_y_extra_std_rad_s**2, g**2])
        if sensor == "attitude":
            return np.diag([self.attitude_roll_std_rad**2] + [self.attitude_rate_std_rad_s**2] * 2)
        if sensor == "accel":
            var = self.accel_std_m_s2**2 + self.accel_model_std_m_s2**2
            return np.diag([var, var, var + self.accel_z_extra_std_m_s2**2])
        std = {
            "steer": self.steer_std_rad,
            "front": self.front_wheel_speed_std_rad_s,
            "rear": self.rear_wheel_speed_std_rad_s,
        }[sensor]
        return np.array([[std**2]])


_RATE_MODELS = {"gyro": gyro_model, "attitude": attitude_model, "imu_pair": imu_pair_model}


def _paired(
    samples: list[tuple[int, int, str, np.ndarray, float]],
) -> list[tuple[int, int, str, np.ndarray, float]]:
    """``samples`` (sorted) with each ATTITUDE sample and a gyro sample of the same grid step
    merged into one "imu_pair" sample ([gyro, ATTITUDE], at ATTITUDE's place, its pitch).

    Fused one after the other, ATTITUDE pulled the rates to itself and the gyro sample of the
    same instant, disagreeing by a bias step, was rejected while the gyro samples between
    ATTITUDE samples were accepted: the step went into the rates, and the rejections never
    lasted long enough to count as a change. Fused together, the gate sees the disagreement.
    """
    gyro_at: dict[int, int] = {}
    for i, s in enumerate(samples):
        if s[2] == "gyro":
            gyro_at.setdefault(s[0], i)
    used: set[int] = set()
    out = []
    for i, s in enumerate(samples):
        if s[2] == "attitude" and gyro_at.get(s[0]) is not None and gyro_at[s[0]] not in used:
            j = gyro_at[s[0]]
            used.add(j)
            out.append((s[0], s[1], "imu_pair", np.concatenate([samples[j][3], s[3], [s[4][1]]]), s[4]))
        elif i not in used:
            out.append(s)
    return out  # (a pair's gyro sample comes after its ATTITUDE sample: it is skipped above)


#: The sensors whose innovations score a friction change: the rates. A mu error shows at once as a
#: yaw (and roll) acceleration the model does not have; the accelerometer's mu direction is ~0 (its
#: R is the equivalent-white 2.0 m/s^2 of a correlated model error) and the encoders' is the servo
#: models' error (docs/ekf.md, "Friction changes").
_FRICTION_SCORE_SENSORS = frozenset({"gyro", "imu_pair"})
#: The ``source`` of the EKF's health records (:class:`~sttw_stack.core.msgs.SourceHealth`).
HEALTH_SOURCE = ESTIMATOR_SOURCE_PREFIX + "ekf"


@dataclass(frozen=True)
class FrictionChange:
    """A friction change the EKF detected (:attr:`EkfEstimator.friction_changes`).

    Attributes:
        t_ns: the sample time of the detection (I/O clock, ns).
        mu_before, std_before: mu's estimate and standard deviation just before it.
        mu_after, std_after: after the jump (the window's estimate of the change, its variance added).
        score: the friction score T at the detection (negative: the data ask for a lower mu).
    """

    t_ns: int
    mu_before: float
    std_before: float
    mu_after: float
    std_after: float
    score: float

    def as_dict(self) -> dict:
        """For summaries: the time in s (I/O clock)."""
        return {
            "t_s": self.t_ns / 1e9,
            "mu_before": self.mu_before,
            "std_before": self.std_before,
            "mu_after": self.mu_after,
            "std_after": self.std_after,
            "score": self.score,
        }

    def describe(self) -> str:
        """One line for a person (the health record's detail)."""
        return (
            f"{FRICTION_CHANGE_DETAIL} at {self.t_ns / 1e9:.3f} s: mu {self.mu_before:.3f} -> {self.mu_after:.3f} "
            f"(std {self.std_before:.3f} -> {self.std_after:.3f}, score {self.score:+.1f})"
        )


@dataclass
class SensorHealth:
    """One sensor's record in :attr:`EkfEstimator.health` (counts since the last reset).

    Attributes:
        accepted: samples fused.
        rejected: samples refused by the innovation gate (the state was left unchanged).
        invalid: samples refused before the gate (non-finite, or out of the sensor's range).
        recovered: samples fused after a rejection streak of ``gate_recovery_s`` (covariance inflated).
        late: samples older than the filter's time, fused at the filter's time.
        skipped: samples more than ``max_backlog_s`` older than their frame, not fused (a loop
            that fell behind catches up on the newest data).
        last_nis: the NIS of the last sample that reached the gate (NaN before any).
        nis_sum, nis_count: for the mean NIS of accepted samples (about the measurement's
            dimension when the filter is tuned; see docs/ekf.md).
        last_accepted_ns: the sample time of the last fused sample (None before any).
    """

    accepted: int = 0
    rejected: int = 0
    invalid: int = 0
    recovered: int = 0
    late: int = 0
    skipped: int = 0
    last_nis: float = math.nan
    nis_sum: float = 0.0
    nis_count: int = 0
    last_accepted_ns: int | None = None
    rejected_since_ns: int | None = field(default=None, repr=False)

    @property
    def mean_nis(self) -> float:
        """Mean NIS of the fused samples (NaN before any)."""
        return self.nis_sum / self.nis_count if self.nis_count else math.nan


class _DriftEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the predict step of the drift model (filterpy's own is linear) and
    a lean update on a linearisation the caller already has.

    filterpy's ``update`` recomputes S (already formed for the gate), inverts it with scipy
    and copies z, x and P into its bookkeeping attributes: ~50 us a sample, measured, a third
    of the filter's cost. :meth:`innovate` does the same Joseph-form update in one compiled
    call (:class:`~estimators.ekf.process_model.UpdateModel`: S, the NIS for the gate, K, the
    posterior), :meth:`fuse` takes its posterior when the gate accepts.
    """

    def __init__(self, model: ProcessModel, Q: np.ndarray, updates: dict[int, UpdateModel]) -> None:
        super().__init__(dim_x=N_STATES, dim_z=1)
        self.model = model
        self.Q = Q
        self.x = np.zeros(N_STATES)
        self._updates = updates
        self._last: UpdateModel | None = None

    def predict(self, u: Any = None, steps: int = 1, since_command_s: float | None = None) -> None:
        """``steps`` steps of h with ``u = (steer_rate_rad_s, rear_cmd_rad_s or None)``: x = f(x, u), P = F P F' + Q
        (the rates' Q after ``since_command_s`` from the last new command: ProcessModel.predict)."""
        steer_rate, rear_cmd = u
        self.x, self.P = self.model.predict(self.x, self.P, steer_rate, rear_cmd, steps, since_command_s)

    def innovate(self, y: np.ndarray, H: np.ndarray, R: np.ndarray) -> float:
        """The NIS y' S^-1 y of innovation ``y`` (S = H P H' + R); the posterior x + K y,
        (I - K H) P (I - K H)' + K R K' (Joseph form, K = P H' S^-1, symmetrised) is kept for
        :meth:`fuse`. While the rear tyre does not slide, mu's row of K is zero (mu held: the
        Joseph form stays exact for any gain)."""
        self._last = self._updates[len(y)]
        return self._last(self.x, self.P, y, H, R, hold=None if self.model.sliding else MU)

    def fuse(self) -> None:
        """Take the posterior of the last :meth:`innovate` (mu clipped to MU_BOUNDS)."""
        self.x = self._last.z.copy()
        self.P = self._last.P.copy()
        self.x[MU] = min(max(self.x[MU], MU_BOUNDS[0]), MU_BOUNDS[1])


class EkfEstimator:
    """The EKF (module docstring); ``update`` returns None until steer, wheels, ATTITUDE and the gyro reported.

    Args:
        params: the vehicle parameters of the model (the controller's ``config.model_params``).
        options: the ``[estimator]`` keys (:class:`EkfOptions`).
        imu_mount_m: (ahead of the rear contact, above the ground) of the IMU as the I/O knows
            it (m), used where ``imu_x_m`` / ``imu_height_m`` are not set; None: the model's COM.
    """

    name = "ekf"

    def __init__(
        self,
        params: VehicleParams | None = None,
        options: EkfOptions | None = None,
        imu_mount_m: tuple[float, float] | None = None,
    ) -> None:
        from sttw_stack.app.config import CONTROLLER_MODELS
        from sttw_stack.core.params import DEFAULT_PARAMS

        self.params = params or DEFAULT_PARAMS.replace(**CONTROLLER_MODELS["extended"])
        self.options = options or EkfOptions()
        o = self.options
        self._h_ns = int(round(o.predict_step_s * 1e9))
        self._timeout_ns = int(round(o.timeout_s * 1e9))
        self._backlog_ns = int(round(o.max_backlog_s * 1e9))
        self._recovery_ns = int(round(o.gate_recovery_s * 1e9))
        self._latency_ns = int(round(o.imu_latency_s * 1e9))
        self._encoder_ns = int(round(o.encoder_period_s * 1e9))
        self._Q = o.process_noise()
        self._model = ProcessModel(
            self.params,
            self._h_ns / 1e9,
            o.rear_wheel_time_constant_s,
            np.diag(self._Q),
            o.sliding_threshold_m_s,
            o.attitude_wander_time_s,
            (o.command_noise_hold_s, o.command_noise_time_s, o.command_noise_floor),
            o.rolling_slip_m_s,
        )
        mount = imu_mount_m or (self.params.com_to_rear_contact_m, self.params.com_height_m)
        #: the IMU's mount the accelerometer model uses (m ahead of the rear contact, m above the ground)
        self.imu_mount_m = (
            mount[0] if o.imu_x_m is None else o.imu_x_m,
            mount[1] if o.imu_height_m is None else o.imu_height_m,
        )
        self._accel = AccelModel(self.params, *self.imu_mount_m)
        self._R = {s: o.measurement_noise(s) for s in SENSORS}
        # [gyro (3), ATTITUDE (3), ATTITUDE's body y rate]: the two y rates share the model's
        # missing pitch rate (gyro_y_extra_std_rad_s), so it is their covariance too
        self._R["imu_pair"] = np.zeros((7, 7))
        self._R["imu_pair"][:3, :3], self._R["imu_pair"][3:6, 3:6] = self._R["gyro"], self._R["attitude"]
        self._R["imu_pair"][6, 6] = o.attitude_rate_std_rad_s**2 + o.gyro_y_extra_std_rad_s**2
        self._R["imu_pair"][1, 6] = self._R["imu_pair"][6, 1] = o.gyro_y_extra_std_rad_s**2
        p_tail = chi2.sf(o.gate_sigma**2, 1)
        self._gate = {dof: float(chi2.isf(p_tail, dof)) for dof in (1, 3, 7)}
        # one compiled update per measurement size (encoders 1; gyro, accel, ATTITUDE 3; the pair 7)
        self._updates = {dof: UpdateModel(dof) for dof in self._gate}
        self.resets = 0
        self.reset()

    @classmethod
    def from_config(cls, config: Any, io: Any = None) -> EkfEstimator:
        """``[estimator] name = "ekf"`` with the :class:`EkfOptions` keys; the model is ``config.model_params``;
        the IMU's mount, where the keys leave it open, is ``io.imu_mount_m`` if the I/O has one."""
        return cls(
            config.model_params,
            table_from_mapping(EkfOptions, config.estimator_options, "estimator"),
            imu_mount_m=getattr(io, "imu_mount_m", None),
        )

    def reset(self) -> None:
        """Forget everything (the filter re-initialises from the next samples); counters restart."""
        self.ekf: _DriftEKF | None = None
        self._k: int | None = None  # the filter's time, in grid steps
        self._pitch = 0.0
        self._body_y_rate = 0.0  # ATTITUDE's last body y rate (its pitchspeed: the pitch rate is in it)
        self._steer_rate: float | None = None  # the steer encoder's last rate (the steer's model input)
        self._command_ns: int | None = None  # when the applied command was applied (I/O clock)
        self._latest: dict[str, tuple[int, np.ndarray]] = {}  # before initialisation
        self._offsets: dict[tuple[str, int], tuple[int, int]] = {}  # device clock -> (offset, at t_ns)
        self.health: dict[str, SensorHealth] = {s: SensorHealth() for s in SENSORS}
        self.covariance_repairs = 0
        #: the friction changes detected since the last reset, oldest first
        self.friction_changes: list[FrictionChange] = []
        self._score_window: deque[tuple[int, float, float]] = deque()  # (t_ns, dmu, v) of the score's samples
        self._gyro_nis: deque[tuple[int, float]] = (
            deque()
        )  # (t_ns, NIS) of the gyro's samples, for the quiet test
        self._messages: list[SourceHealth] = []  # health records not yet taken (drain_messages)
        self._model.reset()  # the tyre's sliding flag too: nothing from before the reset (a replay starts here)
        self.observe(None)

    def observe(self, msg: Any) -> None:
        """A message of the controller's (the loop hands over every one it publishes; None: forget).

        The full-run supervisor's :class:`~sttw_stack.core.msgs.PhaseState`: in a phase where the rear
        tyre rolls by design (:data:`ROLLING_PHASES`) mu is held whatever the estimated slip, so
        a slip transient (the launch, the pre-entry turn's start) cannot move it; in ``entry``
        and ``drift`` the slip decides (``sliding_threshold_m_s``). Other messages are ignored.
        """
        if msg is None or isinstance(msg, PhaseState):
            hold = msg is not None and msg.phase in ROLLING_PHASES
            self._model.hold_mu = hold
            if hold:
                self._model.sliding = False

    # -- samples out of a frame -------------------------------------------------------------

    def _device_time(self, msg: ImuSample | AttitudeSample) -> int:
        """The sample time of ``msg`` on the I/O clock (module docstring)."""
        key = (type(msg).__name__, msg.device_id)
        observed = msg.t_ns - msg.sample_time_ns
        previous = self._offsets.get(key)
        if previous is None:
            offset = observed
        else:
            crept = previous[0] + int((msg.t_ns - previous[1]) * _CLOCK_CREEP)
            offset = min(crept, observed)
        self._offsets[key] = (offset, msg.t_ns)
        return msg.sample_time_ns + offset - self._latency_ns

    def _encoder_times(self, frame: SensorFrame) -> dict[int, int]:
        """The sample time of each encoder message (by ``id``): its receive time, but at least one
        encoder period before the same axis' next sample in the frame.

        Encoder frames carry no sample time. A bus read late (the lock-step virtual bike hands
        over a period's frames at its end) stamps several samples of an axis with one receive
        time, oldest first; the node sends them one ``encoder_period_s`` apart.
        """
        times: dict[int, int] = {}
        following: dict[str, int] = {}
        for msg in reversed(frame.messages):
            if isinstance(msg, AxisFeedback):
                t_ns = (
                    msg.t_ns
                    if msg.axis not in following
                    else min(msg.t_ns, following[msg.axis] - self._encoder_ns)
                )
                times[id(msg)] = following[msg.axis] = t_ns
        return times

    def _samples(self, frame: SensorFrame) -> list[tuple[int, int, str, np.ndarray, float]]:
        """The frame's usable samples as (grid step, order, sensor, value, extra), sorted by time;
        extra: (pitch, body y rate) of an ATTITUDE sample, the steer rate of a steer sample."""
        out = []
        encoder_times = self._encoder_times(frame)
        o = self.options
        for msg in frame.messages:
            if isinstance(msg, ImuSample):
                t_ns = self._device_time(msg)
                gyro = np.array([msg.gyro_x_rad_s, msg.gyro_y_rad_s, msg.gyro_z_rad_s], dtype=float)
                accel = np.array([msg.accel_x_m_s2, msg.accel_y_m_s2, msg.accel_z_m_s2], dtype=float)
                candidates = [
                    (
                        "gyro",
                        t_ns,
                        gyro,
                        math.nan,
                        bool(np.all(np.isfinite(gyro))) and float(np.max(np.abs(gyro))) <= o.gyro_range_rad_s,
                    ),
                    (
                        "accel",
                        t_ns,
                        accel,
                        math.nan,
                        bool(np.all(np.isfinite(accel)))
                        and float(np.max(np.abs(accel))) <= o.accel_range_m_s2,
                    ),
                ]
            elif isinstance(msg, AttitudeSample):
                value = np.array([msg.roll_rad, msg.roll_rate_rad_s, msg.yaw_rate_rad_s], dtype=float)
                pitch = float(msg.pitch_rad)
                y_rate = float(msg.pitch_rate_rad_s)
                ok = bool(np.all(np.isfinite(value))) and math.isfinite(pitch) and abs(msg.roll_rad) < math.pi
                candidates = [
                    (
                        "attitude",
                        self._device_time(msg),
                        value,
                        (pitch, y_rate if math.isfinite(y_rate) else 0.0),
                        ok,
                    )
                ]
            elif isinstance(msg, AxisFeedback) and msg.axis in _DIRECT_INDEX:
                reading = msg.position_rad if msg.axis == "steer" else msg.velocity_rad_s
                rate = float(msg.velocity_rad_s)
                candidates = [
                    (
                        msg.axis,
                        encoder_times[id(msg)],
                        np.array([reading], dtype=float),
                        rate,
                        math.isfinite(reading) and math.isfinite(rate),
                    )
                ]
            else:
                continue
            for sensor, t_ns, value, extra, ok in candidates:
                if not ok:
                    self.health[sensor].invalid += 1
                    continue
                out.append((int(round(t_ns / self._h_ns)), _ORDER[sensor], sensor, value, extra))
        out.sort(key=lambda s: (s[0], s[1]))
        return _paired(out)

    # -- the filter -------------------------------------------------------------------------

    def _initialise(self, k: int) -> None:
        """Start the filter at grid step ``k`` from the latest steer, roll and wheel samples (rates 0, bias 0)."""
        o = self.options
        x = np.zeros(N_STATES)
        for sensor, index in _DIRECT_INDEX.items():
            x[index] = self._latest[sensor][1][0]
        x[ROLL] = self._latest["attitude"][1][0]
        mu0 = o.initial_friction_coefficient
        x[MU] = self.params.friction_coefficient if mu0 is None else mu0
        wander = o.attitude_wander_std_rad
        std = np.array(
            [
                o.steer_std_rad,
                math.hypot(o.attitude_roll_std_rad, wander),
                o.initial_rate_std_rad_s,
                o.initial_rate_std_rad_s,
                o.front_wheel_speed_std_rad_s,
                o.rear_wheel_speed_std_rad_s,
            ]
            + [o.initial_gyro_bias_std_rad_s] * 3
            + [o.initial_friction_std]
            + [o.initial_accel_bias_std_m_s2] * 3
            + [wander, wander]
        )
        self.ekf = _DriftEKF(self._model, self._Q, self._updates)
        self.ekf.x = x
        self.ekf.P = np.diag(std**2)
        # roll starts at ATTITUDE's roll, off by its error: the two errors are correlated
        self.ekf.P[ROLL, ATTITUDE_ERROR] = self.ekf.P[ATTITUDE_ERROR, ROLL] = -(wander**2)
        self._k = k
        for sensor, (t_ns, _) in self._latest.items():
            self.health[sensor].last_accepted_ns = t_ns

    def _since_command_s(self) -> float | None:
        """From the applied command's time to the filter's time (s; None before any command)."""
        return None if self._command_ns is None else (self._k * self._h_ns - self._command_ns) / 1e9

    def _predict_to(self, k: int, command: tuple[float, float | None]) -> None:
        if k > self._k:
            self.ekf.predict(command, k - self._k, self._since_command_s())
            self._k = k

    def _measure(self, sensor: str) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
        if sensor in _RATE_MODELS:
            pitch, model = self._pitch, _RATE_MODELS[sensor]
            return lambda z: model(z, pitch)
        if sensor == "accel":
            steer_rate, pitch, model = self._steer_rate, self._pitch, self._accel
            return lambda z: model(z, steer_rate, pitch)
        index = _DIRECT_INDEX[sensor]
        return lambda z: direct_model(z, index)

    def _fuse(self, sensor: str, value: np.ndarray, t_ns: int) -> None:
        """Gate and fuse one sample at the filter's current time (module docstring)."""
        ekf, R = self.ekf, self._R[sensor]
        health = self.health["attitude" if sensor == "imu_pair" else sensor]
        gyro = self.health["gyro"] if sensor == "imu_pair" else None  # also counts the pair's gyro sample
        h, H = self._measure(sensor)(ekf.x)
        if sensor == "accel":
            # state-dependent: what the quasi-steady model leaves out (the model's own
            # accelerations, large in a transient) counts as noise, so a transient's specific
            # force does not pull the roll (docs/ekf.md, Accelerometer)
            R = R + np.diag(self._accel.omitted_m_s2**2)
        elif sensor in ("gyro", "imu_pair"):
            # state-dependent too: the gyro's y axis reads the pitch rate, which the model does
            # not carry (0, with gyro_y_extra_std_rad_s for a steady drift's). ATTITUDE's body y
            # rate (bias-corrected) minus the model's sin(phi) psidot is the pitch rate of its last
            # sample: counted as noise on y, so a transient's pitching (the front wheel lifting,
            # +-0.3 rad/s) does not go into the y bias and, through it, into roll, e_att and mu
            # (docs/ekf.md, "Transients").
            x = ekf.x
            pitch_rate2 = (self._body_y_rate - math.sin(x[ROLL]) * x[YAW_RATE]) ** 2
            R = R.copy()
            R[1, 1] += pitch_rate2
            if sensor == "imu_pair":  # ATTITUDE's y rate reads the same pitch rate
                R[6, 6] += pitch_rate2
                R[1, 6] += pitch_rate2
                R[6, 1] += pitch_rate2
        y = value - h
        nis = ekf.innovate(y, H, R)
        if sensor == "gyro" and self.options.friction_change_sigma:
            self._note_gyro_nis(t_ns, nis)
        if sensor in _FRICTION_SCORE_SENSORS and self._friction_changed(t_ns):
            nis = ekf.innovate(y, H, R)  # mu moved: this sample's update from the new prior
        health.last_nis = nis
        if nis > self._gate[len(y)]:
            if health.rejected_since_ns is None:
                health.rejected_since_ns = t_ns
            if t_ns - health.rejected_since_ns < self._recovery_ns and not self._model_missed(sensor, y):
                health.rejected += 1
                if gyro is not None:
                    gyro.rejected += 1
                return
            # A sensor that disagrees this long has changed, or the model has: make room for
            # the change it shows, in the states that explain it (_recovery).
            states, extra_r = _recovery(sensor, y)
            for index, var in states:
                ekf.P[index, index] += var
            if extra_r is not None:
                R = R + np.diag(extra_r)
            ekf.innovate(y, H, R)
            health.recovered += 1
            if gyro is not None:
                gyro.recovered += 1
        health.rejected_since_ns = None
        ekf.fuse()
        health.accepted += 1
        health.nis_sum += nis
        health.nis_count += 1
        health.last_accepted_ns = t_ns
        if gyro is not None:
            gyro.accepted += 1
            gyro.last_accepted_ns = t_ns

    def _friction_changed(self, t_ns: int) -> bool:
        """Score the last innovation's mu direction; on a detected change move mu and its variance (True).

        The last :meth:`_DriftEKF.innovate` (gated or not) asks mu to move by dmu = (K y)_mu; if
        mu were right, dmu would be zero-mean with variance v = (K S K')_mu,mu = P_mu - P+_mu, and
        the sum over independent innovations has variance sum(v). So T = sum(dmu) / sqrt(sum(v))
        over ``friction_change_window_s`` is ~N(0, 1) (narrower: the filter is conservative on the
        rates); a mu step biases every sample the same way (docs/ekf.md, "Friction changes").
        While the tyre does not slide mu's gain row is zero (v = 0): nothing is scored.
        """
        o, ekf = self.options, self.ekf
        if not o.friction_change_sigma:
            return False
        post = ekf._last
        v = float(ekf.P[MU, MU] - post.P[MU, MU])
        if not v > 0.0:
            return False
        changes = self.friction_changes
        if changes and t_ns - changes[-1].t_ns < o.friction_change_holdoff_s * 1e9:
            return False
        window = self._score_window
        window.append((t_ns, float(post.z[MU] - ekf.x[MU]), v))
        start = t_ns - int(o.friction_change_window_s * 1e9)
        while window[0][0] <= start:
            window.popleft()
        sum_dmu, sum_v = sum(w[1] for w in window), sum(w[2] for w in window)
        score = sum_dmu / math.sqrt(sum_v)
        var = float(ekf.P[MU, MU])
        if abs(score) < o.friction_change_sigma or var / math.sqrt(sum_v) > o.friction_change_max_std:
            return False
        # quiet before the window: a step from a steady drift, not a transient's model error (the
        # rates' NIS: 0.05 in a steady drift, 1.8-37 in the transient after a step)
        before = [n for t, n in self._gyro_nis if t <= start]
        if o.friction_change_quiet_nis and (
            not before or sum(before) / len(before) > o.friction_change_quiet_nis
        ):
            return False
        # The window's own estimate of the change: each sample's dmu has mean (v / P_mu) e for a mu
        # error e (the regression of the state's error on mu's, P[:, mu] / P_mu), so the least-squares
        # e is P_mu sum(dmu) / sum(v), with variance P_mu^2 / sum(v) (T is their ratio). Measured on
        # the 0.30 -> 0.20 step: -0.106 at 20 ms, mu 0.303 -> 0.197, std 0.022 (docs/ekf.md).
        mu = float(ekf.x[MU])
        ekf.x[MU] = min(max(mu + var * sum_dmu / sum_v, MU_BOUNDS[0]), MU_BOUNDS[1])
        ekf.P[MU, MU] += var**2 / sum_v  # a larger diagonal: P stays positive definite
        window.clear()
        change = FrictionChange(t_ns, mu, math.sqrt(var), float(ekf.x[MU]), math.sqrt(ekf.P[MU, MU]), score)
        changes.append(change)
        self._messages.append(SourceHealth(t_ns, HEALTH_SOURCE, True, detail=change.describe()))
        return True

    def _note_gyro_nis(self, t_ns: int, nis: float) -> None:
        """Keep the gyro's NIS over the friction score's window and the quiet span before it."""
        o, kept = self.options, self._gyro_nis
        kept.append((t_ns, nis))
        oldest = t_ns - int((o.friction_change_window_s + o.friction_change_quiet_s) * 1e9)
        while kept[0][0] <= oldest:
            kept.popleft()

    def drain_messages(self) -> list[SourceHealth]:
        """The health records since the last call (the loop publishes them): one per detected friction
        change ("friction change detected at t s: mu a -> b")."""
        out, self._messages = self._messages, []
        return out

    def health_summary(self) -> dict:
        """The health record for a run's summary: per sensor its counts and mean NIS, the filter's
        resets and covariance repairs, and the friction changes detected (:meth:`FrictionChange.as_dict`)."""
        return {
            "sensors": {
                name: {
                    "accepted": h.accepted,
                    "rejected": h.rejected,
                    "invalid": h.invalid,
                    "recovered": h.recovered,
                    "late": h.late,
                    "skipped": h.skipped,
                    "mean_nis": None if math.isnan(h.mean_nis) else h.mean_nis,
                }
                for name, h in self.health.items()
            },
            "resets": self.resets,
            "covariance_repairs": self.covariance_repairs,
            "friction_changes": [c.as_dict() for c in self.friction_changes],
        }

    def _model_missed(self, sensor: str, y: np.ndarray) -> bool:
        """A rejected gyro + ATTITUDE pair whose two halves agree with each other (x and z rates
        within the gate of their difference, which is the bias alone): the sensors are right and
        the model missed a transient; it is taken at once (recovered), not after ``gate_recovery_s``."""
        if sensor != "imu_pair":
            return False
        P, R = self.ekf.P, self._R["imu_pair"]
        for g, a, b in ((0, 4, _BIAS_X), (1, 6, _BIAS_Y), (2, 5, _BIAS_Z)):
            if (y[g] - y[a]) ** 2 > self._gate[1] * (R[g, g] + R[a, a] - 2.0 * R[g, a] + P[b, b]):
                return False
        return True

    def _repair(self) -> None:
        """Keep P symmetric positive definite; reset the filter if its state stopped being finite."""
        ekf = self.ekf
        if not (np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))):
            self.resets += 1
            self.ekf, self._k, self._latest = None, None, {}
            return
        try:
            np.linalg.cholesky(ekf.P)
        except np.linalg.LinAlgError:
            w, v = np.linalg.eigh(ekf.P)
            ekf.P = (v * np.maximum(w, 1e-12)) @ v.T
            self.covariance_repairs += 1

    def update(self, frame: SensorFrame, applied: AppliedCommand | None = None) -> StateEstimate | None:
        """Fuse ``frame``'s samples in time order, the model driven by ``applied`` (held since the
        previous update); the estimate is the filter predicted to ``frame.t_ns`` (None before it started)."""
        rear_cmd = None if applied is None else float(applied.rear_wheel_rad_s)
        # when the command the model runs on was applied: the rates' process noise decays from it
        self._command_ns = None if applied is None else int(applied.t_ns)
        if self._steer_rate is None:
            self._steer_rate = 0.0 if applied is None else float(applied.steer_rate_rad_s)
        oldest_k = int(round((frame.t_ns - self._backlog_ns) / self._h_ns))
        for k, _, sensor, value, extra in self._samples(frame):
            if k < oldest_k:
                self.health["attitude" if sensor == "imu_pair" else sensor].skipped += 1
                continue
            t_ns = k * self._h_ns
            if self.ekf is not None:
                self._predict_to(k, (self._steer_rate, rear_cmd))
            if sensor in ("attitude", "imu_pair"):
                self._pitch, self._body_y_rate = extra
            elif sensor == "steer":
                self._steer_rate = extra  # the steer moves at its measured rate from here on
            if self.ekf is None:
                if sensor == "imu_pair":
                    self._latest["gyro"], self._latest["attitude"] = (t_ns, value[:3]), (t_ns, value[3:6])
                else:
                    self._latest[sensor] = (t_ns, value)
                if sensor not in ("gyro", "accel", "imu_pair") or len(self._latest) < len(SENSORS):
                    continue
                self._initialise(k)
            if k < self._k:
                self.health["attitude" if sensor == "imu_pair" else sensor].late += 1
            self._fuse(sensor, value, max(t_ns, self._k * self._h_ns))
        if self.ekf is None:
            return None
        self._repair()
        if self.ekf is None:
            return None
        return self._estimate(frame.t_ns, (self._steer_rate, rear_cmd))

    def _estimate(self, now_ns: int, command: tuple[float, float | None]) -> StateEstimate:
        """The filter predicted to ``now_ns`` (a copy: the filter itself stays at its last sample)."""
        k_now = max(self._k, int(round(now_ns / self._h_ns)))
        x, P = self.ekf.x, self.ekf.P
        if k_now > self._k:
            x, P = self._model.predict(
                x, P, *command, steps=k_now - self._k, since_command_s=self._since_command_s()
            )
        t_ns = k_now * self._h_ns
        fresh = all(
            h.last_accepted_ns is not None and t_ns - h.last_accepted_ns <= self._timeout_ns
            for h in self.health.values()
        )
        finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(P)) and np.all(np.diag(P) > 0))
        return StateEstimate.from_x(
            t_ns,
            x[:5],
            rear_wheel_rad_s=float(x[REAR]),
            valid=fresh and finite,
            covariance=tuple(float(v) for v in P[:5, :5].ravel()),
            friction_coefficient=float(x[MU]),
            friction_std=float(math.sqrt(P[MU, MU])),
        )

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """The filter's gyro bias estimate (3,), FRD rad/s (NaN before it started)."""
        return np.full(3, math.nan) if self.ekf is None else self.ekf.x[BIAS].copy()

    @property
    def state_std(self) -> np.ndarray:
        """The filter's standard deviations (N,) in :data:`~estimators.ekf.process_model.EKF_STATE_NAMES` order."""
        return np.full(N_STATES, math.nan) if self.ekf is None else np.sqrt(np.diag(self.ekf.P))
