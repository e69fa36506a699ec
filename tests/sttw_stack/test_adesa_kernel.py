"""The compiled ADESA kernel gives the numpy reference's results; numpy stays the fallback."""

import numpy as np
import pytest

from sttw_stack.equilibrium import adesa, adesa_kernel
from sttw_stack.params import VehicleParams

FIELDS = ("steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s", "rear_slip_angle_rad")

pytestmark = pytest.mark.skipif(adesa_kernel.load() is None, reason="no C compiler: the kernel cannot be built")


def numpy_adesa(*args, **kwargs):
    """ADESA forced onto the numpy reference path."""
    saved = adesa_kernel.MIN_POINTS
    adesa_kernel.MIN_POINTS = 10**18
    try:
        return adesa(*args, **kwargs)
    finally:
        adesa_kernel.MIN_POINTS = saved


def targets(n: int, seed: int, mu: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Counter- and positive-steer targets up to 17 deg, both turn directions: yaw rates
    0.3-2.5 rad/s (Algorithm 1 converges) and 15 % at 3-4 rad/s (no turn-centre geometry:
    NaN). The band between (about 2.6-2.75 rad/s for the default vehicle, where the
    geometry vanishes) is left out: there the iteration wanders chaotically to max_iter
    and no two roundings agree, numpy's included. The edge is at k = b psidot^2 / (mu g) = 1,
    so for another ``mu`` the yaw rates scale with sqrt(mu)."""
    scale = 1.0 if mu is None else np.sqrt(mu / VehicleParams().friction_coefficient)
    rng = np.random.default_rng(seed)
    steer = rng.uniform(-0.3, 0.3, n)
    no_geometry = rng.random(n) < 0.15
    yaw = np.where(no_geometry, rng.uniform(3.0, 4.0, n), rng.uniform(0.3, 2.5, n)) * scale * rng.choice([-1.0, 1.0], n)
    return steer, yaw


def assert_same(kernel, reference) -> None:
    assert np.array_equal(kernel.converged, reference.converged)
    assert np.array_equal(kernel.iterations, reference.iterations)
    for name in FIELDS:
        k, r = getattr(kernel, name), getattr(reference, name)
        assert np.array_equal(np.isnan(k), np.isnan(r)), f"{name}: NaN in different places"
        np.testing.assert_allclose(k, r, rtol=1e-12, atol=0.0, equal_nan=True, err_msg=name)
    # the residual is |delta - delta_target| itself, ~1e-16 at convergence: compare absolutely
    np.testing.assert_allclose(kernel.residual, reference.residual, rtol=0.0, atol=1e-14, equal_nan=True)


PARAMS = {
    "default": VehicleParams(),
    "front_gyro": VehicleParams().replace(front_gyro_factor=1.0),
    "low_mu": VehicleParams().replace(friction_coefficient=0.3),
    "heavier": VehicleParams().replace(mass_kg=VehicleParams().mass_kg * 1.7),
}


@pytest.mark.parametrize("name", sorted(PARAMS))
def test_kernel_equals_numpy_reference(name):
    steer, yaw = targets(20_000, seed=len(name), mu=PARAMS[name].friction_coefficient)
    kernel, reference = adesa(steer, yaw, PARAMS[name]), numpy_adesa(steer, yaw, PARAMS[name])
    assert reference.converged.mean() > 0.5 and (~reference.converged).any()  # both kinds present
    assert np.isnan(reference.roll_rad).any()  # no-geometry points are in the grid
    assert_same(kernel, reference)


def test_kernel_equals_numpy_with_mu_override_and_loose_tol():
    steer, yaw = targets(5000, seed=7, mu=0.5)
    assert_same(adesa(steer, yaw, mu=0.5, tol=1e-8), numpy_adesa(steer, yaw, mu=0.5, tol=1e-8))


def test_kernel_mirrors_left_turns_and_keeps_shape():
    steer, yaw = targets(3000, seed=3)
    steer, yaw = steer.reshape(30, 100), np.abs(yaw).reshape(30, 100)
    right, left = adesa(steer, yaw), adesa(-steer, -yaw)
    assert right.roll_rad.shape == (30, 100)
    np.testing.assert_array_equal(left.roll_rad, -right.roll_rad)
    np.testing.assert_array_equal(left.rear_wheel_rad_s, right.rear_wheel_rad_s)
    assert_same(left, numpy_adesa(-steer, -yaw))


def test_kernel_result_does_not_depend_on_threads():
    steer, yaw = targets(30_000, seed=5)
    lib = adesa_kernel.load()
    params = VehicleParams()
    one = adesa_kernel.solve(lib, steer, yaw, params, params.friction_coefficient, 1e-12, 100, 4096, threads=1)
    two = adesa_kernel.solve(lib, steer, yaw, params, params.friction_coefficient, 1e-12, 100, 4096, threads=2)
    for name, value in one.items():
        np.testing.assert_array_equal(value, two[name])


def test_published_scheme_still_agrees_with_the_kernel():
    steer, yaw = targets(2000, seed=11)
    published, projection = adesa(steer, yaw, scheme="published", max_iter=400), adesa(steer, yaw)
    both = published.converged & projection.converged
    assert both.mean() > 0.5
    for name in FIELDS:
        np.testing.assert_allclose(getattr(published, name)[both], getattr(projection, name)[both], rtol=1e-9)


def test_fallback_to_numpy_when_the_kernel_is_unavailable(monkeypatch):
    steer, yaw = targets(1000, seed=13)
    with_kernel = adesa(steer, yaw)
    monkeypatch.setattr(adesa_kernel, "load", lambda: None)
    without = adesa(steer, yaw)
    assert_same(with_kernel, without)


def test_small_batches_and_scalars_use_numpy(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("kernel used below MIN_POINTS")

    monkeypatch.setattr(adesa_kernel, "solve", boom)
    assert adesa(-0.2, 1.2).converged
    assert adesa(np.full(adesa_kernel.MIN_POINTS - 1, -0.2), 1.2).converged.all()
