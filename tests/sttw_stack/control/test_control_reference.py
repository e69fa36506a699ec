"""Schedules, reference generation, the discrete Riccati solver."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.control import (
    ReferenceGenerator,
    Schedule,
    ScheduleError,
    dare,
    paper_transition_schedule,
    steady,
)
from sttw_stack.equilibrium import adesa, ndesa


def test_paper_schedule_ramps_and_holds():
    s = paper_transition_schedule()
    steer, yaw = s(np.array([0.0, 2.0, 4.5, 7.0, 11.0, 20.0, 30.0]))
    np.testing.assert_allclose(np.degrees(steer), [-15, -15, -10, -5, -5, -5, -5])
    np.testing.assert_allclose(yaw, [1.5, 1.5, 1.5 - 0.9 * 2.5 / 18, 1.5 - 0.9 * 5 / 18, 1.05, 0.6, 0.6])
    assert s.end_s == 20.0


def test_smoothstep_has_zero_rate_at_the_waypoints():
    s = paper_transition_schedule("smoothstep")
    assert abs(s.steer_rate(np.array([2.0 + 1e-3]))[0]) < 1e-3
    np.testing.assert_allclose(np.degrees(s(4.5)[0]), -10.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"steer": (), "yaw_rate": ((0.0, 1.0),)},
        {"steer": ((1.0, 0.1), (1.0, 0.2)), "yaw_rate": ((0.0, 1.0),)},
        {"steer": ((0.0, 0.1),), "yaw_rate": ((0.0, 1.0), (1.0, -1.0))},
        {"steer": ((0.0, 0.1),), "yaw_rate": ((0.0, 1.0),), "interpolation": "cubic"},
    ],
)
def test_bad_schedules_are_refused(kwargs):
    with pytest.raises(ScheduleError):
        Schedule(**kwargs)


def test_steady_reference_is_the_ndesa_equilibrium():
    gen = ReferenceGenerator(steady(math.radians(-15), 1.5), 30, 0.02)
    ref = gen.reference(3.0)
    eq = ndesa(math.radians(-15), 1.5)
    np.testing.assert_allclose(ref.x_target, eq.state, atol=1e-10)
    np.testing.assert_allclose(ref.x_ref, np.tile(eq.state, (30, 1)), atol=1e-10)
    np.testing.assert_allclose(ref.u_ref[:, 1], eq.rear_wheel_rad_s)
    assert ref.x_ref.shape == (30, 5) and ref.u_ref.shape == (30, 2)
    assert ref.message(5).rear_wheel_rad_s == pytest.approx(eq.rear_wheel_rad_s)


def test_transition_reference_is_adesa_shaped_with_exact_ends():
    gen = ReferenceGenerator(paper_transition_schedule(), 30, 0.02)
    ref = gen.reference(4.0)
    t = 4.0 + 0.02 * np.arange(31)
    steer, yaw = paper_transition_schedule()(t)
    np.testing.assert_allclose(ref.x_ref[:, 0], steer[:30], atol=1e-12)
    np.testing.assert_allclose(ref.x_ref[:, 3], yaw[:30], atol=1e-12)
    np.testing.assert_allclose(ref.x_ref[0], ndesa(steer[0], yaw[0]).state, atol=1e-9)
    np.testing.assert_allclose(ref.x_target, ndesa(steer[30], yaw[30]).state, atol=1e-9)
    # In between, within the NDESA/ADESA difference of plain ADESA.
    plain = adesa(steer[:30], yaw[:30]).state.T
    assert np.max(np.abs(ref.x_ref[:, 1] - plain[:, 1])) < 0.03
    np.testing.assert_allclose(ref.u_ref[:, 0], math.radians(10) / 5.0, rtol=1e-6)  # the steer ramp rate
    plain_gen = ReferenceGenerator(paper_transition_schedule(), 30, 0.02, stage_method="adesa")
    np.testing.assert_allclose(plain_gen.reference(4.0).x_ref, plain, atol=1e-12)


def test_new_schedule_bumps_the_revision():
    gen = ReferenceGenerator(steady(math.radians(-15), 1.5), 10, 0.02)
    r0 = gen.reference(0.0)
    gen.set_schedule(steady(math.radians(-10), 1.2))
    assert gen.reference(0.0).revision == r0.revision + 1


def test_a_target_without_equilibrium_is_refused():
    gen = ReferenceGenerator(steady(math.radians(30), 0.2), 10, 0.02)
    with pytest.raises(ScheduleError, match="no drift equilibrium"):
        gen.reference(0.0)


def test_dare_matches_the_riccati_recursion():
    rng = np.random.default_rng(4)
    A = np.eye(4) + 0.1 * rng.standard_normal((4, 4))
    A[0, 0] = 1.2  # unstable
    B = rng.standard_normal((4, 2))
    Q, R = np.eye(4), 0.1 * np.eye(2)
    P = dare(A, B, Q, R)
    P_iter = Q.copy()
    for _ in range(5000):
        P_iter = (
            Q + A.T @ P_iter @ A - A.T @ P_iter @ B @ np.linalg.solve(R + B.T @ P_iter @ B, B.T @ P_iter @ A)
        )
    np.testing.assert_allclose(P, P_iter, rtol=1e-9)


def test_the_integrators_shift_is_applied_on_its_grid_so_a_creeping_target_reuses_the_equilibrium():
    from sttw_stack.control.loop_controller import SHIFT_GRID, ShiftedSchedule

    shifted = ShiftedSchedule(steady(math.radians(-15.0), 1.5))
    gen = ReferenceGenerator(shifted, horizon=10, dt_s=0.04)
    exact = gen.reference(0.0)
    np.testing.assert_allclose(
        exact.x_target, ndesa(math.radians(-15.0), 1.5).state, atol=1e-9
    )  # no shift: exact
    # The integrator creeps by less than half a grid step: the same (cached) equilibrium.
    shifted.steer_shift_rad, shifted.yaw_shift_rad_s = 0.3 * SHIFT_GRID, -0.4 * SHIFT_GRID
    assert gen.reference(0.02).x_target is not None and len(gen._steady_cache) == 1
    np.testing.assert_array_equal(gen.reference(0.02).x_target, exact.x_target)
    # A shift past half a step moves the target by one step, to the equilibrium there.
    shifted.steer_shift_rad, shifted.yaw_shift_rad_s = 2.6 * SHIFT_GRID, -1.2 * SHIFT_GRID
    moved = gen.reference(0.04)
    want = ndesa(math.radians(-15.0) + 3 * SHIFT_GRID, 1.5 - SHIFT_GRID)
    np.testing.assert_allclose(moved.x_target, want.state, atol=1e-9)
    assert abs(moved.x_target[0] - (math.radians(-15.0) + shifted.steer_shift_rad)) <= SHIFT_GRID / 2 + 1e-12
