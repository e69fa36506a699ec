"""The per-period work when the friction estimate moves every period (docs/mpc.md, "Per-period work"):
the terminal weight's DARE warm-started from the previous period's solution and a held target's
equilibrium continued from the previous period's root are the full solutions to round-off, and
fall back to the full solves where the point jumped."""

from __future__ import annotations

import numpy as np
import pytest

from sttw_stack.control import ReferenceGenerator, steady
from sttw_stack.equilibrium import ndesa
from sttw_stack.model.discrete import WarmDare, dare, rk4_jacobians
from sttw_stack.model.drift import param_vector

from .conftest import STEER_RAD, YAW_RATE_RAD_S

#: The stated tolerances (measured: 2e-14 and 2e-14).
DARE_RTOL = 1e-9
REFERENCE_ATOL = 1e-10


def _walk(periods: int = 120, seed: int = 0, step: float = 2.5e-4):
    """A friction walk (the EKF's mu handed over: ~2e-4 a period) and a steer target that creeps
    (the target integrator's 1e-3 rad steps every 10 periods)."""
    rng = np.random.default_rng(seed)
    mu = 0.3 + np.cumsum(rng.normal(0.0, step, periods))
    steer = STEER_RAD + 1e-3 * (np.arange(periods) // 10)
    return mu, steer


def _full_dare(x, u, p, Q, R, dt_s=0.02):
    A, B = (np.asarray(m) for m in rk4_jacobians(dt_s, 1)(x, u, p))
    return dare(A, B, Q, R)


def test_the_warm_started_dare_is_the_full_solve_within_1e_9_and_falls_back_when_the_point_jumps(params):
    Q, R = np.diag([10.0, 200.0, 1.0, 50.0, 0.1]), np.diag([0.1, 0.05])
    warm = WarmDare(0.02, 1, Q, R)
    gen = ReferenceGenerator(steady(STEER_RAD, YAW_RATE_RAD_S), 30, 0.02, params)
    mus, steers = _walk()
    worst = 0.0
    for k, (mu, steer) in enumerate(zip(mus, steers)):
        ref = gen.steady_reference(steer, YAW_RATE_RAD_S, mu)
        p = param_vector(params, mu)
        K, P = warm(ref.x_target, ref.u_target, p)
        P_full = _full_dare(ref.x_target, ref.u_target, p, Q, R)
        worst = max(worst, np.max(np.abs(P - P_full)) / np.max(np.abs(P_full)))
        A, B = (np.asarray(m) for m in rk4_jacobians(0.02, 1)(ref.x_target, ref.u_target, p))
        np.testing.assert_allclose(
            K, np.linalg.solve(R + B.T @ P_full @ B, B.T @ P_full @ A), rtol=1e-8, atol=1e-10
        )
    assert worst <= DARE_RTOL
    assert warm.full == 1 and warm.warm == len(mus) - 1  # the first call has no previous P
    # a jump (another friction, another target): the warm start does not converge in its steps
    ref = gen.steady_reference(-0.35, 1.2, 0.5)
    p = param_vector(params, 0.5)
    K, P = warm(ref.x_target, ref.u_target, p)
    assert warm.full == 2
    np.testing.assert_allclose(P, _full_dare(ref.x_target, ref.u_target, p, Q, R), rtol=1e-12)
    # the same inputs after the same history: the same outputs
    again = WarmDare(0.02, 1, Q, R)
    for mu, steer in zip(mus[:5], steers[:5]):
        ref = gen.steady_reference(steer, YAW_RATE_RAD_S, mu)
        first = again(ref.x_target, ref.u_target, param_vector(params, mu))
    twin = WarmDare(0.02, 1, Q, R)
    for mu, steer in zip(mus[:5], steers[:5]):
        ref = gen.steady_reference(steer, YAW_RATE_RAD_S, mu)
        second = twin(ref.x_target, ref.u_target, param_vector(params, mu))
    np.testing.assert_array_equal(first[1], second[1])


def test_the_mpc_terminal_weight_follows_the_full_dare_while_mu_moves(mpc, params, steady_generator):
    Q, R = np.diag(mpc.config.q_diag), np.diag(mpc.config.r_diag)
    for mu in 0.3 + 2.5e-4 * np.arange(1, 6):
        ref = steady_generator.reference(0.0, mu)
        Qf = mpc.terminal_weight(ref, mu)
        P_full = _full_dare(ref.x_target, ref.u_target, param_vector(params, mu), Q, R)
        assert np.max(np.abs(Qf - P_full)) <= DARE_RTOL * np.max(np.abs(P_full))
        assert mpc.terminal_weight(ref, mu) is Qf  # exactly the same point: the cache's arrays


def test_a_held_target_continued_from_the_last_root_is_ndesa_within_1e_10_and_jumps_solve_ndesa(params):
    gen = ReferenceGenerator(steady(STEER_RAD, YAW_RATE_RAD_S), 30, 0.02, params)
    mus, _ = _walk()
    for k, mu in enumerate(mus):
        ref = gen.reference(0.02 * k, mu)
        eq = ndesa(STEER_RAD, YAW_RATE_RAD_S, params, mu=mu)
        np.testing.assert_allclose(ref.x_target, eq.state, rtol=0, atol=REFERENCE_ATOL)
        np.testing.assert_allclose(ref.u_target, eq.input, rtol=0, atol=REFERENCE_ATOL)
        np.testing.assert_array_equal(ref.x_ref, np.tile(ref.x_target, (30, 1)))
        assert ref.mu == mu
    assert gen.solves == 1 and gen.continued == len(mus) - 1
    gen.reference(3.0, mus[-1])  # exactly equal inputs: the cache, no solve
    assert gen.solves + gen.continued == len(mus)
    gen.reference(3.02, mus[-1] + 0.05)  # beyond the continuation's radius: NDESA
    assert gen.solves == 2


def test_a_continuation_that_does_not_converge_falls_back_to_ndesa(params, monkeypatch):
    import sttw_stack.control.mpc.reference as reference

    gen = ReferenceGenerator(steady(STEER_RAD, YAW_RATE_RAD_S), 30, 0.02, params)
    gen.reference(0.0, 0.3)
    steer, yaw, mu, z = gen._last_steady
    gen._last_steady = (steer, yaw, mu, z + np.array([0.3, 0.0, 0.0]))  # a start far off the root
    monkeypatch.setattr(reference, "CONTINUATION_RADIUS", (1.0, 1.0, 1.0))
    ref = gen.reference(0.02, 0.3001)
    assert gen.solves == 2 and gen.continued == 0
    eq = ndesa(STEER_RAD, YAW_RATE_RAD_S, params, mu=0.3001)
    np.testing.assert_allclose(ref.x_target, eq.state, rtol=0, atol=REFERENCE_ATOL)


@pytest.mark.parametrize("mu", [0.2, 0.45])
def test_continuation_across_the_friction_range_stays_on_ndesa(params, mu):
    gen = ReferenceGenerator(steady(STEER_RAD, YAW_RATE_RAD_S), 30, 0.02, params)
    for k in range(10):
        m = mu + 1e-3 * k
        ref = gen.reference(0.02 * k, m)
        np.testing.assert_allclose(
            ref.x_target, ndesa(STEER_RAD, YAW_RATE_RAD_S, params, mu=m).state, rtol=0, atol=REFERENCE_ATOL
        )
    assert gen.continued == 9
