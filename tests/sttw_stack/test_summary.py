"""The summary's estimator and friction objects, on hand-built telemetry (keys and meanings)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.app.summary import (
    NEES_BOUNDS_5DOF,
    RunStatistics,
    estimator_errors,
    friction_summary,
    steer_spectrum,
)
from sttw_stack.core.msgs import GroundTruth, PhaseState, StateEstimate
from sttw_stack.telemetry import Topics

PERIOD_NS = 20_000_000


def _truth(k: int, mu: float = 0.3) -> GroundTruth:
    return GroundTruth(
        k * PERIOD_NS,
        steer_rad=-0.26,
        roll_rad=0.36,
        roll_rate_rad_s=0.0,
        yaw_rate_rad_s=1.5,
        front_wheel_rad_s=-17.5,
        rear_wheel_rad_s=-23.4,
        mu_rear=mu,
    )


def _estimate(k: int, *, d=(0.0,) * 6, mu=math.nan, std=math.nan, cov=()) -> StateEstimate:
    t = _truth(k)
    return StateEstimate(
        k * PERIOD_NS,
        t.steer_rad + d[0],
        t.roll_rad + d[1],
        t.roll_rate_rad_s + d[2],
        t.yaw_rate_rad_s + d[3],
        t.front_wheel_rad_s + d[4],
        t.rear_wheel_rad_s + d[5],
        covariance=cov,
        friction_coefficient=mu,
        friction_std=std,
    )


def test_estimator_errors_are_rms_against_the_truth_matched_by_time():
    sink = RunStatistics()
    cov = tuple(np.diag([1e-4] * 5).ravel())
    for k in range(100):
        sink.write(Topics.TRUTH, _truth(k))
        sign = 1.0 if k % 2 else -1.0  # +-: the RMS is the magnitude
        # roll off by 0.01 rad, yaw rate by 1.5 % of 1.5 rad/s, front wheel by 2 %, rear by 1 %
        d = (0.002 * sign, 0.01 * sign, 0.0, 0.0225 * sign, -0.35 * sign, 0.234 * sign)
        sink.write(Topics.ESTIMATE, _estimate(k, d=d, cov=cov))
    s = estimator_errors(sink)
    assert s["samples"] == 100
    assert s["roll_rms_deg"] == pytest.approx(math.degrees(0.01))
    assert s["steer_rms_deg"] == pytest.approx(math.degrees(0.002))
    assert s["yaw_rate_rms_pct"] == pytest.approx(1.5)
    assert s["front_wheel_rms_pct"] == pytest.approx(2.0)
    assert s["rear_wheel_rms_pct"] == pytest.approx(1.0)
    # e' P^-1 e = (0.002^2 + 0.01^2 + 0.0225^2 + 0.35^2) / 1e-4, far outside the bounds
    assert s["nees_mean"] == pytest.approx((0.002**2 + 0.01**2 + 0.0225**2 + 0.35**2) / 1e-4)
    assert s["nees_within_95_pct"] == 0.0


def test_nees_counts_the_estimates_inside_the_chi_square_bounds():
    sink = RunStatistics()
    cov = tuple(np.diag([1e-4] * 5).ravel())
    for k in range(10):
        sink.write(Topics.TRUTH, _truth(k))
        # a roll error of 0.02 rad (NEES 4, inside) for the first 7, 0.04 rad (NEES 16, outside) after
        err = 0.02 if k < 7 else 0.04
        sink.write(Topics.ESTIMATE, _estimate(k, d=(0.0, err, 0, 0, 0, 0), cov=cov))
    s = estimator_errors(sink)
    assert NEES_BOUNDS_5DOF[0] < 4.0 < NEES_BOUNDS_5DOF[1] < 16.0
    assert s["nees_within_95_pct"] == pytest.approx(70.0)


def test_a_full_run_reports_the_roll_error_per_phase():
    """estimator_errors' roll_rms_deg_by_phase: each estimate counts in the phase in force when it came
    (the supervisor's last PhaseState), in the order the phases came; no phases, no entry."""
    sink = RunStatistics()
    for k in range(30):
        phase = "drift" if k < 10 else "braking" if k < 20 else "stopped"
        sink.write(Topics.PHASE, PhaseState(k * PERIOD_NS, phase, 0.0, 1.0))
        sink.write(Topics.TRUTH, _truth(k))
        err = {"drift": 0.001, "braking": 0.004, "stopped": 0.002}[phase] * (1.0 if k % 2 else -1.0)
        sink.write(Topics.ESTIMATE, _estimate(k, d=(0.0, err, 0, 0, 0, 0)))
    s = estimator_errors(sink)
    by_phase = s["roll_rms_deg_by_phase"]
    assert list(by_phase) == ["drift", "braking", "stopped"]
    assert by_phase["braking"] == pytest.approx(math.degrees(0.004))
    assert by_phase["stopped"] == pytest.approx(math.degrees(0.002))
    plain = RunStatistics()
    plain.write(Topics.TRUTH, _truth(0))
    plain.write(Topics.ESTIMATE, _estimate(0))
    assert "roll_rms_deg_by_phase" not in estimator_errors(plain)


def test_no_truth_or_no_estimate_gives_empty_objects_and_no_covariance_gives_nan_nees():
    sink = RunStatistics()
    assert estimator_errors(sink) == {} and friction_summary(sink) == {}
    sink.write(Topics.TRUTH, _truth(0))
    assert estimator_errors(sink) == {}
    sink.write(Topics.ESTIMATE, _estimate(0))
    s = estimator_errors(sink)
    assert s["roll_rms_deg"] == 0.0 and math.isnan(s["nees_within_95_pct"])
    f = friction_summary(sink)
    assert f["mu_hat_final"] is None and f["settle_s"] is None and f["mu_true_mean"] == pytest.approx(0.3)


def test_friction_settle_time_after_the_last_change_under_the_tyre():
    sink = RunStatistics()
    # mu 0.3 for 1 s, 0.2 from 1 s on (10 s); mu_hat lags: 0.3 until 1.5 s, then 0.215 (7.5 %
    # off) until 2.0 s, then 0.205 (2.5 %, within 5 %) to the end: settled 1.0 s after the step
    for k in range(500):
        t_s = k * PERIOD_NS / 1e9
        sink.write(Topics.TRUTH, _truth(k, mu=0.3 if t_s < 1.0 else 0.2))
        hat = 0.3 if t_s < 1.5 else 0.215 if t_s < 2.0 else 0.205
        sink.write(Topics.ESTIMATE, _estimate(k, mu=hat, std=0.01))
    f = friction_summary(sink)
    assert f["change_t_s"] == pytest.approx(1.0)
    assert f["settle_s"] == pytest.approx(1.0)
    assert f["mu_hat_final"] == 0.205 and f["mu_std_final"] == 0.01
    assert f["mu_true_mean"] == pytest.approx(0.2)  # the last 5 s


def test_friction_never_settled_or_never_changed():
    sink = RunStatistics()
    for k in range(100):
        sink.write(Topics.TRUTH, _truth(k, mu=0.4))
        sink.write(Topics.ESTIMATE, _estimate(k, mu=0.3 if k < 99 else 0.5, std=0.01))
    f = friction_summary(sink)
    assert f["change_t_s"] is None and f["settle_s"] is None  # the last estimate is 25 % off
    sink = RunStatistics()
    for k in range(100):
        sink.write(Topics.TRUTH, _truth(k, mu=0.4))
        sink.write(Topics.ESTIMATE, _estimate(k, mu=0.3 if k < 50 else 0.39, std=0.01))
    assert friction_summary(sink)["settle_s"] == pytest.approx(1.0)  # from the first truth (no change)


def _steer_window(steer) -> tuple[np.ndarray, np.ndarray]:
    """5 s at the 24 ms period of the large motorcycle's loop (its Nyquist frequency 20.8 Hz)."""
    t = np.arange(0, 5.0, 0.024)
    return t, steer(t)


def test_steer_spectrum_tells_a_limit_cycle_from_a_slow_response():
    # a 10 Hz steering oscillation (issue 12's) on a constant countersteer
    t, x = _steer_window(lambda t: -0.26 + 0.01 * np.sin(2 * np.pi * 10.0 * t))
    s = steer_spectrum(t, x)
    assert s["peak_hz"] == pytest.approx(10.0, abs=0.2)  # resolution 1 / 5 s
    assert s["share_above_5hz"] > 0.99 and s["share_below_1hz"] < 0.01
    assert s["nyquist_hz"] == pytest.approx(0.5 / 0.024)
    # a steer wandering with the friction under the tyre (0.3 Hz), a little 20.8 Hz alternation on top
    t, x = _steer_window(
        lambda t: -0.26 + 0.03 * np.sin(2 * np.pi * 0.3 * t) + 0.001 * (-1.0) ** np.arange(t.size)
    )
    s = steer_spectrum(t, x)
    assert s["peak_hz"] < 1.0
    assert s["share_below_1hz"] > 0.95
    assert 0.0 < s["share_above_5hz"] < 0.01  # (0.001 / 0.03)^2 x 2 of the power: there, and small


def test_steer_spectrum_of_too_few_samples_or_a_constant_steer_is_nan():
    assert all(math.isnan(v) for v in steer_spectrum([0.0, 0.024], [0.1, 0.2]).values())
    t, x = _steer_window(lambda t: np.full(t.size, -0.26))
    assert all(math.isnan(v) for v in steer_spectrum(t, x).values())


def test_the_summary_reports_the_steer_spectrum_of_the_steady_window():
    from sttw_stack.app.summary import summarise

    sink = RunStatistics()
    for k in range(500):  # 10 s at 20 ms; the window is the last 5 s
        t = k * PERIOD_NS * 1e-9
        truth = _truth(k)
        sink.write(
            Topics.TRUTH,
            GroundTruth(
                truth.t_ns,
                steer_rad=-0.26 + 0.01 * math.sin(2 * math.pi * 8.0 * t),
                roll_rad=truth.roll_rad,
                roll_rate_rad_s=0.0,
                yaw_rate_rad_s=1.5,
                front_wheel_rad_s=-17.5,
                rear_wheel_rad_s=-23.4,
                mu_rear=0.3,
            ),
        )
    s = summarise(sink, {}, {}, 10.0, 1.0, "")
    assert s["steer_spectrum_last5s"]["peak_hz"] == pytest.approx(8.0, abs=0.2)
    assert s["steer_spectrum_last5s"]["nyquist_hz"] == pytest.approx(25.0)


def test_a_run_keeps_a_bounded_record_and_summarises_all_of_it():
    """The run's in-memory record holds the loop's own topics of its last ``memory_history_s`` only;
    the summary, accumulated as the run goes, still covers the whole run."""
    from dataclasses import replace

    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import RECORD_TOPICS, run

    config = scenario_config("steady-drift", duration_s=3.0, io="frames", estimator="ekf")
    config = config.replace(telemetry=replace(config.telemetry, memory_history_s=1.0))
    outcome = run(config, confirm_arm=lambda: True)
    sink, s = outcome.sink, outcome.summary
    assert s["survived"]
    assert set(sink.topics()) <= RECORD_TOPICS and Topics.ESTIMATE in sink.topics()
    estimates = sink.messages(Topics.ESTIMATE)
    assert (estimates[-1].t_ns - estimates[0].t_ns) / 1e9 == pytest.approx(1.0, abs=0.03)
    # whole-run statistics: every period's solve, every valid estimate against the truth
    assert s["mpc"]["steps"] == 150 and s["estimator_errors"]["samples"] > 140
    assert s["steady_state"] and s["steady_state_source"] == "truth"
