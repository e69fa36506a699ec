"""The friction loop closed: the EKF's mu handed to the MPC (``[estimator] friction_std_max``),
on the virtual bike (frames), against the shipped friction-mismatch and friction-step runs.

Measured (seed 0, the EKF branch; docs/ekf.md "Transients" for seeds 0-2 since fricfix:
mu_hat 0.413-0.419 at 3 s, settled in 0.7-1.7 s): friction-mismatch (floor 0.4, controller
prior 0.3) with adaptation holds 1.504 rad/s for a 1.5 target, mu_hat ends at 0.416 (std
0.0096, 4 % high: the model's error against MuJoCo, as 0.31 for 0.3 in docs/ekf.md), settled
within 5 % at 0.98 s; without it the rear tyre grips (yaw rate 0.41 rad/s, steer -0.6 deg at 2 s) and the
robot falls at 2.96 s. friction-step (a step in time, ``[io] floor = "step"``): 0.30 -> 0.27 at
2 s is held with mu_hat settled in 2.3 s; 0.30 -> 0.25 and -> 0.20 fall (see
:func:`test_friction_step_settles_and_holds`); docs/ekf.md, "Friction", has the table. The
paper's variable friction through frames (tiles 0.25-0.35) holds since the MPC's input-change
term (docs/mpc.md, "The Nyquist alternation").
"""

from __future__ import annotations

import dataclasses

import pytest

from sim_bridge.scenarios import scenario_config
from sttw_stack.run import run
from sttw_stack.telemetry import Topics

YAW_TARGET = 1.5


def _run(name: str, *, adapt: bool = True, duration_s: float | None = None, **io_options):
    config = scenario_config(name, duration_s=duration_s, adapt=adapt)
    if io_options:
        config = config.replace(io=dataclasses.replace(config.io, options={**config.io.options, **io_options}))
    return run(config, confirm_arm=lambda: True)


def test_friction_mismatch_hands_mu_to_the_controller_and_the_summary_reports_it():
    # 3 s: mu_hat moves from the prior 0.3 to the floor's 0.4 and is handed over (std <= 0.02).
    # Its 5 % band is not asserted here: since the MPC's input-change term mu_hat ends at 0.422
    # (5.5 % high; 0.419 without the term), the EKF's known bias against MuJoCo (docs/ekf.md), so
    # it never "settles" within 5 % in 3 s; the 12 s run below asserts the 5 % band (measured 0.419).
    outcome = _run("friction-mismatch", duration_s=3.0)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    assert s["estimator"] == "ekf" and s["controller_mu"] == 0.3
    f = s["friction"]
    assert f["mu_true_mean"] == pytest.approx(0.4)
    assert f["mu_hat_final"] == pytest.approx(0.4, rel=0.08) and f["mu_std_final"] <= 0.02
    assert f["change_t_s"] is None
    # The whole run's errors, its first second a transient (the MPC on 0.3, the floor 0.4) seen
    # through the bike's sensor noise (ATTITUDE's wander, the encoders' PLL noise): measured
    # roll 0.18 deg, yaw rate 2.0 % RMS (seed 0, with the pre-arm window; 0.13 deg and 0.27 % with the
    # MPC's input-change term, whose transient is calmer). Before branch fricfix
    # 1.39 deg and 11.9 %: the gate recovery put the transient into the gyro bias, and the y
    # bias, the roll and ATTITUDE's error state stayed off together (docs/ekf.md, "Transients").
    e = s["estimator_errors"]
    assert e["samples"] > 100 and e["yaw_rate_rms_pct"] < 5.0 and e["roll_rms_deg"] < 0.5


@pytest.mark.slow
def test_friction_mismatch_with_adaptation_holds_the_target():
    s = _run("friction-mismatch").summary  # 12 s
    assert s["survived"], s["stop_reason"]
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)  # mean of the last 5 s
    assert s["friction"]["mu_hat_final"] == pytest.approx(s["friction"]["mu_true_mean"], rel=0.05)


def test_friction_mismatch_without_adaptation_loses_the_drift():
    # The MPC plans on 0.3 on a 0.4 floor: the rear tyre grips and the robot falls (measured at
    # 2.96 s); the estimate still says 0.4 (it is only not handed over).
    s = _run("friction-mismatch", adapt=False, duration_s=6.0).summary
    assert not s["survived"] and s["stop_reason"].startswith("fell"), s
    assert s["friction"]["mu_hat_final"] == pytest.approx(0.4, rel=0.1)


@pytest.mark.slow
def test_a_friction_step_in_time_to_a_lower_mu_settles_within_3_s_and_holds_the_target():
    # Until issue 10 mu_hat ended at 0.2835 (5.0 % high: the drift model's geometry against
    # MuJoCo's, docs/drift_model.md "Against MuJoCo") and never settled within the 5 % band.
    # friction-step with mu_after 0.27: the floor steps at 2 s of the plant's clock.
    outcome = _run("friction-step", duration_s=8.0, mu_after=0.27)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    f = s["friction"]
    assert f["change_t_s"] == pytest.approx(2.0, abs=0.021) and f["mu_true_mean"] == pytest.approx(0.27)
    assert f["settle_s"] is not None and f["settle_s"] <= 3.0, f  # measured 1.08 s
    assert f["mu_hat_final"] == pytest.approx(0.27, rel=0.05)  # measured 0.2802 (0.269-0.280 over 5-8 s)
    # the controller planned on the estimate: the last reference was computed for mu_hat, not the prior
    assert outcome.sink.messages(Topics.REFERENCE)[-1].friction_coefficient == pytest.approx(f["mu_hat_final"], abs=0.002)
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)  # measured 1.487


@pytest.mark.slow
def test_the_papers_variable_friction_through_frames_holds_with_adaptation():
    # A strict xfail until two fixes landed, each enough alone: it fell at 10.3 s of 20 with an
    # accurate estimate; with the MPC's input-change term (docs/mpc.md, "The Nyquist alternation")
    # and with the EKF's rolling mode (docs/ekf.md, "Rolling") it holds.
    s = _run("variable-friction-ekf").summary  # 20 s; without adaptation it falls at 2.7 s (docs/ekf.md)
    assert s["survived"], s["stop_reason"]
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)  # measured 1.447
    assert s["friction"]["mu_hat_final"] == pytest.approx(s["friction"]["mu_true_mean"], rel=0.05)  # 2.3 %


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "measured (seed 0, frames, EKF): the 0.18-0.42 tiles fall with adaptation on at 7.88 s (2.02 s before the "
    "MPC's input-change term removed the Nyquist alternation; docs/mpc.md); with the simulator's truth and no "
    "wire (--io direct --estimator truth) they fell at 5.0 s before it: the MPC loses the drift on the low tiles"))
def test_wider_tiles_than_the_papers_hold_with_adaptation():
    s = _run("variable-friction-ekf", friction_min=0.18, friction_max=0.42).summary
    assert s["survived"], s["stop_reason"]
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "measured (seed 0, frames, mu 0.30 -> 0.20 at 2 s of the plant's clock): the robot falls 0.5-1 s after "
    "the step in every variant tried: adaptation on (2.74 s with the MPC's input-change term, which holds a steady "
    "drift at 0.2 through frames now: the step's transient is what is lost; 2.96 s before it, mu_hat only 0.26 "
    "by then, walk 0.01/sqrt(s)), "
    "off, a faster mu walk (0.1 and 0.3/sqrt(s) with the gate at 0.04/0.07: mu_hat reaches 0.20 in 0.2 s "
    "but the MPC's swings excite it, 0.10-0.37), the true mu handed to the MPC at once (2.58 s), and the "
    "references' mu rate-limited to 0.2/s (2.74 s; with the truth as the state too, 4.12 s); 0.30 -> 0.25 falls "
    "at 3.2 s, 0.30 -> 0.27 holds. Before the input-change term a steady drift at mu 0.2 through frames, "
    "started in its own equilibrium with the truth as the estimate, alternated at 25 Hz (steer -10 to +9 deg, "
    "rear wheel -35 to +11 rad/s); it now holds (steer std 0.97 deg, yaw 1.490 rad/s, docs/mpc.md), so what "
    "remains is the step's transient (the state must travel a third of the wheel speeds and 7 deg of roll)"))
def test_friction_step_settles_and_holds():
    s = _run("friction-step").summary
    assert s["survived"], s["stop_reason"]
    assert s["friction"]["settle_s"] is not None and s["friction"]["settle_s"] <= 3.0
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)
