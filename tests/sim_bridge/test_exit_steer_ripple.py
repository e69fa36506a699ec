"""The full run's exit: its steer rate does not chatter (issue 21, item 5: ripple at most 1 rad/s RMS).

Ripple is the applied steer rate minus its centred 0.1 s (5-period) moving mean, RMS over the exit
phase. Measured (seeds 0-2): before, 1.44 rad/s direct with the truth and 1.23 through frames with
the EKF (+-6 rad/s: the yaw-ramp reference's 35 deg steer swing, and a Nyquist ring of the roll-rate
feedback through frames); now 0.19 and 0.14-0.16 (docs/full_run.md, "The exit's steer rate").
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.experiments.scenarios import run_scenario
from sttw_stack.telemetry import Topics

#: The issue's bar (rad/s RMS).
RIPPLE_MAX_RAD_S = 1.0
#: The moving mean the ripple is taken about (control periods).
MEAN_PERIODS = 5


def steer_rate_ripple(rates) -> float:
    """RMS (rad/s) of the steer rates (one per period) minus their centred moving mean."""
    rates = np.asarray(rates, dtype=float)
    mean = np.convolve(rates, np.ones(MEAN_PERIODS) / MEAN_PERIODS, mode="same")
    return math.sqrt(float(np.mean((rates - mean) ** 2)))


def exit_steer_rate_ripple(out) -> float:
    """:func:`steer_rate_ripple` of the applied steer rate over the exit phase."""
    exit_ns = [m.t_ns for m in out.sink.messages(Topics.PHASE) if m.phase == "exit"]
    return steer_rate_ripple(
        [m.steer_rate_rad_s for m in out.sink.messages(Topics.APPLIED) if exit_ns[0] <= m.t_ns <= exit_ns[-1]]
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"io": "frames", "estimator": "ekf"},
        # the faster exit (2.35 m/s), where a two-period mean for the whole exit made the bike weave
        {"steer_rad": math.radians(-10.0), "yaw_rate_rad_s": 1.2},
    ],
    ids=["direct-truth", "frames-ekf", "direct-truth-10deg"],
)
def test_the_exits_steer_rate_ripple_is_at_most_1_rad_s_rms(overrides):
    out = run_scenario("full-run", seed=0, drift_s=6.0, **overrides)
    s = out.summary
    assert s["survived"] and s["stopped"] is True, s["stop_reason"]
    assert math.isfinite(s["full_run"]["exit_time_to_upright_s"])  # upright, not the exit's timeout
    assert exit_steer_rate_ripple(out) <= RIPPLE_MAX_RAD_S
