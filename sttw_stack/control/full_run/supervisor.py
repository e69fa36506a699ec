"""The full-run phase supervisor: from rest, upright, into the target drift, hold it, out, stop.

Phases and the readable condition that ends each (every change is a ``"phase"`` event in the
loop's log, and every period publishes a :class:`~sttw_stack.core.msgs.PhaseState`):

``upright``
    Balanced riding by steering (:class:`~sttw_stack.control.full_run.balance.BalanceController`; below
    its lowest design speed the steer is held straight and the launch assist holds the frame).
    The rear wheel accelerates at ``launch_accel_m_s2`` to the entry speed (the target
    equilibrium's front-contact speed, -omega_f* r), then the bike rides a *pre-entry turn* in
    the drift's direction: yaw rate W_pre = min(0.75 |psidot*|, 0.6 mu g / v_entry) (a rolling
    turn below the rear tyre's grip). Ends (-> entry) when: the rolling speed (front speed x cos(steer): the
    rear contact's) within 3 % of the entry speed and yaw rate within 10 % of W_pre, held for 1 s.
``entry``
    The drift MPC (:class:`~sttw_stack.control.loop_controller.MPCController`) takes over.
    With ``entry_plan = "blend"`` (the default: measured faster into the drift, docs/full_run.md)
    the reference is the target equilibrium and the MPC's 0.6 s horizon plans the break-loose
    (rear wheel overspin and counter-steer) itself, warm-started from a straight blend of the
    riding state into the equilibrium. With ``"ocp"`` its reference is the planned entry
    (:mod:`sttw_stack.control.full_run.entry_plan`: an OCP on the drift model from the state the entry
    begins in to the target equilibrium, solved once and cached on disk), time-indexed from the
    entry's start, then the equilibrium.
    Ends (-> drift) when: the yaw rate's mean over the last 1 s is within 5 % of the target and
    the roll's within 5 deg of the reference's (means: on a tiled floor a held drift's yaw rate
    swings +-20 % around its target). Failsafe (-> exit): not there after ``entry_timeout_s``.
``drift``
    The same MPC, holding the drift. Ends (-> exit) after ``drift_s`` in the phase, on an
    operator stop request (:meth:`FullRunController.request_stop`; the deployment's controlled
    stop starts here), or by failsafe: ``fallback_exit_count`` (2) of
    the MPC's commands from its fallback within ``fallback_window_s`` (0.5 s) (a solver that keeps
    failing: the model no longer describes the robot; the RTI's regularised retries produced a
    plan and count only with ``failsafe_counts_retries``: counted, pairs of retries within 0.5 s
    ended healthy entries, docs/full_run.md), |roll| > 40 deg, or the drift lost
    (:meth:`FullRunController._drift_lost`): the yaw rate more than ``drift_lost_yaw_fraction``
    (60 %) below the target; or more than 60 % above it while still rising (against its value
    ``drift_lost_trend_s`` = 0.1 s before) although the steer is counter-steered at least as far as
    the drift's equilibrium: the controller already steers against the spin and the rear tyre no
    longer holds it (after a step from 0.3 to 0.2 the yaw rate went 1.47 -> 2.9 rad/s in 0.3 s
    with the counter-steer 3-6 deg beyond the drift's); or more than ``drift_lost_hard_fraction``
    (100 %) off, whatever the steer. A tiled floor's swings (measured to +70 % at -10 deg / 1.2
    rad/s, recovered) come while the controller has steered *less* than the drift's counter-steer
    and are falling again by the time it steers more: they pass.
``exit``
    Back to upright riding: the balance controller with its roll and steer references ramped
    from the state the exit began in (the drift's lean and counter-steer) to straight and upright
    over ``exit_ramp_s`` and the rear wheel commanded at the ground speed the
    exit began with (capped at the entry speed: the overspin stops, the rear tyre grips again)
    (``exit_plan = "ramp"``). With ``"ocp"`` the MPC first tracks the planned exit
    (:func:`~sttw_stack.control.full_run.entry_plan.plan_exit`: from the drift equilibrium to the model's
    lowest-slip state, solved before the run by :meth:`FullRunController.prepare`, cached) and
    hands over (an ``exit-handover`` event) to the balance controller riding straight when the
    measured rear slip (the model's kinematics from the estimate) is at the plan's floor, the
    plan is over, or by the entry/drift failsafe. Ends (-> braking) when: the ramp is done (no
    ramp after a handover) and |roll| < 5 deg and |yaw rate| < 0.1 rad/s, held for 0.5 s (or after 6 s).
``braking``
    Balanced riding while the rear wheel's speed ramps down at ``brake_decel_m_s2``. Ends
    (-> stopped) when: speed below 0.05 m/s with |roll| < 5 deg.
``stopped``
    Steer straight, rear wheel at rest; the run ends half a second later.

Speeds are the forward speed from the front wheel (v = -omega_f r; the front tyre always
rolls, on the paper's assumption (i)). Everything the conditions read is in the estimate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from sttw_stack.control.full_run.balance import SPEED_GRID_M_S, BalanceController, turn_lean
from sttw_stack.control.full_run.entry_plan import (
    ENTRY_PLANS,
    EXIT_PLANS,
    EntryPlan,
    EntryPlanConfig,
    EntryPlanError,
    ExitPlan,
    ExitPlanConfig,
    plan_entry,
    plan_exit,
    rear_slip_speed,
)
from sttw_stack.control.loop_controller import MPCController
from sttw_stack.control.mpc.controller import MODE_MPC
from sttw_stack.control.mpc.reference import Reference, ScheduleError
from sttw_stack.control.output import Controller, ControllerOutput
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import LoopEvent, MotorCommand, PhaseState, StateEstimate
from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium import ndesa

PHASES = ("upright", "entry", "drift", "exit", "braking", "stopped")
#: The phases in which the rear tyre rolls by design (balanced riding, at rest); in ``entry`` and
#: ``drift`` it slides. Published as :attr:`~sttw_stack.core.msgs.PhaseState.rear_tyre_rolls`: the EKF
#: holds its friction estimate there whatever slip it estimates (docs/ekf.md, "Rolling").
ROLLING_PHASES = frozenset({"upright", "exit", "braking", "stopped"})

#: How long the run goes on after ``stopped`` (s) before the loop's stop condition ends it.
STOPPED_LINGER_S = 0.5
#: Integral time (s) and clamp (rad/s) of the pre-entry turn's yaw-rate trim: the balance law's
#: turn (from the linear rolling model) yaws ~30 % slower on the MuJoCo bike; the trim removes that.
YAW_TRIM_TIME_S = 1.0
YAW_TRIM_MAX_RAD_S = 0.6
#: The pre-entry yaw band's floor (rad/s): 10 % of W_pre is 0.1 rad/s in the shipped turns, and
#: nothing when the entry starts from straight riding (``pre_entry_yaw_fraction = 0``).
PRE_ENTRY_YAW_BAND_MIN_RAD_S = 0.02
#: ``entry = "straight"``: the yaw band of straight riding before the roll-in (rad/s), as wide as the
#: shipped pre-entry turns' 10 % (through frames the EKF's yaw rate never held within 0.02 for 1 s).
STRAIGHT_YAW_BAND_RAD_S = 0.1
#: Steer held straight (below the balance speed, when stopped): steer rate = -steer / this (s).
STEER_HOLD_TIME_S = 0.1
#: ``entry``: "turn" (ride the settled pre-entry turn, then the MPC) or "straight" (ride straight,
#: then roll in: the balance law steps to the pre-entry turn and the MPC takes over as soon as the
#: lean reaches ``roll_in_fraction`` of that turn's, without waiting for the turn to settle).
ENTRIES: tuple[str, ...] = ("turn", "straight")


@dataclass(frozen=True)
class FullRunConfig:
    """The supervisor's settings (SI; see the module docstring for where each one acts).

    Only ``drift_s``, ``entry_speed_m_s``, ``stop_request_at_s`` and ``entry_plan`` are ``[controller]`` keys
    of a run configuration (validated there, :class:`~sttw_stack.app.config.ControllerTable`); the rest are
    the measured defaults of docs/full_run.md.
    """

    drift_s: float = 10.0
    entry_speed_m_s: float | None = None
    stop_request_at_s: float | None = None
    entry_plan: str = "blend"
    entry: str = "turn"
    roll_in_fraction: float = 0.8
    roll_in_timeout_s: float = 3.0
    entry_plan_config: EntryPlanConfig | None = None  # None: EntryPlanConfig.from_mpc(the MPC's config)
    exit_plan: str = "ramp"
    exit_plan_config: ExitPlanConfig | None = None  # None: ExitPlanConfig.from_mpc(the MPC's config)
    launch_accel_m_s2: float = 1.0
    brake_decel_m_s2: float = 0.5
    pre_entry_yaw_fraction: float = 0.75
    pre_entry_grip_fraction: float = 0.6
    speed_tol: float = 0.03
    pre_entry_yaw_tol: float = 0.10
    settle_s: float = 1.0
    drift_yaw_tol: float = 0.05
    drift_roll_tol_rad: float = math.radians(5.0)
    drift_hold_s: float = 1.0
    entry_timeout_s: float = 8.0
    fallback_exit_count: int = 2
    fallback_window_s: float = 0.5
    failsafe_counts_retries: bool = False
    failsafe_roll_rad: float = math.radians(40.0)
    drift_lost_yaw_fraction: float = 0.6
    drift_lost_trend_s: float = 0.1
    drift_lost_hard_fraction: float = 1.0
    exit_ramp_s: float = 0.5  # 1.5 s until the planned exit was measured against it: docs/full_run.md
    exit_timeout_s: float = 6.0
    upright_roll_rad: float = math.radians(5.0)
    upright_yaw_rad_s: float = 0.1
    upright_hold_s: float = 0.5
    stop_speed_m_s: float = 0.05

    def __post_init__(self) -> None:
        # The drift-lost condition's settings are read mid-run (a NaN trend window would raise inside
        # the drift phase, a negative band would end every drift at once): refused here, by name.
        for name in ("drift_lost_yaw_fraction", "drift_lost_trend_s", "drift_lost_hard_fraction"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (math.isfinite(value) and value > 0)
            ):
                raise UserError(f"FullRunConfig {name}: expected a positive finite number, got {value!r}")


class FullRunController(Controller):
    """The phase supervisor of the module docstring, behind the loop's :class:`Controller` interface.

    Args:
        mpc: the drift MPC controller for the target (its schedule's first target is the drift).
        params: the vehicle (for the balance law and speeds).
        dt_s: control period (s).
        config: the supervisor's settings.
        steer_rate_max_rad_s: clip of the balance law's steer-rate command.

    Attributes:
        phase: the current phase (one of :data:`PHASES`).
        phase_starts_ns: phase -> loop time it began (ns), for the phases reached.
        figures: measured figures of the run so far (see :meth:`summary`).

    Raises:
        ScheduleError: if the schedule's first target has no drift equilibrium.
    """

    has_own_stop = True  # the exit to upright riding and the braking are its own phases
    #: The phases in which the drift MPC commands (a tracked exit besides), and those among them that
    #: end by the entry's condition (the held drift reached): a subclass adds its own (the figure-8's
    #: switch between the drift and its mirror, :mod:`sttw_stack.control.full_run.figure_eight`).
    MPC_PHASES: frozenset[str] = frozenset({"entry", "drift"})
    ENTERING_PHASES: frozenset[str] = frozenset({"entry"})

    def __init__(
        self,
        mpc: MPCController,
        params: VehicleParams,
        dt_s: float,
        config: FullRunConfig | None = None,
        steer_rate_max_rad_s: float = 6.0,
    ) -> None:
        self.mpc = mpc
        self.params = params
        self.dt_s = dt_s
        self.config = config or FullRunConfig()
        if self.config.entry_plan not in ENTRY_PLANS:
            raise EntryPlanError(
                f"entry_plan: expected one of {', '.join(ENTRY_PLANS)}, got {self.config.entry_plan!r}"
            )
        if self.config.entry not in ENTRIES:
            raise EntryPlanError(f"entry: expected one of {', '.join(ENTRIES)}, got {self.config.entry!r}")
        if self.config.exit_plan not in EXIT_PLANS:
            raise EntryPlanError(
                f"exit_plan: expected one of {', '.join(EXIT_PLANS)}, got {self.config.exit_plan!r}"
            )
        self.balance = BalanceController(params, dt_s, steer_rate_max_rad_s=steer_rate_max_rad_s)
        steer, yaw = mpc.schedule(np.array([0.0]))
        self.target_steer_rad, self.target_yaw_rad_s = float(steer[0]), float(yaw[0])
        target = ndesa(self.target_steer_rad, self.target_yaw_rad_s, params)
        if not target.converged:
            raise ScheduleError(
                f"[targets]: no drift equilibrium at {math.degrees(self.target_steer_rad):.2f} deg, "
                f"{self.target_yaw_rad_s:.3f} rad/s for the full run"
            )
        self.target = target
        r = params.wheel_radius_m
        self.entry_speed_m_s = (
            self.config.entry_speed_m_s
            if self.config.entry_speed_m_s is not None
            else abs(target.front_wheel_rad_s) * r
        )
        self.mu: float | None = None
        self._plans: dict[str, EntryPlan | None] = {}  # "entry" / "exit" -> the plan solved ahead
        self._plan_errors: dict[str, str] = {}
        self.reset()

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        self.mpc.reset()
        self.phase = "upright"
        self.phase_starts_ns: dict[str, int] = {}
        self._start_ns: int | None = None
        self._phase_ns = 0
        self._held_since: int | None = None
        self._rear_cmd = 0.0  # the ramped rear wheel command (rad/s, paper sign: forward < 0)
        self._exit_from = (0.0, 0.0)  # (roll, steer) rad the exit's reference ramp starts from
        self._exit_last_rate: float | None = None  # the exit's balance law in the last period (rad/s)
        self._exit_speed = 0.0
        self._yaw_trim = 0.0
        self._roll_in_ns: int | None = None  # entry = "straight": when the roll-in began
        self._stop_reason: str | None = None
        self._entry_solve_s: list[float] = []  # the MPC's solve times (wall, s) during the entry
        self._window: list[tuple[float, float]] = []
        self._drift_yaws: list[float] = []  # the drift phase's yaw rates of the last drift_lost_trend_s
        self._fallbacks: list[int] = []  # loop times of the MPC's fallback commands in entry/drift
        self._pending: list[LoopEvent] = []
        self.figures: dict[str, float] = {"entry_peak_roll_deg": 0.0, "entry_peak_steer_deg": 0.0}
        self.drift_end_ns: int | None = None
        self.stopped_upright = False
        self._now_ns = 0
        self.entry_plan: EntryPlan | None = None  # the planned entry being tracked (entry_plan = "ocp")
        self.exit_plan: ExitPlan | None = None  # the planned exit being tracked (exit_plan = "ocp")
        self._exit_ramp_ns = 0  # the exit's reference ramp starts here (its start, or the plan's handover)
        self._exit_handover_ns: int | None = None

    def set_mu(self, mu: float | None) -> None:
        """Assume friction ``mu`` (None: the vehicle's) in the MPC and in the pre-entry turn's grip limit."""
        self.mu = mu
        self.mpc.set_mu(mu)
        self._plans = {}  # planned for another friction: plan again (prepare)

    def safe_command(self, t_ns: int) -> MotorCommand:
        """No estimate: in the MPC's phases its safe command; otherwise steer held, rear wheel at its ramp."""
        if self.phase in self.MPC_PHASES or self._tracking_exit():
            return self.mpc.safe_command(t_ns)
        return MotorCommand(t_ns, 0.0, self._rear_cmd)

    def request_stop(self, t_ns: int, reason: str = "operator stop request") -> None:
        """Ask for a controlled stop: from upright/entry/drift the run goes to exit (upright: to braking)
        at the next step. The deployment's controlled stop calls this."""
        if self._stop_reason is None and (self.phase == "upright" or self.phase in self.MPC_PHASES):
            self._stop_reason = reason
            self._pending.append(LoopEvent(t_ns, "stop-request", reason))

    def has_steady_state(self) -> bool:
        """A steady state to summarise only once the drift phase has begun (:attr:`steady_span_ns`)."""
        return self.steady_span_ns is not None

    @property
    def steady_span_ns(self) -> tuple[int, int] | None:
        """(start, end) loop times of the drift phase (its end: now while it lasts), None before it:
        the summary's steady state is the mean over its last 5 s."""
        start = self.phase_starts_ns.get("drift")
        if start is None:
            return None
        return start, self.drift_end_ns if self.drift_end_ns is not None else self._now_ns

    @property
    def finished(self) -> bool:
        """True once the run has been ``stopped`` for :data:`STOPPED_LINGER_S`."""
        start = self.phase_starts_ns.get("stopped")
        return start is not None and self._now_ns - start >= STOPPED_LINGER_S * 1e9

    # ------------------------------------------------------------------ the step
    def step(self, estimate: StateEstimate, t_ns: int) -> ControllerOutput:
        if self._start_ns is None:
            self._start_ns = t_ns
            self.phase_starts_ns["upright"] = t_ns
            self._phase_ns = t_ns
        self._now_ns = t_ns
        cfg = self.config
        if cfg.stop_request_at_s is not None and (t_ns - self._start_ns) / 1e9 >= cfg.stop_request_at_s:
            self.request_stop(t_ns, f"operator stop request (simulated at {cfg.stop_request_at_s:g} s)")
        speed = -estimate.front_wheel_rad_s * self.params.wheel_radius_m
        self._transition(estimate, t_ns, speed)
        stats = reference = None
        if self.phase in self.MPC_PHASES or self._tracking_exit():
            out = self.mpc.step(estimate, t_ns, self._phase_reference(t_ns))
            command, stats, reference = out.command, out.stats, out.reference
            if self.phase == "entry":
                f = self.figures
                f["entry_peak_roll_deg"] = max(f["entry_peak_roll_deg"], abs(math.degrees(estimate.roll_rad)))
                f["entry_peak_steer_deg"] = max(
                    f["entry_peak_steer_deg"], abs(math.degrees(estimate.steer_rad))
                )
                self._entry_solve_s.append(stats.solve_time_s)
            # A troubled step: a fallback command, or (failsafe_counts_retries) a solve the RTI
            # could only make with its regularised retry (sttw_stack.control.mpc.controller.RETRY_CONVEXIFY).
            # A retry is not a failure (it produced a plan): counted, single pairs of retries in
            # healthy entries ended runs; a lost drift is caught by the drift-lost yaw band.
            if stats.mode != MODE_MPC or (self.config.failsafe_counts_retries and self.mpc.mpc.retried):
                self._fallbacks.append(t_ns)
            self._rear_cmd = command.rear_wheel_rad_s
        else:
            command = MotorCommand(t_ns, self._balance_rate(estimate, speed, t_ns), self._rear_command(speed))
        if self.phase == "exit":
            self.figures["exit_peak_roll_deg"] = max(
                self.figures.get("exit_peak_roll_deg", 0.0), abs(math.degrees(estimate.roll_rad))
            )
        events, self._pending = tuple(self._pending), []
        phase_msg = PhaseState(
            t_ns,
            self.phase,
            (t_ns - self._phase_ns) / 1e9,
            speed,
            rear_tyre_rolls=self.phase in ROLLING_PHASES,
        )
        return ControllerOutput(command, stats, reference, events=events, messages=(phase_msg,))

    # ------------------------------------------------------------------ pieces
    def _troubled_kinds(self) -> str:
        """What the troubled-step failsafe counts (``failsafe_counts_retries``), for its event's text."""
        return (
            "fallback commands or regularised retries"
            if self.config.failsafe_counts_retries
            else "fallback commands"
        )

    def _pre_entry_yaw(self) -> float:
        """W_pre (rad/s, the drift's sign): 75 % of the target's yaw rate, below 60 % of the rolling grip."""
        mu = self.mu if self.mu is not None else self.params.friction_coefficient
        grip = self.config.pre_entry_grip_fraction * mu * self.params.gravity_m_s2 / self.entry_speed_m_s
        return math.copysign(
            min(self.config.pre_entry_yaw_fraction * abs(self.target_yaw_rad_s), grip), self.target_yaw_rad_s
        )

    def _yaw_reference(self, t_ns: int, est: StateEstimate) -> float:
        """The yaw rate the balance law rides now (rad/s): the pre-entry turn (plus its integral trim),
        or straight (the exit ramps its roll and steer references instead: :meth:`_balance_rate`)."""
        if self.phase == "upright":
            reached = abs(self._rear_cmd) * self.params.wheel_radius_m >= self.entry_speed_m_s - 1e-9
            if not reached:
                return 0.0
            w_pre = self._pre_entry_yaw()
            if self.config.entry == "straight":
                # Straight until the roll-in, then the pre-entry turn as a step. The trim integrates
                # toward straight riding (an estimated roll 0.7 deg off the truth rode a 0.22 rad/s
                # turn through frames with the EKF) and is frozen during the brief roll-in.
                if self._roll_in_ns is not None:
                    return w_pre + self._yaw_trim
                w_pre = 0.0
            self._yaw_trim = float(
                np.clip(
                    self._yaw_trim + self.dt_s / YAW_TRIM_TIME_S * (w_pre - est.yaw_rate_rad_s),
                    -YAW_TRIM_MAX_RAD_S,
                    YAW_TRIM_MAX_RAD_S,
                )
            )
            return w_pre + self._yaw_trim
        return 0.0

    def _balance_rate(self, est: StateEstimate, speed: float, t_ns: int) -> float:
        if self.phase == "stopped" or speed < self.balance.min_speed_m_s:
            return -est.steer_rad / STEER_HOLD_TIME_S  # too slow to steer-balance: steer straight
        if self.phase == "exit":
            # The roll and steer references ramp from the state the exit began in to upright and
            # straight. A yaw-rate reference ramped from the drift's (a rolling turn at 1.5 rad/s: steer
            # +20 deg against the drift's -15) asked for a 35 deg steer swing at once: the command
            # saturated at +6 rad/s and, with the servo's lag, rang at +-4.5 rad/s while the rear tyre
            # regained grip. Through frames (a period more of latency) the roll-rate feedback also
            # rang at the Nyquist frequency (+-6 rad/s, period 2 steps) as the rear tyre gripped: during
            # the ramp the command is the mean of this period's law and the last one's, which has a
            # zero there (only then: its half period of lag made the bike weave at 2.35 m/s, the
            # -10 deg / 1.2 rad/s exit, until the exit's timeout). Steer-rate ripple 1.44 (direct) /
            # 1.23 (frames, EKF) rad/s RMS -> 0.19 / 0.14-0.16 (docs/full_run.md, "The exit's steer rate").
            ramp_s = self._ramp_s()
            frac = max(0.0, 1.0 - (t_ns - self._exit_ramp_ns) / 1e9 / ramp_s) if ramp_s > 0 else 0.0
            roll_ref, steer_ref = (frac * v for v in self._exit_from)
            rate = self.balance.steer_rate_about(
                est.roll_rad, est.roll_rate_rad_s, est.steer_rad, speed, roll_ref, steer_ref
            )
            last, self._exit_last_rate = self._exit_last_rate, rate
            return rate if last is None or frac <= 0.0 else 0.5 * (rate + last)
        yaw_ref = self._yaw_reference(t_ns, est)
        return self.balance.steer_rate(est.roll_rad, est.roll_rate_rad_s, est.steer_rad, speed, yaw_ref)

    def _rear_command(self, speed: float) -> float:
        r, dt, cfg = self.params.wheel_radius_m, self.dt_s, self.config
        if self.phase == "upright":
            self._rear_cmd = max(self._rear_cmd - cfg.launch_accel_m_s2 * dt / r, -self.entry_speed_m_s / r)
        elif self.phase == "exit":
            # Roll at the ground speed the exit began with (the rear tyre grips again); a fixed
            # speed, since following the measured speed feeds back the rear's drive into it.
            self._rear_cmd = -self._exit_speed / r
        elif self.phase == "braking":
            self._rear_cmd = min(self._rear_cmd + cfg.brake_decel_m_s2 * dt / r, 0.0)
        else:
            self._rear_cmd = 0.0
        return self._rear_cmd

    def _held(self, condition: bool, t_ns: int, hold_s: float) -> bool:
        """``condition`` has been true continuously for ``hold_s`` (resets when false)."""
        if not condition:
            self._held_since = None
            return False
        if self._held_since is None:
            self._held_since = t_ns
        return t_ns - self._held_since >= hold_s * 1e9 - 1

    def _go(self, phase: str, t_ns: int, why: str) -> None:
        self._pending.append(LoopEvent(t_ns, "phase", f"{self.phase} -> {phase}: {why}"))
        if self.phase == "drift":
            self.drift_end_ns = t_ns  # the steady state is the drift phase's last 5 s
        self.phase = phase
        self.phase_starts_ns[phase] = t_ns
        self._phase_ns = t_ns
        self._held_since = None
        self._fallbacks = []
        self._window: list[tuple[float, float]] = []  # (yaw rate, roll) of the entry's last drift_hold_s
        self._drift_yaws = []

    def _transition(self, est: StateEstimate, t_ns: int, speed: float) -> None:
        cfg, phase = self.config, self.phase
        in_phase_s = (t_ns - self._phase_ns) / 1e9
        roll, yaw = est.roll_rad, est.yaw_rate_rad_s
        if phase == "upright":
            if self._stop_reason is not None:
                self._go("braking", t_ns, self._stop_reason)
                return
            if self._roll_in_ns is not None:
                self._roll_in(est, t_ns)
                return
            straight = self.config.entry == "straight"
            w_pre = 0.0 if straight else self._pre_entry_yaw()
            # The speed the launch ramp rode to is the rear contact's: in the rolling pre-entry turn
            # the front contact runs 1 / cos(steer) faster (2.8 % at its 13 deg), which left the
            # front speed itself at the band's edge, so encoder noise (--io frames) never held it.
            rolling = speed * math.cos(est.steer_rad)
            ok = (
                abs(rolling - self.entry_speed_m_s) <= cfg.speed_tol * self.entry_speed_m_s
                # (at least PRE_ENTRY_YAW_BAND_MIN: an entry from straight riding, W_pre = 0)
                and abs(yaw - w_pre)
                <= (
                    STRAIGHT_YAW_BAND_RAD_S
                    if straight
                    else max(cfg.pre_entry_yaw_tol * abs(w_pre), PRE_ENTRY_YAW_BAND_MIN_RAD_S)
                )
            )
            if self._held(ok, t_ns, cfg.settle_s):
                why = (
                    f"rolling speed {rolling:.2f} m/s (front {speed:.2f} x cos(steer)) within "
                    f"{cfg.speed_tol:.0%} of the entry speed "
                    f"{self.entry_speed_m_s:.2f} m/s and yaw rate {yaw:.2f} rad/s within "
                    + (
                        f"{STRAIGHT_YAW_BAND_RAD_S:g} rad/s of straight riding"
                        if straight
                        else f"{cfg.pre_entry_yaw_tol:.0%} of the pre-entry turn's {w_pre:.2f}"
                    )
                    + f" for {cfg.settle_s:g} s"
                )
                if straight:
                    self._roll_in_ns = t_ns
                    self._pending.append(LoopEvent(t_ns, "roll-in", f"roll-in from straight riding: {why}"))
                else:
                    self._start_entry(est, t_ns, why)
        elif phase in self.MPC_PHASES:
            if self._stop_reason is not None:
                self._start_exit(t_ns, est, speed, self._stop_reason)
                return
            failsafe = self._mpc_failsafe(t_ns, roll)
            if failsafe is not None:
                self._start_exit(t_ns, est, speed, failsafe)
                return
            lost = self._drift_lost(est) if phase == "drift" else None
            if lost is not None:
                self._start_exit(t_ns, est, speed, f"failsafe: drift lost, {lost}")
                return
            if phase in self.ENTERING_PHASES:
                ref_roll = self._reference_roll()
                # Means over the last drift_hold_s: on a tiled floor the held drift's yaw rate swings
                # +-20 % lap by lap (its 5 s mean is on target), so an instantaneous band never holds.
                self._window.append((yaw, roll))
                keep = max(1, int(round(cfg.drift_hold_s / self.dt_s)))
                del self._window[:-keep]
                yaw_m, roll_m = (float(np.mean(v)) for v in zip(*self._window))
                ok = (
                    len(self._window) == keep
                    and in_phase_s >= cfg.drift_hold_s
                    and abs(yaw_m - self.target_yaw_rad_s) <= cfg.drift_yaw_tol * abs(self.target_yaw_rad_s)
                    and abs(roll_m - ref_roll) <= cfg.drift_roll_tol_rad
                )
                if ok:
                    self._go(
                        "drift",
                        t_ns,
                        f"yaw rate {yaw_m:.3f} rad/s within {cfg.drift_yaw_tol:.0%} of the target "
                        f"{self.target_yaw_rad_s:.3f} and roll {math.degrees(roll_m):.1f} deg within "
                        f"{math.degrees(cfg.drift_roll_tol_rad):.0f} deg of the reference's "
                        f"{math.degrees(ref_roll):.1f} (means over {cfg.drift_hold_s:g} s)",
                    )
                elif in_phase_s >= cfg.entry_timeout_s:
                    self._start_exit(
                        t_ns, est, speed, f"failsafe: no drift after {cfg.entry_timeout_s:g} s of entry"
                    )
            else:
                self._drift_over(est, t_ns, in_phase_s, speed)
        elif phase == "exit":
            if self._tracking_exit():
                self._exit_handover_check(est, t_ns, in_phase_s, speed)
                return  # the upright condition is the balance law's, after the handover
            ramp_done = (t_ns - self._exit_ramp_ns) / 1e9 >= self._ramp_s()
            ok = ramp_done and abs(roll) < cfg.upright_roll_rad and abs(yaw) < cfg.upright_yaw_rad_s
            if self._held(ok, t_ns, cfg.upright_hold_s):
                self.figures["exit_time_to_upright_s"] = in_phase_s
                self.figures["exit_end_roll_deg"] = math.degrees(roll)
                self._go(
                    "braking",
                    t_ns,
                    f"upright: |roll| {math.degrees(abs(roll)):.1f} deg < "
                    f"{math.degrees(cfg.upright_roll_rad):.0f} deg and |yaw rate| {abs(yaw):.2f} < "
                    f"{cfg.upright_yaw_rad_s:g} rad/s for {cfg.upright_hold_s:g} s",
                )
            elif in_phase_s >= cfg.exit_timeout_s:
                self.figures["exit_time_to_upright_s"] = math.nan
                self.figures["exit_end_roll_deg"] = math.degrees(roll)
                self._go(
                    "braking",
                    t_ns,
                    f"exit timeout after {cfg.exit_timeout_s:g} s (|roll| {math.degrees(abs(roll)):.1f} deg)",
                )
        elif phase == "braking":
            if speed < cfg.stop_speed_m_s and abs(roll) < cfg.upright_roll_rad:
                self.stopped_upright = True
                self._go(
                    "stopped",
                    t_ns,
                    f"speed {speed:.3f} m/s < {cfg.stop_speed_m_s:g} m/s with |roll| "
                    f"{math.degrees(abs(roll)):.1f} deg < {math.degrees(cfg.upright_roll_rad):.0f} deg",
                )

    def _drift_over(self, est: StateEstimate, t_ns: int, in_phase_s: float, speed: float) -> None:
        """The held drift's own end (its failsafes checked): the exit after ``drift_s``."""
        if in_phase_s >= self.config.drift_s:
            self._start_exit(t_ns, est, speed, f"drift held for {self.config.drift_s:g} s")

    def _drift_lost(self, est: StateEstimate) -> str | None:
        """Why the held drift is lost (the yaw-rate failsafe of the module docstring), or None.

        With e = (psidot - psidot*) sign(psidot*) / |psidot*| (> 0: yawing faster than the target,
        in the drift's direction) and the counter-steer beyond the drift's c = (delta* - delta)
        sign(psidot*) (rad; > 0: steered further against the turn than the equilibrium): lost when
        e < -``drift_lost_yaw_fraction``, or e > ``drift_lost_yaw_fraction`` and e has grown over the
        last ``drift_lost_trend_s`` and c >= 0, or |e| > ``drift_lost_hard_fraction``.
        """
        cfg, target = self.config, self.target_yaw_rad_s
        sign = math.copysign(1.0, target)
        self._drift_yaws.append(est.yaw_rate_rad_s)
        del self._drift_yaws[: -(max(1, int(round(cfg.drift_lost_trend_s / self.dt_s))) + 1)]
        e = (est.yaw_rate_rad_s - target) * sign / abs(target)
        e_before = (self._drift_yaws[0] - target) * sign / abs(target)
        counter = (self.target_steer_rad - est.steer_rad) * sign
        band, hard = cfg.drift_lost_yaw_fraction, cfg.drift_lost_hard_fraction
        what = f"yaw rate {est.yaw_rate_rad_s:.2f} rad/s ({e:+.0%} of the target {target:.2f})"
        if abs(e) > hard:
            return f"{what}: more than {hard:.0%} off"
        if e < -band:
            return f"{what}: more than {band:.0%} below it"
        if e > band and e > e_before and counter >= 0.0:
            return (
                f"{what}: more than {band:.0%} above it and rising ({e_before:+.0%} "
                f"{cfg.drift_lost_trend_s:g} s before) with the steer {math.degrees(est.steer_rad):.1f} deg, "
                f"counter-steered {math.degrees(counter):.1f} deg beyond the drift's "
                f"{math.degrees(self.target_steer_rad):.1f}"
            )
        return None

    def _start_entry(self, est: StateEstimate, t_ns: int, why: str) -> None:
        """upright -> entry: the drift MPC takes over, warm-started (:meth:`_warm_start_entry`)."""
        self.mpc.reset()
        self.mpc.start_ns = t_ns
        self._go("entry", t_ns, why)
        self._warm_start_entry(est, t_ns)

    def _roll_in(self, est: StateEstimate, t_ns: int) -> None:
        """``entry = "straight"``: the balance law rides the step into the pre-entry turn (it
        counter-steers, then leans into the drift's side); the entry starts as soon as the roll
        reaches ``roll_in_fraction`` of that turn's steady lean (:func:`turn_lean`). Not there
        within ``roll_in_timeout_s``: braking (the roll-in failed, nothing was broken loose)."""
        cfg = self.config
        lean, _ = turn_lean(self.params, self.entry_speed_m_s, self._pre_entry_yaw())
        roll_s = (t_ns - self._roll_in_ns) / 1e9
        if est.roll_rad * math.copysign(1.0, lean) >= cfg.roll_in_fraction * abs(lean):
            self._start_entry(
                est,
                t_ns,
                f"rolled in from straight riding in {roll_s:.2f} s: roll "
                f"{math.degrees(est.roll_rad):.1f} deg "
                f"reached {cfg.roll_in_fraction:.0%} of the pre-entry turn's {math.degrees(lean):.1f} deg "
                f"(yaw rate {est.yaw_rate_rad_s:.2f} rad/s, steer {math.degrees(est.steer_rad):.1f} deg)",
            )
        elif roll_s >= cfg.roll_in_timeout_s:
            self._go("braking", t_ns, f"failsafe: no roll-in after {cfg.roll_in_timeout_s:g} s")

    def _plan_entry(self, est: StateEstimate, t_ns: int) -> bool:
        """``entry_plan = "ocp"``: plan the entry from ``est`` (cached on disk), warm-start the MPC from
        it. False (and an event) when the OCP has no solution: the entry then runs as "blend"."""
        plan = self._get_plan("entry", t_ns)
        if plan is None:
            return False
        self.entry_plan = plan
        self._warm_start_from("entry", plan)
        self._pending.append(
            LoopEvent(
                t_ns,
                "entry-plan",
                f"entry planned over {plan.duration_s:g} s from the "
                f"predicted pre-entry turn ({self._plan_origin(plan)}, key {plan.key})",
            )
        )
        return True

    def _warm_start_from(self, kind: str, plan: EntryPlan) -> None:
        """Start the MPC's next solve from ``plan``'s first horizon (the MPC's last solve was of
        another phase) and note the plan's solve figures (``<kind>_plan_solve_s`` / ``_cached``)."""
        mpc = self.mpc.mpc
        n, dt = mpc.config.horizon, mpc.config.dt_s
        x, u = plan.sample(np.arange(n + 1) * dt)
        mpc.set_warm_start(x, u[:n])
        self.figures[f"{kind}_plan_solve_s"] = plan.solve_time_s
        self.figures[f"{kind}_plan_cached"] = float(plan.cached)

    def _planned_reference(self, t_ns: int) -> Reference | None:
        """The entry's MPC reference: the plan at t, t + dt, ... from the entry's start (then the
        equilibrium; None once the plan is over, or without a plan: the schedule's own)."""
        plan = self.entry_plan
        t = (t_ns - self._phase_ns) / 1e9
        if plan is None or t >= plan.duration_s:
            return None
        base = self.mpc.reference_at(t_ns)  # the schedule's: its target (shifted), revision and mu
        n, dt = base.horizon, self.mpc.mpc.config.dt_s
        x, u = plan.sample(t + np.arange(n) * dt)
        after = t + np.arange(n) * dt >= plan.duration_s
        x[after], u[after] = base.x_ref[after], base.u_ref[after]
        return replace(base, x_ref=x, u_ref=u)

    def _warm_start_entry(self, est: StateEstimate, t_ns: int) -> None:
        """The MPC's first entry solve starts from the planned entry ("ocp") or from a straight blend
        of the riding state into the target equilibrium over its horizon (from its own reference
        alone, the first RTI steps fail)."""
        self.entry_plan = None
        if self.config.entry_plan == "ocp" and self._plan_entry(est, t_ns):
            return
        mpc = self.mpc.mpc
        n = mpc.config.horizon
        x0, x1 = est.x, np.asarray(self.target.state, dtype=float)
        s = np.linspace(0.0, 1.0, n + 1)[:, None]
        u = np.tile(np.asarray(self.target.input, dtype=float), (n, 1))
        u[:, 0] = (x1[0] - x0[0]) / (n * mpc.config.dt_s)  # the steer rate of the blend
        mpc.set_warm_start(x0 + s * (x1 - x0), u)

    def _start_exit(self, t_ns: int, est: StateEstimate, speed: float, why: str) -> None:
        self._exit_from = (est.roll_rad, est.steer_rad)
        self._exit_last_rate = None
        self._exit_speed = min(max(speed, 0.0), self.entry_speed_m_s)
        self._go("exit", t_ns, why)
        self._exit_ramp_ns = t_ns
        self.exit_plan = None
        self._exit_handover_ns: int | None = None
        if self.config.exit_plan == "ocp":
            plan = self._get_plan("exit", t_ns)
            if plan is not None:
                self.exit_plan = plan
                self._warm_start_from("exit", plan)

    def _ramp_s(self) -> float:
        """The exit's reference ramp (s): ``exit_ramp_s`` from the drift; none after a planned exit's
        handover, whose plan has already taken the drift's yaw rate out (the bike then yaws the
        other way, ~-0.9 rad/s at -15 deg / 1.5 rad/s, and a ramp from there holds it in that turn:
        measured with 0.3-1.5 s ramps, 4.6-7.7 deg of roll overshoot and upright 0.2-1.2 s later)."""
        return 0.0 if self._exit_handover_ns is not None else self.config.exit_ramp_s

    def _tracking_exit(self) -> bool:
        """The exit tracks its plan with the MPC (exit_plan = "ocp", before the handover)."""
        return self.phase == "exit" and self.exit_plan is not None and self._exit_handover_ns is None

    def _measured_slip(self, est: StateEstimate) -> float:
        """The rear contact's slip speed (m/s) by the drift model's kinematics from the estimate and
        the rear wheel's measured speed (the last command where the estimator has none)."""
        rear = est.rear_wheel_rad_s if math.isfinite(est.rear_wheel_rad_s) else self._rear_cmd
        return rear_slip_speed(self.params, est.x, rear, self.mu)

    def _mpc_failsafe(self, t_ns: int, roll_rad: float) -> str | None:
        """Why the MPC's phases (entry, drift, a tracked exit) must end now, or None: |roll| beyond
        ``failsafe_roll_rad``, or ``fallback_exit_count`` troubled steps within ``fallback_window_s``
        (older ones are forgotten here)."""
        cfg = self.config
        if abs(roll_rad) > cfg.failsafe_roll_rad:
            return (
                f"failsafe: |roll| {math.degrees(abs(roll_rad)):.1f} deg > "
                f"{math.degrees(cfg.failsafe_roll_rad):.0f} deg"
            )
        self._fallbacks = [t for t in self._fallbacks if t_ns - t <= cfg.fallback_window_s * 1e9]
        if len(self._fallbacks) >= cfg.fallback_exit_count:
            return (
                f"failsafe: {len(self._fallbacks)} troubled MPC steps ({self._troubled_kinds()}) "
                f"within {cfg.fallback_window_s:g} s"
            )
        return None

    def _exit_handover_check(self, est: StateEstimate, t_ns: int, in_phase_s: float, speed: float) -> None:
        """Hand the planned exit over to the balance LQR when the measured rear slip is at the plan's
        floor (the model's rear is then effectively rolling, the LQR's model), when the plan is over,
        or by the entry/drift failsafe (roll, troubled MPC steps). The handover is an event."""
        plan = self.exit_plan
        slip = self._measured_slip(est)
        band = plan.handover_margin * plan.slip_floor_m_s
        failsafe = self._mpc_failsafe(t_ns, est.roll_rad)
        if slip <= band:
            why = f"rear slip {slip:.3f} m/s at the plan's floor (<= {band:.3f} m/s)"
        elif in_phase_s >= plan.duration_s:
            why = (
                f"the plan's {plan.duration_s:g} s are over (rear slip {slip:.3f} m/s, floor {band:.3f} m/s)"
            )
        elif failsafe is not None:
            why = failsafe
        else:
            return
        self._exit_handover_ns = t_ns
        self._exit_ramp_ns = t_ns
        self._exit_from = (est.roll_rad, est.steer_rad)  # (no ramp after a handover: straight at once)
        self._exit_last_rate = None
        # Keep the rear wheel at the rear contact's rolling speed now (front speed x cos(steer)): a
        # jump to another speed would make the rear slide again. Capped at the balance law's design range.
        self._exit_speed = float(np.clip(speed * math.cos(est.steer_rad), 0.0, SPEED_GRID_M_S[-1]))
        self.figures["exit_handover_s"] = in_phase_s
        self.figures["exit_handover_slip_m_s"] = slip
        self.figures["exit_handover_roll_deg"] = math.degrees(est.roll_rad)
        self.figures["exit_handover_yaw_rate_rad_s"] = est.yaw_rate_rad_s
        self._pending.append(
            LoopEvent(t_ns, "exit-handover", f"planned exit -> balance LQR after {in_phase_s:.2f} s: {why}")
        )

    def _phase_reference(self, t_ns: int) -> Reference | None:
        """The MPC's reference in this phase: the planned entry's, the planned exit's, else None (the
        schedule's)."""
        if self.phase == "entry":
            return self._planned_reference(t_ns)
        return self._exit_reference(t_ns) if self.phase == "exit" else None

    def _exit_reference(self, t_ns: int) -> Reference:
        """The exit's MPC reference: the plan at t, t + dt, ... from the exit's start, its terminal
        target the plan's state at the horizon's end (held after the plan's end)."""
        plan = self.exit_plan
        t = (t_ns - self._phase_ns) / 1e9
        base = self.mpc.reference_at(t_ns)  # the schedule's revision and mu
        n, dt = base.horizon, self.mpc.mpc.config.dt_s
        x, u = plan.sample(t + np.arange(n + 1) * dt)
        return replace(base, x_ref=x[:n], u_ref=u[:n], x_target=x[n], u_target=u[n])

    def _get_plan(self, kind: str, t_ns: int) -> EntryPlan | None:
        """The plan solved ahead by :meth:`prepare` (solved here, inside a step, only when prepare was
        not called: an event says so). None when ipopt has no solution (an event: blend / ramp then)."""
        if kind not in self._plans:
            self._pending.append(
                LoopEvent(
                    t_ns,
                    f"{kind}-plan",
                    f"the {kind} plan was not prepared before the run: "
                    "solving it inside this control step (call FullRunController.prepare)",
                )
            )
            self.prepare(only=kind)
        plan = self._plans.get(kind)
        if plan is None:
            self._pending.append(
                LoopEvent(
                    t_ns,
                    f"{kind}-plan",
                    f"{self._plan_errors.get(kind, 'no plan')}; "
                    f"{'entering by the blend' if kind == 'entry' else 'exiting by the ramp'} instead",
                )
            )
        elif kind == "exit":
            self._pending.append(
                LoopEvent(
                    t_ns,
                    "exit-plan",
                    f"exit planned over {plan.duration_s:g} s, handover "
                    f"planned at {plan.handover_s:.2f} s ({self._plan_origin(plan)}, key {plan.key})",
                )
            )
        return plan

    @staticmethod
    def _plan_origin(plan: EntryPlan) -> str:
        return "from the cache" if plan.cached else f"solved in {plan.solve_time_s:.2f} s before the run"

    def predicted_entry_state(self) -> np.ndarray:
        """The state the entry is planned from (5,): the steady rolling pre-entry turn at the entry
        speed and W_pre (:func:`~sttw_stack.control.full_run.balance.turn_lean`), known before the run. The
        MPC tracks the plan from the measured state, which differs by the balance law's tracking error."""
        v, w = self.entry_speed_m_s, self._pre_entry_yaw()
        roll, steer = turn_lean(self.params, v, w)
        delta_f = math.atan(math.tan(steer) * math.cos(self.params.caster_rad) / math.cos(roll))
        return np.array([steer, roll, 0.0, w, -v / (self.params.wheel_radius_m * math.cos(delta_f))])

    def _target_at_mu(self):
        return (
            self.target
            if self.mu is None
            else ndesa(self.target_steer_rad, self.target_yaw_rad_s, self.params, mu=self.mu)
        )

    def prepare(
        self, announce: Callable[[str], None] | None = None, *, only: str | None = None
    ) -> dict[str, float]:
        """Solve (or load from the disk cache) every plan this run will track, before the run, so
        that no control step waits for ipopt: the entry plan (``entry_plan = "ocp"``, from
        :meth:`predicted_entry_state` to the target equilibrium) and the exit plan (``exit_plan =
        "ocp"``, from the target equilibrium). ``announce(text)`` hears about each before it starts
        (a cold exit solve takes 10-60 s). Call after :meth:`set_mu`. Returns kind -> wall time (s)
        of getting the plan (a cache load: milliseconds). A plan ipopt cannot solve is kept as
        None with its reason: the run then enters by the blend / exits by the ramp (an event says so)."""
        mpc_config = self.mpc.mpc.config
        target = self._target_at_mu()
        wanted = {"entry": self.config.entry_plan == "ocp", "exit": self.config.exit_plan == "ocp"}
        times: dict[str, float] = {}
        for kind, want in wanted.items():
            if not want or (only is not None and kind != only):
                continue
            if announce is not None:
                announce(
                    f"planning the {kind} (an OCP on the drift model with ipopt: "
                    f"{'seconds to a minute' if kind == 'exit' else 'about a second'} the first time, then "
                    "cached)"
                )
            t0 = time.perf_counter()
            try:
                if kind == "entry":
                    cfg = self.config.entry_plan_config or EntryPlanConfig.from_mpc(mpc_config)
                    plan = plan_entry(self.params, target, self.predicted_entry_state(), cfg, mu=self.mu)
                else:
                    cfg = self.config.exit_plan_config or ExitPlanConfig.from_mpc(mpc_config)
                    plan = plan_exit(self.params, target, cfg, mu=self.mu)
            except EntryPlanError as exc:
                plan = None
                self._plan_errors[kind] = str(exc)
            self._plans[kind] = plan
            times[kind] = time.perf_counter() - t0
            self.figures[f"{kind}_plan_prepare_s"] = times[kind]
        return times

    def prepared_plan(self, kind: str) -> EntryPlan | None:
        """The plan :meth:`prepare` got for ``kind`` ("entry" or "exit"; None: not prepared, or
        unsolvable)."""
        return self._plans.get(kind)

    def _reference_roll(self) -> float:
        ref = self.mpc.last_reference  # its target: a planned entry's stage 0 is on the way there
        return float(ref.x_target[1]) if ref is not None else self.target.roll_rad

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict:
        """``phases`` (phase -> start time in s from the run's start), ``stopped`` (the run reached
        ``stopped``: at rest, upright) and ``full_run`` figures: time from rest to a held drift, the
        entry's peak |roll| and |steer| (deg), the MPC's solve times during the entry (ms, wall clock),
        the entry plan's (``entry_plan``: "ocp" or "blend"; with a plan ``entry_plan_solve_s``, its
        OCP's wall time, 0 from the cache, and ``entry_plan_cached``), the exit's time to upright (s) and its
        end roll (deg), its peak |roll| (deg) and what it tracked (``exit_plan``: "ocp" or "ramp"; with a plan
        ``exit_plan_solve_s`` / ``exit_plan_cached``, the handover's time in the exit ``exit_handover_s``,
        the measured slip, roll and yaw rate then); ``<kind>_plan_prepare_s``: the wall time
        :meth:`prepare` took to get each plan before the run (a cache load: milliseconds);
        ``entry_from`` ("turn" or "straight") and, from straight riding, ``roll_in_at_s`` (when the
        roll-in began) and ``roll_in_s`` (how long it took to the entry)."""
        start = self._start_ns or 0
        phases = {
            name: (ns - start) / 1e9
            for name, ns in sorted(self.phase_starts_ns.items(), key=lambda kv: kv[1])
        }
        figures = dict(self.figures)
        if "drift" in phases:
            figures["time_to_drift_s"] = phases["drift"]
            figures["entry_duration_s"] = phases["drift"] - phases["entry"]
        if self._entry_solve_s:  # wall time: depends on the machine and its load
            figures["entry_solve_ms_p50"] = float(np.percentile(self._entry_solve_s, 50)) * 1e3
            figures["entry_solve_ms_max"] = max(self._entry_solve_s) * 1e3
        figures["entry_speed_m_s"] = self.entry_speed_m_s
        figures["entry_plan"] = "ocp" if self.entry_plan is not None else "blend"  # what the entry tracked
        if "exit" in phases:
            figures["exit_plan"] = "ocp" if self.exit_plan is not None else "ramp"  # what the exit tracked
        figures["pre_entry_yaw_rate_rad_s"] = self._pre_entry_yaw()
        figures["entry_from"] = self.config.entry  # "turn" or "straight"
        if self._roll_in_ns is not None:
            figures["roll_in_at_s"] = (self._roll_in_ns - start) / 1e9
            if "entry" in phases:
                figures["roll_in_s"] = phases["entry"] - figures["roll_in_at_s"]
        return {
            "phases": phases,
            "stopped": self.stopped_upright and self.phase == "stopped",
            "full_run": figures,
        }
