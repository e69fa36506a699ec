"""Closed loop on the nominal model: steady drift, transition, mu as a runtime parameter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.control import MODE_MPC, ReferenceGenerator, paper_transition_schedule
from sttw_stack.equilibrium import ndesa
from sttw_stack.model import compiled

from .conftest import CONTROL_DT_S, NominalPlant

#: Initial perturbations of [delta, phi, phidot, psidot, omega_f] from the equilibrium: the
#: issue's roll +-0.05 rad, yaw rate +-0.1 rad/s, wheel speed +-1 rad/s, and a roll-rate kick.
PERTURBATIONS = [
    (0.0, 0.05, 0.0, 0.1, 1.0),
    (0.0, -0.05, 0.0, -0.1, -1.0),
    (0.02, 0.03, 0.3, 0.0, 0.0),
]


def run(mpc, generator, plant, seconds, t0=0.0):
    modes, states = [], []
    for k in range(round(seconds / CONTROL_DT_S)):
        t = t0 + k * CONTROL_DT_S
        result = mpc.step(plant.x, generator.reference(t), t_ns=round(t * 1e9))
        assert np.all(np.isfinite(result.u))
        modes.append(result.mode)
        plant.step(result.u)
        states.append(plant.x.copy())
    return np.array(states), modes


@pytest.mark.parametrize("perturbation", PERTURBATIONS)
def test_steady_drift_converges_to_the_ndesa_equilibrium(mpc, steady_generator, params, perturbation):
    target = steady_generator.reference(0.0).x_target
    plant = NominalPlant(target + np.array(perturbation), params)
    states, modes = run(mpc, steady_generator, plant, seconds=4.0)
    err = np.abs(states - target)
    # Tolerances: the roll/yaw/steer modes settle within ~1.5 s; omega_f (weight 0.1) is the
    # slowest mode (time constant ~1 s), so 4 s leaves a few % of its 1 rad/s kick.
    assert np.all(err[-1] < [0.01, 0.003, 0.01, 0.005, 0.1]), err[-1]
    # ... and no excursion on the way: the roll never leaves a +-0.1 rad band around the drift.
    assert np.max(err[:, 1]) < 0.1
    # Nominal model, no noise: a fallback may only come from a CPU hiccup (late solve).
    assert modes.count(MODE_MPC) >= 0.95 * len(modes)


@pytest.mark.slow  # 24 s of closed loop: ~16 s serially (measured)
def test_paper_transition_is_tracked(mpc, params):
    cfg = mpc.config
    generator = ReferenceGenerator(paper_transition_schedule(), cfg.horizon, cfg.dt_s, params)
    plant = NominalPlant(generator.reference(0.0).x_target, params)
    states, modes = run(mpc, generator, plant, seconds=24.0)
    final = ndesa(math.radians(-5.0), 0.6, params)
    x_final = np.asarray(final.state)
    # Final state (4 s after the last ramp ends) within 5 % of the final equilibrium
    # in steer and within 1 % in roll, yaw rate and front wheel speed.
    rel = np.abs(states[-1] - x_final)[[0, 1, 3, 4]] / np.abs(x_final[[0, 1, 3, 4]])
    assert np.all(rel < [0.05, 0.01, 0.01, 0.01]), rel
    # During the ramps the roll stays within 0.05 rad of the reference equilibria.
    times = np.arange(len(states)) * cfg.dt_s + cfg.dt_s
    refs = np.array([generator.reference(t).x_ref[0] for t in times[::10]])
    assert np.max(np.abs(states[::10, 1] - refs[:, 1])) < 0.05
    assert modes.count(MODE_MPC) >= 0.95 * len(modes)


def test_mu_changes_the_solution_without_rebuilding(mpc, steady_generator):
    solver = mpc.solver
    compiles = compiled.STATS.compiles
    reference = steady_generator.reference(0.0)
    x0 = reference.x_target + np.array([0.0, 0.02, 0.0, 0.05, 0.5])
    a = mpc.step(x0, reference, mu=0.3)
    mpc.reset()
    b = mpc.step(x0, reference, mu=0.35)
    assert a.success and b.success
    assert mpc.solver is solver
    assert compiled.STATS.compiles == compiles
    # More friction on the same reference: a different plan (the rear force grows ~17 %).
    assert np.max(np.abs(a.x_pred - b.x_pred)) > 1e-3
    assert not np.allclose(a.u, b.u)
