"""The full run on the MuJoCo bike: from rest, upright, into the drift, hold it, exit, stop."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from sim_bridge.bike.frames_io import FramesIO
from sim_bridge.experiments.scenarios import ScenarioError, run_scenario, scenario_config
from sim_bridge.plant.mujoco_plant import Plant
from sttw_stack.app.cli import main
from sttw_stack.app.config import ConfigError, RunConfig, load_config
from sttw_stack.app.plugins import estimator_from_config, io_from_config
from sttw_stack.control.full_run.supervisor import PHASES, ROLLING_PHASES
from sttw_stack.core.msgs import MotorCommand, PhaseState, topic_of
from sttw_stack.core.params import VehicleParams
from sttw_stack.telemetry import Topics

ORDER = ["upright", "entry", "drift", "exit", "braking", "stopped"]


def _ride(plant: Plant, seconds: float, rear_rad_s: float = 0.0) -> list:
    return [plant.step(MotorCommand(0, 0.0, rear_rad_s)) for _ in range(int(seconds / 0.02))]


def test_the_launch_assist_holds_the_bike_at_rest_and_lets_go_above_its_speed():
    params = VehicleParams()
    plant = Plant(params, control_period_s=0.02)
    plant.set_state(np.array([0.0, math.radians(2.0), 0.0, 0.0, 0.0]), np.zeros(2))
    assert abs(_ride(plant, 1.0)[-1].roll_rad) > math.radians(30)  # on its own it falls over
    plant.set_launch_assist(0.8)
    plant.set_state(np.array([0.0, math.radians(2.0), 0.0, 0.0, 0.0]), np.zeros(2))
    truths = _ride(plant, 2.0)
    assert max(abs(t.roll_rad) for t in truths[25:]) < math.radians(0.1) and plant.assist.active
    # rolling at 1.5 m/s the assist is up: the same lean now grows (the bike is on its own)
    plant.set_state(np.array([0.0, math.radians(2.0), 0.0, 0.0, -15.0]), np.array([0.0, -15.0]))
    truths = _ride(plant, 0.5, -15.0)
    assert not plant.assist.active and abs(truths[-1].roll_rad) > math.radians(4.0)


def test_a_start_at_rest_is_upright_at_the_origin_and_pairs_only_with_the_full_run():
    io = io_from_config(load_config("full-run").with_overrides(run__seed=3))
    truth = io.plant.truth()
    assert truth.front_wheel_rad_s == 0.0 and truth.rear_wheel_rad_s == 0.0 and truth.steer_rad == 0.0
    assert 0.0 < abs(truth.roll_rad) < math.radians(3.0)  # the seeded perturbation only
    assert io.plant.assist is not None and io.plant.assist.speed_m_s == 0.8
    with pytest.raises(ConfigError, match="does not go with"):
        io_from_config(load_config("steady-drift").with_overrides(controller__name="full-run"))
    # the virtual bike behind frames pairs them the same way, refused when it is built (before a run
    # opens its log), not first in open()
    for config in (
        scenario_config("steady-drift", io="frames").with_overrides(controller__name="full-run"),
        _frames_full_run(start="equilibrium"),
    ):
        with pytest.raises(ConfigError, match="does not go with"):
            io_from_config(config)


def _frames_full_run(**io_keys) -> RunConfig:
    """The shipped full run through frames (``--io frames``), with ``[io]`` keys replaced."""
    config = scenario_config("full-run", io="frames", estimator="sensors")
    return config.replace(io=dataclasses.replace(config.io, options={**config.io.options, **io_keys}))


@pytest.fixture
def frames_io():
    """open(config) -> an open FramesIO, closed at teardown."""
    opened: list[FramesIO] = []

    def open_(config: RunConfig) -> FramesIO:
        io = io_from_config(config)
        opened.append(io)
        io.open()
        return io

    yield open_
    for io in opened:
        io.close()


def _ride_frames(io: FramesIO, seconds: float, rear_rad_s: float = 0.0) -> list:
    """Steer held straight (rate 0), the rear wheel at ``rear_rad_s``, for ``seconds``: the truths."""
    out = []
    for _ in range(int(round(seconds / 0.02))):
        io.read()
        io.write(MotorCommand(io.clock.now_ns(), 0.0, rear_rad_s))
        out.append(io.bike.truth())
    return out


def test_the_virtual_bike_starts_at_rest_held_still_until_armed_then_the_launch_assist_holds_it(frames_io):
    io = frames_io(_frames_full_run())
    bike = io.bike
    start = bike.truth()
    # the direct plant's seeded lean (same seed, same draw), held still: no roll rate, wheels at rest
    direct = io_from_config(load_config("full-run")).plant.truth()
    assert start.roll_rad == direct.roll_rad and 0.0 < abs(start.roll_rad) < math.radians(3.0)
    assert start.roll_rate_rad_s == 0.0 and start.steer_rad == 0.0
    assert start.front_wheel_rad_s == 0.0 and start.rear_wheel_rad_s == 0.0
    assert bike.start_pose == "upright" and io.start_pose == "upright"
    assert bike.plant.assist is not None and bike.plant.assist.speed_m_s == 0.8
    for _ in range(300):  # 0.3 s of listening, not armed: held exactly where it was put
        io._tick()
    assert not bike.released and bike.truth().roll_rad == start.roll_rad
    io.arm()
    truths = _ride_frames(io, 1.0)
    assert bike.released and bike.plant.assist.active
    # on its launch stand: the assist brings the lean to < 0.1 deg (on its own it would fall, below)
    assert max(abs(t.roll_rad) for t in truths[25:]) < math.radians(0.1)
    # above the assist's speed the stand lets go, as on the direct plant
    truths = _ride_frames(io, 0.6, rear_rad_s=-12.0)
    assert abs(truths[-1].front_wheel_rad_s) * 0.1 > 0.8 and not bike.plant.assist.active


def test_without_the_launch_assist_the_bike_at_rest_falls_once_released(frames_io):
    config = _frames_full_run()
    options = {k: v for k, v in config.io.options.items() if k != "launch_assist_m_s"}
    io = frames_io(config.replace(io=dataclasses.replace(config.io, options=options)))
    assert io.bike.plant.assist is None
    io.arm()
    # from the held ~0.6 deg lean, still: past 20 deg within 1 s (the assisted bike stays below 0.1 deg)
    assert abs(_ride_frames(io, 1.0)[-1].roll_rad) > math.radians(20.0)


def test_the_prearm_pose_of_a_start_at_rest_is_upright_and_a_tilted_start_fails_it(frames_io):
    from sttw_stack.app.run import prearm_checks

    config = _frames_full_run()
    io = frames_io(config)
    estimator = estimator_from_config(config, io)
    report = prearm_checks(config, io, estimator)
    assert report.passed, report.table()
    # "auto" on a bike at rest is "upright": roll, body rates, wheels and gravity are checked
    for name in ("pose: roll", "pose: body rates", "pose: wheels", "imu: gravity"):
        assert report.by_name(name).status == "pass", report.by_name(name)
    # the same start held at a 10 deg lean: the roll check fails with its reason, nothing is armed
    io = frames_io(config)
    x = np.zeros(5)
    x[1] = math.radians(10.0)
    io.bike.plant.set_state(x, np.zeros(2))
    report = prearm_checks(config, io, estimator)
    # (a held lean is not a static pose of the plant, so "imu: gravity" may fail beside it; the
    # pose check is the one that names the tilt)
    assert "pose: roll" in [c.name for c in report.checks if c.status == "fail"], report.table()
    assert "tilted" in report.by_name("pose: roll").detail and not io.bike.released


def test_full_run_keys_are_checked():
    text = load_config("full-run")
    with pytest.raises(ConfigError, match="drift_s"):
        text.with_overrides(controller__drift_s=-1.0)
    with pytest.raises(ConfigError, match="entry_speed_m_s"):
        text.with_overrides(controller__entry_speed_m_s=10.0)
    with pytest.raises(ConfigError, match='entry: expected "turn" or "straight"'):
        text.with_overrides(controller__entry="sideways")
    assert text.controller.entry == "turn"  # the default: the settled pre-entry turn
    with pytest.raises(ScenarioError, match="--drift-s: only for a full run"):
        scenario_config("steady-drift", drift_s=3.0)


def test_the_cli_runs_a_short_full_run_with_phases_stopped_and_the_plot(tmp_path, capsys):
    plot = tmp_path / "full.png"
    code = main(["sim", "--scenario", "full-run", "--drift-s", "1", "--json", "--plot", str(plot)])
    out, err = capsys.readouterr()
    s = json.loads(out)
    assert code == 0, err
    assert s["survived"] and s["stopped"] is True and s["stop_reason"] == ""
    assert list(s["phases"]) == ORDER and set(PHASES) == set(ORDER)
    starts = list(s["phases"].values())
    assert starts[0] == 0.0 and starts == sorted(starts)
    assert s["phases"]["exit"] - s["phases"]["drift"] == pytest.approx(1.0, abs=0.021)
    # today's keys stay; the steady state is the drift phase's (here: its 1 s just after the entry,
    # not yet settled: within 10 %), not the last 5 s of the run (at rest: 0)
    assert {"steady_state", "mpc", "equilibrium_error_pct"} <= set(s)
    assert abs(s["steady_state"]["yaw_rate_rad_s"] / 1.5 - 1.0) < 0.10
    assert plot.read_bytes()[:4] == b"\x89PNG"
    assert main(["sim", "--scenario", "steady-drift", "--drift-s", "3"]) == 2
    err = capsys.readouterr().err
    assert "--drift-s" in err and "Traceback" not in err


def _check_full_run(s: dict, target_yaw: float) -> None:
    assert s["survived"], s["stop_reason"]
    assert list(s["phases"]) == ORDER and s["stopped"] is True
    # the held drift: the drift phase's last 5 s within 5 % of the target yaw rate
    assert abs(s["steady_state"]["yaw_rate_rad_s"] / target_yaw - 1.0) < 0.05
    f = s["full_run"]
    assert abs(f["exit_end_roll_deg"]) < 5.0 and math.isfinite(f["exit_time_to_upright_s"])
    assert s["mpc"]["failures"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("steer_deg, yaw", [(-15.0, 1.5), (-10.0, 1.2)])
def test_full_run_from_rest_into_the_drift_and_back_to_rest(steer_deg, yaw):
    out = run_scenario("full-run", steer_rad=math.radians(steer_deg), yaw_rate_rad_s=yaw, seed=0)
    _check_full_run(out.summary, yaw)
    truths = out.sink.messages(Topics.TRUTH)
    assert abs(truths[-1].roll_rad) < math.radians(5.0) and abs(truths[-1].front_wheel_rad_s) * 0.1 < 0.05
    events = [e for e in out.sink.messages(Topics.EVENT) if e.kind == "phase"]
    assert [e.detail.split(":")[0] for e in events] == [f"{a} -> {b}" for a, b in zip(ORDER, ORDER[1:])]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 3])
def test_a_tiles_run_that_a_failsafe_used_to_end_holds_its_drift_and_stops(seed):
    # Tiles 0.25-0.35, -10 deg / 1.2 rad/s (docs/full_run.md, "Seeds 0-4"). Seed 1: counting the
    # RTI's regularised retries as troubled steps, 2 of them 20 ms apart ended this entry at 4.56 s
    # (a plan was solved each time, no fallback); with the 40 % drift-lost band its drift left at a
    # +42 % tile swing. Seed 3: the plain 60 % band ended its drift at +5.38 s on a swing to +70 %
    # that the MPC recovered from (its steer less counter-steered than the drift's while the yaw rate
    # rose). Now: the drift is reached and held for the whole drift_s, no failsafe.
    from sttw_stack.app.run import run

    config = scenario_config(
        "full-run",
        steer_rad=math.radians(-10.0),
        yaw_rate_rad_s=1.2,
        seed=seed,
        friction_min=0.25,
        friction_max=0.35,
    )
    out = run(
        config.replace(io=dataclasses.replace(config.io, options={**config.io.options, "floor": "tiles"}))
    )
    s = out.summary
    _check_full_run(s, 1.2)
    assert s["phases"]["exit"] - s["phases"]["drift"] == pytest.approx(
        10.0, abs=0.021
    )  # held the whole drift_s
    assert not any("failsafe" in e.detail for e in out.sink.messages(Topics.EVENT) if e.kind == "phase")
    if seed == 3:  # the swing the plain band ended it on is still in the run: the test is about it
        truths = out.sink.messages(Topics.TRUTH)
        starts = {msg.phase: msg.t_ns for msg in reversed(out.sink.messages(topic_of(PhaseState)))}
        assert max(t.yaw_rate_rad_s for t in truths if starts["drift"] <= t.t_ns < starts["exit"]) > 1.2 * 1.6


@pytest.mark.slow
def test_an_operator_stop_request_mid_drift_exits_and_stops():
    config = load_config("full-run").with_overrides(controller__stop_request_at_s=8.0)
    from sttw_stack.app.run import run

    out = run(config)
    s = out.summary
    assert s["survived"] and s["stopped"] is True
    assert (
        s["phases"]["exit"] == pytest.approx(8.0, abs=0.021)
        and s["phases"]["exit"] - s["phases"]["drift"] < 10.0
    )
    assert abs(s["full_run"]["exit_end_roll_deg"]) < 5.0
    kinds = [e.kind for e in out.sink.messages(Topics.EVENT)]
    assert "stop-request" in kinds


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides", [{}, {"io": "frames", "estimator": "ekf"}], ids=["direct-truth", "frames-ekf"]
)
def test_a_friction_step_during_the_drift_ends_in_the_failsafe_exit_and_a_stop(overrides):
    # Measured (seed 0): the rear tyre on the 0.2 patch spins the robot up (yaw rate 1.47 -> 2.2
    # rad/s in 0.1 s); the drift-lost failsafe (more than 60 % over the target and rising, the steer
    # counter-steered 3.3 / 6.0 deg beyond the drift's) starts the exit at 5.40 s (direct) / 5.56 s
    # (frames, EKF), stopped upright at 10.2 s. Before it, the run fell at 5.90 s before the MPC's
    # trouble count reached its threshold; through frames a band at 65 % or more exits too late and falls.
    out = run_scenario("full-run-friction-step", **overrides)
    s = out.summary
    assert s["survived"] and s["stopped"] is True and "drift" in s["phases"], s["stop_reason"]
    exit_event = next(
        e for e in out.sink.messages(Topics.EVENT) if e.kind == "phase" and "-> exit" in e.detail
    )
    assert "failsafe: drift lost" in exit_event.detail and "rising" in exit_event.detail
    # the step happened in the drift: the rear tyre was on the 0.2 side after the drift began
    truths = out.sink.messages(Topics.TRUTH)
    starts: dict[
        str, int
    ] = {}  # on the loop's clock (the summary's phases count from the supervisor's start)
    for msg in out.sink.messages(topic_of(PhaseState)):
        starts.setdefault(msg.phase, msg.t_ns)
    assert any(t.mu_rear == pytest.approx(0.2) for t in truths if starts["drift"] <= t.t_ns <= starts["exit"])
    assert abs(s["full_run"]["exit_end_roll_deg"]) < 5.0


@pytest.mark.slow
def test_the_failsafe_ladders_controlled_stop_is_the_supervisors_exit_and_braking_to_rest():
    # A roll limit below the drift's (about 21 deg) makes the ladder ask for a controlled stop
    # during the entry; the supervisor performs it: exit to upright riding, braking, stopped.
    from sttw_stack.app.run import run

    config = load_config("full-run")
    config = config.replace(safety=dataclasses.replace(config.safety, roll_limit_deg=15.0))
    out = run(config)
    s = out.summary
    assert s["failsafe"]["highest_step"] == "controlled stop" and "roll_limit_deg" in s["failsafe"]["cause"]
    assert s["stop_reason"].startswith("failsafe: controlled stop complete")
    assert s["stopped"] is True and "drift" not in s["phases"]
    assert s["phases"]["exit"] == pytest.approx(s["failsafe"]["reached_at_s"], abs=0.021)
    assert abs(s["full_run"]["exit_end_roll_deg"]) < 5.0
    requests = [e for e in out.sink.messages(Topics.EVENT) if e.kind == "stop-request"]
    assert len(requests) == 1 and "failsafe" in requests[0].detail


@pytest.mark.slow
def test_full_run_through_frames_with_the_sensor_direct_estimator():
    """The whole run through the drivers (emulated ODrives over CAN, the flight controller over
    MAVLink), every state from the sensors, at the paper's target: survives, holds the drift within
    5 % of the target yaw rate (truth, the drift phase's last 5 s) and stops upright."""
    out = run_scenario("full-run", io="frames", estimator="sensors", seed=0)
    s = out.summary
    assert s["io"] == "frames" and s["estimator"] == "sensors" and s["prearm"]["passed"]
    _check_full_run(s, 1.5)
    assert s["failsafe"]["highest_step"] == "normal"
    truths = out.sink.messages(Topics.TRUTH)
    assert abs(truths[-1].roll_rad) < math.radians(5.0) and abs(truths[-1].front_wheel_rad_s) * 0.1 < 0.05


@pytest.mark.slow
def test_full_run_through_frames_with_the_ekf_estimating_everything_mu_included():
    """The whole run through the drivers with the EKF (rolling-tyre mode: docs/full_run.md, "With the
    EKF"): the drift held within 5 % of the target, exit and stop upright; mu held at its prior while
    the tyre rolls (upright), estimated in the drift and handed to the controller (its references
    follow it), held again from the exit on."""
    out = run_scenario("full-run", io="frames", estimator="ekf", seed=0, drift_s=6.0)
    s = out.summary
    assert s["estimator"] == "ekf" and s["friction_std_max"] == 0.02 and s["prearm"]["passed"]
    _check_full_run(s, 1.5)
    assert s["failsafe"]["highest_step"] == "normal"
    truths = out.sink.messages(Topics.TRUTH)
    assert abs(truths[-1].roll_rad) < math.radians(5.0) and abs(truths[-1].front_wheel_rad_s) * 0.1 < 0.05
    # each phase's start on the loop's clock (the summary's phases count from the supervisor's start)
    starts: dict[str, int] = {}
    for msg in out.sink.messages(topic_of(PhaseState)):
        starts.setdefault(msg.phase, msg.t_ns)
        # what the EKF holds mu by: the supervisor's flag, set in its rolling phases
        assert msg.rear_tyre_rolls is (msg.phase in ROLLING_PHASES), msg
    estimates = [e for e in out.sink.messages(Topics.ESTIMATE) if e.valid]

    def during(name: str, until: str | None = None) -> list:
        start, end = starts[name], (starts[until] if until else math.inf)
        return [e for e in estimates if start <= e.t_ns < end]

    upright = during("upright", "entry")
    # held while rolling: the prior exactly (0.3, std 0.1), through the launch and the pre-entry turn
    assert {(e.friction_coefficient, round(e.friction_std, 12)) for e in upright} == {(0.3, 0.1)}
    drift = during("drift", "exit")
    mu_drift = drift[-1].friction_coefficient
    # estimated: the floor's 0.3 to 8 % (measured 0.312 with a std of 0.009: the model's own error,
    # docs/ekf.md)
    assert abs(mu_drift - 0.3) < 0.08 * 0.3 and drift[-1].friction_std < 0.02
    assert len({e.friction_coefficient for e in drift}) > 100  # it moves while the rear slides
    # held from the exit on (the tyre regrips, then rolls)
    assert {e.friction_coefficient for e in during("exit")} == {during("exit")[0].friction_coefficient}
    # the controller planned on the estimate (ADESA references at mu_hat, not the prior)
    refs = [r for r in out.sink.messages(Topics.REFERENCE) if starts["drift"] <= r.t_ns < starts["exit"]]
    assert refs and abs(refs[-1].friction_coefficient - mu_drift) < 0.005
    errors = s["estimator_errors"]
    assert (
        errors["roll_rms_deg"] < 1.0 and errors["yaw_rate_rms_pct"] < 3.0
    )  # the 10 s drift: 0.11 deg, 0.76 %
    # the roll in braking and at rest, where the rolling tyre's aliased rates pulled it 0.9 / 1.3 deg
    # off before the loose roll dynamics (docs/ekf.md, "Rolling"; measured 0.07-0.18 deg, seeds 0-4)
    by_phase = errors["roll_rms_deg_by_phase"]
    assert by_phase["braking"] <= 0.3 and by_phase["stopped"] <= 0.3, by_phase
    assert by_phase["drift"] <= 0.15, by_phase  # unchanged (0.05-0.07)


@pytest.mark.slow
def test_a_full_run_from_straight_riding_rolls_in_and_lands_in_the_drift_through_frames_with_the_ekf():
    """[controller] entry = "straight": straight riding at the entry speed (no pre-entry turn), a brief
    roll-in by the balance law, the MPC taking over on the way into the lean (docs/full_run.md,
    "Entry from straight riding"); the same criteria as the pre-entry turn's."""
    from sttw_stack.app.run import run

    config = scenario_config("full-run", io="frames", estimator="ekf", seed=0, drift_s=6.0)
    out = run(config.with_overrides(controller__entry="straight"), confirm_arm=lambda: True)
    s = out.summary
    _check_full_run(s, 1.5)
    f = s["full_run"]
    assert f["entry_from"] == "straight" and 0.0 < f["roll_in_s"] < 1.0  # measured 0.3-0.4 s
    rolls = [e for e in out.sink.messages(Topics.EVENT) if e.kind == "roll-in"]
    assert len(rolls) == 1 and "straight riding" in rolls[0].detail
    phases = [e.detail for e in out.sink.messages(Topics.EVENT) if e.kind == "phase"]
    assert phases[0].startswith("upright -> entry: rolled in from straight riding")
    # the roll-in started from straight, upright riding (its last second: no pre-entry turn)
    t0 = rolls[0].t_ns
    before = [e for e in out.sink.messages(Topics.ESTIMATE) if e.valid and t0 - 1e9 <= e.t_ns < t0]
    assert before and max(abs(e.yaw_rate_rad_s) for e in before) <= 0.12
    assert max(abs(e.roll_rad) for e in before) < math.radians(3.0)


@pytest.mark.slow
def test_a_full_run_with_the_planned_entry_tracks_the_ocp_into_the_drift_and_stops():
    # [controller] entry_plan = "ocp": the entry's MPC reference is the OCP's plan from the state the
    # entry began in (sttw_stack.control.full_run.entry_plan), then the equilibrium; same criteria as the
    # blend's.
    from sttw_stack.app.run import run

    out = run(load_config("full-run").with_overrides(controller__entry_plan="ocp", controller__drift_s=6.0))
    s = out.summary
    _check_full_run(s, 1.5)
    f = s["full_run"]
    assert f["entry_plan"] == "ocp" and f["entry_plan_solve_s"] >= 0.0
    plans = [e for e in out.sink.messages(Topics.EVENT) if e.kind == "entry-plan"]
    assert len(plans) == 1 and "entry planned over 0.8 s" in plans[0].detail
    # the drift is reached within the entry timeout, and the planned entry is no slower than 2 s
    assert f["entry_duration_s"] < 2.0


@pytest.mark.slow
def test_a_full_run_with_the_planned_exit_hands_over_at_the_slip_floor_and_stops_upright():
    # [controller] exit_plan = "ocp": the exit's MPC tracks the plan from the drift equilibrium to the
    # model's lowest-slip state (solved before the run, sttw_stack.control.full_run.entry_plan.plan_exit),
    # then hands over to the balance LQR when the rear slip is at the plan's floor.
    from sttw_stack.app.run import run

    out = run(load_config("full-run").with_overrides(controller__exit_plan="ocp", controller__drift_s=6.0))
    s = out.summary
    _check_full_run(s, 1.5)
    f = s["full_run"]
    assert f["exit_plan"] == "ocp"
    events = out.sink.messages(Topics.EVENT)
    plans = [e.detail for e in events if e.kind == "exit-plan"]
    assert len(plans) == 1 and "not prepared" not in plans[0]
    assert "from the cache" in plans[0] or "before the run" in plans[0]
    # the handover is an event, at the floor (on the uniform floor the slip gets there, not a failsafe)
    handovers = [e.detail for e in events if e.kind == "exit-handover"]
    assert len(handovers) == 1 and "at the plan's floor" in handovers[0]
    assert 0.0 < f["exit_handover_s"] < 1.2 and f["exit_handover_slip_m_s"] <= 0.055
    # the exit criterion: |roll| < 5 deg at the end of the exit, and it stops upright
    truths = out.sink.messages(Topics.TRUTH)
    t_braking = truths[0].t_ns + s["phases"]["braking"] * 1e9
    at_end_of_exit = min(truths, key=lambda t: abs(t.t_ns - t_braking))
    assert abs(at_end_of_exit.roll_rad) < math.radians(5.0)
    assert abs(truths[-1].roll_rad) < math.radians(5.0) and abs(truths[-1].front_wheel_rad_s) * 0.1 < 0.05
    # measured: upright 1.16 s after the exit began (the 0.5 s ramp exit: 1.12 s, the 1.5 s ramp's 2.10 s)
    assert f["exit_time_to_upright_s"] < 2.0
