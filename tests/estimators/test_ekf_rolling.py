"""The EKF's rolling-tyre mode (estimators.ekf.process_model.rolling_friction, ProcessModel): one smooth rear
tyre law for upright riding and the drift, and mu held while the tyre rolls (docs/ekf.md, "Rolling")."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq

from estimators.ekf.filter import EkfEstimator, EkfOptions
from estimators.ekf.process_model import (
    MU,
    N_STATES,
    REAR,
    ROLL,
    ROLL_RATE,
    YAW_RATE,
    ProcessModel,
    rolling_friction,
    rolling_xdot,
)
from sttw_stack.app.config import ConfigError, table_from_mapping
from sttw_stack.equilibrium import ndesa
from sttw_stack.model.discrete import rk4_steps
from sttw_stack.model.drift import FORCE_NAMES, drift_functions, param_vector

#: The filter's defaults: the law's slip scale (m/s) and the predict step (s).
V_EPS = EkfOptions().rolling_slip_m_s
STEP_S = EkfOptions().predict_step_s


@pytest.fixture(scope="module")
def law():
    """(params, p, forces(x, u, p, v_eps) -> (6 forces, slip speed), xdot(x, u, p, v_eps))."""
    params = EkfEstimator().params
    x, u = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    p, v_eps = ca.SX.sym("p", param_vector(params).size), ca.SX.sym("v_eps")
    p_rolling, slip = rolling_friction(x, u, p, v_eps)
    forces = ca.Function("forces", [x, u, p, v_eps], [drift_functions().forces(x, u, p_rolling), slip])
    xdot = ca.Function("xdot", [x, u, p, v_eps], [rolling_xdot(x, u, p, v_eps)])
    return params, param_vector(params), forces, xdot


def _rolling_turn(params, p) -> tuple[np.ndarray, float]:
    """(x, omega_r): a rolling right turn at 1.75 m/s and 1.0 rad/s (the pre-entry turn's), both
    contacts rolling: the steer that makes the rear contact's lateral velocity 0, the rear wheel at
    its contact's forward speed, the lean of a steady turn (atan(v W / g))."""
    v, yaw = 1.75, 1.0
    omega_f, phi = -v / params.wheel_radius_m, math.atan(v * yaw / params.gravity_m_s2)

    def lateral(delta: float) -> float:
        return float(
            np.asarray(
                drift_functions().kinematics([delta, phi, 0.0, yaw, omega_f], [0.0, 0.0], p)[1]
            ).ravel()[1]
        )

    delta = brentq(lateral, 0.0, 0.5)
    v_r = np.asarray(drift_functions().kinematics([delta, phi, 0.0, yaw, omega_f], [0.0, 0.0], p)[1]).ravel()
    return np.array([delta, phi, 0.0, yaw, omega_f]), -v_r[0] / params.wheel_radius_m


def _settle(xdot, x0, u, p, v_eps: float, step_s: float, duration_s: float = 0.02) -> np.ndarray:
    """x after ``duration_s`` of the model with the rolling law, input held (the project's RK4)."""
    x = np.asarray(x0, dtype=float)
    for _ in range(int(round(duration_s / step_s))):
        x = np.asarray(rk4_steps(lambda x_, u_, p_: xdot(x_, u_, p_, v_eps), x, u, p, step_s)).ravel()
    return x


def test_while_the_tyre_slides_the_law_is_the_drift_models_coulomb_tyre(law):
    params, p, forces, xdot = law
    eq = ndesa(math.radians(-15.0), 1.5, params)
    x, u = (
        [eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s],
        [0.0, eq.rear_wheel_rad_s],
    )
    f_law, slip = (np.asarray(v).ravel() for v in forces(x, u, p, V_EPS))
    f_coulomb = np.asarray(drift_functions().forces(x, u, p)).ravel()
    assert slip[0] > 1.0  # the paper's drift: the rear slides at 1.2 m/s
    # the regularised law, on its own normal load: |f_r| = mu N_r s / sqrt(s^2 + v_eps^2)
    F = dict(zip(FORCE_NAMES, f_law))
    s = slip[0]
    assert math.hypot(F["f_rx"], F["f_ry"]) == pytest.approx(
        params.friction_coefficient * F["N_r"] * s / math.sqrt(s * s + V_EPS**2), rel=1e-12
    )
    # a relative change of (v_eps / s)^2 / 2 = 3e-5 in the tyre; every force within 1e-4 of the model's
    np.testing.assert_allclose(f_law, f_coulomb, rtol=1e-4)
    # the model's equilibrium stays one: accelerations below 1e-3 rad/s^2 (measured 7.7e-4; the
    # filter's process noise there is 1 rad/s^2/sqrt(Hz))
    np.testing.assert_allclose(
        np.asarray(xdot(x, u, p, V_EPS)).ravel(),
        np.asarray(drift_functions().xdot(x, u, p)).ravel(),
        atol=1e-3,
    )
    # and v_eps = 0 is the model unchanged, exactly
    np.testing.assert_array_equal(np.asarray(forces(x, u, p, 0.0)[0]).ravel(), f_coulomb)


def test_in_a_rolling_turn_the_rear_force_is_what_the_rolling_constraint_demands(law):
    """The constraint's force is the limit v_eps -> 0 (an infinitely stiff contact); the filter's
    v_eps at its 1 ms step gives it to a few per cent, inside the friction circle, with the slip
    below v_eps. The drift model's Coulomb tyre gives mu N_r whatever the turn needs."""
    params, p, forces, xdot = law
    x0, omega_r = _rolling_turn(params, p)
    u = [0.0, omega_r]
    # the contact's fast mode (mu N_r / v_eps over the mass: ~1100 1/s) settles within 20 ms
    x_filter = _settle(xdot, x0, u, p, V_EPS, STEP_S)
    x_stiff = _settle(xdot, x0, u, p, V_EPS / 10.0, STEP_S / 20.0)
    f_filter, slip = (np.asarray(v).ravel() for v in forces(x_filter, u, p, V_EPS))
    f_stiff, slip_stiff = (np.asarray(v).ravel() for v in forces(x_stiff, u, p, V_EPS / 10.0))
    F = dict(zip(FORCE_NAMES, f_filter))
    limit = params.friction_coefficient * F["N_r"]
    assert slip[0] < V_EPS and slip_stiff[0] < V_EPS / 10.0  # rolling: a creep below v_eps
    assert math.hypot(F["f_rx"], F["f_ry"]) < 0.6 * limit  # inside the friction circle (measured 0.42)
    rear = np.array([F["f_rx"], F["f_ry"]])
    stiff = np.array([f_stiff[FORCE_NAMES.index("f_rx")], f_stiff[FORCE_NAMES.index("f_ry")]])
    assert np.linalg.norm(rear - stiff) < 0.03 * np.linalg.norm(stiff), (rear, stiff)  # measured 1.1 %
    # the drift model's own tyre at the same state: the full mu N_r, whatever the constraint needs
    g = dict(zip(FORCE_NAMES, np.asarray(drift_functions().forces(x_filter, u, p)).ravel()))
    assert math.hypot(g["f_rx"], g["f_ry"]) == pytest.approx(params.friction_coefficient * g["N_r"], rel=1e-6)


def _model(v_eps: float = V_EPS) -> ProcessModel:
    est = EkfEstimator()
    return ProcessModel(
        est.params, STEP_S, 0.05, np.diag(est.options.process_noise()), rolling_slip_m_s=v_eps
    )


def test_mu_and_its_covariance_are_held_while_the_tyre_rolls(law):
    params, p, _, _ = law
    x0, omega_r = _rolling_turn(params, p)
    model = _model()
    z = np.zeros(N_STATES)
    z[:5], z[REAR], z[MU] = x0, omega_r, 0.3
    P = np.eye(N_STATES) * 1e-4
    P[MU, MU] = 0.01
    z1, P1 = model.predict(z, P, 0.0, omega_r, steps=200)
    assert not model.sliding and model.slip_m_s < V_EPS
    assert z1[MU] == 0.3 and P1[MU, MU] == 0.01
    # no covariance between mu and the states builds up (the rolling tyre's force does not depend on mu),
    # so no later update can move mu through it
    others = np.delete(P1[MU], MU)
    assert np.all(others == 0.0), np.abs(others).max()


def test_mu_is_coupled_to_the_states_while_the_tyre_slides(law):
    params, p, _, _ = law
    eq = ndesa(math.radians(-15.0), 1.5, params)
    model = _model()
    z = np.zeros(N_STATES)
    z[:5] = eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s
    z[REAR], z[MU] = eq.rear_wheel_rad_s, 0.3
    P = np.eye(N_STATES) * 1e-4
    model.predict(z, P, 0.0, eq.rear_wheel_rad_s)  # the first step decides from the state it starts at
    _, P1 = model.predict(z, P, 0.0, eq.rear_wheel_rad_s, steps=20)
    assert model.sliding
    assert P1[MU, MU] > 1e-4  # the walk
    assert np.abs(P1[MU, :5]).max() > 1e-7  # the drift's states depend on mu: it is informed


def test_the_roll_dynamics_are_held_loosely_while_the_tyre_rolls_by_design(law):
    """While the supervisor says the rear tyre rolls by design (PhaseState.rear_tyre_rolls) the roll's
    process noise is rolling_roll_noise_rad_s_sqrt_hz and the roll and yaw accelerations' is
    rolling_accel_noise_scale times their density right after a command, whatever the time since it
    (docs/ekf.md, "Rolling": the roll then follows ATTITUDE's, not the rolling tyre's aliased rates);
    in the drift the command-period profile as before, and 0 turns either part off."""
    from sttw_stack.core.msgs import PhaseState

    params, p, _, _ = law
    x0, omega_r = _rolling_turn(params, p)
    z = np.zeros(N_STATES)
    z[:5], z[REAR], z[MU] = x0, omega_r, 0.3
    h = STEP_S

    def one_step(est: EkfEstimator, rolls: bool) -> np.ndarray:
        est.observe(PhaseState(0, "braking" if rolls else "drift", 0.0, 1.75, rear_tyre_rolls=rolls))
        # from P = 0 one step's covariance is Q itself; 0.1 s after the command (the profile at its floor)
        return np.diag(est._model.predict(z, np.zeros((N_STATES, N_STATES)), 0.0, omega_r, 1, 0.1)[1])

    o = EkfOptions()
    est = EkfEstimator(options=o)
    rolling, drift = one_step(est, True), one_step(est, False)
    assert rolling[ROLL] == pytest.approx(o.rolling_roll_noise_rad_s_sqrt_hz**2 * h, rel=1e-9)
    assert drift[ROLL] == pytest.approx(o.roll_noise_rad_s_sqrt_hz**2 * h, rel=1e-9)
    for index, density in (
        (ROLL_RATE, o.roll_accel_noise_rad_s2_sqrt_hz),
        (YAW_RATE, o.yaw_accel_noise_rad_s2_sqrt_hz),
    ):
        assert rolling[index] == pytest.approx((o.rolling_accel_noise_scale * density) ** 2 * h, rel=1e-9)
        assert drift[index] == pytest.approx(o.command_noise_floor * density**2 * h, rel=1e-3)
    off = EkfEstimator(
        options=EkfOptions(rolling_accel_noise_scale=0.0, rolling_roll_noise_rad_s_sqrt_hz=0.0)
    )
    np.testing.assert_array_equal(one_step(off, True), drift)


@pytest.mark.parametrize("value, ok", [(0.0, True), (0.02, True), (-0.01, False), (math.nan, False)])
def test_the_rolling_slip_option_is_checked(value, ok):
    if ok:
        assert (
            table_from_mapping(EkfOptions, {"rolling_slip_m_s": value}, "estimator").rolling_slip_m_s == value
        )
    else:
        with pytest.raises(ConfigError, match=r"rolling_slip_m_s: expected"):
            table_from_mapping(EkfOptions, {"rolling_slip_m_s": value}, "estimator")


@pytest.mark.parametrize(
    "phase, held",
    [
        ("upright", True),
        ("entry", False),
        ("drift", False),
        ("exit", True),
        ("braking", True),
        ("stopped", True),
    ],
)
def test_the_supervisors_phase_holds_mu_where_the_tyre_rolls_by_design(law, phase, held):
    """EkfEstimator.observe(PhaseState): in upright riding, the exit, braking and at rest mu is held even
    where the estimated slip says the tyre slides (a launch or turn-in transient); entry and drift: the
    slip decides. The EKF reads the message's rear_tyre_rolls, which the supervisor sets from its phase."""
    from sttw_stack.control.full_run.supervisor import ROLLING_PHASES
    from sttw_stack.core.msgs import PhaseState

    params, _, _, _ = law
    est = EkfEstimator()
    est.observe(PhaseState(0, phase, 0.0, 1.75, rear_tyre_rolls=phase in ROLLING_PHASES))
    model = est._model
    eq = ndesa(math.radians(-15.0), 1.5, params)
    z = np.zeros(N_STATES)
    z[:5] = eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s
    z[REAR], z[MU] = eq.rear_wheel_rad_s, 0.3
    P = np.eye(N_STATES) * 1e-4
    _, P1 = model.predict(z, P, 0.0, eq.rear_wheel_rad_s, steps=20)  # a sliding state (1.2 m/s of slip)
    assert model.slip_m_s > 1.0 and model.sliding is not held
    assert bool(P1[MU, MU] == 1e-4) is held
    est.observe(None)  # forgotten (reset): the slip decides again
    assert not model.hold_mu


def test_while_the_tyre_slides_the_predict_is_the_drift_models_exactly(law):
    """The regularised law is the rolling mode's only: a sliding step is the Coulomb tyre bit for bit."""
    params, _, _, _ = law
    eq = ndesa(math.radians(-15.0), 1.5, params)
    z = np.zeros(N_STATES)
    z[:5] = eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s
    z[REAR], z[MU] = eq.rear_wheel_rad_s, 0.3
    P = np.eye(N_STATES) * 1e-4
    runs = []
    for v_eps in (V_EPS, 0.0):
        model = _model(v_eps)
        model.predict(z, P, 0.0, eq.rear_wheel_rad_s)  # the first step decides from the state it starts at
        runs.append(model.predict(z, P, 0.0, eq.rear_wheel_rad_s, steps=20))
        assert model.sliding
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
