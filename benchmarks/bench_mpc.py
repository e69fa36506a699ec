"""Drift MPC solve time per step, in closed loop on the nominal model.

Run: ``/work/venv/bin/pytest benchmarks/bench_mpc.py --benchmark-enable`` (add
``-k rti`` for the two RTIs). Each benchmark round is one MPC step at the state the closed
loop reached (the loop advances the nominal plant between rounds, so warm starts are
realistic); pytest-benchmark reports the median, and the p99 of the whole closed loop is
printed and stored in ``extra_info``. First run per solver compiles (rti/ipopt are then
cached on disk; fatrop recompiles in every process, CasADi jit).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.control import DriftMPC, MPCConfig, ReferenceGenerator, rk4_function, steady
from sttw_stack.control.mpc.bench import DEFAULT_PERTURBATION, closed_loop_timing
from sttw_stack.core.params import VehicleParams
from sttw_stack.model.drift import param_vector

SOLVERS = ["rti", "rti-riccati", "fatrop", "ipopt"]


@pytest.fixture(scope="module", params=SOLVERS)
def mpc(request) -> DriftMPC:
    return DriftMPC(VehicleParams(), MPCConfig(solver=request.param))


def test_mpc_step(benchmark, mpc):
    cfg = mpc.config
    params = mpc.params
    generator = ReferenceGenerator(steady(math.radians(-15.0), 1.5), cfg.horizon, cfg.dt_s, params)
    F, p = rk4_function(0.005), param_vector(params)
    state = {"x": generator.reference(0.0).x_target + np.array(DEFAULT_PERTURBATION), "k": 0}
    mpc.reset()

    def one_step():
        k = state["k"]
        result = mpc.step(state["x"], generator.reference(k * cfg.dt_s))
        x = state["x"]
        for _ in range(4):
            x = np.asarray(F(x, result.u, p)).ravel()
        state["x"], state["k"] = x, k + 1 if k < 199 else 0  # 4 s loops from the same start
        if k >= 199:
            state["x"] = generator.reference(0.0).x_target + np.array(DEFAULT_PERTURBATION)
            mpc.reset()
        return result

    result = benchmark.pedantic(one_step, rounds=400, iterations=1, warmup_rounds=5)
    assert np.all(np.isfinite(result.u))
    report = closed_loop_timing(mpc=mpc, seconds=4.0)
    benchmark.extra_info.update(report.as_dict())
    print("\n" + report.line())
