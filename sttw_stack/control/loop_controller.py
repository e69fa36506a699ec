"""``MPCController``: the drift MPC and its reference generator behind the loop's Controller interface.

Offset-free targets. The MPC tracks equilibria of the model; the robot's true equilibria
differ a little (what the model neglects), so holding the model's equilibrium at (delta*,
psidot*) leaves the robot drifting at a slightly different steer and yaw rate. Because an
equilibrium is fixed by exactly those two numbers, a slow integrator on them removes the
offset: the references are computed at (delta* + d_delta, psidot* + d_psidot), with

    d/dt d_delta  = (delta*  - delta_measured)  / T_i
    d/dt d_psidot = (psidot* - psidot_measured) / T_i

clamped (anti-windup) to :data:`MAX_STEER_SHIFT_RAD` and :data:`MAX_YAW_SHIFT_RAD`, and held
while a solve is not the MPC's own (fallback modes). The references apply the shifts on the
:data:`SHIFT_GRID` (the integrator itself stays continuous), so a held target's NDESA
equilibrium and its DARE terminal weight are cached while the integrator creeps instead of
solved again every period.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sttw_stack.control.mpc.controller import MODE_MPC, DriftMPC
from sttw_stack.control.mpc.fallback import HOLD_STATUS
from sttw_stack.control.mpc.reference import Reference, ReferenceGenerator, Schedule, ScheduleError
from sttw_stack.control.output import Controller, ControllerOutput
from sttw_stack.control.path.circle import CircleTracker
from sttw_stack.core.msgs import MotorCommand, PredictedHorizon, SolverStats, StateEstimate

#: Largest target shifts the integrator may apply (anti-windup). The steer's bound is above every
#: measured steady need (the paper's tiles without a mu estimate: 4.4 deg; uniform floors about
#: 1 deg); at 10 deg the 0.18-0.42 tiles' counter-steer bias moved a -15 deg target to -5 deg and
#: that drift was lost (docs/ekf.md, "The controller on wide tiles").
MAX_STEER_SHIFT_RAD = math.radians(5.0)
MAX_YAW_SHIFT_RAD = 0.5
#: Step (rad of steer, rad/s of yaw rate) of the shifts the references are computed with. The
#: integrator moves them by ~1e-4-1e-3 every period (the measured steer's noise over T_i), and
#: each new value would cost an NDESA solve and a DARE (~1.3 ms of a 20 ms period, measured):
#: on this grid the target is within 0.03 deg / 5e-4 rad/s (0.03 % of 1.5 rad/s) of the
#: integrator's, far inside the 5 % the targets are held to.
SHIFT_GRID = 1e-3


class ShiftedSchedule:
    """A :class:`~sttw_stack.control.mpc.reference.Schedule` with constant offsets on both targets and
    a scale on the yaw rate's (``yaw_scale``, 1: none; :meth:`MPCController.set_mu`).

    ``sign`` (+1, or -1: the mirror image) multiplies both of the schedule's targets: a figure-8 of
    drifts holds the schedule's drift on one circle and its mirror (steer and yaw rate negated, the
    equilibria of a left-right symmetric robot) on the other
    (:mod:`sttw_stack.control.full_run.figure_eight`). The offsets apply after it."""

    def __init__(self, schedule: Schedule, steer_shift_rad: float = 0.0, yaw_shift_rad_s: float = 0.0):
        self.schedule = schedule
        self.steer_shift_rad = steer_shift_rad
        self.yaw_shift_rad_s = yaw_shift_rad_s
        #: the outer loop's yaw-rate offset (rad/s; :mod:`sttw_stack.control.path.circle`), 0 without one
        self.path_yaw_rad_s = 0.0
        self.yaw_scale = 1.0
        self.sign = 1.0

    def targets(self, t_s):
        """(steer, yaw rate) of the schedule at ``t_s`` with the yaw scale and the outer loop's
        offset, before the integrator's shifts: what the integrator holds the robot to."""
        steer, yaw = self.schedule(t_s)
        if self.sign != 1.0:
            steer, yaw = self.sign * steer, self.sign * yaw
        if self.yaw_scale != 1.0:
            yaw = yaw * self.yaw_scale
        return steer, yaw + self.path_yaw_rad_s

    def __call__(self, t_s):
        steer, yaw = self.targets(t_s)
        return steer + _on_grid(self.steer_shift_rad), yaw + _on_grid(self.yaw_shift_rad_s)

    def steer_rate(self, t_s, *args, **kwargs):
        rate = self.schedule.steer_rate(t_s, *args, **kwargs)
        return rate if self.sign == 1.0 else self.sign * rate

    @property
    def end_s(self) -> float:
        return self.schedule.end_s


def _on_grid(shift: float) -> float:
    """``shift`` rounded to the nearest multiple of :data:`SHIFT_GRID` (0 stays exactly 0)."""
    return round(shift / SHIFT_GRID) * SHIFT_GRID


def horizon_message(result: Any, dt_s: float) -> PredictedHorizon:
    """The plan of an MPC step (:class:`~sttw_stack.control.mpc.controller.MPCResult`) as a message (state
    columns in the paper's order x = [steer, roll, roll rate, yaw rate, front wheel])."""
    x, u = np.asarray(result.x_pred, dtype=float), np.asarray(result.u_pred, dtype=float)
    return PredictedHorizon(
        result.t_ns,
        float(dt_s),
        *(tuple(x[:, i].tolist()) for i in range(5)),
        *(tuple(u[:, i].tolist()) for i in range(2)),
    )


class MPCController(Controller):
    """Each step: the reference for now (ADESA/NDESA over the horizon), then one MPC solve.

    Args:
        mpc: a built :class:`~sttw_stack.control.mpc.controller.DriftMPC`.
        references: the schedule's :class:`~sttw_stack.control.mpc.reference.ReferenceGenerator`
            (same horizon and interval as the MPC).
        start_ns: the loop time at which the schedule's t = 0 falls.
        mu: friction coefficient assumed by references and MPC (None: the vehicle's);
            :meth:`set_mu` changes it between steps (the friction estimator's hook), which
            recomputes references but never rebuilds the solver.
        target_integral_time_s: T_i of the offset-free target integrator (module docstring);
            None disables it (the paper's plain tracking of the model's equilibrium).
        hold_speed_below_mu: below this mu the yaw-rate target is scaled by mu /
            ``hold_speed_below_mu`` (None: never): in a drift the rear tyre's force, ~mu N_r,
            carries the turn, so v psidot ~ mu g and the scaled target keeps the drift's speed at
            that mu's instead of slowing it to v ~ mu g / psidot. Measured (docs/ekf.md, "The
            friction envelope"): a -15 deg, 1.5 rad/s drift at 0.15 is a 0.7 m/s equilibrium the
            MPC does not reach from a 0.30 drift even with the floor's mu at once; the same step
            with the yaw target 0.75-1.2 rad/s holds.
        path: the outer loop that places the drift circle in the world
            (:class:`~sttw_stack.control.path.circle.CircleTracker`), or None: the drift lies where it
            began. It needs estimates with a pose; without one it leaves the targets alone.
    """

    def __init__(
        self,
        mpc: DriftMPC,
        references: ReferenceGenerator,
        start_ns: int = 0,
        mu: float | None = None,
        target_integral_time_s: float | None = 2.0,
        hold_speed_below_mu: float | None = None,
        path: CircleTracker | None = None,
    ):
        if references.horizon != mpc.config.horizon or abs(references.dt_s - mpc.config.dt_s) > 1e-12:
            raise ValueError("references: horizon and dt_s must match the MPC's configuration")
        if target_integral_time_s is not None and not target_integral_time_s > 0:
            raise ValueError(
                f"target_integral_time_s: expected a positive time or None, got {target_integral_time_s!r}"
            )
        self.mpc = mpc
        self.references = references
        self.schedule = references.schedule
        self.shifted = ShiftedSchedule(self.schedule)
        self.references.schedule = self.shifted  # the generator samples the shifted targets
        self.start_ns = int(start_ns)
        self.integral_time_s = target_integral_time_s
        self.path = path
        if hold_speed_below_mu is not None and not 0.0 < hold_speed_below_mu <= 2.0:
            raise ValueError(
                f"hold_speed_below_mu: expected a mu in (0, 2] or None, got {hold_speed_below_mu!r}"
            )
        self.hold_speed_below_mu = hold_speed_below_mu
        self.set_mu(mu)
        self._last_reference: Reference | None = None
        self._last_t_ns: int | None = None

    @property
    def last_reference(self) -> Reference | None:
        """The reference of the last :meth:`step` (None before the first, and after :meth:`reset`)."""
        return self._last_reference

    @property
    def target_shift(self) -> tuple[float, float]:
        """(steer shift rad, yaw-rate shift rad/s) the integrator applies now."""
        return self.shifted.steer_shift_rad, self.shifted.yaw_shift_rad_s

    def set_mu(self, mu: float | None) -> None:
        """Assume friction ``mu`` from the next step on (None: the vehicle's nominal value); below
        ``hold_speed_below_mu`` the yaw-rate target follows it (on :data:`SHIFT_GRID`, so that a
        creeping estimate does not cost a new equilibrium every period).

        mu itself is not put on a grid: held on 1e-3 it saved 0.07 ms of a period (measured,
        ``benchmarks/stack_ab.py``) and made the wide tiles' held case
        (``tests/sttw_stack/control/test_wide_tiles.py``) fall at 12.5 s."""
        self.mu = mu
        floor = self.hold_speed_below_mu
        scale = 1.0
        if floor is not None:
            nominal = self.references.params.friction_coefficient if self.mu is None else self.mu
            if nominal < floor:
                scale = max(_on_grid(nominal / floor), SHIFT_GRID)
        self.shifted.yaw_scale = scale

    def reset(self) -> None:
        self.mpc.reset()
        self.shifted.steer_shift_rad = self.shifted.yaw_shift_rad_s = 0.0
        self.shifted.path_yaw_rad_s = 0.0
        if self.path is not None:
            self.path.reset()
        self._last_reference = None
        self._last_t_ns = None

    def _schedule_time(self, t_ns: int) -> float:
        return (t_ns - self.start_ns) / 1e9

    def reference_at(self, t_ns: int) -> Reference:
        """The reference whose stage 0 is at loop time ``t_ns`` (with the current target shift)."""
        try:
            return self.references.reference(self._schedule_time(t_ns), self.mu)
        except ScheduleError:
            # The shifted target left the drift region: drop the shift rather than stop.
            self.shifted.steer_shift_rad = self.shifted.yaw_shift_rad_s = 0.0
            self.shifted.path_yaw_rad_s = 0.0
            return self.references.reference(self._schedule_time(t_ns), self.mu)

    def _integrate(self, estimate: StateEstimate, t_ns: int) -> None:
        if self.integral_time_s is None or self._last_t_ns is None:
            return
        dt = (t_ns - self._last_t_ns) / 1e9
        steer_target, yaw_target = self.shifted.targets(np.array([self._schedule_time(t_ns)]))
        gain = dt / self.integral_time_s
        s = self.shifted
        s.steer_shift_rad = float(
            np.clip(
                s.steer_shift_rad + gain * (steer_target[0] - estimate.steer_rad),
                -MAX_STEER_SHIFT_RAD,
                MAX_STEER_SHIFT_RAD,
            )
        )
        s.yaw_shift_rad_s = float(
            np.clip(
                s.yaw_shift_rad_s + gain * (yaw_target[0] - estimate.yaw_rate_rad_s),
                -MAX_YAW_SHIFT_RAD,
                MAX_YAW_SHIFT_RAD,
            )
        )

    def step(
        self, estimate: StateEstimate, t_ns: int, reference: Reference | None = None
    ) -> ControllerOutput:
        """One solve against ``reference`` (None: the schedule's, :meth:`reference_at`; the full run's
        planned entry passes its own, a continuation of the schedule's: same revision and target)."""
        if self.path is not None and estimate.valid:
            self.shifted.path_yaw_rad_s = self.path.update(estimate, t_ns)
        if reference is None:
            reference = self.reference_at(t_ns)
        self._last_reference = reference
        result = self.mpc.step(estimate, reference, self.mu, t_ns=t_ns)
        if result.mode == MODE_MPC:  # no integration while a fallback holds the robot
            self._integrate(estimate, t_ns)
        self._last_t_ns = t_ns
        plan = (horizon_message(result, self.mpc.config.dt_s),) if result.mode == MODE_MPC else ()
        path = self.path.message(estimate.t_ns) if self.path is not None else None
        messages = plan if path is None else (*plan, path)
        return ControllerOutput(
            result.motor_command, result.stats, reference.message(t_ns), messages=messages
        )

    def hold(self, estimate: StateEstimate | None, t_ns: int) -> ControllerOutput:
        """The failsafe ladder's hold: no solve, the MPC's fallback about the last good reference.

        The shifted last good plan with LQR feedback, then the LQR at the reference equilibrium
        (:class:`~sttw_stack.control.mpc.fallback.Fallback`), with ``estimate`` as the feedback
        (None: no usable estimate, feed-forward only). The reference is frozen at the last one
        a step used, the target integrator holds; ``stats.status`` is :data:`HOLD_STATUS`.
        """
        reference = self._last_reference or self.reference_at(t_ns)
        x0 = estimate.x if estimate is not None else np.full(len(reference.x_ref[0]), np.nan)
        mu = float(reference.mu if self.mu is None else self.mu)
        u, mode = self.mpc.fallback.command(x0, reference.x_ref[0], reference.u_ref[0], mu)
        stats = SolverStats(t_ns, 0.0, 0, HOLD_STATUS, False, False, mode, self.mpc.config.solver)
        return ControllerOutput(MotorCommand(t_ns, float(u[0]), float(u[1])), stats, reference.message(t_ns))

    def safe_command(self, t_ns: int) -> MotorCommand:
        """No estimate: hold the steer still and the rear wheel at the reference equilibrium's speed."""
        reference = self._last_reference or self.reference_at(t_ns)
        return MotorCommand(t_ns, 0.0, float(reference.u_ref[0, 1]))
