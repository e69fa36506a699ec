"""What a user sees when the virtual bike injects a fault while the EKF drives the steady drift
through real frames (``--io frames --estimator ekf --fault K=V``): the run's outcome and where
the estimate says so. Short runs (4-5 s, the fault at 2 s; the drift has settled by then).

The EKF's own reaction to a gyro bias step (the pair rejected, recovered, the bias moved by
0.02) is tests/estimators/test_ekf.py::test_a_gyro_bias_step_is_absorbed; here is the run's
outcome around it.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from sim_bridge.bike.fault_flags import with_fault_flags
from sim_bridge.experiments.scenarios import scenario_config
from sttw_stack.app.run import build_run, run
from sttw_stack.telemetry import Topics

YAW_TARGET = 1.5
FAULT_AT_S = 2.0


def _config(duration_s: float, *faults: str):
    config = scenario_config("steady-drift", io="frames", estimator="ekf", duration_s=duration_s, seed=0)
    # one IMU, whose faults these are the filter's own to ride through (with two the vote switches:
    # sim_bridge.experiments.failsafe_suite's two-IMU cases)
    config = config.replace(io=replace(config.io, options={**config.io.options, "imus": 1}))
    return with_fault_flags(config, list(faults))


def _yaw_rms_after(sink, t0_s: float) -> float:
    """RMS of the truth's yaw rate minus the target after ``t0_s`` (rad/s): how well it was held."""
    yaw = [t.yaw_rate_rad_s - YAW_TARGET for t in sink.messages(Topics.TRUTH) if t.t_ns >= t0_s * 1e9]
    return (sum(v * v for v in yaw) / len(yaw)) ** 0.5


@pytest.mark.slow  # ~10 s alone, 28 s measured on the shared machine
def test_an_imu_dropout_of_200_ms_invalidates_the_estimate_during_the_gap_and_recovers():
    config = _config(4.0, f"imu_dropout_at_s={FAULT_AT_S}", "imu_dropout_s=0.2")
    parts = build_run(config, confirm_arm=lambda: True)
    est, results, falls = parts.estimator, [], []
    gap_health, t_gap = None, None
    try:
        for _ in range(int(4.0 / 0.02)):
            results.append(parts.loop.step())
            falls.append(parts.loop.stop(results[-1]))  # the run's survival check, as loop.run applies it
            if gap_health is None and results[-1].t_ns >= 2.15e9:  # inside the gap, past the timeout
                t_gap = results[-1].t_ns
                gap_health = {k: v.last_accepted_ns for k, v in est.health.items()}
        events, sim_events = list(parts.loop.events), list(parts.io.sim_events)
    finally:
        parts.close()
    assert any("dropout: no IMU output" in e for e in sim_events), sim_events
    timeout_ns = int(est.options.timeout_s * 1e9)
    gap_start, gap_end = int(FAULT_AT_S * 1e9), int((FAULT_AT_S + 0.2) * 1e9)
    # During the gap the IMU sources went silent (the encoders did not) ...
    assert t_gap - gap_health["gyro"] > 0.1e9 and t_gap - gap_health["attitude"] > 0.1e9, gap_health
    assert t_gap < gap_end and t_gap - gap_health["steer"] < 0.03e9, (t_gap, gap_health)
    # ... so the estimate is invalid from the timeout on, and valid everywhere else.
    invalid = [r.t_ns for r in results if r.estimate is None or not r.estimate.valid]
    assert (
        invalid
        and min(invalid) >= gap_start + timeout_ns - 20_000_000
        and max(invalid) <= gap_end + 40_000_000
    )
    assert all(r.estimate.valid for r in results if r.t_ns > gap_end + 40_000_000)
    kinds = [(e.kind, e.t_ns) for e in events]
    assert ("invalid-estimate" in [k for k, _ in kinds]) and ("estimate-ok" in [k for k, _ in kinds]), kinds
    # the loop held the safe command and the robot came through: no fall, yaw rate back near its target
    assert not any(falls), [f for f in falls if f]
    assert _yaw_rms_after(parts.sink, FAULT_AT_S + 1.0) < 0.05 * YAW_TARGET


@pytest.mark.slow  # ~8 s alone, 18 s measured on the shared machine
def test_a_gyro_bias_step_of_0_02_rad_s_is_absorbed_and_the_drift_holds():
    s = run(
        _config(5.0, f"gyro_bias_step_at_s={FAULT_AT_S}", "gyro_bias_step_rad_s=[0, 0, 0.02]"),
        confirm_arm=lambda: True,
    )
    summary = s.summary
    assert summary["survived"], summary["stop_reason"]
    assert any("gyro bias step" in e for e in summary["sim_events"]), summary["sim_events"]
    # the estimate never went invalid for it (a bias step is a change to absorb, not a dead sensor)
    assert all(e.valid for e in s.sink.messages(Topics.ESTIMATE) if e.t_ns > 0.5e9)
    # the EKF's yaw-rate error stays small over the whole run (measured 0.4 % RMS; the raw gyro
    # would carry the 0.02 rad/s step, 1.3 % of 1.5 rad/s, into every sample after it)
    assert summary["estimator_errors"]["yaw_rate_rms_pct"] < 0.8
    assert _yaw_rms_after(s.sink, FAULT_AT_S + 1.0) < 0.05 * YAW_TARGET


def test_ten_percent_can_frame_loss_is_survived_and_counted():
    # Was a strict xfail (seed 0 fell at 2.32 s: the steer estimate drifted 2 deg off, then the
    # gyro/ATTITUDE pair was rejected and the recovery put the model's error into the gyro bias).
    # Passes since the recovery inflates what explains a disagreement and a pair whose halves
    # agree is taken at once (branch fricfix, docs/ekf.md "Transients").
    s = run(_config(5.0, "frame_loss_percent=10"), confirm_arm=lambda: True).summary
    counters = s["io_counters"]
    # the loss shows in the bike's counter (about 10 % of what it sent and received)
    assert counters["bike_frames_dropped"] >= 0.05 * (
        counters["bike_frames_sent"] + counters["bike_frames_received"]
    )
    assert s["survived"], s["stop_reason"]
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)
