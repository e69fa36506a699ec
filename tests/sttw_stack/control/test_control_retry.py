"""The RTI step whose eigenvalue clipping fails is solved again, regularised (issue 12).

The fixture is a real step of the paper's robot on the variable-friction tiles (seed 1,
t = 4.76 s, `sim_bridge.experiments.scenarios.run_scenario("variable-friction", seed=1)` before the
retry): the solver's arguments (warm start, parameters, bounds, multipliers) as they were.
Eigen-clip failed on it under the drift model of its day; since issue 10's fork geometry
(docs/drift_model.md) it takes the step (iteration 1), and variable-friction seeds 0-2, direct
and through frames, had no failing step left to capture (measured; seed 1 direct had one
with the earlier model). The retry is still what runs when one fails, so it is tested here
on the captured step.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sttw_stack.control.mpc.controller import NU, RETRY_CONVEXIFY, RTI_CONVEXIFY, solver_stats

STEP = Path(__file__).parent / "data" / "eigen_clip_failure.npz"
#: Parameters added after the capture: S (2), u_prev (2), the factor on u_0 - u_prev (1).
_ADDED = 2 * NU + 1


def _args(n_par: int) -> dict:
    with np.load(STEP) as data:
        args = {key: data[key] for key in data.files}
    assert args["p"].size + _ADDED == n_par  # the fixture is the problem of before, zero-padded
    args["p"] = np.concatenate([np.ravel(args["p"]), np.zeros(_ADDED)])
    return args


def test_the_captured_step_steps_when_regularised(rti_mpc):
    assert (RTI_CONVEXIFY, RETRY_CONVEXIFY) == ("eigen-clip", "regularize")
    args = _args(rti_mpc.n_par)
    sol = rti_mpc._retry(**args)
    retry = solver_stats(rti_mpc._retry)
    # an RTI step: at least one iteration taken (up to RTI_MAX_ITER on a step this far from converged)
    assert 1 <= retry["iter_count"] <= rti_mpc.config.iterations
    assert retry["return_status"] in ("Maximum_Iterations_Exceeded", "Solve_Succeeded")
    x_pred, u_pred = rti_mpc.layout.split(np.asarray(sol["x"]).ravel())
    assert np.all(np.isfinite(x_pred)) and np.all(np.isfinite(u_pred))
    # the step keeps the pinned initial state and the input bounds
    np.testing.assert_allclose(x_pred[0], args["lbx"][rti_mpc.layout.ix[0]])
    u_min, u_max = np.array(rti_mpc.config.u_min), np.array(rti_mpc.config.u_max)
    assert np.all(u_pred >= u_min - 1e-9) and np.all(u_pred <= u_max + 1e-9)
