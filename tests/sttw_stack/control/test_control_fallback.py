"""A failed or late solve returns the fallback command and says so."""

from __future__ import annotations

import dataclasses

import numpy as np

from sttw_stack.control import MODE_LQR, MODE_MPC, MODE_SHIFTED_PLAN, DriftMPC


def _nan_warm_start(mpc: DriftMPC) -> None:
    """Break the real solver: a NaN initial guess makes CasADi's sqpmethod abort its first iteration."""
    N = mpc.config.horizon
    mpc.set_warm_start(np.full((N + 1, 5), np.nan), np.full((N, 2), np.nan))


def _in_bounds(mpc: DriftMPC, u: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(u)) and np.all(u >= mpc.config.u_min) and np.all(u <= mpc.config.u_max))


def test_solver_failure_uses_the_shifted_plan_then_the_lqr(mpc, steady_generator):
    reference = steady_generator.reference(0.0)
    x0 = reference.x_target + np.array([0.0, 0.01, 0.0, 0.02, 0.0])
    good = mpc.step(x0, reference)
    assert good.success and good.mode == MODE_MPC
    for k in range(1, mpc.config.max_shift_steps + 2):
        _nan_warm_start(mpc)
        result = mpc.step(x0, reference, t_ns=k)
        assert not result.success
        assert result.fallback and result.stats.mode == result.mode
        assert result.stats.status == result.status and result.stats.t_ns == k
        assert _in_bounds(mpc, result.u)
        if k <= mpc.config.max_shift_steps:
            # The last good plan, advanced k steps, with feedback about its predicted state.
            assert result.mode == MODE_SHIFTED_PLAN
            K = mpc.lqr_gain(reference.x_ref[0], reference.u_ref[0], reference.mu)
            expected = good.u_pred[k] - K @ (x0 - good.x_pred[k])
            np.testing.assert_allclose(result.u, np.clip(expected, mpc.config.u_min, mpc.config.u_max))
        else:
            assert result.mode == MODE_LQR
    # The next solve (warm start reset from the reference) works again.
    recovered = mpc.step(x0, reference)
    assert recovered.success and recovered.mode == MODE_MPC


def test_failure_without_a_plan_holds_the_equilibrium_with_lqr(mpc, steady_generator):
    reference = steady_generator.reference(0.0)
    _nan_warm_start(mpc)
    result = mpc.step(reference.x_target, reference)
    assert not result.success and result.mode == MODE_LQR
    # At the equilibrium itself the LQR command is the equilibrium input.
    np.testing.assert_allclose(result.u, reference.u_target, atol=1e-9)


def test_a_late_solve_is_flagged_and_replaced(mpc, steady_generator):
    reference = steady_generator.reference(0.0)
    late_mpc = mpc
    original = late_mpc.config
    late_mpc.config = dataclasses.replace(original, deadline_s=1e-9)  # every solve is late
    try:
        first = late_mpc.step(reference.x_target, reference)
        second = late_mpc.step(reference.x_target, reference)
    finally:
        late_mpc.config = original
    assert first.success and first.late and first.mode == MODE_LQR  # no plan yet
    assert second.success and second.late and second.mode == MODE_SHIFTED_PLAN  # the late plan of step 1
    assert second.stats.late


def test_a_non_finite_state_gives_a_feed_forward_command(mpc, steady_generator):
    reference = steady_generator.reference(0.0)
    result = mpc.step(np.full(5, np.nan), reference)
    assert not result.success and result.status == "invalid_state"
    np.testing.assert_allclose(result.u, reference.u_target)
