"""The drift model: derivation checks that do not reuse the derivation, identities, symmetry."""

import numpy as np
import pytest

from sttw_stack.core.params import VehicleParams
from sttw_stack.model import DriftModel, param_vector

RNG = np.random.default_rng(7)


def sliding_states(n: int):
    """Random drifting states and inputs (rear wheel spinning faster than the ground)."""
    for _ in range(n):
        x = np.array(
            [
                RNG.uniform(-0.4, 0.4),  # delta
                RNG.uniform(-0.5, 0.5),  # phi
                RNG.uniform(-1.0, 1.0),  # phidot
                RNG.uniform(-2.0, 2.0),  # psidot
                RNG.uniform(-40.0, -10.0),  # omega_f
            ]
        )
        u = np.array([RNG.uniform(-1.0, 1.0), RNG.uniform(-50.0, -10.0)])
        yield x, u


@pytest.fixture(scope="module")
def model():
    return DriftModel()


def rk4(model, x, u, dt):
    k1 = model.xdot(x, u)
    k2 = model.xdot(x + 0.5 * dt * k1, u)
    k3 = model.xdot(x + 0.5 * dt * k2, u)
    k4 = model.xdot(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_com_acceleration_matches_finite_difference_of_world_velocity(model):
    """a_g from the symbolic chain rule equals d/dt of the COM velocity in the world frame."""
    h = 1e-4
    for x, u in sliding_states(5):
        x_plus, x_minus = rk4(model, x, u, h), rk4(model, x, u, -h)
        # yaw angle change over +-h (second order is enough at this h)
        acc = model.xdot(x, u)
        dpsi_plus = x[3] * h + 0.5 * acc[3] * h * h
        dpsi_minus = -x[3] * h + 0.5 * acc[3] * h * h

        def world(v, dpsi):
            c, s = np.cos(dpsi), np.sin(dpsi)  # yaw about z (down) by the right-hand rule
            return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])

        v_plus = world(model.kinematics(x_plus, u)["v_g"], dpsi_plus)
        v_minus = world(model.kinematics(x_minus, u)["v_g"], dpsi_minus)
        fd = (v_plus - v_minus) / (2 * h)
        a_g = model.com_acceleration(x, u)
        np.testing.assert_allclose(a_g, fd, rtol=1e-5, atol=1e-5)


def test_mass_matrix_and_forcing_give_xdot(model):
    for x, u in sliding_states(10):
        acc = model.accelerations(x, u)
        np.testing.assert_allclose(model.mass_matrix(x, u) @ acc, model.forcing(x, u), rtol=1e-10, atol=1e-10)
        xdot = model.xdot(x, u)
        assert xdot[0] == u[0] and xdot[1] == x[2]


def test_contact_forces_satisfy_newton_euler_balances(model):
    p = VehicleParams()
    m, a, b, h, g, mu = p.mass_kg, p.com_to_rear_contact_m, p.wheelbase_m, p.com_height_m, p.gravity_m_s2, 0.3
    for x, u in sliding_states(10):
        f = model.contact_forces(x, u)
        a_g = model.com_acceleration(x, u)
        phi = x[1]
        assert f["f_fx"] + f["f_rx"] == pytest.approx(m * a_g[0], abs=1e-9)
        assert f["f_fy"] + f["f_ry"] == pytest.approx(m * a_g[1], abs=1e-9)
        assert f["N_f"] + f["N_r"] == pytest.approx(m * (g - a_g[2]), abs=1e-9)
        assert f["N_f"] * (b - a) + (f["f_fx"] + f["f_rx"]) * h * np.cos(phi) == pytest.approx(
            f["N_r"] * a, abs=1e-9
        )
        # friction circle (mu N_r)^2 (the paper's squared mu is a typo), opposing the slip
        assert np.hypot(f["f_rx"], f["f_ry"]) == pytest.approx(mu * f["N_r"], rel=1e-12)
        v_r = model.kinematics(x, u)["v_r"]
        slip = np.array([v_r[0] + u[1] * p.wheel_radius_m, v_r[1]])
        assert np.dot(slip, [f["f_rx"], f["f_ry"]]) < 0.0


def test_jacobians_match_finite_differences(model):
    eps = 1e-6
    for x, u in sliding_states(5):
        A, B = model.jacobians(x, u)
        A_fd = np.column_stack(
            [(model.xdot(x + eps * e, u) - model.xdot(x - eps * e, u)) / (2 * eps) for e in np.eye(5)]
        )
        B_fd = np.column_stack(
            [(model.xdot(x, u + eps * e) - model.xdot(x, u - eps * e)) / (2 * eps) for e in np.eye(2)]
        )
        np.testing.assert_allclose(A, A_fd, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(B, B_fd, rtol=1e-5, atol=1e-6)


def test_mirror_symmetry(model):
    """Reflecting left/right flips delta, phi, phidot, psidot (and their rates), not wheel spins."""
    flip_x = np.array([-1, -1, -1, -1, 1])
    flip_u = np.array([-1, 1])
    for x, u in sliding_states(10):
        np.testing.assert_allclose(
            model.xdot(flip_x * x, flip_u * u), flip_x * model.xdot(x, u), rtol=1e-11, atol=1e-11
        )


def test_upright_robot_falls_towards_its_lean(model):
    """Gravity is destabilising: leaning right with no turn accelerates the lean to the right."""
    x = np.array([0.0, 0.1, 0.0, 0.0, -10.0])
    u = np.array([0.0, -12.0])
    assert model.accelerations(x, u)[0] > 0.0
    assert model.accelerations(x * np.array([1, -1, 1, 1, 1]), u)[0] < 0.0


def test_mu_is_a_runtime_parameter(model):
    x, u = next(sliding_states(1))
    lower = DriftModel(VehicleParams().replace(friction_coefficient=0.25))
    np.testing.assert_allclose(model.xdot(x, u, mu=0.25), lower.xdot(x, u), rtol=1e-14)
    assert not np.allclose(model.xdot(x, u, mu=0.25), model.xdot(x, u))
    assert param_vector(mu=0.25)[5] == 0.25


def test_front_gyro_factor_adds_exactly_the_front_wheels_gyroscopic_roll_moment(model):
    """The extension changes only F's roll row, by k I_f omega_f psidot cos(delta_f) cos(phi)."""
    p = VehicleParams()
    ext = DriftModel(p.replace(front_gyro_factor=1.0))
    for x, u in sliding_states(5):
        delta_f = model.kinematics(x, u)["delta_f"]
        expected = p.front_wheel_inertia_kg_m2 * x[4] * x[3] * np.cos(delta_f) * np.cos(x[1])
        np.testing.assert_allclose(ext.mass_matrix(x, u), model.mass_matrix(x, u), rtol=1e-14)
        diff = ext.forcing(x, u) - model.forcing(x, u)
        assert diff[0] == pytest.approx(expected, rel=1e-10)
        assert diff[1:] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_trail_geometry_moves_the_front_contact_and_keeps_it_rolling(model):
    """With trail_geometry_factor = 1 the front contact, the heading and the COM follow the fork's
    exact geometry (its agreement with MuJoCo's placed bike is tests/sim_bridge/
    test_model_against_mujoco.py); the contact's velocity still points along the wheel heading
    at the rolling speed -omega_f r, and the front wheel's lowest point is on the ground."""
    p = VehicleParams().replace(trail_geometry_factor=1.0)
    trail = DriftModel(p)
    b, c, r = p.wheelbase_m, p.trail_m, p.wheel_radius_m
    for x, u in sliding_states(5):
        kin = trail.kinematics(x, u)
        df = kin["delta_f"]
        x_f, y_f = trail.geometry(x, u)["r_f"]
        # steering moves the contact back towards the axis' ground point's trail circle, and
        # towards the turn's outside; the paper's (b, 0) is off by up to the trail
        assert abs(x_f - b) < c and abs(y_f) < c and np.sign(y_f) == -np.sign(x[0])
        v_front = kin["v_r"] + x[3] * np.array([-y_f, x_f])  # v_r + [0, 0, psidot] x [x_f, y_f, 0]
        np.testing.assert_allclose(v_front, -x[4] * r * np.array([np.cos(df), np.sin(df)]), atol=1e-12)
    # straight ahead with the steer held the trail moves nothing: the paper's model exactly
    # (a steer rate does move the trailing contact, d/dt y_f = -c cos(df) d(df)/dt)
    x0, u0 = np.array([0.0, 0.2, 0.1, 1.0, -20.0]), np.array([0.0, -25.0])
    np.testing.assert_allclose(trail.xdot(x0, u0), model.xdot(x0, u0), rtol=1e-13, atol=1e-13)
    # and it is mirror-symmetric like the rest of the model
    flip_x, flip_u = np.array([-1, -1, -1, -1, 1]), np.array([-1, 1])
    for x, u in sliding_states(3):
        np.testing.assert_allclose(
            trail.xdot(flip_x * x, flip_u * u), flip_x * trail.xdot(x, u), rtol=1e-11, atol=1e-11
        )
