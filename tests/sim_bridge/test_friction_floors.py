"""Friction that changes in time (``TimedFloor``, ``[io] floor = "step"``) and the adaptation switch."""

from __future__ import annotations

import json
import math

import pytest

from sim_bridge import Plant
from sim_bridge.errors import SimConfigError
from sim_bridge.experiments.scenarios import DEFAULT_FRICTION_STD_MAX, ScenarioError, scenario_config
from sim_bridge.plant.floors import TimedFloor, UniformFloor
from sim_bridge.plant.sim_config import SimIoOptions, start_equilibrium
from sttw_stack.app.config import ConfigError, load_config, table_from_mapping
from sttw_stack.app.plugins import run_facts
from sttw_stack.core.msgs import MotorCommand


def test_a_step_floor_changes_at_its_time_only():
    floor = TimedFloor.step(0.3, 0.2, 1.5)
    assert floor.floor_at(0) == UniformFloor(0.3) and floor.floor_at(1_499_999_999) == UniformFloor(0.3)
    assert floor.floor_at(1_500_000_000) == UniformFloor(0.2) and floor.floor_at(10**12) == UniformFloor(0.2)
    assert floor.mu_at(5.0, -3.0) == 0.3  # the Floor protocol describes the floor at t = 0


@pytest.mark.parametrize(
    "changes, match",
    [
        ((), "at least one"),
        (((0.0, UniformFloor(0.2)),), "positive, strictly increasing"),
        (((2.0, UniformFloor(0.2)), (1.0, UniformFloor(0.25))), "positive, strictly increasing"),
        (((math.nan, UniformFloor(0.2)),), "positive, strictly increasing"),
    ],
)
def test_a_timed_floor_refuses_bad_change_times(changes, match):
    with pytest.raises(SimConfigError, match=match):
        TimedFloor(UniformFloor(0.3), changes)


def _drifting(floor) -> tuple[Plant, MotorCommand]:
    """A plant placed in the 0.3 drift equilibrium of the steady-drift scenario, and its hold command."""
    start = start_equilibrium(run_facts(load_config("steady-drift")))
    plant = Plant(floor=floor, control_period_s=0.01)
    plant.set_state(start.state, start.input)
    return plant, MotorCommand(0, 0.0, float(start.input[1]))


def test_the_plant_swaps_the_floor_at_the_physics_step_of_the_change():
    # 10.5 ms: inside the second control period, so the period is split at a physics step.
    plant, hold = _drifting(TimedFloor.step(0.3, 0.2, 0.0105))
    uniform, _ = _drifting(UniformFloor(0.3))
    first = plant.step(hold)
    assert first.mu_rear == 0.3 and plant.tyre.mu == 0.3
    # Before the change the timeline changes nothing, bit for bit.
    assert first == uniform.step(hold)
    mid = plant.t_ns
    plant.step_physics(1)  # 10 -> 11 ms: this step starts before 10.5 ms, still on 0.3 ...
    assert plant.tyre.mu == 0.3
    assert plant.truth().mu_rear == 0.2  # ... but the floor at 11 ms is the new one
    before = math.hypot(*plant.tyre.force_xy)
    plant.step_physics(1)  # starts at 11 ms >= 10.5 ms: on 0.2
    assert plant.tyre.mu == 0.2 and plant.truth().mu_rear == 0.2 and plant.t_ns == mid + 2_000_000
    # The sliding tyre's Coulomb force is mu N: it dropped with mu (N moved by a few %).
    assert math.hypot(*plant.tyre.force_xy) / before == pytest.approx(0.2 / 0.3, rel=0.05)


def test_a_change_inside_a_control_period_is_the_same_as_stepping_it_physics_step_by_step():
    whole, hold = _drifting(TimedFloor.step(0.3, 0.2, 0.0153))
    split, _ = _drifting(TimedFloor.step(0.3, 0.2, 0.0153))
    for _ in range(3):
        a = whole.step(hold)
        split.apply_command(hold)
        for _ in range(split.substeps):
            split.step_physics(1)
        assert a == split.truth()
    assert a.mu_rear == 0.2


def test_placing_the_robot_again_restarts_the_timeline():
    plant, hold = _drifting(TimedFloor.step(0.3, 0.2, 0.02))
    for _ in range(3):
        plant.step(hold)
    assert plant.truth().mu_rear == 0.2
    start = start_equilibrium(run_facts(load_config("steady-drift")))
    assert plant.set_state(start.state, start.input).mu_rear == 0.3
    assert plant.step(hold).mu_rear == 0.3


def test_held_time_counts_toward_the_change():
    # The virtual bike holds the robot (time runs, physics does not) until the drives are live.
    plant, _ = _drifting(TimedFloor.step(0.3, 0.2, 0.05))
    plant.hold_physics(60)
    assert plant.truth().mu_rear == 0.2 and plant.tyre.floor == UniformFloor(0.2)


def test_io_floor_step_builds_a_timed_floor_and_names_a_bad_key():
    options = table_from_mapping(
        SimIoOptions, {"floor": "step", "mu": 0.3, "mu_after": 0.2, "mu_step_at_s": 2.5}, "io"
    )
    assert options.build_floor(0.3, 0) == TimedFloor.step(0.3, 0.2, 2.5)
    bad = table_from_mapping(SimIoOptions, {"floor": "step", "mu_step_at_s": -1.0}, "io")
    with pytest.raises(ConfigError, match=r"^\[io\] mu_step_at_s: expected a positive time"):
        bad.build_floor(0.3, 0)
    with pytest.raises(ConfigError, match=r"^\[io\] mu_after"):
        table_from_mapping(SimIoOptions, {"floor": "step", "mu_after": 0.0}, "io").build_floor(0.3, 0)


def test_the_shipped_friction_step_steps_in_time():
    config = load_config("friction-step")
    floor = table_from_mapping(SimIoOptions, config.io.options, "io").build_floor(0.3, 0)
    assert isinstance(floor, TimedFloor)
    assert floor.floor_at(0).mu_at(0, 0) == 0.3 and floor.floor_at(10**10).mu_at(0, 0) == 0.2


def test_adaptation_is_switched_on_and_off_by_the_scenario_overrides():
    assert scenario_config("friction-mismatch").estimator.friction_std_max == 0.02
    assert scenario_config("friction-mismatch", adapt=False).estimator.friction_std_max is None
    assert scenario_config("friction-mismatch", adapt=True).estimator.friction_std_max == 0.02
    # a scenario without a gate of its own gets the default one (with an estimator that estimates mu;
    # steady-drift's truth has none: --adapt is refused, tests/sim_bridge/test_adaptation_flags.py)
    assert scenario_config("steady-drift").estimator.friction_std_max is None
    gated = scenario_config("steady-drift", estimator="ekf", adapt=True)
    assert gated.estimator.friction_std_max == DEFAULT_FRICTION_STD_MAX
    with pytest.raises(ScenarioError, match=r"^--adapt: estimator 'truth' estimates no friction"):
        scenario_config("steady-drift", adapt=True)


@pytest.mark.parametrize("flag, gate", [("--no-adapt", None), ("--adapt", 0.02)])
def test_sim_adapt_flags_switch_the_hand_off_and_the_summary_says_so(flag, gate, capsys):
    from sttw_stack.app.cli import main

    code = main(["sim", "--scenario", "friction-mismatch", flag, "--duration", "0.4", "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["friction_std_max"] == gate and summary["estimator"] == "ekf"
    assert summary["friction"]["mu_true_mean"] == pytest.approx(0.4)
