"""NDESA and ADESA: residuals, agreement, symmetry, branches, shapes and refusals."""

import numpy as np
import pytest

from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium import EquilibriumInputError, adesa, ndesa, with_stability
from sttw_stack.model import DriftModel

# The paper's comparison range: counter-steer 5-15 deg, yaw rates 0.6-1.5 rad/s.
CS_STEER_DEG = np.linspace(5.0, 15.0, 11)
YAW_RATES = np.linspace(0.6, 1.5, 10)


@pytest.fixture(scope="module")
def cs_grid():
    yaw, steer_deg = np.meshgrid(YAW_RATES, CS_STEER_DEG)
    steer = -np.sign(yaw) * np.radians(steer_deg)
    return steer, yaw, ndesa(steer, yaw), adesa(steer, yaw)


def test_ndesa_residuals_near_machine_precision(cs_grid):
    steer, _, nd, _ = cs_grid
    assert nd.converged.all()
    assert np.max(nd.residual) < 1e-11  # rad/s^2; accelerations of order 1-100 at these states
    model = DriftModel()
    # re-evaluated through the model's own xdot, not the solver's residual function
    for eq in (nd.at(k) for k in range(0, steer.size, 37)):
        assert np.max(np.abs(model.xdot(eq.state, eq.input))) < 1e-11


def test_adesa_within_six_percent_of_ndesa_on_roll_and_wheels(cs_grid):
    _, _, nd, ad = cs_grid
    assert ad.converged.all()
    for name in ("roll_rad", "front_wheel_rad_s", "rear_wheel_rad_s"):
        rel = np.abs(getattr(ad, name) / getattr(nd, name) - 1.0)
        assert rel.max() < 0.06, f"{name}: worst relative error {rel.max():.3f}"


def test_counter_steer_drift_is_physical(cs_grid):
    steer, yaw, nd, _ = cs_grid
    assert np.all(nd.roll_rad > 0.0)  # right turns lean right
    assert np.all(nd.front_wheel_rad_s < 0.0) and np.all(nd.rear_wheel_rad_s < 0.0)  # rolling forward
    # the rear wheel spins faster than the ground passes under it (power drift) and the rear
    # friction points ahead of the rear axle, towards the turn centre
    assert np.all(nd.rear_wheel_rad_s < nd.front_wheel_rad_s)
    assert np.all((nd.rear_slip_angle_rad > 0.0) & (nd.rear_slip_angle_rad < np.pi / 2))


@pytest.mark.parametrize("solver", [ndesa, adesa])
def test_mirror_symmetry(solver):
    steer = np.radians([-15.0, -10.0, -5.0, 10.0])
    yaw = np.array([1.5, 1.0, 0.6, 1.5])
    right, left = solver(steer, yaw), solver(-steer, -yaw)
    np.testing.assert_allclose(left.roll_rad, -right.roll_rad, rtol=1e-12)
    np.testing.assert_allclose(left.rear_slip_angle_rad, -right.rear_slip_angle_rad, rtol=1e-12)
    np.testing.assert_allclose(left.front_wheel_rad_s, right.front_wheel_rad_s, rtol=1e-12)
    np.testing.assert_allclose(left.rear_wheel_rad_s, right.rear_wheel_rad_s, rtol=1e-12)
    np.testing.assert_allclose(left.steer_rad, -right.steer_rad, rtol=1e-12)


def test_adesa_published_and_fast_schemes_reach_the_same_fixed_point(cs_grid):
    steer, yaw, _, fast = cs_grid
    published = adesa(steer, yaw, scheme="published")
    assert published.converged.all()
    assert np.all(fast.iterations <= published.iterations)
    for name in ("steer_rad", "roll_rad", "front_wheel_rad_s", "rear_wheel_rad_s", "rear_slip_angle_rad"):
        np.testing.assert_allclose(getattr(fast, name), getattr(published, name), rtol=0, atol=1e-9)
    assert np.max(np.abs(fast.steer_rad - steer)) < 1e-12


def test_adesa_uses_the_papers_closed_forms():
    """Spot-check eqs. 28-31 at the returned point: R_r = mu g / psidot^2 and the rolling relations."""
    p = VehicleParams()
    eq = adesa(np.radians(-15.0), 1.5)
    R_r = p.friction_coefficient * p.gravity_m_s2 / 1.5**2
    V = 1.5 * R_r
    assert eq.rear_wheel_rad_s == pytest.approx(
        -V / (p.wheel_radius_m * np.sin(eq.rear_slip_angle_rad)), rel=1e-12
    )
    delta_f = np.arctan(np.tan(eq.steer_rad) * np.cos(p.caster_rad) / np.cos(eq.roll_rad))
    assert eq.front_wheel_rad_s == pytest.approx(
        -V * np.sin(eq.rear_slip_angle_rad) / (p.wheel_radius_m * np.cos(delta_f)), rel=1e-12
    )
    assert eq.rear_slip_angle_rad == pytest.approx(
        np.pi / 2 + delta_f - np.arcsin(p.wheelbase_m * np.cos(delta_f) / R_r), rel=1e-12
    )


def test_scalars_in_scalars_out_arrays_keep_their_shape():
    eq = ndesa(-0.2, 1.2)
    assert isinstance(eq.roll_rad, float) and isinstance(eq.converged, bool)
    grid = ndesa(np.full((2, 3), -0.2), np.linspace(0.8, 1.3, 3))
    assert grid.roll_rad.shape == (2, 3) and grid.converged.shape == (2, 3)
    assert isinstance(adesa(-0.2, 1.2).rear_wheel_rad_s, float)


def test_no_drift_equilibrium_is_reported_not_invented():
    # positive steer at a low yaw rate: the drift branch has ended (delta_r passes 90 deg)
    ps = ndesa(np.radians(5.0), 0.5)
    assert not ps.converged and np.isnan(ps.roll_rad)
    # a yaw rate so high that R_r = mu g / psidot^2 is shorter than the wheelbase
    fast = adesa(np.radians(-10.0), 6.0)
    assert not fast.converged and np.isnan(fast.roll_rad)
    assert not ndesa(np.radians(-10.0), 6.0).converged


def test_continuation_guess_extends_a_branch():
    """A neighbour's solution is an accepted warm start (used by the curve sweeps)."""
    near = ndesa(np.radians(5.0), 0.85)
    assert near.converged
    again = ndesa(np.radians(5.0), 0.84, initial_guess=near)
    assert again.converged and abs(again.roll_rad - near.roll_rad) < 0.01


@pytest.mark.parametrize(
    "steer, yaw, name",
    [
        (np.nan, 1.0, "steer_rad"),
        (0.1, np.nan, "yaw_rate_rad_s"),
        (np.pi / 2, 1.0, "steer_rad"),
        (0.1, 0.0, "yaw_rate_rad_s"),
        ("abc", 1.0, "steer_rad"),
    ],
)
@pytest.mark.parametrize("solver", [ndesa, adesa])
def test_invalid_targets_are_refused_by_name(solver, steer, yaw, name):
    with pytest.raises(EquilibriumInputError, match=name):
        solver(steer, yaw)


def test_stability_is_reported_and_mirror_invariant():
    right = with_stability(ndesa(np.radians(-15.0), 1.5))
    left = with_stability(ndesa(np.radians(15.0), -1.5))
    assert right.eigenvalues.shape == (4,)
    np.testing.assert_allclose(
        np.sort_complex(right.eigenvalues), np.sort_complex(left.eigenvalues), rtol=1e-9
    )
    # open loop, an STTW drift is unstable: the capsize mode has a positive real part
    assert right.stable is False and right.eigenvalues[0].real > 0.0
    arr = with_stability(ndesa(np.radians([-15.0, -5.0]), [1.5, 0.6]))
    assert arr.eigenvalues.shape == (2, 4) and arr.stable.shape == (2,)


def test_mu_changes_the_equilibrium():
    base, slippery = ndesa(-0.2, 1.2), ndesa(-0.2, 1.2, mu=0.2)
    assert slippery.converged and abs(slippery.front_wheel_rad_s) < abs(base.front_wheel_rad_s)
    same = ndesa(-0.2, 1.2, VehicleParams().replace(friction_coefficient=0.2))
    assert same.roll_rad == pytest.approx(slippery.roll_rad, rel=1e-12)


def test_front_gyro_extension_leans_further_and_adesa_follows():
    """The front wheel's gyroscope needs more lean for the same drift; ADESA carries the same term."""
    ext = VehicleParams().replace(front_gyro_factor=1.0)
    paper, extended = ndesa(np.radians(-15.0), 1.5), ndesa(np.radians(-15.0), 1.5, ext)
    assert extended.converged and extended.roll_rad > paper.roll_rad * 1.05
    steer, yaw = np.radians([-5.0, -10.0, -15.0]), np.array([0.8, 1.2, 1.5])
    nd, ad = ndesa(steer, yaw, ext), adesa(steer, yaw, ext)
    assert np.max(np.abs(ad.roll_rad / nd.roll_rad - 1.0)) < 0.07
    assert np.max(np.abs(ad.front_wheel_rad_s / nd.front_wheel_rad_s - 1.0)) < 0.04


def test_adesa_points_do_not_depend_on_their_batch_mates():
    """A target near the edge of the drift region (where the fixed point can wander) neither
    slows its batch-mates' convergence nor changes their results."""
    rng = np.random.default_rng(3)
    steer, yaw = -np.radians(rng.uniform(5.0, 15.0, 300)), rng.uniform(0.6, 1.5, 300)
    clean = adesa(steer, yaw)
    yaw_edge = yaw.copy()
    yaw_edge[7] = 2.7
    mixed = adesa(steer, yaw_edge)
    others = np.arange(300) != 7
    np.testing.assert_array_equal(mixed.roll_rad[others], clean.roll_rad[others])
    np.testing.assert_array_equal(mixed.iterations[others], clean.iterations[others])
    assert clean.iterations.max() <= 6


@pytest.mark.parametrize("scheme", ["newton", "published"])
@pytest.mark.parametrize(
    "params", [VehicleParams(), VehicleParams(front_gyro_factor=1.0, friction_coefficient=0.4)]
)
def test_adesa_scalar_path_equals_the_array_path(scheme, params):
    """Scalars take a float fast path; it must give what a one-element array gives (to rounding:
    libm's and numpy's tan/atan may differ by an ulp)."""
    targets = [(-0.26, 1.5), (0.26, -1.5), (-0.09, 0.6), (0.17, 1.5), (0.09, 0.5), (-0.17, 6.0), (-0.3, 2.65)]
    for steer, yaw in targets:
        one = adesa(steer, yaw, params, scheme=scheme)
        arr = adesa(np.array([steer]), np.array([yaw]), params, scheme=scheme)
        assert isinstance(one.roll_rad, float) and isinstance(one.converged, bool)
        assert one.converged == bool(arr.converged[0])
        if one.converged:  # at the edge of the drift region an ulp can change a wandering path
            assert one.iterations == int(arr.iterations[0])
        for name in ("steer_rad", "roll_rad", "front_wheel_rad_s", "rear_wheel_rad_s", "rear_slip_angle_rad"):
            np.testing.assert_allclose(getattr(one, name), getattr(arr, name)[0], rtol=1e-12, atol=1e-14)
