"""The RTI's iterations with ``max_iter`` > 1: one per step when it converges, up to ``max_iter``
in a transient (``MPCConfig.tol_pr`` / ``tol_du``; docs/mpc.md, "Iterations in a transient"; the
shipped friction-step sets 3, the default stays the classic one-iteration RTI).

A step from the shifted warm start of a held drift converges in its one iteration; a step whose
model has just changed (the friction parameter handed a drop from 0.3 to 0.2, as after a detected
friction step) does not, and iterates again. What that buys in closed loop (the step to 0.2 held
with the new mu up to 0.12 s late instead of 0.02 s) is tested in tests/estimators/test_friction.py.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sttw_stack.control import DriftMPC
from sttw_stack.control.mpc.controller import RTI_MAX_ITER, MPCConfig, MPCConfigError

DT_NS = 20_000_000


def _held(mpc, reference, x0, steps=40):
    """Run ``steps`` periods of ``mpc`` on the nominal model from ``x0`` (the state the plan predicts): a held
    drift."""
    x = np.asarray(x0, dtype=float)
    result = None
    for k in range(steps):
        result = mpc.step(x, reference, t_ns=k * DT_NS)
        x = result.x_pred[1]
    return x, result


def test_a_held_drift_takes_one_iteration_and_a_friction_drop_takes_more(rti_mpc, params, steady_generator):
    assert rti_mpc.config.iterations == RTI_MAX_ITER == 1
    mpc = DriftMPC(params, dataclasses.replace(rti_mpc.config, max_iter=3))
    reference = steady_generator.reference(0.0)
    x, last = _held(mpc, reference, reference.x_target + np.array([0.01, -0.01, 0.02, 0.02, 0.1]))
    assert last.success and last.iterations <= 1, last.status
    # mu drops under the tyre and the MPC is handed it: its plan (made for 0.3) is now far from optimal
    dropped = mpc.step(x, reference, mu=0.2, t_ns=40 * DT_NS)
    assert dropped.success and dropped.iterations > 1, (dropped.iterations, dropped.status)


@pytest.mark.parametrize(
    "field, value",
    [("max_iter", 0), ("max_iter", 2.5), ("tol_pr", 0.0), ("tol_du", -1.0), ("tol_pr", math.nan)],
)
def test_bad_iteration_settings_are_refused_with_the_field_named(field, value):
    with pytest.raises(MPCConfigError, match=field):
        MPCConfig(**{field: value})
