"""The friction envelope through frames with the EKF (``sttw_stack/configs/friction-envelope.toml``;
docs/ekf.md, "The friction envelope"): steps down at any time of the drift, a drift begun on a 0.15
floor with the prior at 0.30, and a step up to 0.40, each held; a step 0.30 -> 0.60 and a drift begun on
a 0.60 floor are not held by any controller and end in the failsafe's "front tyre lifting" stop,
upright.

The file: the detection's longer windows and its hold of mu after a jump, the jump's std under the
hand-off gate, the yaw-rate target scaled below the prior (the drift's speed kept). Each case is the
file with its ``[io]`` floor keys changed, as ``sttw sim --scenario friction-envelope`` runs it."""

from __future__ import annotations

import dataclasses
import math

import pytest

from sim_bridge.experiments.scenarios import scenario_config
from sttw_stack.app.run import run
from sttw_stack.telemetry import Topics

SCENARIO = "friction-envelope"
YAW_TARGET = 1.5
PRIOR = 0.3


def _front_lift_stop_upright(out) -> None:
    """The run ended in the failsafe's "front tyre lifting" controlled stop, its only move, complete, at
    rest on the robot's stand and upright (the truth's roll within stop_end_roll_deg at the end)."""
    s = out.summary
    assert s["stop_reason"].startswith("failsafe: controlled stop complete (front tyre lifting"), s[
        "stop_reason"
    ]
    fs = s["failsafe"]
    assert fs["highest_step"] == "controlled stop" and len(fs["transitions"]) == 1, fs
    truth = out.sink.messages(Topics.TRUTH)[-1]
    assert abs(truth.roll_rad) < math.radians(10.0) and abs(truth.rear_contact_vx_m_s) < 0.1, truth


def _run_out(seed: int, duration_s: float, **io_options):
    config = scenario_config(SCENARIO, duration_s=duration_s, seed=seed)
    config = config.replace(io=dataclasses.replace(config.io, options={**config.io.options, **io_options}))
    return run(config, confirm_arm=lambda: True)


def _run(seed: int, duration_s: float, **io_options) -> dict:
    return _run_out(seed, duration_s, **io_options).summary


def _held(s: dict, mu: float) -> None:
    """Survived (the front-lift watchdog, like every other, never asked for a stop), the yaw rate over the
    last 5 s within 5 % of the target the file re-chose for ``mu`` (scaled by mu / 0.3 below the prior),
    mu_hat within 5 % of ``mu``."""
    assert s["survived"], s["stop_reason"]
    assert s["failsafe"]["highest_step"] in ("normal", "warn"), s["failsafe"]
    target = YAW_TARGET * min(1.0, mu / PRIOR)
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(target, rel=0.05), s["steady_state"]
    assert s["friction"]["mu_hat_final"] == pytest.approx(mu, rel=0.05), s["friction"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "seed, mu_after, at_s",
    [(0, 0.15, 2.0), (2, 0.15, 2.0), (0, 0.2, 5.0), (3, 0.15, 7.7)],
    ids=["0.15-at-2s-seed0", "0.15-at-2s-seed2", "0.20-at-5s", "0.15-at-7.7s-seed3"],
)
def test_a_step_down_is_held_at_any_time_of_the_drift(seed, mu_after, at_s):
    # Measured (seeds 0-9 at 2 s; docs/ekf.md): detected 20-38 ms after the step, mu 0.30 -> 0.148-0.158
    # (0.15) / 0.195-0.209 (0.20); before the file, the 0.15 step fell at 2.68 s and the 0.20 step
    # 5 s into the drift was never detected (score -4.87 over 20 ms) and fell at 5.98 s.
    s = _run(seed, at_s + 6.0, mu_after=mu_after, mu_step_at_s=at_s)
    _held(s, mu_after)
    f = s["friction"]
    assert f["change_t_s"] == pytest.approx(at_s, abs=0.021) and f["settle_s"] <= 3.0, f
    changes = s["estimator_health"]["friction_changes"]
    assert len(changes) == 1 and 0 < changes[0]["t_s"] - at_s <= 0.05, changes


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 9])
def test_a_drift_begun_on_a_0_15_floor_with_the_prior_at_0_30_is_held(seed):
    # Measured (seeds 0-9): detected at 1.12-1.15 s of the plant's clock (the loop starts at ~1.1 s,
    # after the pre-arm window), mu 0.24-0.30 -> 0.13-0.20; held, 0.78-0.82 rad/s over the last 5 s.
    _held(_run(seed, 8.0, floor="uniform", mu=0.15), 0.15)


@pytest.mark.slow
@pytest.mark.parametrize(
    "seed, floor",
    [
        (0, {"mu": 0.2, "mu_after": 0.4}),
        (6, {"mu": 0.2, "mu_after": 0.4}),
        (1, {"mu": 0.3, "mu_after": 0.45}),
        (2, {"floor": "uniform", "mu": 0.5}),
    ],
    ids=["step-0.20-0.40-seed0", "step-0.20-0.40-seed6", "step-0.30-0.45", "begun-on-0.50"],
)
def test_more_grip_is_held_up_to_about_one_and_a_half_times_the_drifts_mu(seed, floor):
    # Measured: the step 0.20 -> 0.40 (seeds 0-9) detected at 2.02 s (mu 0.21-0.22 -> 0.44-0.46), held,
    # 1.48-1.49 rad/s; 0.30 -> 0.45 (seeds 0-1) 1.494; drifts begun on 0.40 / 0.50 (seeds 0-2)
    # 1.497-1.515 rad/s. The step 0.30 -> 0.60 is not held (below).
    _held(_run(seed, 8.0, **floor), floor.get("mu_after", floor["mu"]))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 2])
def test_a_step_up_from_0_30_to_0_60_ends_in_the_front_lift_stop_upright(seed):
    # A step 0.30 -> 0.60 in the settled drift throws the front tyre off the ground at the step (fell at
    # 2.12 s, seeds 0-2, and with the truth and the floor's mu at once, direct, at 2.10 s): no controller
    # holds it, so the failsafe's front-lift watchdog ([safety] front_lift_accel_m_s2, 4.8 m/s^2 as the
    # mean over 16 ms: 5.25-5.31 at the step, every held case at most 4.45) begins the controlled stop
    # at 2.06 s, which ends upright, at rest on the stand at 8.70 s (docs/ekf.md, "The friction envelope").
    _front_lift_stop_upright(_run_out(seed, 9.5, mu_after=0.6))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 2])
def test_a_drift_begun_on_a_0_60_floor_with_the_prior_at_0_30_ends_in_the_front_lift_stop_upright(seed):
    # Placed in the 0.30 drift on a 0.60 floor, the front tyre is off the ground from 1.14 s, 0.04 s
    # after the loop's first period (fell at 1.24 s, seeds 0 and 2; with the truth and the floor's mu at
    # once, direct, at 0.10 s): no controller holds it. The rear drive's setpoint steps once a period and
    # the forward force dips for 2-4 ms before each step, so the smallest sample of 16 ms read 4.07-4.16,
    # below the held 0.50 floor's 4.06-4.28; the mean over 16 ms reads 5.35-5.57 here against the held
    # cases' 4.45 at most, and the stop it begins at 1.16 s ends upright, at rest on the stand at 7.1-7.2 s.
    _front_lift_stop_upright(_run_out(seed, 8.0, floor="uniform", mu=0.6))


def test_a_floor_with_no_equilibrium_for_the_target_is_said_and_begins_the_controlled_stop(floor_mu_oracle):
    # friction-step (the written target, no scaling) with the floor stepping to 0.08 at 2 s, the
    # floor's mu handed at once (the truth as the state, direct): (-15 deg, 1.5 rad/s) has no drift
    # equilibrium below ~0.09. Before, the references' error ended the run ("sttw: error: schedule:
    # no drift equilibrium ...", exit 2, the drives idled); now the loop says so and begins the
    # controlled stop. It does not end upright: measured, roll 63.5 deg at 4.52 s (the whole floor at
    # 0.08 holds ~0.08 g sideways against the drift's 21 deg lean; docs/ekf.md, "The friction envelope").
    floor_mu_oracle(0.0)
    config = scenario_config("friction-step", duration_s=2.5, io="sim", estimator="truth", adapt=True)
    config = config.replace(
        io=dataclasses.replace(config.io, options={**config.io.options, "mu_after": 0.08})
    )
    s = run(config, confirm_arm=lambda: True).summary
    fs = s["failsafe"]
    assert fs["highest_step"] == "controlled stop", fs
    assert fs["cause"].startswith("no drift equilibrium for the target at the estimated mu"), fs
    assert "at mu 0.08" in fs["cause"] and fs["reached_at_s"] == pytest.approx(2.0, abs=0.05), fs
