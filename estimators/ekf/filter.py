"""The extended Kalman filter (``[estimator] name = "ekf"``): the drift model, the gyro, the
accelerometer, the encoders, ATTITUDE.

Layout (as PX4's EKF2 keeps its aid sources): this module is the filter core (the options, the
samples' times, the generic gated update with its health records, the estimate);
:mod:`estimators.ekf.core` the EKF itself (:class:`~estimators.ekf.core.DriftEKF`) and the
health record; :mod:`estimators.ekf.process_model` the state, process and measurement models
(the equations and their tuning are in ``docs/ekf.md``); :mod:`estimators.ekf.aid_sources` one
module per measurement source, each with its options, message type, measurement function and
Jacobian, noise and recovery; :mod:`estimators.ekf.friction_change` the friction change
detection. The filter holds a list of sources and hands each message to the sources of its type.

The filter is filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter` with its (linear)
predict replaced by the project's drift model, discretised by the model's own RK4 on a fixed
time grid of ``predict_step_s``: every measurement is fused at the grid point nearest its
sample time, in time order (at one grid point: by :attr:`AidSource.order
<estimators.ekf.aid_sources.base.AidSource.order>`), the filter predicted to it step by step
with the command applied since the previous update.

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
  (each source's :meth:`~estimators.ekf.aid_sources.base.AidSource.recovery`) is inflated by
  the innovation squared and the sample fused, so the filter follows instead of ignoring the
  sensor forever;
- non-finite values and gyro (accelerometer) readings beyond ``gyro_range_rad_s``
  (``accel_range_m_s2``) are refused before the gate (counted as invalid);
- a source (gyro, accel, attitude, steer, front, rear) with no accepted sample for ``timeout_s``
  makes the estimate invalid (the loop then sends the safe command);
- the covariance is updated in Joseph form (one compiled call per update:
  :class:`~estimators.ekf.process_model.UpdateModel`, or a source's whole update with its
  measurement, :class:`~estimators.ekf.process_model.SourceUpdate`), symmetrised after every
  predict and update, and repaired (eigenvalues clipped) if it ever stops being positive
  definite; a non-finite state resets the filter, which re-initialises from the sensors.

The health record is :attr:`EkfEstimator.health` (per sensor: accepted, rejected, invalid,
recovered, late counts, the last and mean NIS), plus :attr:`EkfEstimator.resets`,
:attr:`EkfEstimator.covariance_repairs` and :attr:`EkfEstimator.friction_changes` (each also a
:class:`~sttw_stack.core.msgs.SourceHealth` record through :meth:`EkfEstimator.drain_messages`, which
the loop publishes; :meth:`EkfEstimator.health_summary` for a run's summary). The estimate
carries the 5x5 covariance of the paper's x, and the friction coefficient mu with its standard
deviation (a state: a random walk while the rear tyre slides, held otherwise and wherever the
controller says the rear tyre rolls by design (:meth:`EkfEstimator.observe`), clipped to its
physical range; with ``friction_change_sigma`` set, a step of it is detected from the rates'
innovations and mu jumps to the window's estimate of it: :mod:`estimators.ekf.friction_change`).

A gyro sample and an ATTITUDE sample of the same grid step are fused as one 7-D measurement
(the "imu pair", :mod:`estimators.ekf.aid_sources.imu_pair`): their difference is the gyro
bias, so a bias step trips one gate and its recovery moves the bias, not the rates (docs/ekf.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from operator import itemgetter
from typing import Any

import numpy as np
from scipy.linalg.lapack import dpotrf as potrf
from scipy.stats import chi2

from estimators.ekf.aid_sources.accel import AccelOptions, AccelSource
from estimators.ekf.aid_sources.attitude import AttitudeOptions, AttitudeSource
from estimators.ekf.aid_sources.base import AidSource, Context
from estimators.ekf.aid_sources.encoders import EncoderOptions, encoder_sources, encoder_times
from estimators.ekf.aid_sources.gyro import GyroOptions, GyroSource
from estimators.ekf.aid_sources.imu_pair import ImuPairSource, Sample
from estimators.ekf.core import DriftEKF, SensorHealth
from estimators.ekf.friction_change import FrictionChange, FrictionChangeDetector, FrictionChangeOptions
from estimators.ekf.process_model import BIAS, MU, MU_BOUNDS, N_STATES, REAR, ProcessModel, UpdateModel
from estimators.imu_vote import ImuVoteOptions, ImuVoter
from sttw_stack.core.config import check_positive, table_from_mapping
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import (
    ESTIMATOR_SOURCE_PREFIX,
    AppliedCommand,
    AttitudeSample,
    ImuSample,
    PhaseState,
    SensorFrame,
    SourceHealth,
    StateEstimate,
)
from sttw_stack.core.params import DEFAULT_PARAMS, MODEL_VARIANTS, VehicleParams
from sttw_stack.loop.interfaces import Estimator, VehicleIO

__all__ = [
    "HEALTH_SOURCE",
    "EkfEstimator",
    "EkfOptions",
    "FilterOptions",
    "OPTION_PARTS",
    "FrictionChange",
    "SensorHealth",
]

#: The ``source`` of the EKF's health records (:class:`~sttw_stack.core.msgs.SourceHealth`).
HEALTH_SOURCE = ESTIMATOR_SOURCE_PREFIX + "ekf"
# How fast the device-clock offset may creep upwards (s per s): the two clocks drift apart
# by some ppm, and a minimum that could only fall would then lag the true offset forever.
_CLOCK_CREEP = 1e-4
# samples sort by grid step, then by their source's order
_BY_STEP_AND_ORDER = itemgetter(0, 1)


@dataclass(frozen=True)
class FilterOptions:
    """The filter's own ``[estimator]`` keys: its grid, gate and timeouts, the process model's noise
    and the friction state (SI units; noise densities are per sqrt(Hz), i.e. a variance of
    density^2 * h per step of h seconds).

    Filter:
        predict_step_s: the fixed step h of the process model (s, at most 0.02); measurements
            are fused at the nearest multiple of it (1 ms: exact for the virtual bike's 1 kHz physics).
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
        rear_wheel_time_constant_s: tau_r of the rear wheel's first-order lag to its command (s).
    Process noise densities (model error, the servos' imperfection):
        steer_rate_noise_rad_s_sqrt_hz: the steer servo's rate error against its command.
        roll_noise_rad_s_sqrt_hz: directly on the roll angle (its kinematics are exact: small).
        roll_accel_noise_rad_s2_sqrt_hz, yaw_accel_noise_rad_s2_sqrt_hz,
        front_wheel_accel_noise_rad_s2_sqrt_hz: the drift model's acceleration errors (the
            roll and yaw ones: right after a new command, see below).
        command_noise_hold_s, command_noise_time_s, command_noise_floor: the roll and yaw
            acceleration noise's variance is held ``hold`` after each new command, then decays
            as floor + (1 - floor) exp(-(t - hold) / time) (floor: a fraction, at most 1):
            the model's rate error comes from the servos' response to the command (the
            gyro's innovations: 0.03 rad/s per 2 ms in the first 5 ms of a 20 ms period,
            0.002-0.004 in its last 3 ms; docs/ekf.md, "The rates' process noise").
        rear_wheel_accel_noise_rad_s2_sqrt_hz: the rear servo's error against its lag model.
        friction_walk_per_sqrt_s: mu's random walk (1/sqrt(s)), only while the rear tyre slides.
    The rear tyre:
        sliding_threshold_m_s: the rear slip speed above which the tyre counts as sliding
            (m/s): below it mu is held (no random walk, no update), as the data does not
            inform it.
        rolling_slip_m_s: v_eps of the rear tyre's law while it rolls (slip below
            ``sliding_threshold_m_s``, or a rolling phase), f = -mu N_r s / sqrt(|s|^2 + v_eps^2)
            (m/s): a stiff damper (the rolling constraint) below v_eps, so the filter runs through
            upright riding as well as the drift (docs/ekf.md, "Rolling"; estimators.ekf.process_model);
            while it slides, the drift model's Coulomb law exactly; 0: the Coulomb law always.
        rolling_accel_noise_scale: while the rear tyre rolls by design (the full-run supervisor's
            upright riding, exit, braking and rest: :meth:`EkfEstimator.observe`), the roll and yaw
            acceleration densities are this times their value right after a command, for the
            whole period (no decay); 0: as in the drift.
        rolling_roll_noise_rad_s_sqrt_hz: the roll's own density then (rad/s/sqrt(Hz)); 0: as in
            the drift. With both, the roll follows ATTITUDE's (minus its error state, known from
            the drift) instead of the integrated rates, which the rolling tyre's chatter aliases
            by up to 0.016 rad/s on the virtual bike, and the model's balance, which a stand's
            moment breaks (docs/ekf.md, "Rolling": roll 0.9 / 1.3 deg RMS in braking / at rest
            without them, 0.07-0.17 with them).
        initial_friction_coefficient: mu's prior (None: the model parameters' mu; within MU_BOUNDS).
        initial_friction_std: its standard deviation.
    """

    predict_step_s: float = 0.001
    timeout_s: float = 0.1
    gate_sigma: float = 5.0
    gate_recovery_s: float = 0.05
    imu_latency_s: float = 0.001
    max_backlog_s: float = 0.1
    rear_wheel_time_constant_s: float = 0.05
    steer_rate_noise_rad_s_sqrt_hz: float = 0.02
    roll_noise_rad_s_sqrt_hz: float = 1.28e-3
    roll_accel_noise_rad_s2_sqrt_hz: float = 0.66
    yaw_accel_noise_rad_s2_sqrt_hz: float = 0.38
    command_noise_hold_s: float = 0.016
    command_noise_time_s: float = 0.001
    command_noise_floor: float = 0.02
    front_wheel_accel_noise_rad_s2_sqrt_hz: float = 0.5
    rear_wheel_accel_noise_rad_s2_sqrt_hz: float = 5.0
    friction_walk_per_sqrt_s: float = 0.01
    sliding_threshold_m_s: float = 0.05
    rolling_slip_m_s: float = 0.01
    rolling_accel_noise_scale: float = 3.0
    rolling_roll_noise_rad_s_sqrt_hz: float = 0.04
    initial_friction_coefficient: float | None = None
    initial_friction_std: float = 0.1

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """UserError naming the first key out of range."""
        check_positive(
            self,
            FilterOptions,
            {
                "rolling_slip_m_s": "0 (the Coulomb tyre) or a positive slip speed (m/s)",
                "rolling_accel_noise_scale": "0 (as in the drift) or a positive factor",
                "rolling_roll_noise_rad_s_sqrt_hz": "0 (as in the drift) or a positive density",
            },
        )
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
        if self.predict_step_s > 0.02:
            raise UserError(
                f"predict_step_s: expected at most 0.02 s (one control period), got {self.predict_step_s!r}"
            )


#: The parts :class:`EkfOptions` is composed of, in the order they are checked.
OPTION_PARTS = (
    FilterOptions,
    GyroOptions,
    AccelOptions,
    AttitudeOptions,
    EncoderOptions,
    FrictionChangeOptions,
    ImuVoteOptions,
)


# the bases in reverse: a dataclass' fields are its bases' from the last, so the keys keep OPTION_PARTS' order
@dataclass(frozen=True)
class EkfOptions(
    ImuVoteOptions,
    FrictionChangeOptions,
    EncoderOptions,
    AttitudeOptions,
    AccelOptions,
    GyroOptions,
    FilterOptions,
):
    """``[estimator] name = "ekf"`` keys: the filter's own (:class:`FilterOptions`) and each
    source's (:class:`~estimators.ekf.aid_sources.gyro.GyroOptions`,
    :class:`~estimators.ekf.aid_sources.accel.AccelOptions`,
    :class:`~estimators.ekf.aid_sources.attitude.AttitudeOptions`,
    :class:`~estimators.ekf.aid_sources.encoders.EncoderOptions`) and the friction change
    detection's (:class:`~estimators.ekf.friction_change.FrictionChangeOptions`) and the IMU vote's
    (:class:`~estimators.imu_vote.ImuVoteOptions`); their docstrings describe the keys.

    This is the one place the flat ``[estimator]`` keys users write map onto the parts: every
    key is a field of exactly one part, by the same name, and EkfOptions has all of them
    (its fields are the parts' fields), so a key's errors name it as ``[estimator] key``
    (:func:`~sttw_stack.core.config.table_from_mapping`). The filter hands each source its part
    (:attr:`gyro`, :attr:`accel`, ...).
    """

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """UserError naming the first key out of range, part by part."""
        for part in OPTION_PARTS:
            part.check(self)

    def part(self, cls: type) -> Any:
        """The options of part ``cls`` (one of the parts above) as its own dataclass."""
        return cls(**{f.name: getattr(self, f.name) for f in fields(cls)})

    @property
    def filter(self) -> FilterOptions:
        return self.part(FilterOptions)

    @property
    def gyro(self) -> GyroOptions:
        return self.part(GyroOptions)

    @property
    def accel(self) -> AccelOptions:
        return self.part(AccelOptions)

    @property
    def attitude(self) -> AttitudeOptions:
        return self.part(AttitudeOptions)

    @property
    def encoders(self) -> EncoderOptions:
        return self.part(EncoderOptions)

    @property
    def friction_change(self) -> FrictionChangeOptions:
        return self.part(FrictionChangeOptions)

    @property
    def imu_vote(self) -> ImuVoteOptions:
        return self.part(ImuVoteOptions)

    def process_noise(self) -> np.ndarray:
        """Q per step (N x N, diagonal; mu's entry applies only while the rear tyre slides): density^2 * h
        of each state (:mod:`estimators.ekf.process_model`); the biases' walks are their sources'."""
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


class EkfEstimator(Estimator):
    """The EKF (module docstring); ``update`` returns None until steer, wheels, ATTITUDE and the gyro
    reported.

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
        self.params = params or DEFAULT_PARAMS.replace(**MODEL_VARIANTS["extended"])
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
            (o.rolling_accel_noise_scale, o.rolling_roll_noise_rad_s_sqrt_hz),
        )
        mount = imu_mount_m or (self.params.com_to_rear_contact_m, self.params.com_height_m)
        gyro, attitude = GyroSource(o.gyro), AttitudeSource(o.attitude)
        accel = AccelSource(o.accel, self.params, mount)
        #: the measurement sources, one per sensor; their names are the health record's keys
        self.sources: tuple[AidSource, ...] = (gyro, accel, attitude, *encoder_sources(o.encoders))
        self._by_type: dict[type, list[AidSource]] = {}
        for source in self.sources:
            self._by_type.setdefault(source.message_type, []).append(source)
        self._pair = ImuPairSource(gyro, attitude)
        self._attitude_name = attitude.name
        #: the records of the selected IMU's samples (the pair counts in ATTITUDE's and the gyro's)
        self._imu_records = (gyro.name, accel.name, attitude.name)
        #: the IMU's mount the accelerometer model uses (m ahead of the rear contact, m above the ground)
        self.imu_mount_m = accel.imu_mount_m
        p_tail = chi2.sf(o.gate_sigma**2, 1)
        self._gate = {dof: float(chi2.isf(p_tail, dof)) for dof in (1, 3, 7)}
        # one compiled update per measurement size (encoders 1; gyro, accel, ATTITUDE 3; the pair 7)
        self._updates = {dof: UpdateModel(dof) for dof in self._gate}
        self._friction = FrictionChangeDetector(o.friction_change)
        #: the vote between the flight controller's IMUs (estimators.imu_vote): the filter fuses one
        self.imu_voter = ImuVoter(o.imu_vote)
        self.resets = 0
        self.reset()

    @classmethod
    def from_config(
        cls, options: Mapping[str, Any], model: VehicleParams, io: VehicleIO | None = None
    ) -> EkfEstimator:
        """``[estimator] name = "ekf"``: ``options`` are the table's :class:`EkfOptions` keys
        (checked, errors name ``[estimator] key``), ``model`` the controller's model parameters;
        the IMU's mount, where the keys leave it open, is ``io.imu_mount_m`` (None: the model's COM)."""
        return cls(
            model,
            table_from_mapping(EkfOptions, options, "estimator"),
            imu_mount_m=io.imu_mount_m if io is not None else None,
        )

    def reset(self) -> None:
        """Forget everything (the filter re-initialises from the next samples); counters restart."""
        self.ekf: DriftEKF | None = None
        self._k: int | None = None  # the filter's time, in grid steps
        self._context = Context()  # what the sources leave for each other (pitch, y rate, steer rate)
        self._command_ns: int | None = None  # when the applied command was applied (I/O clock)
        self._latest: dict[str, tuple[int, np.ndarray]] = {}  # before initialisation
        self._offsets: dict[tuple[str, int], tuple[int, int]] = {}  # device clock -> (offset, at t_ns)
        self.health: dict[str, SensorHealth] = {s.name: SensorHealth() for s in self.sources}
        # the records each source's samples count in, its own first (looked up once, not per sample)
        self._records = {
            s: tuple(self.health[name] for name in s.health_names) for s in (*self.sources, self._pair)
        }
        self.covariance_repairs = 0
        self._friction.reset()
        self.imu_voter.reset()
        self._imu_judged = 0  # the IMU records' rejected + recovered counts at the previous vote
        self._messages: list[SourceHealth] = []  # health records not yet taken (drain_messages)
        # the tyre's sliding flag too: nothing from before the reset (a replay starts here)
        self._model.reset()
        self.observe(None)

    @property
    def friction_changes(self) -> list[FrictionChange]:
        """The friction changes detected since the last reset, oldest first."""
        return self._friction.changes

    def observe(self, msg: Any) -> None:
        """A message of the controller's (the loop hands over every one it publishes; None: forget).

        A :class:`~sttw_stack.core.msgs.PhaseState` with ``rear_tyre_rolls`` (the full-run
        supervisor's phases where the rear tyre rolls by design: upright riding, the exit, braking,
        at rest): mu is held whatever the estimated slip, so a slip transient (the launch, the
        pre-entry turn's start) cannot move it; without it (the entry, the drift) the slip decides
        (``sliding_threshold_m_s``). Other messages are ignored.
        """
        if msg is None or isinstance(msg, PhaseState):
            hold = msg is not None and msg.rear_tyre_rolls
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

    def _samples(self, frame: SensorFrame) -> list[Sample]:
        """The frame's usable samples as (grid step, order, source, value, extra), sorted by time,
        each message read by the sources of its type (:meth:`AidSource.read`), each gyro sample
        paired with an ATTITUDE sample of its grid step where there is one."""
        out = []
        encoder_ns = encoder_times(frame.messages, self._encoder_ns)
        for msg in frame.messages:
            readings = [(s, r) for s in self._by_type.get(type(msg), ()) if (r := s.read(msg)) is not None]
            if not readings:
                continue
            # the sources of one message type share its clock
            t_ns = self._device_time(msg) if readings[0][0].device_clock else encoder_ns[id(msg)]
            k = int(round(t_ns / self._h_ns))
            for source, (value, extra, ok) in readings:
                if not ok:
                    self.health[source.name].invalid += 1
                    continue
                out.append((k, source.order, source, value, extra))
        out.sort(key=_BY_STEP_AND_ORDER)
        return self._pair.pair(out)

    # -- the filter -------------------------------------------------------------------------

    def _initialise(self, k: int) -> None:
        """Start the filter at grid step ``k`` from each source's latest sample (rates 0, biases 0)."""
        o = self.options
        x, std = np.zeros(N_STATES), np.zeros(N_STATES)
        for source in self.sources:
            source.initial(x, std, self._latest[source.name][1])
        mu0 = o.initial_friction_coefficient
        x[MU] = self.params.friction_coefficient if mu0 is None else mu0
        std[MU] = o.initial_friction_std
        self.ekf = DriftEKF(self._model, self._Q, self._updates)
        self.ekf.x = x
        self.ekf.P = np.diag(std**2)
        for source in self.sources:
            source.correlate(self.ekf.P)
        self._k = k
        for sensor, (t_ns, _) in self._latest.items():
            self.health[sensor].last_accepted_ns = t_ns

    def _since_command_s(self) -> float | None:
        """From the applied command's time to the filter's time (s; None before any command)."""
        return None if self._command_ns is None else (self._k * self._h_ns - self._command_ns) / 1e9

    def _fuse(self, source: AidSource, value: np.ndarray, t_ns: int) -> None:
        """Gate and fuse one sample of ``source`` at the filter's current time (module docstring);
        counted in its health records (the pair's: ATTITUDE's, and the gyro's)."""
        ekf, context = self.ekf, self._context
        ekf.mu_held = self._friction.holds(t_ns)
        records = self._records[source]
        health, also = records[0], records[1:]
        update = source.update
        if update is not None:  # h, H, R and the update in one compiled call
            source.set_context(context)
            R = source.R
            nis = ekf.innovate_source(update, value, R)
            y = update.y  # a view: copied below before a second innovation would overwrite it
        else:
            h, H = source.measure(ekf.x, context)
            R = source.noise(ekf.x, context)  # after measure: the accelerometer's depends on it
            y = value - h
            nis = ekf.innovate(y, H, R)
        if source.quiet_nis and self._friction.on:
            self._friction.note_nis(t_ns, nis)
        if source.scores_friction and self._friction_changed(t_ns):
            # mu moved: this sample's update from the new prior (the rates' h does not read mu); the
            # gate's recovery below reads the first innovation
            if update is None:
                nis = ekf.innovate(y, H, R)
            else:
                y = y.copy()
                nis = ekf.innovate_source(update, value, R)
        health.last_nis = nis
        if nis > self._gate[len(y)]:
            if health.rejected_since_ns is None:
                health.rejected_since_ns = t_ns
            if t_ns - health.rejected_since_ns < self._recovery_ns and not source.model_missed(
                y, ekf.P, self._gate[1]
            ):
                health.rejected += 1
                for other in also:
                    other.rejected += 1
                return
            # A sensor that disagrees this long has changed, or the model has: make room for
            # the change it shows, in the states that explain it (AidSource.recovery).
            states, extra_r = source.recovery(y)
            for index, var in states:
                ekf.P[index, index] += var
            if extra_r is not None:
                R = R + np.diag(extra_r)
            if update is None:
                ekf.innovate(y, H, R)
            else:
                ekf.innovate_source(update, value, R)
            health.recovered += 1
            for other in also:
                other.recovered += 1
        health.rejected_since_ns = None
        ekf.fuse()
        health.accepted += 1
        health.nis_sum += nis
        health.nis_count += 1
        health.last_accepted_ns = t_ns
        for other in also:
            other.accepted += 1
            other.last_accepted_ns = t_ns

    def _friction_changed(self, t_ns: int) -> bool:
        """Score the last innovation (:meth:`FrictionChangeDetector.changed
        <estimators.ekf.friction_change.FrictionChangeDetector.changed>`); on a detected change
        (mu and its variance moved) a health record for the loop, and True."""
        change = self._friction.changed(self.ekf, t_ns)
        if change is None:
            return False
        self._messages.append(SourceHealth(t_ns, HEALTH_SOURCE, True, detail=change.describe()))
        return True

    def drain_messages(self) -> list[SourceHealth]:
        """The health records since the last call (the loop publishes them): one per detected friction
        change ("friction change detected at t s: mu a -> b") and one per IMU selection ("IMU switch
        0 -> 1 (stuck: 5 identical samples)", an IMU leaving or rejoining the vote; ok False when one
        leaves or none is left)."""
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
            "imu_selection": [s.as_dict() for s in self.imu_voter.timeline],
        }

    def _repair(self) -> None:
        """Keep P symmetric positive definite; reset the filter if its state stopped being finite."""
        ekf = self.ekf
        if not np.isfinite(ekf.state).all():
            self.resets += 1
            self.ekf, self._k, self._latest = None, None, {}
            return
        # LAPACK's Cholesky factorisation (what np.linalg.cholesky runs: info > 0 is its
        # LinAlgError, P not positive definite) without numpy.linalg's ~30 us of wrapping a period
        if potrf(ekf.P, lower=True)[1] != 0:
            w, v = np.linalg.eigh(ekf.P)
            ekf.P = (v * np.maximum(w, 1e-12)) @ v.T
            self.covariance_repairs += 1

    def update(self, frame: SensorFrame, applied: AppliedCommand | None = None) -> StateEstimate | None:
        """Fuse ``frame``'s samples in time order, the model driven by ``applied`` (held since the
        previous update); the estimate is the filter predicted to ``frame.t_ns`` (None before it started)."""
        context = self._context
        # the selected IMU's samples only; the filter's gate arbitrates between two that disagree: it
        # agreed with the selected IMU if it took every one of its samples in the previous frame
        judged = sum(self.health[n].rejected + self.health[n].recovered for n in self._imu_records)
        agreed = None if self.ekf is None else judged == self._imu_judged
        self._imu_judged = judged
        frame = self.imu_voter.vote(frame, agreed)
        for t_ns, ok, detail in self.imu_voter.drain_records():
            self._messages.append(SourceHealth(t_ns, HEALTH_SOURCE, ok, detail=detail))
        rear_cmd = None if applied is None else float(applied.rear_wheel_rad_s)
        # when the command the model runs on was applied: the rates' process noise decays from it
        self._command_ns = None if applied is None else int(applied.t_ns)
        if context.steer_rate_rad_s is None:
            context.steer_rate_rad_s = 0.0 if applied is None else float(applied.steer_rate_rad_s)
        oldest_k = int(round((frame.t_ns - self._backlog_ns) / self._h_ns))
        for k, _, source, value, extra in self._samples(frame):
            if k < oldest_k:
                self._records[source][0].skipped += 1
                continue
            t_ns = k * self._h_ns
            if self.ekf is not None and k > self._k:
                self.ekf.predict((context.steer_rate_rad_s, rear_cmd), k - self._k, self._since_command_s())
                self._k = k
            source.note(extra, context)  # e.g. the steer moves at its measured rate from here on
            if self.ekf is None:
                self._latest.update((name, (t_ns, v)) for name, v in source.split(value).items())
                if not source.starts_filter or len(self._latest) < len(self.sources):
                    continue
                self._initialise(k)
            if k < self._k:
                self._records[source][0].late += 1
            self._fuse(source, value, max(t_ns, self._k * self._h_ns))
        if self.ekf is None:
            return None
        self._repair()
        if self.ekf is None:
            return None
        return self._estimate(frame.t_ns, (context.steer_rate_rad_s, rear_cmd))

    def _estimate(self, now_ns: int, command: tuple[float, float | None]) -> StateEstimate:
        """The filter predicted to ``now_ns`` (a copy: the filter itself stays at its last sample)."""
        k_now = max(self._k, int(round(now_ns / self._h_ns)))
        x, P = self.ekf.x, self.ekf.P
        if k_now > self._k:
            x, P = self._model.predict(
                x, P, *command, steps=k_now - self._k, since_command_s=self._since_command_s()
            )
        t_ns = k_now * self._h_ns
        # ATTITUDE is not awaited while the IMU whose lane it is has been voted out
        excused = () if self.imu_voter.attitude_trusted else (self._attitude_name,)
        fresh = all(
            h.last_accepted_ns is not None and t_ns - h.last_accepted_ns <= self._timeout_ns
            for name, h in self.health.items()
            if name not in excused
        )
        finite = bool(np.isfinite(x).all() and np.isfinite(P).all() and (np.diag(P) > 0).all())
        return StateEstimate.from_x(
            t_ns,
            x[:5],
            rear_wheel_rad_s=float(x[REAR]),
            valid=fresh and finite,
            covariance=tuple(P[:5, :5].ravel().tolist()),
            friction_coefficient=float(x[MU]),
            friction_std=float(math.sqrt(P[MU, MU])),
        )

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """The filter's gyro bias estimate (3,), FRD rad/s (NaN before it started)."""
        return np.full(3, math.nan) if self.ekf is None else self.ekf.x[BIAS].copy()

    @property
    def state_std(self) -> np.ndarray:
        """The filter's standard deviations (N,), in
        :data:`~estimators.ekf.process_model.EKF_STATE_NAMES` order."""
        return np.full(N_STATES, math.nan) if self.ekf is None else np.sqrt(np.diag(self.ekf.P))
