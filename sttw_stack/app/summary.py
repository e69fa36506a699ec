"""The summary of a run: what a person (and ``--json``) reads after it, from its telemetry alone.

Everything here reads the statistics a run accumulated as it went (:class:`RunStatistics`,
one of its sinks; from a log, the same sink fed the log's messages), so a live run, a
scenario and a replay summarise the same way, in memory that does not grow with the run.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sttw_stack.control.mpc.fallback import HOLD_STATUS
from sttw_stack.control.mpc.reference import Schedule
from sttw_stack.core.msgs import GroundTruth, PhaseState, SolverStats, StateEstimate
from sttw_stack.core.params import MODEL_VARIANTS, VehicleParams
from sttw_stack.core.running_stats import LogHistogram, RmsAccumulator, TimeWindow
from sttw_stack.equilibrium import adesa, ndesa
from sttw_stack.equilibrium.types import ERROR_QUANTITIES
from sttw_stack.telemetry import Topics
from sttw_stack.telemetry.sinks import Sink

#: Steady-state statistics are means over the last this many seconds.
STEADY_WINDOW_S = 5.0
#: The summary key holding each controller model's errors.
ERROR_KEYS = {"extended": "equilibrium_error_pct", "paper": "equilibrium_error_pct_paper_model"}
#: The full-run supervisor's phase whose last :data:`STEADY_WINDOW_S` is the steady state.
STEADY_PHASE = "drift"

#: The NEES's 95 % two-sided chi-square bounds for the 5 states (chi2.ppf(0.025 / 0.975, 5)).
NEES_BOUNDS_5DOF = (0.8312116, 12.8325020)
#: mu_hat has settled once it stays within this fraction of the mu under the rear tyre.
FRICTION_SETTLE_FRACTION = 0.05
#: How far back a truth is kept to be matched with an estimate (s): the estimates of a period
#: come within a period of its truth.
_MATCH_WINDOW_S = 1.0

_STEADY_NAMES = ("steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s")
_STATE_NAMES = ("steer_rad", "roll_rad", "roll_rate_rad_s", "yaw_rate_rad_s", "front_wheel_rad_s")
_ERROR_NAMES = ("steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s")


class _SettleTracker:
    """When mu_hat entered, for good, the band of :data:`FRICTION_SETTLE_FRACTION` around the mu under
    the tyre, counted from the last change of that mu (or the first truth)."""

    def __init__(self, start_ns: int) -> None:
        self.start_ns = start_ns
        self._first_ns: int | None = None  # the first estimate from start_ns on
        self._outside = False  # the latest estimate was outside the band
        self._seen_outside = False
        self._entered_ns: int | None = None  # the estimate after the last one outside

    def add(self, t_ns: int, mu_hat: float, mu_true: float) -> None:
        if t_ns < self.start_ns:
            return
        if self._first_ns is None:
            self._first_ns = t_ns
        if abs(mu_hat - mu_true) > FRICTION_SETTLE_FRACTION * mu_true:
            self._outside = self._seen_outside = True
        elif self._outside:
            self._outside = False
            self._entered_ns = t_ns

    @property
    def settle_s(self) -> float | None:
        if self._first_ns is None or self._outside:
            return None
        entered = self._entered_ns if self._seen_outside else self._first_ns
        return (entered - self.start_ns) / 1e9


class RunStatistics(Sink):
    """A sink that keeps what a run's summary needs, in memory bounded however long the run lasts.

    It sees every message the loop publishes (it is one of the run's sinks) and keeps:

    - the steady-state window: the states of the last :data:`STEADY_WINDOW_S` (the simulator's
      truth; the valid estimates where there is no truth, on a robot), within the full-run
      supervisor's drift phase where there are phases (the drift's last 5 s, frozen when it ends);
    - the solver's statistics (solve-time percentiles to 1 %, failures, fallbacks, late solves,
      iterations);
    - the estimator against the truth: RMS errors and the NEES, each valid estimate matched with
      the latest truth at or before its time;
    - the friction estimate against the mu under the tyre: the last change of that mu, when
      mu_hat settled after it, the last estimate.

    Nothing grows with the run's length (:mod:`sttw_stack.core.running_stats`).
    """

    def __init__(self) -> None:
        self._truths: TimeWindow = TimeWindow(STEADY_WINDOW_S)  # the run's last 5 s of truth
        self._estimates: TimeWindow = TimeWindow(STEADY_WINDOW_S)  # ... of valid estimates
        self.has_truth = False
        self.has_valid_estimate = False
        # the full-run phases: the steady state is the last drift phase's last 5 s
        self.has_phases = False
        self._phase: str | None = None
        self._drift_start_ns: int | None = None
        self._frozen: tuple[list, list] | None = None  # (truths, estimates) of a drift phase that ended
        # the solver
        self.solve_s = LogHistogram()
        self.solver: str | None = None
        self.solver_steps = 0
        self.solver_failures = 0
        self.fallback_steps = 0
        self.late_solves = 0
        self.iterations_total = 0
        # the estimator against the truth
        self._recent_truths: TimeWindow = TimeWindow(_MATCH_WINDOW_S)
        self._errors = {name: RmsAccumulator() for name in _ERROR_NAMES}
        # the roll's error per full-run phase (the phase in force when the estimate came), first seen first
        self._phase_roll: dict[str, RmsAccumulator] = {}
        self.matched = 0
        self.nees_count = 0
        self.nees_total = 0.0
        self.nees_within = 0
        # the friction
        self._mu_truths: TimeWindow = TimeWindow(STEADY_WINDOW_S)  # the last 5 s of truths with a finite mu
        self._last_mu: float | None = None
        self.mu_change_ns: int | None = None
        self._settle: _SettleTracker | None = None
        self.last_friction_estimate: StateEstimate | None = None

    # -- the sink ---------------------------------------------------------------------------

    def write(self, topic: str, msg: Any) -> None:
        if topic == Topics.TRUTH:
            self._truth(msg)
        elif topic == Topics.ESTIMATE:
            self._estimate(msg)
        elif topic == Topics.SOLVER:
            self._solver(msg)
        elif topic == Topics.PHASE:
            self._phase_message(msg)

    def close(self) -> None:
        return None

    def _truth(self, truth: GroundTruth) -> None:
        self.has_truth = True
        self._truths.append(truth)
        self._recent_truths.append(truth)
        mu = truth.mu_rear
        if not math.isfinite(mu):
            return
        self._mu_truths.append(truth)
        if self._last_mu is None:
            self._settle = _SettleTracker(truth.t_ns)
        elif mu != self._last_mu:
            self.mu_change_ns = truth.t_ns
            self._settle = _SettleTracker(truth.t_ns)
        self._last_mu = mu

    def _truth_at(self, t_ns: int) -> GroundTruth | None:
        """The latest truth at or before ``t_ns`` (among the last :data:`_MATCH_WINDOW_S`)."""
        for truth in reversed(self._recent_truths):
            if truth.t_ns <= t_ns:
                return truth
        return None

    def _estimate(self, estimate: StateEstimate) -> None:
        if not estimate.valid:
            return
        self.has_valid_estimate = True
        self._estimates.append(estimate)
        truth = self._truth_at(estimate.t_ns) if self.has_truth else None
        if truth is not None:
            self.matched += 1
            for name, errors in self._errors.items():
                errors.add(getattr(estimate, name), getattr(truth, name))
            if self._phase is not None:
                self._phase_roll.setdefault(self._phase, RmsAccumulator()).add(
                    estimate.roll_rad, truth.roll_rad
                )
            if len(estimate.covariance) == 25:
                self._nees(estimate, truth)
        if math.isfinite(estimate.friction_coefficient):
            self.last_friction_estimate = estimate
            if truth is not None and self._settle is not None and math.isfinite(truth.mu_rear):
                self._settle.add(estimate.t_ns, estimate.friction_coefficient, truth.mu_rear)

    def _nees(self, estimate: StateEstimate, truth: GroundTruth) -> None:
        diff = np.array([getattr(estimate, n) - getattr(truth, n) for n in _STATE_NAMES])
        try:
            nees = float(diff @ np.linalg.solve(np.reshape(estimate.covariance, (5, 5)), diff))
        except np.linalg.LinAlgError:
            nees = math.inf
        lo, hi = NEES_BOUNDS_5DOF
        self.nees_count += 1
        self.nees_total += nees
        self.nees_within += lo <= nees <= hi

    def _solver(self, stats: SolverStats) -> None:
        if self.solver is None:
            self.solver = stats.solver
        self.solver_steps += 1
        self.solve_s.add(stats.solve_time_s)
        # a failsafe hold tried no solve: not a solver failure
        self.solver_failures += not stats.success and stats.status != HOLD_STATUS
        self.fallback_steps += stats.mode != "mpc"
        self.late_solves += bool(stats.late)
        self.iterations_total += stats.iterations

    def _phase_message(self, msg: PhaseState) -> None:
        self.has_phases = True
        if msg.phase == STEADY_PHASE and self._phase != STEADY_PHASE:
            self._drift_start_ns = msg.t_ns
        elif msg.phase != STEADY_PHASE and self._phase == STEADY_PHASE:
            # the drift ended at this step (its states were written before this message): keep its last 5 s
            self._frozen = (self._in_drift(self._truths, msg.t_ns), self._in_drift(self._estimates, msg.t_ns))
            self._drift_start_ns = None
        self._phase = msg.phase

    def _in_drift(self, window: TimeWindow, end_ns: int) -> list:
        kept = [m for m in window if self._drift_start_ns <= m.t_ns <= end_ns]
        return [m for m in kept if m.t_ns >= kept[-1].t_ns - STEADY_WINDOW_S * 1e9] if kept else []

    # -- what the summary reads -------------------------------------------------------------

    def steady_window(self) -> list:
        """The states of the steady-state window (see the class docstring), oldest first: truths where
        the run had any, else valid estimates; empty without either (or a full run's drift)."""
        use_truth = self.has_truth
        if self.has_phases and (self._drift_start_ns is not None or self._frozen is not None):
            if self._drift_start_ns is not None:  # drifting at the end
                window = self._truths if use_truth else self._estimates
                return [m for m in window if m.t_ns >= self._drift_start_ns]
            return list(self._frozen[0] if use_truth else self._frozen[1])
        return list(self._truths if use_truth else self._estimates)

    @property
    def source(self) -> str:
        """ "truth", "estimate" or "none": what the steady window holds."""
        return "truth" if self.has_truth else "estimate" if self.has_valid_estimate else "none"

    def recent_mu_rear(self) -> list[float]:
        """The finite mu under the rear tyre over the run's last :data:`STEADY_WINDOW_S`."""
        return [t.mu_rear for t in self._truths if math.isfinite(t.mu_rear)]

    @property
    def has_friction_truth(self) -> bool:
        """The truth carried a finite mu under the rear tyre (a simulator's floor)."""
        return bool(self._mu_truths)

    def mu_true_mean(self) -> float:
        """Mean mu under the rear tyre over the last :data:`STEADY_WINDOW_S` of truths that carried one."""
        return float(np.mean([t.mu_rear for t in self._mu_truths]))

    @property
    def friction_settle_s(self) -> float | None:
        """When mu_hat settled after the last change of the mu under the tyre (:func:`friction_summary`)."""
        return self._settle.settle_s if self._settle is not None else None

    def error(self, name: str) -> RmsAccumulator:
        """The estimate's error against the truth in one of the steady states' fields."""
        return self._errors[name]

    def roll_error_by_phase(self) -> dict[str, RmsAccumulator]:
        """The roll's error against the truth per full-run phase (the phase in force at each estimate),
        in the order the phases came; empty without phases."""
        return dict(self._phase_roll)


def steady_window(stats: RunStatistics) -> list:
    """The states of the steady-state window (:meth:`RunStatistics.steady_window`)."""
    return stats.steady_window()


def steady_floor_mu(stats: RunStatistics) -> float | None:
    """The mu under the rear tyre over the steady-state window (:func:`steady_window`) when it was one
    value there (a uniform floor, or a step's new floor); None on tiles, across a step, or without truth."""
    mus = {t.mu_rear for t in steady_window(stats) if math.isfinite(getattr(t, "mu_rear", math.nan))}
    return mus.pop() if len(mus) == 1 else None


def target_error(stats: RunStatistics, schedule: Schedule, start_ns: int, steady_state: dict) -> dict:
    """The steady state against the schedule's targets over the same window (:func:`steady_window`).

    Keys: ``steer_rad`` and ``yaw_rate_rad_s`` (the targets' means over the window: the
    schedule at each sample's time since ``start_ns``), ``steer_error_deg`` (mean measured
    minus target) and ``yaw_rate_error_pct`` (relative, %). Empty without a steady state.
    """
    window = steady_window(stats)
    if not window or not steady_state:
        return {}
    t_s = (np.array([m.t_ns for m in window], dtype=np.int64) - start_ns) / 1e9
    steer, yaw = schedule(t_s)
    steer_target, yaw_target = float(np.mean(steer)), float(np.mean(yaw))
    return {
        "steer_rad": steer_target,
        "yaw_rate_rad_s": yaw_target,
        "steer_error_deg": math.degrees(steady_state["steer_rad"] - steer_target),
        "yaw_rate_error_pct": (steady_state["yaw_rate_rad_s"] / yaw_target - 1.0) * 100.0,
    }


def steady_state_means(stats: RunStatistics) -> dict[str, float]:
    """Means over the steady-state window (:func:`steady_window`; :func:`steady_state_source` says of
    what)."""
    window = steady_window(stats)
    return {n: float(np.mean([getattr(t, n) for t in window])) for n in _STEADY_NAMES} if window else {}


def steady_state_std(stats: RunStatistics) -> dict[str, float]:
    """Standard deviations over the steady-state window (same states and keys as
    :func:`steady_state_means`, SI): how still the drift was held (an oscillation shows here)."""
    window = steady_window(stats)
    return {n: float(np.std([getattr(t, n) for t in window])) for n in _STEADY_NAMES} if window else {}


#: Bands of :func:`steer_spectrum` (Hz). Below 1 Hz: the drift's own slow motion (one turn of
#: the circle at 1.5 rad/s is 0.24 Hz) and the steer's response to the mean friction under the
#: tyre; above 5 Hz: servo and control-rate limit cycles (the ~10 Hz oscillation of a too-weak servo,
#: the 20.8 Hz period-2 alternation of a 24 ms loop), far above any drift dynamics.
SLOW_BAND_HZ = 1.0
FAST_BAND_HZ = 5.0


def steer_spectrum(t_s, steer_rad) -> dict[str, float]:
    """How the steer's variance over a window is spread over frequency: a forced response or a limit cycle.

    ``t_s`` (s, increasing) and ``steer_rad`` (rad): samples of one window (e.g. the last
    :data:`STEADY_WINDOW_S`). The samples are resampled on their median interval, the mean is
    removed and a Hann-windowed periodogram taken. Returns ``peak_hz`` (the strongest
    frequency; its resolution is 1 / the window's length, 0.2 Hz over 5 s, so 0.2 Hz means
    "a trend over the window"), ``share_below_1hz`` and ``share_above_5hz`` (fractions of the
    non-constant power in those bands, :data:`SLOW_BAND_HZ`, :data:`FAST_BAND_HZ`) and
    ``nyquist_hz``. A sustained oscillation puts most of the power in one peak above the
    slow band; NaNs for fewer than 8 samples or a constant steer.
    """
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(steer_rad, dtype=float)
    nan = {
        "peak_hz": math.nan,
        "share_below_1hz": math.nan,
        "share_above_5hz": math.nan,
        "nyquist_hz": math.nan,
    }
    if t.size < 8 or t.size != x.size or not np.ptp(x) > 0:
        return nan
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return nan
    grid = np.arange(t[0], t[-1] + 0.5 * dt, dt)
    y = np.interp(grid, t, x)
    y = (y - y.mean()) * np.hanning(y.size)
    power = np.abs(np.fft.rfft(y)) ** 2
    freq = np.fft.rfftfreq(y.size, dt)
    power[0] = 0.0  # what the mean removal leaves of the window's own shape
    total = float(power.sum())
    if not total > 0:
        return nan
    return {
        "peak_hz": float(freq[int(np.argmax(power))]),
        "share_below_1hz": float(power[freq < SLOW_BAND_HZ].sum() / total),
        "share_above_5hz": float(power[freq > FAST_BAND_HZ].sum() / total),
        "nyquist_hz": float(0.5 / dt),
    }


def steady_state_source(stats: RunStatistics) -> str:
    """ "truth", "estimate" or "none": what :func:`steady_state_means` averaged."""
    return stats.source


def predict_equilibria(steady_state: dict, params: VehicleParams) -> dict:
    """Each controller model's NDESA and ADESA at the measured mean steer and yaw rate.

    Returns model ("extended" / "paper") -> solver ("ndesa" / "adesa") -> Equilibrium.
    """
    return {
        model: {
            label: solver(
                steady_state["steer_rad"], steady_state["yaw_rate_rad_s"], params.replace(**overrides)
            )
            for label, solver in (("ndesa", ndesa), ("adesa", adesa))
        }
        for model, overrides in MODEL_VARIANTS.items()
    }


def equilibrium_errors(eq, steady_state: dict) -> dict[str, float]:
    """RAE/FVE/RVE (%) of a predicted equilibrium against the measured means (NaN if it did not converge)."""
    return {
        key: (abs(getattr(eq, attr) / steady_state[attr] - 1.0) * 100.0 if eq.converged else float("nan"))
        for key, attr in ERROR_QUANTITIES.items()
    }


def summarise(
    stats: RunStatistics,
    steady_state: dict,
    predictions: dict,
    duration_s: float,
    wall_s: float,
    stop_reason: str,
) -> dict:
    """The JSON summary of a run, from its statistics, the measured steady state and the predictions there.

    Keys: ``survived``, ``duration_s`` (I/O time), ``stop_reason``, ``steady_state`` (means
    over the steady-state window, :func:`steady_window`: the last 5 s, of the drift phase in
    a full run, of steer, roll, yaw rate, front and rear wheel speed, from the simulator's
    truth), ``steady_state_std`` (their standard deviations over the same window)
    and ``steer_std_last5s_deg`` (the steer's, in degrees), ``steer_spectrum_last5s`` (where that
    spread lies in frequency, :func:`steer_spectrum`: a response to the floor vs a limit cycle),
    ``equilibrium_error_pct`` (``ndesa`` and ``adesa``: each solver at
    the measured mean steer and yaw rate, relative error of its roll, front and rear wheel
    speed, %; the paper's RAE, FVE, RVE; on the project's model; ``predictions`` are made by the
    caller, sttw_stack.app.run at :func:`steady_floor_mu` where there is one),
    ``equilibrium_error_pct_paper_model`` (the same on the paper's model), ``mpc`` (solve
    time p50/p99 in ms to 1 %, failures, fallback steps, late solves, mean iterations),
    ``realtime_factor`` (I/O time / wall time), ``mu_rear_mean`` (mean mu under the rear
    tyre over the run's last 5 s).
    """
    mu_rear = stats.recent_mu_rear()
    errors = {
        model: {label: equilibrium_errors(eq, steady_state) for label, eq in by_solver.items()}
        for model, by_solver in predictions.items()
    }
    spread = steady_state_std(stats)
    window = steady_window(stats)
    steps = stats.solver_steps
    return {
        "survived": not stop_reason,
        "duration_s": duration_s,
        "stop_reason": stop_reason,
        "steady_state": steady_state,
        "steady_state_std": spread,
        "steer_std_last5s_deg": math.degrees(spread["steer_rad"]) if spread else float("nan"),
        "steer_spectrum_last5s": steer_spectrum(
            [w.t_ns * 1e-9 for w in window], [w.steer_rad for w in window]
        ),
        **{key: errors.get(model, {}) for model, key in ERROR_KEYS.items()},
        "mpc": {
            "solve_ms_p50": stats.solve_s.quantile(50) * 1e3,
            "solve_ms_p99": stats.solve_s.quantile(99) * 1e3,
            "failures": stats.solver_failures,
            "fallback_steps": stats.fallback_steps,
            "late": stats.late_solves,
            "iterations_mean": stats.iterations_total / steps if steps else float("nan"),
            "solver": stats.solver,
            "steps": steps,
        },
        "realtime_factor": duration_s / wall_s if wall_s > 0 else float("inf"),
        "mu_rear_mean": float(np.mean(mu_rear)) if mu_rear else float("nan"),
    }


def estimator_errors(stats: RunStatistics) -> dict:
    """How well the estimator did, against the simulator's truth over the whole run ({} without both).

    Each valid estimate is compared with the latest truth at or before its time. Keys:
    ``roll_rms_deg``, ``steer_rms_deg`` (RMS of estimate - truth), ``yaw_rate_rms_pct``,
    ``front_wheel_rms_pct``, ``rear_wheel_rms_pct`` (RMS error relative to the truth's RMS
    value, %; NaN where the estimator has no such state), ``samples`` (estimates compared),
    and, over the estimates carrying a 5x5 covariance, ``nees_mean`` (the mean of
    e' P^-1 e, e = estimate - truth of [delta, phi, phidot, psidot, omega_f]; 5 for a
    consistent filter) and ``nees_within_95_pct`` (% of them inside the 95 % chi-square
    bounds of 5 dof, :data:`NEES_BOUNDS_5DOF`; 95 for a consistent filter); NaN without
    covariances. A full run adds ``roll_rms_deg_by_phase``: phase -> the roll's RMS error (deg) over
    the estimates made in it (the supervisor's phase in force at each), in the order they came.
    """
    if not stats.matched:
        return {}
    n = stats.nees_count
    out = {
        "roll_rms_deg": math.degrees(stats.error("roll_rad").rms),
        "yaw_rate_rms_pct": stats.error("yaw_rate_rad_s").rms_pct,
        "steer_rms_deg": math.degrees(stats.error("steer_rad").rms),
        "front_wheel_rms_pct": stats.error("front_wheel_rad_s").rms_pct,
        "rear_wheel_rms_pct": stats.error("rear_wheel_rad_s").rms_pct,
        "samples": stats.matched,
        "nees_mean": stats.nees_total / n if n else float("nan"),
        "nees_within_95_pct": 100.0 * stats.nees_within / n if n else float("nan"),
    }
    by_phase = stats.roll_error_by_phase()
    if by_phase:
        out["roll_rms_deg_by_phase"] = {name: math.degrees(acc.rms) for name, acc in by_phase.items()}
    return out


def friction_summary(stats: RunStatistics) -> dict:
    """The friction estimate against the mu under the rear tyre ({} without truth).

    Keys: ``mu_hat_final`` and ``mu_std_final`` (the last estimate's friction and its std;
    None if the estimator does not estimate it), ``mu_true_mean`` (mean mu under the rear
    tyre over the last :data:`STEADY_WINDOW_S`), ``change_t_s`` (time of the last change of
    the mu under the rear tyre; None if it never changed), ``settle_s`` (from that change, or
    from the first truth without one, until mu_hat stays within
    :data:`FRICTION_SETTLE_FRACTION` of the mu under the tyre at each estimate's time to the
    end of the run; None if it never does or there is no estimate).
    """
    if not stats.has_friction_truth:
        return {}
    last = stats.last_friction_estimate
    return {
        "mu_hat_final": last.friction_coefficient if last else None,
        "mu_std_final": last.friction_std if last else None,
        "mu_true_mean": stats.mu_true_mean(),
        "change_t_s": stats.mu_change_ns / 1e9 if stats.mu_change_ns is not None else None,
        "settle_s": stats.friction_settle_s,
    }


def run_identity(config) -> dict:
    """What ran, for a summary: the run's name (``scenario``), seed, I/O back-end, estimator,
    requested duration, the controller's model, the friction it assumed at the start,
    ``friction_std_max`` (the friction hand-off gate; None: adaptation off), ``friction_adapted``
    (whether the gate is set) and ``friction_adaptation`` (which, and why, in words)."""
    mu = config.controller.mu if config.controller.mu is not None else config.vehicle.friction_coefficient
    return {
        "scenario": config.run.name,
        "seed": config.run.seed,
        "io": config.io.name,
        "estimator": config.estimator.name,
        "requested_duration_s": config.run.duration_s,
        "controller_model": config.controller.model,
        "controller_mu": mu,
        "friction_std_max": config.estimator.friction_std_max,
        "friction_adapted": config.estimator.friction_std_max is not None,
        "friction_adaptation": friction_adaptation(config, mu),
    }


def friction_adaptation(config, mu: float) -> str:
    """Whether the controller's mu follows the estimator's, and why, in words (the summary's
    ``friction_adaptation``; ``mu`` is the controller's prior)."""
    from sttw_stack.app.plugins import estimates_friction

    name = config.estimator.name
    gate = config.estimator.friction_std_max
    if gate is not None:
        return f"adapted: {name}'s mu reaches the controller once its std is at most {gate:g} (prior {mu:g})"
    if not estimates_friction(name):
        return f"not adapted: estimator {name!r} estimates no mu; the controller keeps mu {mu:g}"
    return (
        f"not adapted ([estimator] friction_std_max unset; sttw sim: --no-adapt): the controller keeps "
        f"mu {mu:g} whatever {name} estimates"
    )
