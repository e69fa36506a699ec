"""A figure-8 of drifts: two tangent circles in the world, driven in opposite directions.

The full run's supervisor (:mod:`sttw_stack.control.full_run.supervisor`) with more than one drift:
from rest, upright, into the schedule's drift on the first circle (A), then the mirrored drift (steer
and yaw rate negated) on the second (B), A again, ... for ``laps`` figure-8 laps (a lap: once round
each circle), then out of the drift, braking, stopped. Each drift is held on its circle by its own
:class:`~sttw_stack.control.path.circle.CircleTracker` (the MPC's outer loop is switched to the
circle's tracker; its integral on the centre error is kept from one visit of the circle to the
next: the floor's push under a fixed circle is fixed in place too).

**The geometry.** Circles of radius R about c_A and c_B = c_A + 2 R u (u: the unit vector at
``direction_deg`` from X toward Y) touch at the tangent point T = c_A + R u. Driven in opposite
directions (yaw rate w on A, -w on B) their velocities at T agree (w R perp(u) on both): the path
is a figure-8 whatever the sign of w.

**The transition** (``transition``):

``"direct"``
    From the drift on one circle straight into the mirrored drift (the phase ``switch``): the MPC's
    target is mirrored at once and it plans the flick itself (the steer swings through straight to
    the other counter-steer, the frame rolls from one lean to the other) from a straight blend of the
    state into the mirrored equilibrium, as the entry does. Ends (-> drift) by the entry's condition
    (the yaw rate's 1 s mean within 5 % of the mirrored target, the roll's within 5 deg), its window
    begun at the blend's end (:class:`FigureEightConfig` ``switch_blend_s``); failsafe
    (-> exit): not there after ``entry_timeout_s``, or the entry's failsafes.
``"upright"``
    Out of the drift to upright riding (``exit``), the pre-entry turn of the mirrored drift
    (``upright``) and its entry (``entry``): the full run's phases, once per circle.

**When to leave a circle.** After at least ``circle_laps`` laps on it (the heading's turning, from
the yaw rate), the switch starts where the next drift is predicted to land on its own circle: the
next drift's centre is predicted at p + Rot(psi) d from the pose (p, psi) at the switch's start, d
the switch's displacement in body axes (for the switch from the schedule's drift to its mirror;
(d_x, -d_y) the other way). The predicted error |p + Rot(psi) d - c_next| swings once a lap; the
switch starts at its minimum (once it has risen :data:`SWITCH_HYSTERESIS_M` above it, after falling as
far below a high), or after ``max_wait_laps`` more laps
whatever it is. d starts at ``landing_m`` (measured: docs/drift_circle.md) and is replaced by the mean
of the landings measured in the run, in the same direction once there is one (the tracker's centre
1 s into the drift after each switch, in the switch's starting body axes). Without a pose the switch
starts after ``circle_laps`` laps. The tracker converges the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from sttw_stack.control.full_run.supervisor import FullRunConfig, FullRunController
from sttw_stack.control.loop_controller import MPCController
from sttw_stack.control.output import ControllerOutput
from sttw_stack.control.path.circle import CircleTracker
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import StateEstimate
from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium import ndesa

#: ``transition``: straight from one drift into its mirror, or out to upright riding and in again.
TRANSITIONS: tuple[str, ...] = ("direct", "upright")
#: The predicted landing error's minimum counts once the error has fallen this far below a high and
#: risen this far above the low (m): through frames the estimated pose's noise makes the error wobble
#: by a centimetre near its maximum too, where "falling, then growing" started a switch on the far side
#: of the circle (seed 0, uniform floor: the next drift landed 5.4 m off).
SWITCH_HYSTERESIS_M = 0.03
#: How long into the drift after a switch its landing is measured (s): the centre estimate (low-passed
#: over 0.3 s) has followed the new drift by then.
LANDING_AFTER_S = 1.0


@dataclass(frozen=True)
class FigureEight:
    """Two tangent circles of radius ``radius_m`` in the world (m): A about ``centre_m``, B about the
    point 2 R away at ``direction_deg`` (from X toward Y, degrees)."""

    centre_m: tuple[float, float]
    radius_m: float
    direction_deg: float = 90.0

    def __post_init__(self) -> None:
        if len(self.centre_m) != 2 or not all(math.isfinite(v) for v in self.centre_m):
            raise UserError(f"centre_m: expected two finite numbers (m), got {self.centre_m!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise UserError(f"radius_m: expected a positive number of metres, got {self.radius_m!r}")
        if not math.isfinite(self.direction_deg):
            raise UserError(f"direction_deg: expected a finite angle in degrees, got {self.direction_deg!r}")

    @property
    def axis(self) -> np.ndarray:
        """u: the unit vector from A's centre to B's."""
        a = math.radians(self.direction_deg)
        return np.array([math.cos(a), math.sin(a)])

    @property
    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(c_A, c_B) (m)."""
        a = np.asarray(self.centre_m, dtype=float)
        return a, a + 2 * self.radius_m * self.axis

    @property
    def tangent_point(self) -> np.ndarray:
        """T, where the circles touch (m)."""
        return np.asarray(self.centre_m, dtype=float) + self.radius_m * self.axis


@dataclass(frozen=True)
class FigureEightConfig:
    """The figure-8's own settings (the full run's are :class:`FullRunConfig`'s).

    Attributes:
        laps: figure-8 laps (each: once round A, once round B), at least 1.
        circle_laps: laps on a circle (the heading's turning / 2 pi, counted in its drift phase) before
            the switch to the other may start (> 0).
        transition: one of :data:`TRANSITIONS`.
        landing_m: d, the switch's displacement (m, body axes at the switch's start: x forward, y right)
            from the rear contact to the next drift's centre, for the switch from the schedule's drift to
            its mirror; the run's own measured landings replace it.
        max_wait_laps: the switch starts after this many laps beyond ``circle_laps`` whatever the
            predicted landing.
        switch_blend_s: the direct switch's reference: a smoothstep blend from the state the switch
            began in to the mirrored equilibrium over this long (s; 0: the mirrored equilibrium at once).
    """

    laps: int = 3
    circle_laps: float = 2.0
    transition: str = "direct"
    landing_m: tuple[float, float] = (1.5, -1.47)
    max_wait_laps: float = 1.0
    switch_blend_s: float = 0.8

    def __post_init__(self) -> None:
        if isinstance(self.laps, bool) or not isinstance(self.laps, int) or self.laps < 1:
            raise UserError(f"laps: expected a whole number of figure-8 laps >= 1, got {self.laps!r}")
        if not (math.isfinite(self.circle_laps) and self.circle_laps > 0):
            raise UserError(f"circle_laps: expected a positive number of laps, got {self.circle_laps!r}")
        if self.transition not in TRANSITIONS:
            raise UserError(f"transition: expected one of {', '.join(TRANSITIONS)}, got {self.transition!r}")
        if len(self.landing_m) != 2 or not all(math.isfinite(v) for v in self.landing_m):
            raise UserError(f"landing_m: expected two finite numbers (m), got {self.landing_m!r}")
        if not (math.isfinite(self.max_wait_laps) and self.max_wait_laps > 0):
            raise UserError(f"max_wait_laps: expected a positive number of laps, got {self.max_wait_laps!r}")
        if not (math.isfinite(self.switch_blend_s) and self.switch_blend_s >= 0):
            raise UserError(f"switch_blend_s: expected a time >= 0 s, got {self.switch_blend_s!r}")


class MinimumWatch:
    """Tells when a noisy signal has passed a minimum: it has fallen at least ``hysteresis`` below its
    last high and risen ``hysteresis`` above the low since (a wobble smaller than that, near a maximum
    or anywhere, is no minimum)."""

    def __init__(self, hysteresis: float) -> None:
        self.hysteresis = float(hysteresis)
        self.high: float | None = None
        self.low: float | None = None  # the lowest value since the last high

    def passed(self, value: float) -> bool:
        """Feed one value; True once it is past a minimum (:attr:`low`)."""
        if self.high is None or value > self.high:
            self.high = self.low = value  # a new high: the minimum to find comes after it
        self.low = min(self.low, value)
        h = self.hysteresis
        return self.high - self.low >= h and value >= self.low + h


def _rotate(v: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


class FigureEightController(FullRunController):
    """The figure-8's supervisor (module docstring): the full run's phases with a ``switch`` phase
    between the drifts (``transition = "direct"``) or the exit, upright and entry phases between them.

    Args:
        mpc: the drift MPC for the schedule's drift (held targets); its ``path`` is replaced by the
            circle's tracker at each visit.
        params, dt_s, config, steer_rate_max_rad_s: as :class:`FullRunController`'s (``drift_s`` is not
            used: the drifts end by laps).
        trackers: (A's, B's) outer loops; B's for the mirrored drift (its dR/dpsidot and offsets of the
            mirrored sign).
        figure: the circles.
        figure_config: the figure-8's settings.

    Raises:
        ScheduleError: if the schedule's first target or its mirror has no drift equilibrium.
    """

    MPC_PHASES = frozenset({"entry", "drift", "switch"})
    ENTERING_PHASES = frozenset({"entry", "switch"})

    def __init__(
        self,
        mpc: MPCController,
        params: VehicleParams,
        dt_s: float,
        trackers: tuple[CircleTracker, CircleTracker],
        figure: FigureEight,
        config: FullRunConfig | None = None,
        figure_config: FigureEightConfig | None = None,
        steer_rate_max_rad_s: float = 6.0,
    ) -> None:
        config = config or FullRunConfig()
        if config.entry_plan != "blend" or config.exit_plan != "ramp":
            # the planned entry and exit are solved for the schedule's drift only
            raise UserError(
                'figure-eight: enters by entry_plan = "blend" and exits by exit_plan = "ramp" '
                f"(got {config.entry_plan!r}, {config.exit_plan!r})"
            )
        self.figure = figure
        self.figure_config = figure_config or FigureEightConfig()
        self.trackers = trackers
        self._integral_time_s = mpc.integral_time_s
        super().__init__(mpc, params, dt_s, replace(config, drift_s=math.inf), steer_rate_max_rad_s)
        steer, yaw = self.target_steer_rad, self.target_yaw_rad_s
        mirrored = ndesa(-steer, -yaw, params)
        if not mirrored.converged:
            from sttw_stack.control.mpc.reference import ScheduleError

            raise ScheduleError(
                f"[targets]: no drift equilibrium at the mirror image {math.degrees(-steer):.2f} deg, "
                f"{-yaw:.3f} rad/s for the figure-8"
            )
        self._aims = ((steer, yaw, self.target), (-steer, -yaw, mirrored))
        self._aim(0)

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        super().reset()
        for tracker in self.trackers:
            tracker.reset()
        self.visit = 0  # the circle visited: visit % 2 (A, B, A, ...)
        self.visits: list[dict] = []  # per visit: circle, start_s, laps, landing error, ...
        self._turned_rad = 0.0  # the heading's turning in this visit's drift phase (rad)
        self._wait = MinimumWatch(SWITCH_HYSTERESIS_M)
        self._landings: list[tuple[int, np.ndarray]] = []  # (circle left, landing in A -> B body axes, m)
        self._switch_pose: tuple[float, float, float] | None = None  # (x, y, psi) at the switch's start
        self._landing_due_ns: int | None = None
        self._switch_from: np.ndarray | None = None  # the state the direct switch began in
        self._shifts: dict[int, tuple[float, float]] = {}  # circle -> its target integrator's shifts
        if hasattr(self, "_aims"):
            self._aim(0)

    def set_mu(self, mu: float | None) -> None:
        super().set_mu(mu)
        if hasattr(self, "_aims"):
            steer, yaw, _ = self._aims[1]
            mirrored = ndesa(steer, yaw, self.params, mu=mu) if mu is not None else self._aims[1][2]
            self._aims = (self._aims[0], (steer, yaw, mirrored))

    @property
    def circle(self) -> int:
        """The circle of the current visit: 0 (A, the schedule's drift) or 1 (B, its mirror)."""
        return self.visit % 2

    def _aim(self, circle: int, attach: bool = True) -> None:
        """Aim the supervisor and the MPC's schedule at ``circle``'s drift and (``attach``) its outer
        loop at the circle (else none until :meth:`_attach`)."""
        sign = 1.0 if circle == 0 else -1.0
        self.target_steer_rad, self.target_yaw_rad_s, self.target = self._aims[circle]
        shifted = self.mpc.shifted
        if shifted.sign != sign:
            # The target integrator's shifts are the robot's offsets from the model's equilibria under
            # that circle: each circle keeps its own (the floor under it is its own; with B's mirrored
            # onto A, A's drift was lost 1 s into its second visit on the paper's tiles, seeds 0 and
            # 1, the drift-lost failsafe at 2.46 rad/s); a circle not yet driven starts from the
            # mirror of the other's (a left-right symmetric robot on a uniform floor).
            left = 0 if shifted.sign == 1.0 else 1
            self._shifts[left] = (shifted.steer_shift_rad, shifted.yaw_shift_rad_s)
            steer_shift, yaw_shift = self._shifts.get(
                circle, (-shifted.steer_shift_rad, -shifted.yaw_shift_rad_s)
            )
            shifted.steer_shift_rad, shifted.yaw_shift_rad_s = steer_shift, yaw_shift
        shifted.sign = sign
        if attach:
            self._attach()
        else:
            self.mpc.path = None
            shifted.path_yaw_rad_s = 0.0

    def _attach(self) -> None:
        """The current circle's outer loop on the MPC, restarted (its integral kept)."""
        tracker = self.trackers[self.circle]
        tracker.restart()
        self.mpc.path = tracker
        self.mpc.shifted.path_yaw_rad_s = tracker.yaw_rate_offset_rad_s

    def _go(self, phase: str, t_ns: int, why: str) -> None:
        # The flick's state is no drift's: its centre would steer the outer loop and its yaw-rate error
        # wind up the target integrator. Both wait for the drift.
        switched = self.phase == "switch"
        if switched and self.visits:
            self.visits[-1]["switch_s"] = (t_ns - self._phase_ns) / 1e9  # how long the switch took
        super()._go(phase, t_ns, why)
        if phase == "switch":
            self.mpc.integral_time_s = None
        elif switched:
            self.mpc.integral_time_s = self._integral_time_s
            if phase == "drift":
                self._attach()

    def step(self, estimate: StateEstimate, t_ns: int) -> ControllerOutput:
        """The full run's step, and the outer loop's state (:class:`~sttw_stack.core.msgs.PathState`)
        while a circle's loop acts: what the summary's and the views' circles are told apart by."""
        out = super().step(estimate, t_ns)
        tracker = self.mpc.path
        path = (
            tracker.message(estimate.t_ns) if tracker is not None and self.phase in self.MPC_PHASES else None
        )
        return out if path is None else replace(out, messages=(*out.messages, path))

    # ------------------------------------------------------------------ the visits
    def _start_entry(self, est: StateEstimate, t_ns: int, why: str) -> None:
        integral = self.trackers[self.circle].error_integral.copy()
        super()._start_entry(est, t_ns, why)  # (resets the MPC and its outer loop)
        self._aim(self.circle)
        self.trackers[self.circle].error_integral = integral
        self._begin_visit(t_ns)

    def _begin_visit(self, t_ns: int) -> None:
        self._turned_rad = 0.0
        self._wait = MinimumWatch(SWITCH_HYSTERESIS_M)  # the predicted landing error's minimum
        self._landing_due_ns = None
        self.visits.append({"circle": "AB"[self.circle], "start_s": self._run_s(t_ns)})

    def _end_visit(self, laps: float) -> None:
        visit = self.visits[-1]
        visit["laps"] = laps
        tracker = self.mpc.path
        if tracker is not None and tracker.centre is not None:
            visit["end_error_m"] = tracker.centre_error_m()

    def _run_s(self, t_ns: int) -> float:
        return (t_ns - (self._start_ns or 0)) / 1e9

    def _landing_m(self) -> np.ndarray:
        """d for the switch from the current circle: the mean of the run's landings in this direction
        (the switches A -> B and B -> A meet the floor differently: on the paper's tiles, seed 2, B -> A
        landed at (2.25, -1.18) and (2.08, -1.34) m, A -> B at (1.46-1.61, -1.33..-1.58) m), else of
        those in the other, else the configured one; kept in A -> B axes, mirrored for B -> A."""
        same = [d for circle, d in self._landings if circle == self.circle]
        known = same or [d for _, d in self._landings]
        d = np.mean(known, axis=0) if known else np.asarray(self.figure_config.landing_m)
        return d if self.circle == 0 else np.array([d[0], -d[1]])

    def _drift_over(self, est: StateEstimate, t_ns: int, in_phase_s: float, speed: float) -> None:
        fc = self.figure_config
        self._turned_rad += abs(est.yaw_rate_rad_s) * self.dt_s
        self._measure_landing(est, t_ns)
        laps = self._turned_rad / (2 * math.pi)
        if laps < fc.circle_laps:
            return
        last = self.visit >= 2 * fc.laps - 1
        if last:
            self._end_visit(laps)
            self._start_exit(
                t_ns, est, speed, f"figure-8 done: {fc.laps} laps ({laps:.2f} on the last circle)"
            )
            return
        why = self._switch_due(est, laps)
        if why is None:
            return
        self._end_visit(laps)
        self.visit += 1
        if fc.transition == "direct":
            self._aim(self.circle, attach=False)
            self._switch_pose = (est.x_m, est.y_m, est.heading_rad)
            self._switch_from = np.asarray(est.x, dtype=float)
            self._go("switch", t_ns, f"to circle {'AB'[self.circle]}: {why}")
            self._warm_start_switch(est, t_ns)
            self._begin_visit(t_ns)
        else:
            self._start_exit(t_ns, est, speed, f"to circle {'AB'[self.circle]} through upright riding: {why}")

    def _warm_start_switch(self, est: StateEstimate, t_ns: int) -> None:
        """The switch's first solve starts from its blend reference (none: the entry's blend)."""
        ref = self._phase_reference(t_ns)
        if ref is None:
            self._warm_start_entry(est, t_ns)
            return
        self.mpc.mpc.set_warm_start(np.vstack([ref.x_ref, ref.x_target]), ref.u_ref)

    def _phase_reference(self, t_ns: int):
        """In the direct switch (for ``switch_blend_s``): the smoothstep blend s(tau) = 3 tau^2 - 2 tau^3
        from the state the switch began in to the mirrored equilibrium (the schedule's, with the
        integrator's shifts), its steer rate the blend's, the rear wheel the equilibrium's; the
        terminal target the blend at the horizon's end. Otherwise the full run's."""
        blend_s = self.figure_config.switch_blend_s
        t = (t_ns - self._phase_ns) / 1e9
        if self.phase != "switch" or self._switch_from is None or t >= blend_s:
            return super()._phase_reference(t_ns)
        base = self.mpc.reference_at(t_ns)
        n, dt = base.horizon, self.mpc.mpc.config.dt_s
        tau = np.clip((t + np.arange(n + 1) * dt) / blend_s, 0.0, 1.0)
        x0, x1 = self._switch_from, np.asarray(base.x_target, dtype=float)
        x = x0 + (3 * tau**2 - 2 * tau**3)[:, None] * (x1 - x0)
        u = np.tile(np.asarray(base.u_target, dtype=float), (n + 1, 1))
        u[:, 0] = 6 * tau * (1 - tau) / blend_s * (x1[0] - x0[0])  # d/dt of the blend's steer
        return replace(base, x_ref=x[:n], u_ref=u[:n], x_target=x[n], u_target=u[n])

    def _switch_due(self, est: StateEstimate, laps: float) -> str | None:
        """Why the switch starts now (the predicted landing at its closest), or None (wait)."""
        fc = self.figure_config
        pose = np.array([est.x_m, est.y_m, est.heading_rad])
        if not np.all(np.isfinite(pose)):
            return f"{laps:.2f} laps (no pose: the landing is not predicted)"
        target = self.figure.centres[1 - self.circle]
        predicted = pose[:2] + _rotate(self._landing_m(), pose[2])
        error = float(np.linalg.norm(predicted - target))
        if self._wait.passed(error):
            return f"{laps:.2f} laps, the next drift predicted {self._wait.low:.2f} m from its centre"
        if laps >= fc.circle_laps + fc.max_wait_laps:
            return f"{laps:.2f} laps (waited {fc.max_wait_laps:g} laps; predicted {error:.2f} m off)"
        return None

    def _measure_landing(self, est: StateEstimate, t_ns: int) -> None:
        """After a direct switch: the new drift's centre (its tracker's) in the switch's starting body
        axes, once, ``LANDING_AFTER_S`` into the drift (mirrored into A -> B axes for the mean)."""
        visit = self.visits[-1]
        tracker = self.mpc.path
        if "landing_error_m" in visit or tracker is None or tracker.centre is None:
            return
        if self._landing_due_ns is None:
            self._landing_due_ns = t_ns + int(LANDING_AFTER_S * 1e9)
        if t_ns < self._landing_due_ns:
            return
        visit["landing_centre_m"] = tracker.centre.tolist()
        visit["landing_error_m"] = tracker.centre_error_m()
        pose, self._switch_pose = self._switch_pose, None
        if pose is None or not all(math.isfinite(v) for v in pose):
            return  # the entry from upright riding (or no pose): no switch's displacement
        d = _rotate(tracker.centre - np.array(pose[:2]), -pose[2])
        if self.circle == 0:  # a B -> A switch: mirrored into A -> B axes
            d = np.array([d[0], -d[1]])
        self._landings.append((1 - self.circle, d))  # (the circle switched from, d)
        visit["landing_m"] = d.tolist()

    def _transition(self, est: StateEstimate, t_ns: int, speed: float) -> None:
        if self.phase == "switch" and (t_ns - self._phase_ns) / 1e9 < self.figure_config.switch_blend_s:
            # The entry's condition (the 1 s means of yaw rate and roll) counts from the blend's end: with
            # the flick in its window it declared a drift held at a roll 4.8 deg short of the reference's,
            # which spun up 1 s later (the paper's tiles, seed 1: drift lost at 2.46 rad/s).
            self._window = []
        if self.phase == "exit" and self.figure_config.transition == "upright":
            before = self.phase
            super()._transition(est, t_ns, speed)
            if before == "exit" and self.phase == "braking" and self._more_visits():
                # The exit reached upright riding: into the mirrored drift's pre-entry turn instead.
                self.phase_starts_ns.pop("braking", None)
                self._yaw_trim = 0.0
                self._aim(self.circle, attach=False)
                self._go("upright", t_ns, f"to circle {'AB'[self.circle]}: upright again")
            return
        super()._transition(est, t_ns, speed)

    def _more_visits(self) -> bool:
        return (
            self._stop_reason is None
            and len(self.visits) > 0
            and "laps" in self.visits[-1]
            and self.visit < 2 * self.figure_config.laps
            and self.visit == len(self.visits)
        )

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict:
        """The full run's (:meth:`FullRunController.summary`) and ``figure_eight``: ``laps`` (figure-8
        laps completed: pairs of visits held for their ``circle_laps``), ``visits`` (each: circle, start,
        laps, and after a direct switch how long it took, ``switch_s``, its measured landing in body axes and
        the centre error then),
        ``transition``, ``landing_m`` (the mean measured landing, A -> B body axes; None without one)."""
        out = super().summary()
        done = [v for v in self.visits if v.get("laps", 0.0) >= self.figure_config.circle_laps]
        out["figure_eight"] = {
            "laps": len(done) // 2,
            "laps_wanted": self.figure_config.laps,
            "transition": self.figure_config.transition,
            "visits": self.visits,
            "landing_m": np.mean([d for _, d in self._landings], axis=0).tolist() if self._landings else None,
        }
        return out
