"""Watchdogs and the failsafe ladder: normal -> warn -> hold -> controlled stop -> Estop.

Every control period the loop hands the ladder what it saw (:meth:`FailsafeLadder.observe`:
the sensor frame, the estimate and whether the loop could use it, the previous period's
solver statistics, the period's start time). The watchdogs turn that into *requests*, each a
step of the ladder with its cause; the ladder moves to the highest request:

======================  ============================================  =====================
watchdog                trips when                                    requests
======================  ============================================  =====================
sensor staleness        the IMU or an axis' encoder (each source      warn > stale_warn_s,
                        seen once) is silent                          hold > stale_hold_s,
                                                                      stop > stale_stop_s
                                                                      (the IMU: imu_stale_stop_s)
non-finite sample       an IMU / attitude / encoder value is NaN/inf  hold (that period)
implausible CAN value   the CAN driver refused a decoded value that   warn; implausible_stop_count
                        cannot be physical (drivers.odrive.axis.      within implausible_window_s:
                        Plausibility: a jump beyond the axis'         stop
                        limits, undefined heartbeat bits)
stuck IMU               HIGHRES_IMU repeats bit-identical values for  stop
                        imu_stuck_s (a real IMU's noise never does)
estimator               no usable estimate (none, invalid, stale,     hold
                        non-finite) once there has been one
MPC deadline            deadline_miss_streak late solves in a row     hold (a single: warn)
MPC failures            solver_failure_streak failed solves in a row  hold (a single: warn)
command rate            a period longer than OVERRUN_FACTOR x         warn; overrun_streak
                        nominal (the loop's own overrun)              in a row: hold
axis error              axis_error_heartbeats heartbeats in a row     Estop (a single
                        carry axis error bits or error flags, or      one: hold)
                        show an armed axis out of closed loop
bus voltage             a Get_Bus_Voltage_Current answer below        warn < bus_voltage_warn_v,
                        bus_voltage_warn_v / min_bus_voltage_v        stop < min_bus_voltage_v
roll                    the estimate's |roll| beyond roll_limit_deg   stop
front tyre lifting      every live IMU's forward specific force,      stop
                        its mean over front_lift_window_s, above
                        front_lift_accel_m_s2 (a sudden grip)
operator                Ctrl-C (KeyboardInterrupt) during the run     Estop
======================  ============================================  =====================

The ladder (:class:`Step`):

- **warn**: the command is unchanged; an event says why.
- **hold**: no MPC solve; the controller's fallback (the shifted last good plan with LQR
  feedback, then the LQR) about the last good reference (:meth:`MPCController.hold`),
  with the estimate as feedback when it is usable, feed-forward only when it is not.
  Held longer than ``hold_max_s`` it becomes a controlled stop.
- **controlled stop** (latched): the exit manoeuvre (:class:`ExitManoeuvre`): the steer
  follows a balance law on the measured roll (steering into the lean, out of the drift's
  counter-steer, toward upright; without a trusted IMU, the free-steer exit where the steer
  drive takes a torque, else an open-loop release toward zero) and the rear wheel speed is
  ramped down at ``stop_decel_rad_s2`` (the free-steer exit: slower, then braked to rest). Once it is
  down to ``stop_end_rear_rad_s`` (0 by default, at rest; the free-steer exit: at rest; and, steering on a
  roll, upright within ``stop_end_roll_deg``) the run ends ("controlled stop complete", drives idle); if that
  takes longer than ``stop_max_s``: Estop.
- **Estop** (latched): every axis gets Estop (``io.estop()``, or the safe stop where the
  back-end has none) and the run ends with the cause (the CLI exits non-zero).

Stepping down: warn and hold step down, to the highest step still asked for (normal when
none is), once every request has been below them for ``clear_periods`` periods in a row
(one period with a request at their level resets the count); controlled stop and Estop
never step down. Every transition is a
:class:`~sttw_stack.core.msgs.LoopEvent` of kind ``"failsafe"`` (detail: ``"warn -> hold: imu
silent for 0.120 s (stale_hold_s 0.1 s)"``) and a :class:`~sttw_stack.core.msgs.FailsafeState` on
``/failsafe/state``; the run's summary reports the highest step reached, when and why.

All times are on the I/O clock (integer ns), like the loop's: the ladder is deterministic
in lock-step simulation and replay.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Literal

from sttw_stack.core.config import ConfigError
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import (
    AttitudeSample,
    AxisFeedback,
    BusVoltage,
    FailsafeState,
    ImuSample,
    MotorCommand,
    SensorFrame,
    SolverStats,
    SourceHealth,
    StateEstimate,
)
from sttw_stack.core.params import VehicleParams

#: A loop period longer than this many nominal periods is an overrun (the summary counts the same).
OVERRUN_FACTOR = 1.5


class Step(IntEnum):
    """The ladder's steps, in order of severity."""

    NORMAL = 0
    WARN = 1
    HOLD = 2
    STOP = 3  # controlled stop (latched)
    ESTOP = 4  # latched

    @property
    def label(self) -> str:
        return {0: "normal", 1: "warn", 2: "hold", 3: "controlled stop", 4: "Estop"}[int(self)]


class FailsafeConfigError(UserError):
    """A refused ``[safety]`` key; the message names it."""


@dataclass(frozen=True)
class FailsafeConfig:
    """The ladder's ``[safety]`` keys (SI; degrees only where the key says ``_deg``).

    Attributes:
        stale_warn_s, stale_hold_s, stale_stop_s: a sensor source (the IMU, each axis'
            encoder) silent this long requests warn / hold / controlled stop.
        imu_stuck_s: HIGHRES_IMU values bit-identical this long: controlled stop.
        imu_stale_stop_s: the IMU stream (every IMU) silent this long requests a controlled stop, if
            sooner than ``stale_stop_s``: without a roll measurement the hold before it runs open
            loop in the unstable drift (after 0.4 s of it the roll at the stop's start spread 15-26
            deg over the seeds traced, 0, 3 and 4; 21 deg after 0.1 s), and the free-steer exit's
            open-loop first part
            is made for a stop that begins in the drift. Longer than an IMU dropout the run should
            ride through (200 ms holds).
        implausible_stop_count, implausible_window_s: this many CAN values refused as
            implausible (a frame corrupted past the CRC: a buggy node) within this long request
            a controlled stop; a single one warns. A bus that corrupts what the drives send
            corrupts what they receive too, which the stack cannot see: the setpoints a drive
            acts on are no longer the ones sent, so the stack stops while its IMU keeps it up.
        hold_max_s: the longest hold; then a controlled stop.
        axis_error_heartbeats: heartbeats in a row reporting a drive fault before Estop (a
            drive's error is latched and repeats with every heartbeat; a lone one is a
            corrupted frame: hold until the next heartbeat tells).
        clear_periods: periods without a request before warn / hold step back to normal.
        deadline_miss_streak: late MPC solves in a row that request hold.
        solver_failure_streak: failed MPC solves in a row that request hold.
        overrun_streak: loop period overruns in a row that request hold (one: warn).
        roll_limit_deg: |estimated roll| beyond this requests a controlled stop.
        front_lift_accel_m_s2, front_lift_window_s: every live IMU's forward specific force (FRD x,
            m/s^2), its mean over the last ``front_lift_window_s`` (s; each sample standing for the
            time since the one before it), above ``front_lift_accel_m_s2`` requests a controlled
            stop ("front tyre lifting"; 0 disables): the rear tyre's forward force, at the ground
            below the centre of mass, pitches the robot back over the rear contact and unloads the
            front tyre (in the
            virtual bike's 21 deg drift the front leaves the ground from about 4.5 m/s^2 on).
            A sudden grip (the floor's mu doubling under a settled drift) does that within 40 ms,
            before the MPC's inputs can act, while a controlled stop begun then ends upright. The
            defaults are measured on the virtual bike (docs/ekf.md, "The friction envelope"): the
            mean over 16 ms reads 5.25-5.57 m/s^2 on the falling sudden grips (a step 0.30 -> 0.60,
            a drift begun on 0.60), first above 4.8 at the last period a stop still ends upright,
            every held case at most 4.45; a window of 40 ms comes a period too late. A robot's own
            come from its mass geometry and IMU mount.
        bus_voltage_warn_v, min_bus_voltage_v: a drive's bus voltage below these requests
            warn / a controlled stop (0 disables).
        stop_roll_gain, stop_roll_rate_gain, stop_steer_time_constant_s, stop_steer_rate_rad_s:
            the exit manoeuvre's balance law (:class:`ExitManoeuvre`): steer target per roll
            (rad/rad) and per roll rate (s), how fast the steer follows it (s), and its rate
            limit (rad/s; at most the actuator's, 6 rad/s on the virtual bike). The time constant
            0.1 s: at 0.05 s the roll rate's noise, times the gain over it, made the stop's steer
            rate ripple 1.2-1.6 rad/s RMS through frames (and +-6 rad/s below 8 rad/s of rear wheel
            speed); at 0.1 s, with ``stop_gain_scale_max``, 0.03-0.65 (docs/deploy.md).
        stop_gain_rear_rad_s: below this commanded rear wheel speed (rad/s; 0: off) both gains
            of the balance law grow as (stop_gain_rear_rad_s / |omega_r|)^2: the centripetal
            roll moment a steer angle makes falls with the square of the speed, so a fixed gain
            that rights the robot at speed lets its lean diverge at walking pace.
        stop_gain_scale_max: ... but that growth is capped at this factor (>= 1; 3.0: (14 / 8)^2,
            the factor at 8 rad/s, about 0.8 m/s, where the robot's stand takes the roll). Uncapped,
            the factor reached 784 at 0.5 rad/s, and the roll's noise on the stand drove the steer
            from one rate limit to the other.
        stop_release_rate_rad_s: without a trusted roll measurement, the steer's rate toward zero
            (a back-end whose steer drive has no torque control, or ``stop_free_steer`` false).
        stop_free_steer: without a trusted roll measurement (the only IMU stuck or silent), and where
            the steer drive takes a torque (``VehicleIO.supports_steer_torque``): the steer in torque
            control on the steer encoder alone, ``T = kp(omega_r) delta - kd(omega_r) deltadot``, which
            lets the fork's trail and the front wheel's mass steer into the lean (measured on the
            MuJoCo bike: docs/deploy.md, "One IMU, and it fails").
        stop_torque_gain_nm_rad, stop_torque_damping_nms_rad: kp and kd of that law (N m per rad,
            N m s per rad) at ``stop_gain_rear_rad_s`` of rear wheel speed (14 rad/s if that key is 0);
            kp scales with the rear wheel speed squared, kd with it.
        stop_lean_out_s, stop_lean_out_steer_rad, stop_lean_out_rate_rad_s: before the free steer,
            the steer servo takes the steer this long (s) toward ``stop_lean_out_steer_rad`` (rad,
            positive into the last trusted lean, negative: a counter-steer kept) at most this fast
            (rad/s), open loop: from the drift's -15 deg of counter-steer the free steer alone fell
            inward within 0.35 s, steering into the lean or to zero fast whipped the bike over to the
            outside (measured, docs/deploy.md).
        stop_torque_decel_rad_s2: the rear wheel's deceleration in the free-steer exit (rad/s^2): slower
            than ``stop_decel_rad_s2``, the law's weave settles before the stop ends.
        stop_torque_end_rear_rad_s: the free-steer exit's slow ramp ends at this rear wheel speed
            (rad/s): slowed at ``stop_torque_decel_rad_s2`` below about 1.0 m/s the scheduled law did
            not keep the MuJoCo bike up. With ``stop_torque_brake_rad_s2`` 0 the stop ends here
            (drives idle, the robot rolling on at 1.5 m/s: on the MuJoCo bike it fell 2.6 s later).
        stop_torque_brake_rad_s2: from ``stop_torque_end_rear_rad_s`` on, the free-steer exit brakes
            the rear wheel to rest at this deceleration (rad/s^2; 0: no brake), the torque law still on;
            the stop ends at rest (drives idle). Below about 1.0 m/s nothing balances the robot by
            steering: the brake takes it through that band to the speed where its stand or training
            wheels hold it (the virtual bike's, ``[io] launch_assist_m_s``: 0.8 m/s), and to rest.
            Measured on the MuJoCo bike (docs/deploy.md, "One IMU, and it fails"; 7: the middle of the
            band 6-8 where 39-40 of 40 runs came to rest upright): slower, the lean diverged before the
            stand held it (5.5: 20 of 40); faster, the rear tyre slid (the bike slowed at about 1 m/s^2
            whatever was asked) and the lean grew during the brake. At most the rear tyre's
            grip (:meth:`check_grip`). Braked to ``stop_end_rear_rad_s`` instead (8 rad/s, at 10 rad/s^2)
            the bike was left at 0.81 m/s, above the stand's speed, and fell within 1.2 s.
        stop_decel_rad_s2: the exit manoeuvre's rear wheel deceleration.
        stop_end_rear_rad_s: the manoeuvre ends (drives idle) once the rear wheel is down to this (rad/s;
            0, the default: at rest, balancing on the roll all the way down, onto the robot's stand or
            training wheels at walking pace) ... Ended at 8 rad/s (0.82 m/s, the default before) the robot
            rolled on with the drives idle and fell 0.5 s later, on the virtual bike's stand too (its
            0.8 m/s was below the speed left); ended at rest, 33 of 33 runs (the silent rear node, the
            MPC failure streak, CAN corruption, seeds 0-10) stood upright on the stand 3 s later
            (docs/deploy.md, "The exit manoeuvre"). A robot without a stand may set the speed it rolls out at.
        stop_end_roll_deg: ... and, while it steers on a roll measurement, the robot is upright
            within this (it keeps balancing at that speed until it is, or until stop_max_s).
        stop_max_s: the longest controlled stop; then Estop.
        odrive_watchdog_timeout_s: the drives' own watchdog (ODrive ``axis.config.watchdog_timeout``
            with ``enable_watchdog = True``, set with odrivetool; the emulated nodes of the
            virtual bike use it unless ``[io] watchdog_timeout_s`` is set). The stack sends
            every commanded axis a setpoint every period, which feeds it; if the stack dies
            the motors stop on their own after this long. The loop refuses a control period
            that is not at most half of it.
    """

    stale_warn_s: float = 0.05
    stale_hold_s: float = 0.1
    stale_stop_s: float = 0.5
    imu_stale_stop_s: float = 0.25
    imu_stuck_s: float = 0.1
    implausible_stop_count: int = 1
    implausible_window_s: float = 1.0
    hold_max_s: float = 1.0
    axis_error_heartbeats: int = 2
    clear_periods: int = 10
    deadline_miss_streak: int = 3
    solver_failure_streak: int = 3
    overrun_streak: int = 5
    roll_limit_deg: float = 45.0
    front_lift_accel_m_s2: float = 4.8
    front_lift_window_s: float = 0.016
    bus_voltage_warn_v: float = 0.0
    min_bus_voltage_v: float = 10.0
    stop_roll_gain: float = 2.0
    stop_roll_rate_gain: float = 0.5
    stop_gain_rear_rad_s: float = 14.0
    stop_gain_scale_max: float = 3.0
    stop_steer_time_constant_s: float = 0.1
    stop_steer_rate_rad_s: float = 6.0
    stop_release_rate_rad_s: float = 0.2
    stop_free_steer: bool = True
    stop_torque_gain_nm_rad: float = 0.174
    stop_torque_damping_nms_rad: float = 0.056
    stop_torque_end_rear_rad_s: float = 15.0
    stop_torque_decel_rad_s2: float = 2.0
    stop_torque_brake_rad_s2: float = 7.0
    stop_lean_out_s: float = 0.3
    stop_lean_out_steer_rad: float = -0.15
    stop_lean_out_rate_rad_s: float = 1.0
    stop_decel_rad_s2: float = 5.0
    stop_end_rear_rad_s: float = 0.0
    stop_end_roll_deg: float = 10.0
    stop_max_s: float = 8.0
    odrive_watchdog_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        for key in (
            "stale_warn_s",
            "stale_hold_s",
            "stale_stop_s",
            "imu_stuck_s",
            "imu_stale_stop_s",
            "implausible_window_s",
            "hold_max_s",
            "stop_steer_time_constant_s",
            "stop_steer_rate_rad_s",
            "stop_release_rate_rad_s",
            "stop_decel_rad_s2",
            "stop_max_s",
            "odrive_watchdog_timeout_s",
            "front_lift_window_s",
        ):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise FailsafeConfigError(f"{key}: expected a positive number, got {value!r}")
        for key in (
            "stop_roll_gain",
            "stop_roll_rate_gain",
            "stop_gain_rear_rad_s",
            "stop_end_rear_rad_s",
            "stop_torque_gain_nm_rad",
            "stop_torque_damping_nms_rad",
            "stop_torque_end_rear_rad_s",
            "stop_lean_out_s",
            "stop_lean_out_rate_rad_s",
            "stop_torque_decel_rad_s2",
            "stop_torque_brake_rad_s2",
        ):
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise FailsafeConfigError(f"{key}: expected a number >= 0, got {value!r}")
        if not (isinstance(self.stop_gain_scale_max, (int, float)) and self.stop_gain_scale_max >= 1.0):
            raise FailsafeConfigError(
                f"stop_gain_scale_max: expected a factor >= 1, got {self.stop_gain_scale_max!r}"
            )
        if not self.stale_hold_s <= self.imu_stale_stop_s:
            raise FailsafeConfigError(
                f"imu_stale_stop_s: expected at least stale_hold_s ({self.stale_hold_s!r}), got "
                f"{self.imu_stale_stop_s!r}"
            )
        if not self.stale_warn_s <= self.stale_hold_s <= self.stale_stop_s:
            raise FailsafeConfigError(
                f"stale_warn_s <= stale_hold_s <= stale_stop_s: expected increasing times, got "
                f"{self.stale_warn_s!r}, {self.stale_hold_s!r}, {self.stale_stop_s!r}"
            )
        for key in (
            "clear_periods",
            "deadline_miss_streak",
            "solver_failure_streak",
            "overrun_streak",
            "axis_error_heartbeats",
            "implausible_stop_count",
        ):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise FailsafeConfigError(f"{key}: expected an integer >= 1, got {value!r}")
        value = self.stop_lean_out_steer_rad
        if not (isinstance(value, (int, float)) and math.isfinite(value) and abs(value) < 1.0):
            raise FailsafeConfigError(
                f"stop_lean_out_steer_rad: expected a steer angle within +-1 rad, got {value!r}"
            )
        if not isinstance(self.stop_free_steer, bool):
            raise FailsafeConfigError(
                f"stop_free_steer: expected true or false, got {self.stop_free_steer!r}"
            )
        if not (isinstance(self.stop_end_roll_deg, (int, float)) and 0 < self.stop_end_roll_deg < 90):
            raise FailsafeConfigError(
                f"stop_end_roll_deg: expected an angle in (0, 90) deg, got {self.stop_end_roll_deg!r}"
            )
        if not 0 < self.roll_limit_deg < 90:
            raise FailsafeConfigError(
                f"roll_limit_deg: expected an angle in (0, 90) deg, got {self.roll_limit_deg!r}"
            )
        if not (math.isfinite(self.front_lift_accel_m_s2) and self.front_lift_accel_m_s2 >= 0):
            raise FailsafeConfigError(
                "front_lift_accel_m_s2: expected a specific force >= 0 (m/s^2; 0 disables), got "
                f"{self.front_lift_accel_m_s2!r}"
            )
        for key in ("bus_voltage_warn_v", "min_bus_voltage_v"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise FailsafeConfigError(f"{key}: expected a voltage >= 0 (0 disables), got {value!r}")

    def check_grip(self, vehicle: VehicleParams) -> None:
        """Refuse a free-steer brake (``stop_torque_brake_rad_s2``, rad/s^2) beyond what the rear tyre can
        take: braking on the rear wheel alone, the robot decelerates at most at
        ``a = mu g (b - a_c) / (b + mu h)`` (the rear's share of the weight, less what braking moves to the
        front: mu, g, wheelbase b, rear contact to COM a_c, COM height h of ``vehicle``), the wheel at
        ``a / r``. A wheel braked harder slides, and a sliding rear tyre holds no lateral force."""
        v = vehicle
        rear_share = (v.wheelbase_m - v.com_to_rear_contact_m) / (
            v.wheelbase_m + v.friction_coefficient * v.com_height_m
        )
        grip = v.friction_coefficient * v.gravity_m_s2 * rear_share / v.wheel_radius_m
        if not self.stop_torque_brake_rad_s2 <= grip:
            raise FailsafeConfigError(
                f"stop_torque_brake_rad_s2: expected at most the rear tyre's grip in braking, "
                f"mu g (b - a) / (b + mu h) / r = {grip:.3g} rad/s^2, got {self.stop_torque_brake_rad_s2!r}"
            )

    def check_period(self, period_s: float) -> None:
        """Refuse a control period the drives' watchdog would not survive (one lost frame must not trip
        it)."""
        if not period_s <= self.odrive_watchdog_timeout_s / 2:
            raise FailsafeConfigError(
                f"odrive_watchdog_timeout_s: expected at least two control periods ({2 * period_s:g} s), "
                f"got {self.odrive_watchdog_timeout_s!r}"
            )


@dataclass(frozen=True)
class Request:
    """One watchdog's verdict this period: the step it asks for and why."""

    step: Step
    cause: str


@dataclass
class Transition:
    """A move of the ladder (also published as a LoopEvent and a FailsafeState)."""

    t_ns: int
    before: Step
    after: Step
    cause: str


class Watchdogs:
    """The watchdogs of the module docstring; :meth:`observe` once per period, then :meth:`requests`."""

    def __init__(self, config: FailsafeConfig, period_s: float) -> None:
        self.config = config
        self.period_ns = int(round(period_s * 1e9))
        s = lambda v: int(round(v * 1e9))  # noqa: E731 -- seconds to ns, read once
        self._warn_ns, self._hold_ns, self._stop_ns = (
            s(config.stale_warn_s),
            s(config.stale_hold_s),
            s(config.stale_stop_s),
        )
        self._stuck_ns = s(config.imu_stuck_s)
        self._imu_stop_ns = min(self._stop_ns, s(config.imu_stale_stop_s))
        #: source ("imu", "axis/steer", ...) -> receive time of its newest sample
        self.last_seen: dict[str, int] = {}
        #: the first period's time: staleness counts from here at the earliest, because samples
        #: buffered before the run (while the drives armed, or a lock-step bike waited) carry
        #: the older times of the build, not a silent sensor
        self._first_ns: int | None = None
        #: the newest finite measurements the exit manoeuvre steers on: the steer angle, the rear
        #: wheel speed (rad/s) and the attitude (roll and roll rate finite)
        self.steer_rad = math.nan
        self.steer_rate_rad_s = math.nan
        self.rear_rad_s = math.nan
        self.attitude: AttitudeSample | None = None
        #: per IMU (ImuSample.imu_index): [last values, since when identical (None: changing), newest t_ns]
        self._imus: dict[int, list] = {}
        #: per IMU: (sample time on its device clock, forward specific force) of the front-lift window
        self._forward: dict[int, list[tuple[int, float]]] = {}
        self._lift_window_ns = s(config.front_lift_window_s)
        self._nonfinite: list[str] = []
        self._implausible: list[tuple[int, str]] = []  # (time, detail) of refused CAN values in the window
        self._implausible_new = False
        #: CAN values refused as implausible during the run
        self.implausible_count = 0
        self._axis_faults: dict[str, tuple[int, str]] = {}  # source -> (bad heartbeats in a row, last detail)
        self._bus_v: dict[str, float] = {}
        self._had_estimate = False
        self._estimate_problem: str | None = None
        self._roll_rad: float | None = None
        self.late_streak = 0
        self.failure_streak = 0
        self._last_stats: SolverStats | None = None
        self.overruns = 0
        self.overrun_streak = 0
        self._last_start: int | None = None
        self._t_ns = 0

    def observe(
        self,
        t_ns: int,
        start_ns: int,
        frame: SensorFrame,
        estimate: StateEstimate | None,
        unusable: str | None,
        stats: SolverStats | None,
    ) -> None:
        """Take one period: its read time ``t_ns``, its start ``start_ns``, the frame, the estimate,
        why the loop could not use it (None: usable), the previous period's solver statistics."""
        self._t_ns = t_ns
        if self._first_ns is None:
            self._first_ns = t_ns
        self._nonfinite = []
        self._implausible_new = False
        for msg in frame.messages:
            self._sample(msg)
        window_ns = int(round(self.config.implausible_window_s * 1e9))
        self._implausible = [(t, d) for t, d in self._implausible if t_ns - t <= window_ns]
        if estimate is not None and unusable is None and not all(math.isfinite(v) for v in estimate.x):
            unusable = "non-finite estimate"
        if unusable is None and estimate is not None:
            self._had_estimate = True
            self._roll_rad = estimate.roll_rad
        self._estimate_problem = unusable if self._had_estimate else None
        self._solver(stats)
        if self._last_start is not None:
            if start_ns - self._last_start > OVERRUN_FACTOR * self.period_ns:
                self.overruns += 1
                self.overrun_streak += 1
            else:
                self.overrun_streak = 0
        self._last_start = start_ns

    def _sample(self, msg: Any) -> None:
        if isinstance(msg, ImuSample):
            values = (
                msg.gyro_x_rad_s,
                msg.gyro_y_rad_s,
                msg.gyro_z_rad_s,
                msg.accel_x_m_s2,
                msg.accel_y_m_s2,
                msg.accel_z_m_s2,
            )
            if not all(math.isfinite(v) for v in values):
                self._nonfinite.append(f"imu {msg.device_id}")
                return  # a broken sample does not count as the source being alive
            self._seen("imu", msg.t_ns)  # any IMU: the stream is silent only when every IMU is
            imu = self._imus.setdefault(msg.imu_index, [None, None, msg.t_ns])
            imu[2] = max(imu[2], msg.t_ns)
            if values == imu[0]:
                if imu[1] is None:
                    imu[1] = msg.t_ns
            else:
                imu[0], imu[1] = values, None
            if self.config.front_lift_accel_m_s2:
                window = self._forward.setdefault(msg.imu_index, [])
                window.append((msg.sample_time_ns, msg.accel_x_m_s2))
                # the samples of the window and the last one before it: the window is covered at any rate
                while len(window) > 1 and window[1][0] <= msg.sample_time_ns - self._lift_window_ns:
                    window.pop(0)
        elif isinstance(msg, AttitudeSample):
            if math.isfinite(msg.roll_rad) and math.isfinite(msg.roll_rate_rad_s):
                self.attitude = msg
            if not all(
                math.isfinite(v)
                for v in (msg.roll_rad, msg.pitch_rad, msg.roll_rate_rad_s, msg.yaw_rate_rad_s)
            ):
                self._nonfinite.append(f"attitude {msg.device_id}")
        elif isinstance(msg, AxisFeedback):
            if msg.axis == "steer" and math.isfinite(msg.position_rad):
                self.steer_rad = msg.position_rad
                if math.isfinite(msg.velocity_rad_s):
                    self.steer_rate_rad_s = msg.velocity_rad_s
            elif msg.axis == "rear" and math.isfinite(msg.velocity_rad_s):
                self.rear_rad_s = msg.velocity_rad_s
            # A wheel's angle is no state of the paper's model and some back-ends leave it NaN
            # (not measured); the steer's angle and every velocity are states.
            if (
                not math.isfinite(msg.velocity_rad_s)
                or math.isinf(msg.position_rad)
                or (msg.axis == "steer" and not math.isfinite(msg.position_rad))
            ):
                self._nonfinite.append(f"axis/{msg.axis} encoder")
                return
            self._seen(f"axis/{msg.axis}", msg.t_ns)
        elif isinstance(msg, SourceHealth) and msg.is_refused_value:
            # drivers.odrive.axis.Plausibility refused a decoded value (the message is not in the frame)
            self._implausible.append((msg.t_ns, msg.detail))
            self._implausible_new = True
            self.implausible_count += 1
        elif isinstance(msg, SourceHealth) and msg.source.startswith("axis/"):
            # A silent heartbeat is the staleness watchdog's (the encoder stream shows it);
            # anything else not ok is a drive fault: error bits, error flags, left closed loop.
            if msg.detail.startswith("silent"):
                return
            count, _ = self._axis_faults.get(msg.source, (0, ""))
            self._axis_faults[msg.source] = (
                (count + 1, f"{msg.source}: {msg.detail}") if not msg.ok else (0, "")
            )
        elif isinstance(msg, BusVoltage):
            self._bus_v[msg.source] = msg.voltage_v

    def _seen(self, source: str, t_ns: int) -> None:
        # The newest time, not the last message's: a frame's messages come grouped by link,
        # not sorted by time.
        self.last_seen[source] = max(t_ns, self.last_seen.get(source, t_ns))

    def _imu_ok(self, index: int) -> bool:
        imu = self._imus.get(index)
        return imu is not None and self._t_ns - imu[2] <= self._hold_ns and imu[1] is None

    def _imu_stuck_s(self, index: int) -> float:
        """How long IMU ``index`` has sent identical samples (s; 0: it has not)."""
        imu = self._imus[index]
        return 0.0 if imu[1] is None else (imu[2] - imu[1]) / 1e9

    def imu_trusted(self) -> bool:
        """The IMU whose lane ATTITUDE is (the primary, index 0, or the only one) is neither stuck
        (identical samples) nor silent past ``stale_hold_s`` now: ATTITUDE may be steered on."""
        return self._imu_ok(min(self._imus)) if self._imus else False

    def _imu_requests(self) -> list[Request]:
        """An IMU stuck: a controlled stop when no other IMU is live (neither stuck nor silent), else a
        warning (the estimator votes it out); an IMU of several silent while another is live: a warning
        (every IMU silent is the "imu" source's staleness)."""
        cfg, out = self.config, []
        stuck = [i for i in sorted(self._imus) if self._imu_stuck_s(i) * 1e9 >= self._stuck_ns]
        live = [
            i for i in sorted(self._imus) if i not in stuck and self._t_ns - self._imus[i][2] <= self._hold_ns
        ]
        for i in stuck:
            name = "imu" if len(self._imus) == 1 else f"imu {i}"
            text = (
                f"{name} stuck: identical samples for {self._imu_stuck_s(i):.3f} s "
                f"(imu_stuck_s {cfg.imu_stuck_s:g} s)"
            )
            if live:
                out.append(Request(Step.WARN, f"{text}; imu {live[0]} live"))
            elif i == stuck[-1]:
                out.append(Request(Step.STOP, text))
        for i, imu in sorted(self._imus.items()):
            others = [j for j in live if j != i]
            age = self._t_ns - imu[2]
            if others and age > self._warn_ns:
                out.append(Request(Step.WARN, f"imu {i} silent for {age / 1e9:.3f} s; imu {others[0]} live"))
        return out

    def _front_lift_requests(self) -> list[Request]:
        """A controlled stop when every live IMU (neither stuck nor silent) reads a mean forward specific
        force above ``front_lift_accel_m_s2`` over the last ``front_lift_window_s``: a sustained push,
        not a landing's few-ms spike (their agreement: one faulty IMU does not stop the run)."""
        limit = self.config.front_lift_accel_m_s2
        means = [
            _window_mean(window, self._lift_window_ns)
            for i, window in sorted(self._forward.items())
            if window[-1][0] - window[0][0] >= self._lift_window_ns and self._imu_ok(i)
        ]
        if not limit or not means or min(means) <= limit:
            return []
        return [
            Request(
                Step.STOP,
                f"front tyre lifting: forward specific force {min(means):.2f} m/s^2 over "
                f"{self.config.front_lift_window_s * 1e3:g} ms (front_lift_accel_m_s2 {limit:g}: "
                "a sudden grip pitches the robot over its rear tyre)",
            )
        ]

    def _solver(self, stats: SolverStats | None) -> None:
        if stats is None or stats is self._last_stats:
            return
        self._last_stats = stats
        self.late_streak = self.late_streak + 1 if stats.late else 0
        self.failure_streak = self.failure_streak + 1 if not stats.success else 0

    def requests(self) -> list[Request]:
        """What the watchdogs ask for this period (empty: all is well)."""
        cfg, t, out = self.config, self._t_ns, []
        for source, seen in self.last_seen.items():
            age = t - max(seen, self._first_ns if self._first_ns is not None else seen)
            stop = (
                (self._imu_stop_ns, "imu_stale_stop_s")
                if source == "imu"
                else (self._stop_ns, "stale_stop_s")
            )
            for limit, step, key in (
                (stop[0], Step.STOP, stop[1]),
                (self._hold_ns, Step.HOLD, "stale_hold_s"),
                (self._warn_ns, Step.WARN, "stale_warn_s"),
            ):
                if age > limit:
                    out.append(
                        Request(step, f"{source} silent for {age / 1e9:.3f} s ({key} {limit / 1e9:g} s)")
                    )
                    break
        out.extend(self._imu_requests())
        if len(self._implausible) >= cfg.implausible_stop_count:
            n = len(self._implausible)
            out.append(
                Request(
                    Step.STOP,
                    f"{n} implausible CAN value{'s' if n > 1 else ''} within "
                    f"{cfg.implausible_window_s:g} s (implausible_stop_count "
                    f"{cfg.implausible_stop_count}: a node corrupts frames past the CRC, "
                    f"its setpoints may be too): {self._implausible[-1][1]}",
                )
            )
        elif self._implausible_new:
            out.append(Request(Step.WARN, self._implausible[-1][1]))
        if self._nonfinite:
            out.append(
                Request(Step.HOLD, "non-finite sample from " + ", ".join(sorted(set(self._nonfinite))))
            )
        if self._estimate_problem is not None:
            out.append(Request(Step.HOLD, f"no usable estimate ({self._estimate_problem})"))
        for streak, limit, what, key in (
            (self.late_streak, cfg.deadline_miss_streak, "late MPC solves", "deadline_miss_streak"),
            (self.failure_streak, cfg.solver_failure_streak, "failed MPC solves", "solver_failure_streak"),
        ):
            if streak >= limit:
                out.append(Request(Step.HOLD, f"{streak} {what} in a row ({key} {limit})"))
            elif streak:
                out.append(Request(Step.WARN, f"{streak} {what} in a row"))
        if self.overrun_streak >= cfg.overrun_streak:
            out.append(
                Request(
                    Step.HOLD,
                    f"{self.overrun_streak} loop period overruns in a row "
                    f"(overrun_streak {cfg.overrun_streak})",
                )
            )
        elif self.overrun_streak:
            out.append(Request(Step.WARN, f"loop period overrun (> {OVERRUN_FACTOR:g} periods)"))
        for count, detail in self._axis_faults.values():
            if count >= cfg.axis_error_heartbeats:
                out.append(Request(Step.ESTOP, f"{detail} ({count} heartbeats)"))
            elif count:
                out.append(Request(Step.HOLD, f"{detail} (unconfirmed: {count} heartbeat)"))
        for source, volts in self._bus_v.items():
            if cfg.min_bus_voltage_v and volts < cfg.min_bus_voltage_v:
                out.append(
                    Request(
                        Step.STOP,
                        f"{source} bus voltage {volts:.2f} V (min_bus_voltage_v {cfg.min_bus_voltage_v:g})",
                    )
                )
            elif cfg.bus_voltage_warn_v and volts < cfg.bus_voltage_warn_v:
                out.append(
                    Request(
                        Step.WARN,
                        f"{source} bus voltage {volts:.2f} V (bus_voltage_warn_v {cfg.bus_voltage_warn_v:g})",
                    )
                )
        out.extend(self._front_lift_requests())
        if self._roll_rad is not None and abs(self._roll_rad) > math.radians(cfg.roll_limit_deg):
            out.append(
                Request(
                    Step.STOP,
                    f"|roll| {math.degrees(abs(self._roll_rad)):.1f} deg "
                    f"(roll_limit_deg {cfg.roll_limit_deg:g})",
                )
            )
        return out


def _window_mean(window: list[tuple[int, float]], window_ns: int) -> float:
    """The time-weighted mean of ``window``'s values ((sample time ns, value), oldest first, its first
    sample at or before the window's start) over the last ``window_ns`` before its newest sample: each
    sample stands for the time since the one before it, clipped to the window.

    Why a mean and not every sample: the rear drive's velocity setpoint steps once a control period,
    and the forward force dips for the 2-4 ms before each step (the virtual bike's 0.60 floor: 4-6 m/s^2
    with dips to 4.0), so a window's smallest sample told a sudden grip from a held drift too late."""
    start = window[-1][0] - window_ns
    total = weight = 0.0
    for (t_before, _), (t, value) in zip(window, window[1:]):
        w = t - max(t_before, start)
        if w > 0:
            total += w * value
            weight += w
    return total / weight if weight > 0 else window[-1][1]


class ExitManoeuvre:
    """The controlled stop's command: upright by steering into the lean, rear wheel ramped down.

    With a trusted roll measurement (the flight controller's attitude, or a usable estimate)
    the steer follows a bicycle's balance law, steering into the lean:

        delta_des = s(omega_r) * (stop_roll_gain * phi + stop_roll_rate_gain * phidot)
        deltadot  = clip((delta_des - delta) / stop_steer_time_constant_s, +-stop_steer_rate_rad_s)

    (s: :meth:`gain_scale`, 1 above ``stop_gain_rear_rad_s``; the command is the mean of this period's
    deltadot and the last one's, a zero at the Nyquist frequency where the roll-rate feedback rang
    through frames), which takes the robot out of the drift's counter-steer (delta < 0 at phi > 0 in a
    right turn) toward upright. Without one (a stuck or silent IMU) and with ``free_steer`` (the steer
    drive takes a torque and ``stop_free_steer`` is on) the steer goes to torque control on the steer
    encoder alone, for the rest of the stop:

        T = k^2 * stop_torque_gain_nm_rad * delta - k * stop_torque_damping_nms_rad * deltadot
        k = |omega_r| / stop_gain_rear_rad_s

    (:attr:`steer_torque_nm`, N m on the steer joint): a light positive feedback on the steer angle, so
    that the steer the fork's trail and the front assembly's mass turn into a lean is reinforced, which
    rights the bike through the centripetal moment without any roll measurement (docs/deploy.md, "One
    IMU, and it fails"). Otherwise the steer is released toward zero at ``stop_release_rate_rad_s``
    (open loop). The rear wheel speed is ramped down (:meth:`rear_ramp`): at ``stop_decel_rad_s2`` to
    ``stop_end_rear_rad_s``; in the free-steer exit at ``stop_torque_decel_rad_s2`` to
    ``stop_torque_end_rear_rad_s``, then braked at ``stop_torque_brake_rad_s2`` to rest with the torque
    law still on (that key 0: it ends at ``stop_torque_end_rear_rad_s``). The manoeuvre is done once it
    is down to :attr:`end_rear_rad_s` (by default at rest: below about 1 m/s the robot is too slow to
    balance by steering, and its stand holds it; the drives go idle) and, while it steers on a roll
    measurement, the robot is upright within ``stop_end_roll_deg`` (until then it keeps balancing at
    that speed: drives idle at 30 deg of lean would drop it). What this does on the MuJoCo bike is in
    docs/deploy.md.

    Args:
        config: the ``[safety]`` keys.
        period_s: the control period.
        steer_rad: the steer angle at the start (rad; NaN: unknown, the steer is held).
        rear_wheel_rad_s: the rear wheel speed at the start (the last command applied).
        free_steer: the steer drive can take a torque (the back-end's ``supports_steer_torque``); the
            free-steer exit is used without a trusted roll when ``stop_free_steer`` is on too.
        lean_rad: the last roll measured (rad; NaN: none): the side the lean-out's target is on.
    """

    #: stop_gain_rear_rad_s's default, the free-steer law's reference speed when that key is 0 (rad/s)
    TORQUE_REFERENCE_REAR_RAD_S = 14.0

    def __init__(
        self,
        config: FailsafeConfig,
        period_s: float,
        steer_rad: float,
        rear_wheel_rad_s: float,
        free_steer: bool = False,
        lean_rad: float = math.nan,
    ) -> None:
        self.config = config
        self.can_free_steer = free_steer and config.stop_free_steer
        #: the steer torque of the free-steer exit this period (N m on the joint), None: not in it
        self.steer_torque_nm: float | None = None
        #: when the free-steer exit began (ns), None: it did not
        self.free_steer_since_ns: int | None = None
        self.start_ns: int | None = None  # the first period's time
        #: the lean-out's steer target (rad, paper signs): stop_lean_out_steer_rad toward the last
        #: trusted lean's side (the drift's turn), 0 where there was none
        self.lean_out_rad = (
            config.stop_lean_out_steer_rad * math.copysign(1.0, lean_rad) if math.isfinite(lean_rad) else 0.0
        )
        self.dt = period_s
        self.steer_rad = steer_rad
        self.rear = rear_wheel_rad_s if math.isfinite(rear_wheel_rad_s) else 0.0
        self.feedback_periods = 0  # periods steered on a roll measurement (the rest: open loop)
        self._last_law: float | None = None  # the balance law's steer rate in the last period (rad/s)
        self.roll_rad = math.nan  # the newest roll it steered on (NaN: open loop)

    def command(
        self,
        t_ns: int,
        steer_rad: float | None,
        roll: tuple[float, float] | None = None,
        steer_rate_rad_s: float = math.nan,
    ) -> MotorCommand:
        """The command for this period, given the newest measured steer (None/NaN: integrate our
        own), (roll rad, roll rate rad/s) when a trusted measurement is there, and the measured steer
        rate (rad/s; the free-steer exit's damping). In the free-steer exit the command's steer rate is
        the measured one (what the steer did; the drive takes :attr:`steer_torque_nm` instead)."""
        cfg = self.config
        if self.start_ns is None:
            self.start_ns = t_ns
        measured = steer_rad is not None and math.isfinite(steer_rad)
        if measured:
            self.steer_rad = steer_rad
        rate = 0.0
        trusted = roll is not None and all(math.isfinite(v) for v in roll)
        lean_out = self.can_free_steer and not trusted and self.in_lean_out(t_ns)
        if self.can_free_steer and not trusted and not lean_out and self.free_steer_since_ns is None:
            self.free_steer_since_ns = t_ns  # latched: the drive stays in torque control
        if lean_out:
            self.roll_rad = math.nan
            self._last_law = None
            if math.isfinite(self.steer_rad):
                limit = cfg.stop_lean_out_rate_rad_s
                wanted = (self.lean_out_rad - self.steer_rad) / cfg.stop_steer_time_constant_s
                rate = max(-limit, min(limit, wanted))
                if not measured:
                    self.steer_rad += rate * self.dt
        elif self.free_steer_since_ns is not None:
            self.roll_rad = math.nan
            self._last_law = None
            self.steer_torque_nm = self.free_steer_torque(steer_rad, steer_rate_rad_s)
            rate = steer_rate_rad_s if math.isfinite(steer_rate_rad_s) else 0.0
        elif math.isfinite(self.steer_rad):
            if trusted:
                self.roll_rad = roll[0]
                target = self.gain_scale() * (
                    cfg.stop_roll_gain * roll[0] + cfg.stop_roll_rate_gain * roll[1]
                )
                limit, wanted = (
                    cfg.stop_steer_rate_rad_s,
                    (target - self.steer_rad) / cfg.stop_steer_time_constant_s,
                )
                self.feedback_periods += 1
                law = max(-limit, min(limit, wanted))
                # The mean of this period's law and the last one's: a zero at the Nyquist frequency,
                # where the roll-rate feedback rang through frames (the estimate a period old): the
                # measured roll rate alternated +-0.7 rad/s from one period to the next and the steer
                # rate +-6 rad/s with it (the same cure as the full run's exit, docs/full_run.md).
                last, self._last_law = self._last_law, law
                rate = law if last is None else 0.5 * (law + last)
            else:
                self.roll_rad = math.nan
                self._last_law = None
                # Reach zero within this period at most, never faster than the release rate.
                rate = max(
                    -cfg.stop_release_rate_rad_s, min(cfg.stop_release_rate_rad_s, -self.steer_rad / self.dt)
                )
            if not measured:
                self.steer_rad += rate * self.dt
        decel, end = self.rear_ramp()
        if abs(self.rear) > end:
            self.rear = math.copysign(max(end, abs(self.rear) - decel * self.dt), self.rear)
        return MotorCommand(t_ns, rate, self.rear)

    def rear_ramp(self) -> tuple[float, float]:
        """This period's rear wheel deceleration (rad/s^2) and the speed its segment of the ramp ends at
        (rad/s).

        With a roll, or before the free steer: ``stop_decel_rad_s2`` down to ``stop_end_rear_rad_s``. In
        the free-steer exit: ``stop_torque_decel_rad_s2`` down to ``stop_torque_end_rear_rad_s`` (slow:
        the law's weave settles), then ``stop_torque_brake_rad_s2`` down to rest (below about 1.0 m/s the
        law no longer holds the lean: the brake takes the robot through that band onto its stand); with
        ``stop_torque_brake_rad_s2`` 0 the slow ramp's end is the end.
        """
        cfg = self.config
        if self.free_steer_since_ns is None:
            return cfg.stop_decel_rad_s2, cfg.stop_end_rear_rad_s
        if abs(self.rear) > cfg.stop_torque_end_rear_rad_s:
            return cfg.stop_torque_decel_rad_s2, cfg.stop_torque_end_rear_rad_s
        return cfg.stop_torque_brake_rad_s2, self.end_rear_rad_s

    def in_lean_out(self, t_ns: int) -> bool:
        """``t_ns`` is within ``stop_lean_out_s`` of the manoeuvre's first period and the free steer has
        not begun."""
        return self.free_steer_since_ns is None and (
            self.start_ns is None or t_ns - self.start_ns < self.config.stop_lean_out_s * 1e9
        )

    def free_steer_ramp_text(self) -> str:
        """The free-steer exit's rear wheel ramp in words (the ``failsafe-exit`` event, the summary):
        "down to 15 rad/s of rear wheel speed, then braked at 7 rad/s^2 to rest"."""
        cfg = self.config
        text = f"down to {cfg.stop_torque_end_rear_rad_s:g} rad/s of rear wheel speed"
        if cfg.stop_torque_brake_rad_s2:
            text += f", then braked at {cfg.stop_torque_brake_rad_s2:g} rad/s^2 to rest"
        return text

    @property
    def end_rear_rad_s(self) -> float:
        """The rear wheel speed the stop ends at (rad/s): ``stop_end_rear_rad_s``; in the free-steer exit
        0 (at rest, braked at ``stop_torque_brake_rad_s2``), or ``stop_torque_end_rear_rad_s`` without
        that brake (the key 0)."""
        cfg = self.config
        if self.free_steer_since_ns is None:
            return cfg.stop_end_rear_rad_s
        return 0.0 if cfg.stop_torque_brake_rad_s2 else cfg.stop_torque_end_rear_rad_s

    def free_steer_torque(self, steer_rad: float | None, steer_rate_rad_s: float) -> float:
        """The free-steer exit's steer torque (N m on the joint) for the measured steer angle (rad) and
        rate (rad/s) at the commanded rear wheel speed; 0 (the steer free) where the angle is not
        measured, no damping where the rate is not."""
        cfg = self.config
        if steer_rad is None or not math.isfinite(steer_rad):
            return 0.0
        k = abs(self.rear) / (cfg.stop_gain_rear_rad_s or self.TORQUE_REFERENCE_REAR_RAD_S)
        torque = cfg.stop_torque_gain_nm_rad * k * k * steer_rad
        if math.isfinite(steer_rate_rad_s):
            torque -= cfg.stop_torque_damping_nms_rad * k * steer_rate_rad_s
        return torque

    def gain_scale(self) -> float:
        """The balance law's gain factor at the commanded rear wheel speed: (stop_gain_rear_rad_s /
        |omega_r|)^2 below ``stop_gain_rear_rad_s``, at most ``stop_gain_scale_max``, else 1
        (dimensionless).

        Why the square: the linear rolling bicycle (docs/full_run.md, the balance controller)
        rights itself by the moment m h v^2 / b cos(lambda) delta, so steering delta = k phi
        beats gravity's m g h phi only while k > g b / (v^2 cos(lambda)) (on the paper's robot
        2.0 rad/rad at 1.47 m/s, 6.8 at 0.8 m/s). Scaling the gains by 1 / v^2 keeps that
        margin at every speed; the commanded rear speed stands in for v (the rear tyre grips
        again as the manoeuvre slows it, and above the threshold, where it may still slide, the
        factor is 1).
        """
        knee = self.config.stop_gain_rear_rad_s
        rear = abs(self.rear)
        if knee <= 0.0 or rear >= knee:
            return 1.0
        return min(self.config.stop_gain_scale_max, (knee / max(rear, 1e-3)) ** 2)

    @property
    def done(self) -> bool:
        """The rear wheel is commanded down to ``stop_end_rear_rad_s`` and the roll it steers on (if
        any) is within ``stop_end_roll_deg``."""
        upright = not math.isfinite(self.roll_rad) or abs(self.roll_rad) <= math.radians(
            self.config.stop_end_roll_deg
        )
        return abs(self.rear) <= self.end_rear_rad_s and upright


@dataclass
class LadderReport:
    """The summary of a run's ladder: the highest step reached, when and why, and every transition."""

    highest: Step = Step.NORMAL
    highest_t_ns: int | None = None
    highest_cause: str = ""
    transitions: list[Transition] = field(default_factory=list)
    #: how the controlled stop steered when it did not steer on the roll ("" otherwise)
    exit_mode: str = ""

    def as_dict(self, start_ns: int = 0) -> dict:
        """JSON-ready: ``highest_step``, ``highest_step_level``, ``reached_at_s`` (from ``start_ns``),
        ``cause``, ``transitions`` (each ``{t_s, from, to, cause}``)."""
        at = None if self.highest_t_ns is None else (self.highest_t_ns - start_ns) / 1e9
        return {
            "highest_step": self.highest.label,
            "highest_step_level": int(self.highest),
            "reached_at_s": at,
            "cause": self.highest_cause,
            **({"exit": self.exit_mode} if self.exit_mode else {}),
            "transitions": [
                {
                    "t_s": (tr.t_ns - start_ns) / 1e9,
                    "from": tr.before.label,
                    "to": tr.after.label,
                    "cause": tr.cause,
                }
                for tr in self.transitions
            ],
        }


class FailsafeLadder:
    """The ladder: watchdog requests in, the step to act on out (see the module docstring).

    Args:
        config: the ``[safety]`` keys.
        period_s: the control period (refused when the drives' watchdog would not survive it).
    """

    def __init__(self, config: FailsafeConfig, period_s: float) -> None:
        config.check_period(period_s)
        self.config = config
        self.period_s = period_s
        self.watchdogs = Watchdogs(config, period_s)
        self.step = Step.NORMAL
        self.report = LadderReport()
        self._since_ns: int | None = None  # when the current step was entered
        self._clear = 0
        self._causes = ""
        self.manoeuvre: ExitManoeuvre | None = None
        self.ended: str | None = None  # why the ladder ended the run (controlled stop complete, Estop)

    def observe(
        self,
        t_ns: int,
        start_ns: int,
        frame: SensorFrame,
        estimate: StateEstimate | None,
        unusable: str | None,
        stats: SolverStats | None,
    ) -> list[Transition]:
        """One period's observations (see :meth:`Watchdogs.observe`); returns the transitions it caused."""
        self.watchdogs.observe(t_ns, start_ns, frame, estimate, unusable, stats)
        return self.decide(t_ns, self.watchdogs.requests())

    def decide(self, t_ns: int, requests: Iterable[Request]) -> list[Transition]:
        """Move the ladder for ``requests`` at ``t_ns`` (the rules of the module docstring)."""
        requests = sorted(requests, key=lambda r: -int(r.step))
        top = requests[0] if requests else Request(Step.NORMAL, "")
        # Every cause at the top step, not only the first (two silent sources are both named).
        top = (
            Request(top.step, "; ".join(r.cause for r in requests if r.step == top.step)) if requests else top
        )
        moves: list[Transition] = []
        if (
            self.step == Step.HOLD
            and top.step <= Step.HOLD
            and self._since_ns is not None
            and t_ns - self._since_ns > self.config.hold_max_s * 1e9
        ):
            top = Request(
                Step.STOP,
                f"held for {(t_ns - self._since_ns) / 1e9:.2f} s (hold_max_s "
                f"{self.config.hold_max_s:g}): {self._causes}",
            )
        if (
            self.step == Step.STOP
            and self._since_ns is not None
            and top.step < Step.ESTOP
            and t_ns - self._since_ns > self.config.stop_max_s * 1e9
        ):
            top = Request(
                Step.ESTOP, f"controlled stop not complete after {self.config.stop_max_s:g} s (stop_max_s)"
            )
        if top.step > self.step:
            moves.append(self._move(t_ns, top.step, top.cause))
        elif top.step < self.step and self.step in (Step.WARN, Step.HOLD):
            self._clear += 1
            if self._clear >= self.config.clear_periods:
                # Down to what is still asked for (a hold whose cause cleared while a warning stays: warn).
                cleared = f"{self.step.label} causes clear for {self._clear} periods"
                moves.append(
                    self._move(
                        t_ns,
                        top.step,
                        cleared if top.step == Step.NORMAL else f"{cleared}; still {top.cause}",
                    )
                )
        else:
            self._clear = 0
        return moves

    def _move(self, t_ns: int, step: Step, cause: str) -> Transition:
        transition = Transition(t_ns, self.step, step, cause)
        self.step, self._since_ns, self._clear = step, t_ns, 0
        if step >= Step.WARN:
            self._causes = cause
        if step > self.report.highest:
            self.report.highest, self.report.highest_t_ns, self.report.highest_cause = step, t_ns, cause
        self.report.transitions.append(transition)
        return transition

    def force(self, t_ns: int, step: Step, cause: str) -> Transition | None:
        """Move to ``step`` at once (an operator's Ctrl-C); nothing if the ladder is already there or
        higher."""
        return self._move(t_ns, step, cause) if step > self.step else None

    def state(self, t_ns: int) -> FailsafeState:
        """The ladder's state as a message (the ``/failsafe/state`` topic)."""
        return FailsafeState(t_ns, int(self.step), self.step.label, self._causes if self.step else "")


#: The poses the pre-arm check can expect (``[safety] prearm_pose``).
PREARM_POSES = ("auto", "upright", "stand", "drift", "any")


@dataclass(frozen=True)
class SafetyTable(FailsafeConfig):
    """``[safety]``: what must hold before the drives are armed, how a person stops them, and
    (inherited from :class:`~sttw_stack.loop.failsafe.FailsafeConfig`) the loop's watchdog and
    failsafe-ladder thresholds, ``min_bus_voltage_v`` among them (one key for both uses: the
    pre-arm check and the running watchdog refuse the same voltage).

    The pre-arm keys are read by the run layer (``sttw run``) for back-ends with drives
    (``requires_arming``); every pre-arm check and its reason text is listed in docs/deploy.md.

    Attributes:
        prearm: run the pre-arm checks before arming (false: arm without them; for a bench
            that knowingly lacks a sensor, never on a robot that can fall).
        prearm_window_s: how long the checks listen (s, I/O clock) before arming.
        prearm_pose: the pose the robot must be in when it is armed: "auto" (the back-end's
            known start: the in-process virtual bike is held in its drift, or upright for a start
            at rest; a robot or a bike in another process is expected "upright"), "upright" (|roll| within
            ``prearm_max_roll_rad``, body rates and wheel speeds near zero: standing still,
            held or on its stand), "stand" (upright and the frame still, the wheels free and
            not checked: on a bring-up stand), "drift" (held in the configured start drift:
            roll into the turn, counter-steer, both wheels rolling forward; the virtual bike's
            start) or "any" (no pose check).
        prearm_max_roll_rad: |roll| limit of "upright" and "stand" (rad).
        prearm_max_rate_rad_s: |roll rate| and |yaw rate| (gyro) limit of "upright" and "stand" (rad/s).
        prearm_max_wheel_rad_s: |wheel speed| limit of "upright" (rad/s).
        min_bus_voltage_v: (inherited) every node's bus voltage (Get_Bus_Voltage_Current) must
            be above this (V) to arm, and stay above it while running.
        imu_rate_tolerance: measured HIGHRES_IMU / ATTITUDE rates within this fraction of the
            requested ones.
        steer_range_rad: the fork's mechanical range (+-, rad): the steer axis' ``max_angle_rad``
            must lie within it.
        estop_key: a key that sends Estop when pressed at the terminal running ``sttw run``
            (stdin a TTY; "" disables it). Ctrl-C and SIGTERM always do.
    """

    prearm: bool = True
    prearm_window_s: float = 1.0
    prearm_pose: Literal["auto", "upright", "stand", "drift", "any"] = "auto"
    prearm_max_roll_rad: float = 0.087
    prearm_max_rate_rad_s: float = 0.2
    prearm_max_wheel_rad_s: float = 1.0
    imu_rate_tolerance: float = 0.2
    steer_range_rad: float = 0.7854  # 45 deg, the virtual bike's fork (sim_bridge.plant.mjcf.ActuatorLimits)
    estop_key: str = "e"

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in (
            "prearm_window_s",
            "prearm_max_roll_rad",
            "prearm_max_rate_rad_s",
            "prearm_max_wheel_rad_s",
            "steer_range_rad",
        ):
            if not getattr(self, key) > 0:
                raise ConfigError(f"{key}: expected a positive number, got {getattr(self, key)!r}")
        if not 0 < self.imu_rate_tolerance < 1:
            raise ConfigError(
                f"imu_rate_tolerance: expected a fraction in (0, 1), got {self.imu_rate_tolerance!r}"
            )
        if self.prearm_pose not in PREARM_POSES:
            raise ConfigError(
                f"prearm_pose: expected one of {', '.join(PREARM_POSES)}, got {self.prearm_pose!r}"
            )
        if len(self.estop_key) > 1 or self.estop_key in ("\x03", "\x04", "\n", "\r"):
            raise ConfigError(f'estop_key: expected one printable key or "" (none), got {self.estop_key!r}')
