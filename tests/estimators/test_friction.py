"""The friction loop closed: the EKF's mu handed to the MPC (``[estimator] friction_std_max``),
on the virtual bike (frames), against the shipped friction-mismatch and friction-step runs.

Measured (seed 0, the EKF branch; docs/ekf.md "Transients" for seeds 0-2 since fricfix:
mu_hat 0.413-0.419 at 3 s, settled in 0.7-1.7 s): friction-mismatch (floor 0.4, controller
prior 0.3) with adaptation holds 1.504 rad/s for a 1.5 target, mu_hat ends at 0.416 (std
0.0096, 4 % high: the model's error against MuJoCo, as 0.31 for 0.3 in docs/ekf.md), settled
within 5 % at 0.98 s; without it the rear tyre grips (yaw rate 0.41 rad/s, steer -0.6 deg at 2 s) and the
robot falls at 2.96 s. friction-step (a step in time, ``[io] floor = "step"``): 0.30 -> 0.27 at
2 s is held with mu_hat settled in 2.3 s; 0.30 -> 0.20 (the shipped file) is held since the EKF's
friction change detection and the MPC's iterations in a transient (see
:func:`test_friction_step_settles_and_holds`); docs/ekf.md, "Friction", has the table. The
paper's variable friction through frames (tiles 0.25-0.35) holds since the MPC's input-change
term (docs/mpc.md, "The Nyquist alternation").
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_bridge.experiments.scenarios import scenario_config
from sttw_stack.app.run import run
from sttw_stack.telemetry import Topics

YAW_TARGET = 1.5


def _run(
    name: str,
    *,
    adapt: bool = True,
    duration_s: float | None = None,
    io: str | None = None,
    estimator: str | None = None,
    estimator_options: dict | None = None,
    **io_options,
):
    config = scenario_config(name, duration_s=duration_s, adapt=adapt, io=io, estimator=estimator)
    if estimator_options:
        config = config.replace(estimator_options={**config.estimator_options, **estimator_options})
    if io_options:
        config = config.replace(
            io=dataclasses.replace(config.io, options={**config.io.options, **io_options})
        )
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
    assert f["settle_s"] is not None and f["settle_s"] <= 3.0, (
        f
    )  # measured 0.72 s (1.08 s before the shipped file had max_iter 3)
    assert f["mu_hat_final"] == pytest.approx(0.27, rel=0.05)  # measured 0.2759
    # the controller planned on the estimate: the last reference was computed for mu_hat, not the prior
    assert outcome.sink.messages(Topics.REFERENCE)[-1].friction_coefficient == pytest.approx(
        f["mu_hat_final"], abs=0.002
    )
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)  # measured 1.498


@pytest.mark.slow
def test_the_papers_variable_friction_through_frames_holds_with_adaptation():
    # A strict xfail until two fixes landed, each enough alone: it fell at 10.3 s of 20 with an
    # accurate estimate; with the MPC's input-change term (docs/mpc.md, "The Nyquist alternation")
    # and with the EKF's rolling mode (docs/ekf.md, "Rolling") it holds.
    # and with the model's fork geometry too (all three on main, seed 0): 1.493 rad/s.
    outcome = _run("variable-friction-ekf")  # 20 s; without adaptation it falls at 2.7 s (docs/ekf.md)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)  # measured 1.493
    # mu_hat against the mu under the tyre, both over the last 5 s: the tiles change it lap by lap,
    # so the last sample alone is an instant against a mean (measured: 0.3085 against 0.2921, while
    # the means are 0.2953 and 0.2921, +1.1 %)
    estimates = [e for e in outcome.sink.messages(Topics.ESTIMATE) if e.valid]
    last5 = [e.friction_coefficient for e in estimates if e.t_ns >= estimates[-1].t_ns - 5e9]
    assert np.mean(last5) == pytest.approx(s["friction"]["mu_true_mean"], rel=0.05)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason=(
        "measured (seed 0, frames, EKF): the 0.18-0.42 tiles fall with adaptation on at 9.74 s (9.62 s with "
        "the 10 deg steer clamp, 9.96 s before the last merges, 12.22 s with the mu "
        "walk 0.03/sqrt(s); 2.02 s before the MPC's input-change term, docs/mpc.md). With the floor's mu "
        "handed to the MPC at every tile change (the EKF's state) they hold the 20 s (1.506 rad/s); with the "
        "truth as the state and that mu but --io direct they still fall at 9.08 s. The EKF's friction change "
        "detection (friction_change_sigma 5) is no help yet: 16.98 s on seed 0 but 6.10 s against 6.12 s on "
        "seed 1; its 20 ms estimate of a tile change overshoots (0.28 -> 0.43), and a wrong mu at once hurts "
        "the MPC more than a late one (docs/ekf.md, "
        '"Friction changes"). '
        "With the MPC's iterations in a transient (docs/mpc.md), which hold the 0.30 -> 0.20 step, the "
        "walk's mu still falls at 10.12 s"
    ),
)
def test_wider_tiles_than_the_papers_hold_with_adaptation():
    s = _run("variable-friction-ekf", friction_min=0.18, friction_max=0.42).summary
    assert s["survived"], s["stop_reason"]
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)


@pytest.mark.slow
def test_tiles_of_0_22_to_0_38_hold_with_adaptation():
    # Wider than the paper's 0.25-0.35 (it fell at 2.88 s before the rolling mode and the fork
    # geometry). A strict xfail until the target kept the drift's speed on the low tiles
    # (``[controller] hold_speed_below_mu = 0.3``: below the prior the yaw-rate target is scaled by
    # mu / 0.3; docs/ekf.md, "The friction envelope"): with the written target it held its 20 s with
    # the rti solver only with main's bit-identical arithmetic (Qf scaled by 1 +- 1e-15 ... 1e-13 made
    # it fall at 20.34-20.96 s in 10 of 10 runs, docs/mpc.md "Per-period work") and with rti-riccati
    # it fell at 19.70 s (front tyre off the ground). With the change detection on (here) it finds no
    # change to act on; without its quiet guard it detected 4 and fell at 17.8 s (docs/ekf.md,
    # "Friction changes"). Measured now (seed 0): held, 1.422 rad/s over the last 5 s, the mean
    # target there 1.408 (the tiles under 0.3 scale it), 0 detections; seed 1 held too (1.421 rad/s).
    config = scenario_config("variable-friction-ekf", adapt=True, friction_min=0.22, friction_max=0.38)
    config = config.replace(
        estimator_options={**config.estimator_options, "friction_change_sigma": 5.0},
        controller=dataclasses.replace(config.controller, hold_speed_below_mu=0.3),
    )
    outcome = run(config, confirm_arm=lambda: True)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    # the target the controller re-chose (its references' yaw rate, integrator shift included) over
    # the last 5 s, held within 5 %; between the scaled band's ends (0.22 / 0.3 and 1 of 1.5 rad/s)
    references = outcome.sink.messages(Topics.REFERENCE)
    target = np.mean([r.yaw_rate_rad_s for r in references if r.t_ns >= references[-1].t_ns - 5e9])
    assert YAW_TARGET * 0.22 / 0.3 < target < YAW_TARGET * 1.02
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(target, rel=0.05)
    assert s["estimator_health"]["friction_changes"] == []
    # mu_hat against the mu under the tyre over the last 5 s, as for the paper's tiles above
    estimates = [e for e in outcome.sink.messages(Topics.ESTIMATE) if e.valid]
    last5 = [e.friction_coefficient for e in estimates if e.t_ns >= estimates[-1].t_ns - 5e9]
    assert np.mean(last5) == pytest.approx(s["friction"]["mu_true_mean"], rel=0.08)


@pytest.mark.slow
def test_friction_step_settles_and_holds():
    # A strict xfail until two changes together (neither alone holds it; docs/ekf.md "Friction
    # changes", docs/mpc.md "Iterations in a transient"): the EKF's friction change detection (on in
    # the shipped file) finds the step at 2.020 s and hands mu ~0.2 at 2.04 s, and the MPC iterates up
    # to 3 times in the transient. Measured (seed 0, 8 s): 1.503 rad/s over the last 5 s, mu_hat 0.204,
    # settled within 5 % in 1.24 s (seeds 1 / 2: 1.501 / 1.496 rad/s, 1.24 / 1.28 s). With the walk
    # alone it fell at 2.78 s, with detection and one iteration per step at 3.22 s.
    outcome = _run("friction-step")
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    f = s["friction"]
    assert f["change_t_s"] == pytest.approx(2.0, abs=0.021)
    assert f["settle_s"] is not None and f["settle_s"] <= 3.0, f
    assert f["mu_hat_final"] == pytest.approx(0.2, rel=0.05)
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)
    # one detection, at the step (not in its transient)
    changes = s["estimator_health"]["friction_changes"]
    assert len(changes) == 1, changes


def test_the_step_to_0_2_is_held_when_the_mpc_gets_the_new_mu_at_once(floor_mu_oracle):
    # The controller's side of the 0.30 -> 0.20 step (docs/ekf.md, "Friction"): with the truth
    # as the state and the floor's mu handed at the step (references and the MPC's parameter
    # switch at once) the drift holds (measured 1.501 rad/s over the last 5 s of 12, steer
    # -15 -> -23 deg and back, yaw 1.37-1.57 rad/s); the same through frames with the EKF's
    # state holds (1.510). Without the hand-off the same run falls at 3.22 s.
    floor_mu_oracle(0.0)
    s = _run("friction-step", duration_s=8.0, io="sim", estimator="truth").summary
    assert s["survived"], s["stop_reason"]
    assert s["controller_mu"] == 0.3 and s["friction"]["mu_hat_final"] == pytest.approx(0.2)
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)


@pytest.mark.parametrize(
    "max_iter, holds", [(None, True), (1, False)], ids=["scenario-3-iterations", "one-iteration"]
)
def test_the_step_to_0_2_is_held_with_the_new_mu_0_1_s_late_because_the_mpc_iterates_in_the_transient(
    floor_mu_oracle, max_iter, holds
):
    # docs/mpc.md, "Iterations in a transient": with up to 3 RTI iterations per step (friction-step's) the
    # new mu may reach the MPC up to 0.12 s after the step (measured 0.1 s late: 1.497 rad/s over the
    # last 5 s of 8); with one iteration per step (the RTI before) it fell 0.05 s late and later (0.1 s:
    # at 3.06 s), which is why the EKF's mu, 0.04 s after the step at best, needs both.
    floor_mu_oracle(0.1)
    config = scenario_config("friction-step", duration_s=8.0, adapt=True, io="sim", estimator="truth")
    if max_iter is not None:
        config = config.replace(controller_mpc=dataclasses.replace(config.controller_mpc, max_iter=max_iter))
    s = run(config, confirm_arm=lambda: True).summary
    if holds:
        assert s["survived"], s["stop_reason"]
        assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(YAW_TARGET, rel=0.05)
    else:
        assert not s["survived"] and s["stop_reason"].startswith("fell"), s


def test_the_step_to_0_2_falls_when_the_new_mu_reaches_the_mpc_0_2_s_late(floor_mu_oracle):
    # The margin: the same hand-off 0.2 s after the step falls (measured 2.92 s with the MPC's
    # iterations in a transient; 0.12 s late holds, 0.15 s falls; with one iteration per step 0.02 s
    # late held and 0.05 s fell). With its walk alone the
    # EKF's mu is 0.28 at 0.1 s and 0.256 at 0.2 s after the step: too late, hence its change
    # detection in the shipped friction-step (test_friction_step_settles_and_holds).
    floor_mu_oracle(0.2)
    s = _run("friction-step", duration_s=6.0, io="sim", estimator="truth").summary
    assert not s["survived"] and s["stop_reason"].startswith("fell"), s
