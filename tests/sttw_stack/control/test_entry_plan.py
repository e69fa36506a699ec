"""The entry and exit OCPs (sttw_stack.control.full_run.entry_plan): reach their end points, respect the
bounds, are cached."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sttw_stack.app.config import ConfigError, load_config
from sttw_stack.control.full_run import entry_plan as ep
from sttw_stack.control.mpc.controller import MPCConfig
from sttw_stack.core.msgs import StateEstimate
from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium import ndesa
from sttw_stack.model.discrete import rk4_function
from sttw_stack.model.drift import param_vector

PARAMS = VehicleParams()
#: The state the MuJoCo bike's entry began in at -15 deg / 1.5 rad/s (the pre-entry turn, seed 0,
#: docs/full_run.md): steer +13.6 deg (riding the turn), roll 13.1 deg, yaw rate 0.99 rad/s, 1.80 m/s.
START = np.array([0.2375, 0.2295, 0.0037, 0.9911, -18.025])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("STTW_CACHE_DIR", str(tmp_path))
    return tmp_path / "entry_plans"


@pytest.fixture(scope="module")
def target():
    eq = ndesa(math.radians(-15.0), 1.5, PARAMS)
    assert eq.converged
    return eq


def test_the_plan_reaches_the_equilibrium_within_bounds_on_the_models_dynamics(cache, target):
    mpc = MPCConfig()
    cfg = ep.EntryPlanConfig.from_mpc(mpc)
    plan = ep.plan_entry(PARAMS, target, START, cfg)
    assert not plan.cached and plan.solve_time_s > 0
    assert plan.x.shape == (cfg.steps + 1, 5) and plan.u.shape == (cfg.steps, 2)
    np.testing.assert_allclose(plan.x[0], np.round(START, cfg.start_round), atol=1e-9)
    # the terminal constraint: at the end it IS the equilibrium (ipopt's constraint tolerance)
    np.testing.assert_allclose(plan.x[-1], np.asarray(target.state), atol=1e-6)
    # the inputs within the MPC's bounds; the states within its state bounds
    assert np.all(plan.u >= np.array(mpc.u_min) - 1e-7) and np.all(plan.u <= np.array(mpc.u_max) + 1e-7)
    assert np.all(plan.x >= np.array(mpc.x_min) - 1e-7) and np.all(plan.x <= np.array(mpc.x_max) + 1e-7)
    # a trajectory of the model: re-simulating its inputs from its start reproduces its states
    F, p = rk4_function(cfg.dt_s, 1), param_vector(PARAMS)
    x = plan.x[0]
    for k in range(cfg.steps):
        x = np.asarray(F(x, plan.u[k], p)).ravel()
        np.testing.assert_allclose(x, plan.x[k + 1], atol=1e-6)
    # it is an entry: the steer swings from the turn's +13.6 deg to the counter-steer's -15 deg
    assert plan.x[0, 0] > 0.2 and plan.x[-1, 0] == pytest.approx(math.radians(-15.0), abs=1e-4)
    # sampled for the MPC: before the end the plan, after it the equilibrium
    xs, us = plan.sample(np.array([0.0, plan.duration_s / 2, plan.duration_s + 0.3]))
    np.testing.assert_allclose(xs[0], plan.x[0])
    np.testing.assert_allclose(xs[2], target.state)
    np.testing.assert_allclose(us[2], target.input)


def test_the_cache_returns_the_same_plan_without_solving(cache, target, monkeypatch):
    first = ep.plan_entry(PARAMS, target, START)
    assert len(list(cache.glob("entry_*.npz"))) == 1

    def no_solve(*args, **kwargs):
        raise AssertionError("solved although the plan is cached")

    monkeypatch.setattr(ep, "_solve", no_solve)
    # a start within the rounding (0.01) is the same key
    again = ep.plan_entry(PARAMS, target, START + 1e-3)
    assert again.cached and again.solve_time_s == 0.0 and again.key == first.key
    np.testing.assert_array_equal(again.x, first.x)
    np.testing.assert_array_equal(again.u, first.u)
    # another friction, another start or another setting is another key (here: would solve)
    other = {
        ep.plan_key(PARAMS, target, START, ep.EntryPlanConfig(), mu=0.25),
        ep.plan_key(PARAMS, target, START + 0.05, ep.EntryPlanConfig()),
        ep.plan_key(PARAMS, target, START, ep.EntryPlanConfig(horizon_s=1.2)),
    }
    assert first.key not in other and len(other) == 3
    with pytest.raises(AssertionError, match="solved although"):
        ep.plan_entry(PARAMS, target, START + 0.05)


def test_bad_settings_and_keys_are_one_line_errors(target):
    with pytest.raises(ep.EntryPlanError, match="horizon_s: expected a whole number of dt_s"):
        ep.EntryPlanConfig(horizon_s=0.81)
    with pytest.raises(ep.EntryPlanError, match="u_min: expected 2 finite numbers"):
        ep.EntryPlanConfig(u_min=(1.0,))
    with pytest.raises(ep.EntryPlanError, match="finite start state"):
        ep.plan_entry(PARAMS, target, np.full(5, np.nan), use_cache=False)
    with pytest.raises(ConfigError, match='entry_plan: expected "ocp" or "blend", got \'lqr\'') as info:
        load_config("full-run").with_overrides(controller__entry_plan="lqr")
    assert "\n" not in str(info.value)


# ---------------------------------------------------------------- the exit plan
#: The drift the exit is planned from in these tests: -10 deg / 1.2 rad/s (its cold solve is the
#: shorter of the two shipped targets', ~11 s on the loaded machine, so once per module).
EXIT_TARGET = (math.radians(-10.0), 1.2)


@pytest.fixture(scope="module")
def exit_cache(tmp_path_factory):
    """A module-wide plan directory holding the exit plan at EXIT_TARGET, solved once (a real ipopt
    solve). Only the plans' directory moves (not $STTW_CACHE_DIR: the MPC's compiled solver stays warm)."""
    from sim_bridge.experiments.scenarios import scenario_config

    # the vehicle and settings the full run's supervisor plans with (the "extended" model, the MPC's bounds)
    run_config = scenario_config("full-run", steer_rad=EXIT_TARGET[0], yaw_rate_rad_s=EXIT_TARGET[1])
    params, cfg = run_config.model_params, ep.ExitPlanConfig.from_mpc(run_config.controller_mpc)
    path = tmp_path_factory.mktemp("entry_plans")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ep, "plan_cache_dir", lambda: path)
        eq = ndesa(*EXIT_TARGET, params)
        plan = ep.plan_exit(params, eq, cfg)
    return path, params, cfg, eq, plan


def test_the_exit_plan_goes_from_the_drift_to_the_slip_floor_upright_on_the_models_dynamics(exit_cache):
    _, params, cfg, eq, plan = exit_cache
    assert not plan.cached and plan.solve_time_s > 0
    assert plan.x.shape == (cfg.steps + 1, 5) and plan.u.shape == (cfg.steps, 2)
    np.testing.assert_allclose(plan.x[0], np.asarray(eq.state), atol=1e-9)  # it starts in the drift
    # the drift slides at ~0.9 m/s; the plan gets down to its floor (never below it: a constraint)
    slip_eq = ep.rear_slip_speed(params, eq.state, eq.input[1])
    assert slip_eq > 0.5
    assert np.all(plan.slip_m_s >= cfg.slip_floor_m_s * (1 - 1e-4))
    assert plan.slip_m_s[-1] == pytest.approx(cfg.slip_floor_m_s, rel=0.05)
    # the handover is the first stage at the floor, within the plan, and the plan ends upright
    k = int(round(plan.handover_s / cfg.dt_s))
    assert (
        0 < plan.handover_s < plan.duration_s and plan.slip_m_s[k] <= cfg.handover_margin * cfg.slip_floor_m_s
    )
    assert np.all(plan.slip_m_s[:k] > cfg.handover_margin * cfg.slip_floor_m_s)
    assert abs(math.degrees(plan.x[-1, 1])) < 1.0 and abs(plan.x[-1, 2]) < 0.1
    # a trajectory of the model within the MPC's bounds: every interval's RK4 step from the planned
    # state and input lands on the next planned state (the shooting defects, to ipopt's constraint
    # tolerance 1e-4; an open-loop rollout of all 30 drifts further: the exit is solved to tol 1e-6)
    F, p = rk4_function(cfg.dt_s, 1), param_vector(params)
    for j in range(cfg.steps):
        np.testing.assert_allclose(np.asarray(F(plan.x[j], plan.u[j], p)).ravel(), plan.x[j + 1], atol=1e-4)
    assert np.all(plan.u >= np.array(cfg.u_min) - 1e-7) and np.all(plan.u <= np.array(cfg.u_max) + 1e-7)
    # after its end the plan holds its last state (the MPC's terminal target)
    xs, us = plan.sample(np.array([plan.duration_s + 0.5]))
    np.testing.assert_allclose(xs[0], plan.x[-1])


def test_the_exit_plan_is_solved_once_then_loaded_and_a_changed_parameter_plans_again(
    exit_cache, monkeypatch
):
    path, params, cfg, eq, first = exit_cache
    monkeypatch.setattr(ep, "plan_cache_dir", lambda: path)
    assert len(list(path.glob("exit_*.npz"))) == 1

    def no_solve(*args, **kwargs):
        raise AssertionError("solved although the plan is cached")

    monkeypatch.setattr(ep, "_solve_exit", no_solve)
    again = ep.plan_exit(params, eq, cfg)
    assert again.cached and again.solve_time_s == 0.0 and again.key == first.key
    np.testing.assert_array_equal(again.x, first.x)
    np.testing.assert_array_equal(again.slip_m_s, first.slip_m_s)
    assert again.handover_s == first.handover_s
    # another friction, vehicle, target or setting is another key: it plans again
    heavier = dataclasses.replace(params, mass_kg=params.mass_kg * 1.1)
    other_target = ndesa(math.radians(-15.0), 1.5, params)
    keys = {
        ep.exit_plan_key(params, eq, cfg, mu=0.25),
        ep.exit_plan_key(heavier, eq, cfg),
        ep.exit_plan_key(params, other_target, cfg),
        ep.exit_plan_key(params, eq, dataclasses.replace(cfg, slip_floor_m_s=0.08)),
    }
    assert first.key == ep.exit_plan_key(params, eq, cfg) and first.key not in keys and len(keys) == 4
    for args, kwargs in (((heavier, eq, cfg), {}), ((params, eq, cfg), {"mu": 0.25})):
        with pytest.raises(AssertionError, match="solved although"):
            ep.plan_exit(*args, **kwargs)
    # the entry's and the exit's keys never collide
    assert ep.plan_key(params, eq, np.asarray(eq.state), ep.EntryPlanConfig()) != first.key


def test_bad_exit_settings_and_the_exit_plan_key_are_one_line_errors():
    with pytest.raises(ep.EntryPlanError, match="exit plan slip_floor_m_s: expected a slip speed"):
        ep.ExitPlanConfig(slip_floor_m_s=0.0)
    with pytest.raises(ep.EntryPlanError, match="exit plan roll_weight: expected a weight >= 0"):
        ep.ExitPlanConfig(roll_weight=-1.0)
    with pytest.raises(ep.EntryPlanError, match="exit plan horizon_s: expected a whole number of dt_s"):
        ep.ExitPlanConfig(horizon_s=1.21)
    with pytest.raises(ConfigError, match='exit_plan: expected "ocp" or "ramp", got \'lqr\'') as info:
        load_config("full-run").with_overrides(controller__exit_plan="lqr")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("key, bad", [("entry_plan", "fast"), ("exit_plan", "smooth")])
def test_a_cli_config_with_a_bad_plan_choice_exits_2_with_one_line(tmp_path, capsys, key, bad):
    from pathlib import Path

    import sttw_stack
    from sttw_stack.app.cli import main

    base = Path(sttw_stack.__file__).parent / "configs" / "full-run.toml"
    path = tmp_path / "bad.toml"
    path.write_text(base.read_text().replace("drift_s = 10.0", f'drift_s = 10.0\n{key} = "{bad}"', 1))
    assert main(["sim", "--scenario", str(path), "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert key in err and bad in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_the_run_prepares_the_exit_plan_before_the_first_control_step(exit_cache, monkeypatch):
    # build_run solves (here: loads) the plan, so the exit never calls ipopt inside a control step
    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import build_run
    from sttw_stack.control.full_run import supervisor as sup

    path, _, _, _, first = exit_cache
    monkeypatch.setattr(ep, "plan_cache_dir", lambda: path)
    said: list[str] = []
    config = scenario_config("full-run", steer_rad=EXIT_TARGET[0], yaw_rate_rad_s=EXIT_TARGET[1])
    parts = build_run(
        config.with_overrides(controller__exit_plan="ocp"), said.append, confirm_arm=lambda: True
    )
    try:
        supervisor = parts.controller
        assert any("planning the exit" in s for s in said)
        plan = supervisor.prepared_plan("exit")
        assert plan is not None and plan.cached and plan.key == first.key
        assert supervisor.figures["exit_plan_prepare_s"] < 1.0  # a cache load (ms), not a solve (s)

        def solve(*args, **kwargs):
            raise AssertionError("solved inside a control step")

        # from here nothing may solve: the exit's start (a step's transition) takes the prepared plan
        monkeypatch.setattr(sup, "plan_exit", solve)
        drift = StateEstimate(10**9, EXIT_TARGET[0], 0.35, 0.0, 1.2, -20.0)  # (its state at the exit's start)
        supervisor._start_exit(10**9, drift, 2.3, "test")
        assert supervisor.exit_plan is plan and supervisor.phase == "exit"
        details = [e.detail for e in supervisor._pending if e.kind == "exit-plan"]
        assert len(details) == 1 and "from the cache" in details[0]
    finally:
        parts.close()
