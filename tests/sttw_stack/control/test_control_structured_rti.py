"""The structure-exploiting RTI ("rti-riccati") against the reference RTI ("rti")."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from sttw_stack.control import MODE_MPC, DriftMPC, MPCConfig
from sttw_stack.control.mpc.controller import MPCConfigError

from .conftest import NominalPlant
from .test_control_closed_loop import run

#: The bench's kick from the 15 deg / 1.5 rad/s drift (roll, yaw rate, front wheel speed).
KICK = np.array([0.0, 0.05, 0.0, 0.1, 1.0])


@pytest.fixture(scope="module")
def riccati_mpc(params) -> DriftMPC:
    # -O1: the four small libraries compile in a few seconds on a cold cache; no deadline (as rti_mpc)
    return DriftMPC(params, MPCConfig(solver="rti-riccati", cflags=("-O1",), deadline_s=math.inf))


def test_the_solver_is_a_valid_choice_and_others_are_not():
    assert MPCConfig(solver="rti-riccati").iterations == 1
    with pytest.raises(MPCConfigError, match="solver"):
        MPCConfig(solver="riccati")


def test_first_step_matches_rti(riccati_mpc, mpc, steady_generator):
    # From a reset both warm-start from the reference with zero multipliers: the Lagrangian's
    # Hessian is then the cost's in both, so both solve the same QP at the same linearisation
    # (qrqp's active set there, a Riccati recursion here; no bound is active) and take the same
    # full line-search step. What is left is rounding: the plans agree to ~1e-11 (measured), so
    # 1e-7 (rad/s on the inputs, SI on the states) leaves four orders of margin.
    riccati_mpc.reset()
    reference = steady_generator.reference(0.0)
    x0 = reference.x_target + KICK
    a = mpc.step(x0, reference, t_ns=0)
    b = riccati_mpc.step(x0, reference, t_ns=0)
    assert a.success and b.success and b.mode == MODE_MPC and b.iterations == 1
    assert b.solver == "rti-riccati"
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-7)
    np.testing.assert_allclose(b.u_pred, a.u_pred, rtol=0, atol=1e-7)
    np.testing.assert_allclose(b.x_pred, a.x_pred, rtol=0, atol=1e-7)
    assert b.cost == pytest.approx(a.cost, rel=1e-9)


def test_closed_loop_holds_the_steady_drift(riccati_mpc, steady_generator, params):
    riccati_mpc.reset()
    target = steady_generator.reference(0.0).x_target
    plant = NominalPlant(target + KICK, params)
    states, modes = run(riccati_mpc, steady_generator, plant, seconds=3.0)
    err = np.abs(states - target)
    # rti's test gives 4 s; at 3 s the slowest mode (omega_f, weight 0.1, ~1 s) keeps ~5 % of its
    # 1 rad/s kick (measured 0.05 rad/s for both solvers), the rest has settled as in 4 s
    assert np.all(err[-1] < [0.01, 0.003, 0.01, 0.005, 0.15]), err[-1]
    assert np.max(err[:, 1]) < 0.1
    assert modes.count(MODE_MPC) == len(modes)


def test_an_active_input_bound_holds_and_matches_rti(riccati_mpc, mpc, steady_generator):
    # Steer rate limited to 1 rad/s (bounds are solver arguments: same compiled libraries); the
    # kick asks for ~3 rad/s, so the Riccati step violates the bound and the bounded QP is solved.
    tight = dict(u_min=(-1.0, -200.0), u_max=(1.0, 200.0))
    a_mpc = DriftMPC(mpc.params, replace(mpc.config, **tight))
    b_mpc = DriftMPC(riccati_mpc.params, replace(riccati_mpc.config, **tight))
    assert b_mpc.solver is riccati_mpc.solver
    reference = steady_generator.reference(0.0)
    x0 = reference.x_target + KICK
    a = a_mpc.step(x0, reference, t_ns=0)
    b = b_mpc.step(x0, reference, t_ns=0)
    stats = b_mpc.solver.stats()
    assert b.success and stats["qp"]
    # the QP's step d takes u_0 from the warm start's 0 to the bound; the line search then takes
    # t d (t = 0.8 here, as rti's: the merit did not decrease enough at t = 1)
    assert b.u[0] == pytest.approx(stats["step"] * 1.0, abs=1e-9)
    assert np.all(np.abs(b.u_pred[:, 0]) <= 1.0 + 1e-9)
    # the same bounded QP (qrqp in both) at the same linearisation
    np.testing.assert_allclose(b.u_pred, a.u_pred, rtol=0, atol=1e-7)
    # in closed loop the recovery then rides the bound: commands at it, never beyond it
    plant = NominalPlant(x0, b_mpc.params)
    plant.step(b.u)
    steer_rates = [b.u[0]]
    for k in range(1, 10):
        result = b_mpc.step(
            plant.x,
            steady_generator.reference(k * b_mpc.config.dt_s),
            t_ns=round(k * b_mpc.config.dt_s * 1e9),
        )
        assert result.mode == MODE_MPC
        assert np.all(np.abs(result.u_pred[:, 0]) <= 1.0 + 1e-9)  # the plan, before DriftMPC's clip
        steer_rates.append(result.u[0])
        plant.step(result.u)
    assert max(np.abs(steer_rates)) == pytest.approx(1.0, abs=1e-9)
