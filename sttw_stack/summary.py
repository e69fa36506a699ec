"""The summary of a run: what a person (and ``--json``) reads after it, from its telemetry alone.

Everything here reads the messages a run recorded (an in-memory sink today, a log later),
so a live run, a scenario and a replay summarise the same way.
"""

from __future__ import annotations

import math

import numpy as np

from sttw_stack.control.fallback import HOLD_STATUS
from sttw_stack.control.reference import Schedule
from sttw_stack.config import CONTROLLER_MODELS
from sttw_stack.equilibrium import adesa, ndesa
from sttw_stack.equilibrium.types import ERROR_QUANTITIES
from sttw_stack.failsafe import OVERRUN_FACTOR
from sttw_stack.params import VehicleParams
from sttw_stack.telemetry import MemorySink, Topics

#: Steady-state statistics are means over the last this many seconds.
STEADY_WINDOW_S = 5.0
#: The summary key holding each controller model's errors.
ERROR_KEYS = {"extended": "equilibrium_error_pct", "paper": "equilibrium_error_pct_paper_model"}


_STEADY_NAMES = ("steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s")


def steady_window(sink: MemorySink, span_ns: tuple[int, int] | None = None) -> list:
    """The states of the last :data:`STEADY_WINDOW_S` of the run (or of its part ``span_ns`` =
    (start, end), e.g. a full run's drift phase): the simulator's truth, or the valid estimates
    where there is no truth (a robot, or the virtual bike in another process)."""
    truths = sink.messages(Topics.TRUTH) or [e for e in sink.messages(Topics.ESTIMATE) if e.valid]
    if span_ns is not None:
        truths = [t for t in truths if span_ns[0] <= t.t_ns <= span_ns[1]]
    if not truths:
        return []
    return [t for t in truths if t.t_ns >= truths[-1].t_ns - STEADY_WINDOW_S * 1e9]


def steady_floor_mu(sink: MemorySink, span_ns: tuple[int, int] | None = None) -> float | None:
    """The mu under the rear tyre over the steady-state window (:func:`steady_window`) when it was one
    value there (a uniform floor, or a step's new floor); None on tiles, across a step, or without truth."""
    mus = {t.mu_rear for t in steady_window(sink, span_ns) if math.isfinite(getattr(t, "mu_rear", math.nan))}
    return mus.pop() if len(mus) == 1 else None


def target_error(sink: MemorySink, schedule: Schedule, start_ns: int, steady_state: dict,
                 span_ns: tuple[int, int] | None = None) -> dict:
    """The steady state against the schedule's targets over the same window (the last 5 s, of
    ``span_ns`` if given: :func:`steady_window`).

    Keys: ``steer_rad`` and ``yaw_rate_rad_s`` (the targets' means over the window: the
    schedule at each sample's time since ``start_ns``), ``steer_error_deg`` (mean measured
    minus target) and ``yaw_rate_error_pct`` (relative, %). Empty without a steady state.
    """
    window = steady_window(sink, span_ns)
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


def steady_state_means(sink: MemorySink, span_ns: tuple[int, int] | None = None) -> dict[str, float]:
    """Means over the last :data:`STEADY_WINDOW_S` of the run or of ``span_ns`` (of :func:`steady_window`).

    See :func:`steady_state_source` for which states they were.
    """
    window = steady_window(sink, span_ns)
    return {n: float(np.mean([getattr(t, n) for t in window])) for n in _STEADY_NAMES} if window else {}


def steady_state_std(sink: MemorySink, span_ns: tuple[int, int] | None = None) -> dict[str, float]:
    """Standard deviations over the last :data:`STEADY_WINDOW_S` or of ``span_ns`` (same states and
    keys as :func:`steady_state_means`, SI): how still the drift was held (an oscillation shows here)."""
    window = steady_window(sink, span_ns)
    return {n: float(np.std([getattr(t, n) for t in window])) for n in _STEADY_NAMES} if window else {}


#: Bands of :func:`steer_spectrum` (Hz). Below 1 Hz: the drift's own slow motion (one turn of
#: the circle at 1.5 rad/s is 0.24 Hz) and the steer's response to the mean friction under the
#: tyre; above 5 Hz: servo and control-rate limit cycles (issue 12's ~10 Hz steering oscillation,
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
    nan = {"peak_hz": math.nan, "share_below_1hz": math.nan, "share_above_5hz": math.nan, "nyquist_hz": math.nan}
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


def steady_state_source(sink: MemorySink) -> str:
    """"truth", "estimate" or "none": what :func:`steady_state_means` averaged."""
    if sink.messages(Topics.TRUTH):
        return "truth"
    return "estimate" if any(e.valid for e in sink.messages(Topics.ESTIMATE)) else "none"


def predict_equilibria(steady_state: dict, params: VehicleParams) -> dict:
    """Each controller model's NDESA and ADESA at the measured mean steer and yaw rate.

    Returns model ("extended" / "paper") -> solver ("ndesa" / "adesa") -> Equilibrium.
    """
    return {
        model: {
            label: solver(steady_state["steer_rad"], steady_state["yaw_rate_rad_s"], params.replace(**overrides))
            for label, solver in (("ndesa", ndesa), ("adesa", adesa))
        }
        for model, overrides in CONTROLLER_MODELS.items()
    }


def equilibrium_errors(eq, steady_state: dict) -> dict[str, float]:
    """RAE/FVE/RVE (%) of a predicted equilibrium against the measured means (NaN if it did not converge)."""
    return {
        key: (abs(getattr(eq, attr) / steady_state[attr] - 1.0) * 100.0 if eq.converged else float("nan"))
        for key, attr in ERROR_QUANTITIES.items()
    }


def _steer_spectrum_of(sink: MemorySink, span_ns: tuple[int, int] | None) -> dict[str, float]:
    window = steady_window(sink, span_ns)
    return steer_spectrum([w.t_ns * 1e-9 for w in window], [w.steer_rad for w in window])


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def summarise(sink: MemorySink, steady_state: dict, predictions: dict, duration_s: float, wall_s: float,
              stop_reason: str, span_ns: tuple[int, int] | None = None) -> dict:
    """The JSON summary of a run, from its telemetry, the measured steady state and the predictions there.

    Keys: ``survived``, ``duration_s`` (I/O time), ``stop_reason``, ``steady_state`` (means
    over the last 5 s of steer, roll, yaw rate, front and rear wheel speed, from the
    simulator's truth), ``steady_state_std`` (their standard deviations over the same window)
    and ``steer_std_last5s_deg`` (the steer's, in degrees), ``steer_spectrum_last5s`` (where that
    spread lies in frequency, :func:`steer_spectrum`: a response to the floor vs a limit cycle), ``equilibrium_error_pct`` (``ndesa`` and ``adesa``: each solver at
    the measured mean steer and yaw rate, relative error of its roll, front and rear wheel
    speed, %; the paper's RAE, FVE, RVE; on the project's model; ``predictions`` are made by the
    caller, sttw_stack.run at :func:`steady_floor_mu` where there is one),
    ``equilibrium_error_pct_paper_model`` (the same on the paper's model), ``mpc`` (solve
    time p50/p99 in ms, failures, fallback steps, late solves, mean iterations),
    ``realtime_factor`` (I/O time / wall time), ``mu_rear_mean`` (mean mu under the rear
    tyre over the steady-state window). ``span_ns``: the steady state's part of the run (a full
    run's drift phase; see :func:`steady_window`).
    """
    truths = sink.messages(Topics.TRUTH)
    stats = sink.messages(Topics.SOLVER)
    t_end = truths[-1].t_ns if truths else 0
    mu_rear = [t.mu_rear for t in truths if t.t_ns >= t_end - STEADY_WINDOW_S * 1e9 and math.isfinite(t.mu_rear)]
    errors = {model: {label: equilibrium_errors(eq, steady_state) for label, eq in by_solver.items()}
              for model, by_solver in predictions.items()}
    solve_ms = [s.solve_time_s * 1e3 for s in stats]
    spread = steady_state_std(sink, span_ns)
    return {
        "survived": not stop_reason,
        "duration_s": duration_s,
        "stop_reason": stop_reason,
        "steady_state": steady_state,
        "steady_state_std": spread,
        "steer_std_last5s_deg": math.degrees(spread["steer_rad"]) if spread else float("nan"),
        "steer_spectrum_last5s": _steer_spectrum_of(sink, span_ns),
        **{key: errors.get(model, {}) for model, key in ERROR_KEYS.items()},
        "mpc": {
            "solve_ms_p50": _percentile(solve_ms, 50),
            "solve_ms_p99": _percentile(solve_ms, 99),
            # a failsafe hold tried no solve: not a solver failure
            "failures": sum(not s.success and s.status != HOLD_STATUS for s in stats),
            "fallback_steps": sum(s.mode != "mpc" for s in stats),
            "late": sum(s.late for s in stats),
            "iterations_mean": float(np.mean([s.iterations for s in stats])) if stats else float("nan"),
            "solver": stats[0].solver if stats else None,
            "steps": len(stats),
        },
        "realtime_factor": duration_s / wall_s if wall_s > 0 else float("inf"),
        "mu_rear_mean": float(np.mean(mu_rear)) if mu_rear else float("nan"),
    }


def loop_timing(step_starts_ns: list[int], period_s: float) -> dict:
    """The loop's period statistics on the I/O clock: p50/p99 of the period and of its jitter
    |actual - nominal| (ms), and overruns (periods longer than OVERRUN_FACTOR = 1.5 nominal, as the failsafe
    ladder counts them). A lock-step
    simulator's clock gives exactly the nominal period (jitter 0); the wall clock shows the
    machine's real scheduling."""
    periods = np.diff(np.asarray(step_starts_ns, dtype=np.int64)) / 1e6
    if periods.size == 0:
        return {"period_ms_p50": float("nan"), "jitter_ms_p50": float("nan"), "jitter_ms_p99": float("nan"),
                "overruns": 0}
    jitter = np.abs(periods - period_s * 1e3)
    return {"period_ms_p50": float(np.percentile(periods, 50)), "jitter_ms_p50": float(np.percentile(jitter, 50)),
            "jitter_ms_p99": float(np.percentile(jitter, 99)), "overruns": int(np.sum(periods > OVERRUN_FACTOR * period_s * 1e3))}


#: The NEES's 95 % two-sided chi-square bounds for the 5 states (chi2.ppf(0.025 / 0.975, 5)).
NEES_BOUNDS_5DOF = (0.8312116, 12.8325020)
#: mu_hat has settled once it stays within this fraction of the mu under the rear tyre.
FRICTION_SETTLE_FRACTION = 0.05
_STATE_NAMES = ("steer_rad", "roll_rad", "roll_rate_rad_s", "yaw_rate_rad_s", "front_wheel_rad_s")


def _truth_at(truths: list, t_ns: np.ndarray) -> np.ndarray:
    """Index of the latest truth at or before each time (-1 before the first)."""
    times = np.array([t.t_ns for t in truths], dtype=np.int64)
    return np.searchsorted(times, t_ns, side="right") - 1


def _matched(sink: MemorySink) -> tuple[list, list]:
    """(estimates, truths) pairs matched by time: each valid estimate with the latest truth at or
    before its time (the lock-step simulator publishes both at the same instants)."""
    truths = sink.messages(Topics.TRUTH)
    estimates = [e for e in sink.messages(Topics.ESTIMATE) if e.valid]
    if not truths or not estimates:
        return [], []
    index = _truth_at(truths, np.array([e.t_ns for e in estimates], dtype=np.int64))
    pairs = [(e, truths[i]) for e, i in zip(estimates, index) if i >= 0]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def _rms(values) -> float:
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(values ** 2))) if values.size else float("nan")


def _rms_pct(estimate: np.ndarray, truth: np.ndarray) -> float:
    ok = np.isfinite(estimate) & np.isfinite(truth)
    scale = _rms(truth[ok])
    return 100.0 * _rms(estimate[ok] - truth[ok]) / scale if ok.any() and scale > 0 else float("nan")


def estimator_errors(sink: MemorySink) -> dict:
    """How well the estimator did, against the simulator's truth over the whole run ({} without both).

    Each valid estimate is compared with the latest truth at or before its time. Keys:
    ``roll_rms_deg``, ``steer_rms_deg`` (RMS of estimate - truth), ``yaw_rate_rms_pct``,
    ``front_wheel_rms_pct``, ``rear_wheel_rms_pct`` (RMS error relative to the truth's RMS
    value, %; NaN where the estimator has no such state), ``samples`` (estimates compared),
    and, over the estimates carrying a 5x5 covariance, ``nees_mean`` (the mean of
    e' P^-1 e, e = estimate - truth of [delta, phi, phidot, psidot, omega_f]; 5 for a
    consistent filter) and ``nees_within_95_pct`` (% of them inside the 95 % chi-square
    bounds of 5 dof, :data:`NEES_BOUNDS_5DOF`; 95 for a consistent filter); NaN without
    covariances.
    """
    estimates, truths = _matched(sink)
    if not estimates:
        return {}

    def column(messages, name):
        return np.array([getattr(m, name) for m in messages], dtype=float)

    err = {name: column(estimates, name) - column(truths, name)
           for name in ("steer_rad", "roll_rad")}
    nees = []
    for e, t in zip(estimates, truths):
        if len(e.covariance) != 25:
            continue
        diff = np.array([getattr(e, n) - getattr(t, n) for n in _STATE_NAMES])
        try:
            nees.append(float(diff @ np.linalg.solve(np.reshape(e.covariance, (5, 5)), diff)))
        except np.linalg.LinAlgError:
            nees.append(float("inf"))
    nees = np.array(nees)
    lo, hi = NEES_BOUNDS_5DOF
    return {
        "roll_rms_deg": math.degrees(_rms(err["roll_rad"])),
        "yaw_rate_rms_pct": _rms_pct(column(estimates, "yaw_rate_rad_s"), column(truths, "yaw_rate_rad_s")),
        "steer_rms_deg": math.degrees(_rms(err["steer_rad"])),
        "front_wheel_rms_pct": _rms_pct(column(estimates, "front_wheel_rad_s"), column(truths, "front_wheel_rad_s")),
        "rear_wheel_rms_pct": _rms_pct(column(estimates, "rear_wheel_rad_s"), column(truths, "rear_wheel_rad_s")),
        "samples": len(estimates),
        "nees_mean": float(np.mean(nees)) if nees.size else float("nan"),
        "nees_within_95_pct": float(100.0 * np.mean((nees >= lo) & (nees <= hi))) if nees.size else float("nan"),
    }


def friction_summary(sink: MemorySink) -> dict:
    """The friction estimate against the mu under the rear tyre ({} without truth).

    Keys: ``mu_hat_final`` and ``mu_std_final`` (the last estimate's friction and its std;
    None if the estimator does not estimate it), ``mu_true_mean`` (mean mu under the rear
    tyre over the last :data:`STEADY_WINDOW_S`), ``change_t_s`` (time of the last change of
    the mu under the rear tyre; None if it never changed), ``settle_s`` (from that change, or
    from the first truth without one, until mu_hat stays within
    :data:`FRICTION_SETTLE_FRACTION` of the mu under the tyre at each estimate's time to the
    end of the run; None if it never does or there is no estimate).
    """
    truths = [t for t in sink.messages(Topics.TRUTH) if math.isfinite(t.mu_rear)]
    if not truths:
        return {}
    t_end = truths[-1].t_ns
    window = [t.mu_rear for t in truths if t.t_ns >= t_end - STEADY_WINDOW_S * 1e9]
    mus = np.array([t.mu_rear for t in truths])
    changes = np.flatnonzero(mus[1:] != mus[:-1]) + 1
    change_ns = truths[changes[-1]].t_ns if changes.size else None
    start_ns = change_ns if change_ns is not None else truths[0].t_ns
    estimates = [e for e in sink.messages(Topics.ESTIMATE)
                 if e.valid and math.isfinite(e.friction_coefficient)]
    settle_s = None
    after = [e for e in estimates if e.t_ns >= start_ns]
    if after:
        index = _truth_at(truths, np.array([e.t_ns for e in after], dtype=np.int64))
        true_mu = mus[np.maximum(index, 0)]
        hat = np.array([e.friction_coefficient for e in after])
        outside = np.flatnonzero(np.abs(hat - true_mu) > FRICTION_SETTLE_FRACTION * true_mu)
        if not outside.size:
            settle_s = (after[0].t_ns - start_ns) / 1e9
        elif outside[-1] + 1 < len(after):
            settle_s = (after[outside[-1] + 1].t_ns - start_ns) / 1e9
    last = estimates[-1] if estimates else None
    return {
        "mu_hat_final": last.friction_coefficient if last else None,
        "mu_std_final": last.friction_std if last else None,
        "mu_true_mean": float(np.mean(window)),
        "change_t_s": change_ns / 1e9 if change_ns is not None else None,
        "settle_s": settle_s,
    }


def run_identity(config) -> dict:
    """What ran, for a summary: the run's name (``scenario``), seed, I/O back-end, estimator,
    requested duration, the controller's model, the friction it assumed at the start and
    ``friction_std_max`` (the friction hand-off gate; None: adaptation off)."""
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
    }
