"""Closed-loop scenarios on the MuJoCo bike with the compiled MPC in the loop."""

import json
import math

import numpy as np
import pytest

from sim_bridge.experiments.scenarios import SCENARIOS, ScenarioError, run_scenario
from sttw_stack.app.cli import main
from sttw_stack.app.config import load_config
from sttw_stack.app.run import survival_check
from sttw_stack.core.msgs import AppliedCommand, GroundTruth, SensorFrame
from sttw_stack.core.params import VehicleParams
from sttw_stack.loop.control_loop import StepResult
from sttw_stack.telemetry import Topics

SUMMARY_KEYS = {"survived", "duration_s", "steady_state", "equilibrium_error_pct", "mpc", "realtime_factor"}
STATE_KEYS = {"steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s"}


@pytest.fixture(scope="module")
def short_run():
    return run_scenario("steady-drift", duration_s=3.0, seed=1)


def test_summary_has_the_documented_keys_and_meanings(short_run):
    s = short_run.summary
    assert SUMMARY_KEYS <= set(s)
    assert s["survived"] and s["duration_s"] == pytest.approx(3.0)
    assert set(s["steady_state"]) == STATE_KEYS
    for solver in ("ndesa", "adesa"):
        assert set(s["equilibrium_error_pct"][solver]) == {"roll", "front_wheel", "rear_wheel"}
    assert {"solve_ms_p50", "solve_ms_p99", "failures"} <= set(s["mpc"])
    assert 0 < s["mpc"]["solve_ms_p50"] <= s["mpc"]["solve_ms_p99"]
    assert s["mpc"]["steps"] == 150 and s["mpc"]["failures"] == 0
    # the steady state is the mean of the last 5 s (here: the whole run) of MuJoCo's truth
    truths = short_run.sink.messages(Topics.TRUTH)
    assert s["steady_state"]["roll_rad"] == pytest.approx(np.mean([t.roll_rad for t in truths]), rel=1e-12)
    assert s["realtime_factor"] > 0


def test_runs_are_deterministic(short_run):
    again = run_scenario("steady-drift", duration_s=3.0, seed=1)
    a = [(t.roll_rad, t.yaw_rate_rad_s, t.rear_wheel_rad_s) for t in short_run.sink.messages(Topics.TRUTH)]
    b = [(t.roll_rad, t.yaw_rate_rad_s, t.rear_wheel_rad_s) for t in again.sink.messages(Topics.TRUTH)]
    assert a == b
    other_seed = run_scenario("steady-drift", duration_s=0.5, seed=2)
    assert (
        other_seed.sink.messages(Topics.TRUTH)[0].roll_rad
        != short_run.sink.messages(Topics.TRUTH)[0].roll_rad
    )


def _frame(roll=0.3, front_n=20.0, rear_n=33.0, t_ns=0):
    truth = GroundTruth(
        t_ns, -0.26, roll, 0.0, 1.5, -17.8, -23.6, rear_normal_n=rear_n, front_normal_n=front_n, mu_rear=0.3
    )
    return StepResult(t_ns, None, None, AppliedCommand(t_ns, 0.0, 0.0), SensorFrame(t_ns), (truth,))


def test_survival_check_detects_falls_and_lifted_tyres():
    check = survival_check(VehicleParams(), 0.02)
    assert check(_frame()) is None
    assert "fell" in check(_frame(roll=math.radians(61)))
    check = survival_check(VehicleParams(), 0.02)
    results = [check(_frame(front_n=0.0, t_ns=k * 20_000_000)) for k in range(5)]
    assert results[:4] == [None] * 4 and "front tyre off the ground" in results[4]  # 5 x 20 ms = 0.1 s
    check = survival_check(VehicleParams(), 0.02)
    assert all(
        check(_frame(front_n=0.0 if k % 2 else 20.0)) is None for k in range(20)
    )  # bounces are not lifts


def test_bad_scenario_inputs_are_user_errors():
    with pytest.raises(ScenarioError, match="--scenario"):
        run_scenario("donut")
    with pytest.raises(ScenarioError, match="friction_min"):
        run_scenario("variable-friction", friction_min=0.4, friction_max=0.3)
    with pytest.raises(ScenarioError, match="no drift equilibrium"):
        run_scenario("steady-drift", steer_rad=math.radians(5.0), yaw_rate_rad_s=0.4)


def test_cli_json_and_one_line_errors(capsys, tmp_path):
    plot = tmp_path / "run.png"
    code = main(["sim", "--scenario", "steady-drift", "--duration", "1", "--json", "--plot", str(plot)])
    out, err = capsys.readouterr()
    assert code == 0 and SUMMARY_KEYS <= set(json.loads(out))
    assert plot.read_bytes()[:4] == b"\x89PNG"
    code = main(["sim", "--scenario", "steady-drift", "--duration", "-1"])
    err = capsys.readouterr().err
    assert code == 2 and "--duration" in err and "Traceback" not in err


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENARIOS))
@pytest.mark.parametrize("seed", [0, 3])
def test_every_scenario_survives_its_full_duration(name, seed):
    s = run_scenario(name, seed=seed).summary
    assert s["survived"], s["stop_reason"]
    assert s["duration_s"] == pytest.approx(load_config(name).run.duration_s)
    # on uniform floors every RTI step solves; on the tiles an isolated QP failure may occur at a
    # friction jump, and the fallback (last good plan) must carry it: at most 1 % of the steps
    allowed = 0 if name != "variable-friction" else s["mpc"]["steps"] // 100
    assert s["mpc"]["failures"] <= allowed
    ss = s["steady_state"]
    target_steer, target_yaw = (
        (math.radians(-5.0), 0.6) if name == "transition" else (math.radians(-15.0), 1.5)
    )
    # offset-free targets: the robot drifts at the steer and yaw rate it was asked for
    assert abs(ss["yaw_rate_rad_s"] - target_yaw) < 0.03
    assert abs(ss["steer_rad"] - target_steer) < math.radians(1.5)
    if name == "variable-friction":
        # the tiles under the drift circle do not average to the solvers' mu = 0.3, so their
        # predictions are not expected to match here; the run only has to hold the drift
        assert 0.25 <= s["mu_rear_mean"] <= 0.35
        return
    # the project's model predicts MuJoCo's steady drift: the targets, NDESA at most
    # 4 % and ADESA at most 6 % on roll and both wheel speeds (the paper: ~4 % and ~6 % average)
    errors = s["equilibrium_error_pct"]
    assert max(errors["ndesa"].values()) < 4.0, errors["ndesa"]
    assert max(errors["adesa"].values()) < 6.0, errors["adesa"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["steady-drift", "transition"])
def test_scenarios_hold_through_frames_with_the_sensor_estimator(name):
    """The real drivers, CAN frames and MAVLink bytes between the stack and the virtual bike."""
    s = run_scenario(name, io="frames", estimator="sensors").summary
    assert s["survived"], s["stop_reason"]
    assert s["io"] == "frames" and s["estimator"] == "sensors"
    ss = s["steady_state"]
    target_steer, target_yaw = (
        (math.radians(-5.0), 0.6) if name == "transition" else (math.radians(-15.0), 1.5)
    )
    assert abs(ss["yaw_rate_rad_s"] - target_yaw) < 0.03
    assert abs(ss["steer_rad"] - target_steer) < math.radians(1.5)
    c = s["io_counters"]
    assert c["can_bad_frames"] == 0 and c["mavlink_bad_frames"] == 0 and c["bike_frames_dropped"] == 0
    assert s["mpc"]["failures"] == 0


def test_another_estimator_drops_the_scenarios_estimator_keys_and_the_help_says_so(capsys):
    """friction-step ships the EKF's friction_change_sigma: `--estimator sensors|truth` must not hand
    it to an estimator that refuses it (it is dropped, and so is friction_std_max: that estimator has
    no mu to hand over), and `--estimator ekf` (the scenario's own) keeps it. `sttw sim --help` tells
    the user both."""
    from sim_bridge.experiments.scenarios import scenario_config

    assert scenario_config("friction-step").estimator_options["friction_change_sigma"] == 5.0
    assert scenario_config("friction-step", estimator="ekf").estimator_options["friction_change_sigma"] == 5.0
    for name in ("sensors", "truth"):
        config = scenario_config("friction-step", estimator=name)
        assert config.estimator.name == name and config.estimator_options == {}
        assert config.estimator.friction_std_max is None
    assert main(["sim", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert (
        "drops the file's keys for the scenario's own" in text and "truth and sensors estimate no mu" in text
    )


def test_the_equilibrium_errors_are_at_the_mu_the_rear_tyre_had(capsys):
    # A uniform floor of 0.4 under a [vehicle] friction_coefficient of 0.3 (friction-mismatch's
    # pair; friction-step's new floor is the same case): the equilibria were predicted at 0.3, so
    # a drift the model predicts within ~2 % read 23-29 % off (measured; friction-step's ~50 %).
    # The controller plans on 0.4 so that the 6 s direct drift holds.
    import dataclasses

    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import run
    from sttw_stack.app.summary import equilibrium_errors, predict_equilibria

    config = scenario_config("steady-drift", duration_s=6.0)
    config = config.replace(
        io=dataclasses.replace(config.io, options={**config.io.options, "mu": 0.4}),
        controller=dataclasses.replace(config.controller, mu=0.4),
    )
    assert config.vehicle.friction_coefficient == 0.3
    s = run(config).summary
    assert s["survived"], s["stop_reason"]
    assert s["equilibrium_mu"] == 0.4
    assert max(s["equilibrium_error_pct"]["ndesa"].values()) < 4.0, s["equilibrium_error_pct"]
    at_vehicle_mu = predict_equilibria(s["steady_state"], config.vehicle)["extended"]["ndesa"]
    assert min(equilibrium_errors(at_vehicle_mu, s["steady_state"]).values()) > 15.0  # what it used to report
    from sttw_stack.app.commands.run import print_summary

    print_summary(s)  # the text summary says at which mu
    assert "  NDESA (extended model, mu 0.4) vs MuJoCo: roll " in capsys.readouterr().out
