"""The shipped 100 Hz configurations hold, through the virtual bike's frames with the EKF.

A 10 ms period with the horizon kept at 0.6 s (60 intervals): the MPC's weights are per second of
the horizon, the references and the EKF run at the period they are given, so nothing else is
retuned. Each test is one run of the shipped file, as a user starts it.
"""

from __future__ import annotations

import math

import pytest

from sim_bridge.experiments.scenarios import run_scenario
from sttw_stack.app.config import load_config

#: The steady drift's yaw rate is held within 3 % of its target (the project's steady-drift bar).
YAW_RATE_TOLERANCE = 0.03


@pytest.mark.parametrize("name", ["steady-drift-100hz", "full-run-100hz"])
def test_a_100_hz_configuration_is_a_10_ms_period_with_a_0_6_s_horizon(name):
    config = load_config(name)
    mpc = config.controller_mpc
    assert mpc.dt_s == 0.01 and mpc.horizon * mpc.dt_s == pytest.approx(0.6)
    assert config.io.name == "frames" and config.estimator.name == "ekf"


@pytest.mark.slow
def test_the_steady_drift_holds_at_100_hz():
    outcome = run_scenario("steady-drift-100hz", duration_s=10.0)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    assert s["compute"]["period_ms"] == pytest.approx(10.0)
    yaw = s["steady_state"]["yaw_rate_rad_s"]
    assert yaw == pytest.approx(1.5, rel=YAW_RATE_TOLERANCE)
    assert s["mpc"]["failures"] == 0


@pytest.mark.slow
def test_the_full_run_goes_from_rest_to_a_stop_at_100_hz():
    outcome = run_scenario("full-run-100hz")
    s = outcome.summary
    assert s["survived"] and s["stopped"], s["stop_reason"]
    assert list(s["phases"]) == ["upright", "entry", "drift", "exit", "braking", "stopped"]
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(1.5, rel=YAW_RATE_TOLERANCE)
    assert abs(s["full_run"]["exit_end_roll_deg"]) < 5.0 and math.isfinite(s["full_run"]["time_to_drift_s"])
