"""The compiled ADESA kernel gives the numpy path's results, for any batch, split or thread count."""

import platform
import subprocess

import numpy as np
import pytest

from sttw_stack.compiled import compile_source, compiler
from sttw_stack.equilibrium import EquilibriumInputError, adesa, adesa_kernel
from sttw_stack.equilibrium.analytical import NEAR_TARGET_TAN
from sttw_stack.params import VehicleParams

pytestmark = pytest.mark.skipif(compiler() is None, reason="no C compiler")

VALUES = ("steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s", "rear_slip_angle_rad")


def _targets(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Counter-steer and positive-steer drifts, both turns, the edge of the drift region,
    targets with no equilibrium, and wild ones (steer up to 80 deg, yaw up to 4 rad/s)."""
    rng = np.random.default_rng(seed)
    q = n // 4
    yaw = np.concatenate([rng.uniform(0.6, 1.5, q), rng.uniform(0.2, 1.6, q), rng.uniform(-4.0, 4.0, n - 2 * q)])
    yaw[yaw == 0.0] = 1.0
    steer = np.concatenate([-np.radians(rng.uniform(5.0, 15.0, q)), np.radians(rng.uniform(0.0, 20.0, q)),
                            np.radians(rng.uniform(-80.0, 80.0, n - 2 * q))])  # fmt: skip
    return steer, yaw


def _assert_same(a, b, rtol: float = 1e-12) -> None:
    for name in VALUES:
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_array_equal(np.isnan(x), np.isnan(y), err_msg=name)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=1e-14, equal_nan=True, err_msg=name)
    np.testing.assert_array_equal(a.converged, b.converged)
    np.testing.assert_array_equal(a.iterations, b.iterations)
    np.testing.assert_allclose(a.residual, b.residual, rtol=0, atol=1e-13)


def test_compiled_equals_numpy_over_every_kind_of_target():
    steer, yaw = _targets(40_000)
    compiled, reference = adesa(steer, yaw, backend="compiled"), adesa(steer, yaw, backend="numpy")
    _assert_same(compiled, reference)
    # the batch holds converged drifts, targets without an equilibrium and slow wanderers
    assert 0.5 < compiled.converged.mean() < 1.0
    assert compiled.iterations.max() > 5


@pytest.mark.parametrize("params", [VehicleParams(), VehicleParams(friction_coefficient=0.6, front_gyro_factor=1.0,
                                                                   caster_deg=15.0, wheelbase_m=0.5)])
def test_compiled_follows_parameters_mu_tol_and_max_iter(params):
    steer, yaw = _targets(2_000, seed=1)
    for kwargs in ({}, {"mu": 0.45}, {"tol": 1e-6}, {"max_iter": 2}):
        _assert_same(adesa(steer, yaw, params, backend="compiled", **kwargs),
                     adesa(steer, yaw, params, backend="numpy", **kwargs))
    capped = adesa(steer, yaw, params, backend="compiled", max_iter=1)
    assert np.all(capped.iterations == 1) and not capped.converged.any()
    # some of those end far from their target: the kernel's exact results path was taken
    assert np.sum(capped.residual > np.arctan(NEAR_TARGET_TAN)) > 0


def test_results_do_not_depend_on_threads_or_batch_mates():
    steer, yaw = _targets(60_000, seed=2)
    lib = adesa_kernel.load()
    one, _ = adesa_kernel.solve(lib, steer, yaw, VehicleParams(), 0.3, 1e-12, 100, threads=1)
    three, _ = adesa_kernel.solve(lib, steer, yaw, VehicleParams(), 0.3, 1e-12, 100, threads=3)
    for name in one:
        np.testing.assert_array_equal(one[name], three[name], err_msg=name)
    part, _ = adesa_kernel.solve(lib, steer[777:1777].copy(), yaw[777:1777].copy(), VehicleParams(), 0.3, 1e-12, 100)
    for name in part:
        np.testing.assert_array_equal(part[name], one[name][777:1777], err_msg=name)


def test_shapes_scalars_and_the_auto_backend():
    steer, yaw = _targets(600, seed=4)
    grid = adesa(steer.reshape(20, 30), yaw.reshape(20, 30), backend="compiled")
    assert grid.roll_rad.shape == (20, 30) and grid.iterations.shape == (20, 30)
    broadcast = adesa(np.radians(-10.0), np.linspace(0.6, 1.5, 100), backend="compiled")
    _assert_same(broadcast, adesa(np.radians(-10.0), np.linspace(0.6, 1.5, 100), backend="numpy"))
    one = adesa(-0.2, 1.2, backend="compiled")
    assert isinstance(one.roll_rad, float) and isinstance(one.converged, bool)
    assert one.roll_rad == pytest.approx(adesa(-0.2, 1.2).roll_rad, rel=1e-12)
    # auto: large batches take the kernel, and it gives what numpy gives
    _assert_same(adesa(steer, yaw), adesa(steer, yaw, backend="numpy"))


@pytest.mark.parametrize(("bad_steer", "bad_yaw", "name"), [
    (np.nan, 1.0, "steer_rad"), (0.1, np.inf, "yaw_rate_rad_s"), (1.6, 1.0, "steer_rad"), (0.1, 0.0, "yaw_rate_rad_s")])
def test_one_bad_target_in_a_large_batch_is_refused_by_name(bad_steer, bad_yaw, name):
    steer, yaw = _targets(5_000, seed=5)
    steer[4321], yaw[4321] = bad_steer, bad_yaw
    with pytest.raises(EquilibriumInputError, match=name):
        adesa(steer, yaw, backend="compiled")


def test_bad_backend_and_options_are_refused():
    with pytest.raises(ValueError, match="backend"):
        adesa(np.zeros(3) - 0.1, np.ones(3), backend="gpu")
    with pytest.raises(ValueError, match="max_iter"):
        adesa(np.zeros(3) - 0.1, np.ones(3), max_iter=0)
    with pytest.raises(ValueError, match="tol"):
        adesa(np.zeros(3) - 0.1, np.ones(3), tol=float("nan"))
    with pytest.raises(ValueError, match="threads"):
        adesa(np.zeros(3) - 0.1, np.ones(3), threads=0)


def test_the_kernel_loops_are_vectorised():
    """gcc vectorised the pass loops when the library calls glibc's vector math (libmvec)."""
    if platform.machine() not in ("x86_64", "AMD64"):
        pytest.skip("libmvec's symbol names are x86-64's")
    library = compile_source("adesa_kernel", adesa_kernel.kernel_source(), adesa_kernel.KERNEL_FLAGS)  # the cached build
    symbols = subprocess.run(["nm", "-D", str(library)], capture_output=True, text=True, check=True).stdout
    assert "_ZGV" in symbols, "no vector math calls: the pass loops were not vectorised"


def test_without_a_compiler_auto_falls_back_and_compiled_refuses(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("STTW_CACHE_DIR", str(tmp_path))
    adesa_kernel.load.cache_clear()
    try:
        steer, yaw = _targets(1_000, seed=6)
        _assert_same(adesa(steer, yaw), adesa(steer, yaw, backend="numpy"))
        with pytest.raises(RuntimeError, match="cannot be built"):
            adesa(steer, yaw, backend="compiled")
    finally:
        adesa_kernel.load.cache_clear()


def test_concurrent_threaded_batches_from_several_python_threads():
    """Batches posted at once from several threads take turns on the helpers; each gets its own results."""
    from concurrent.futures import ThreadPoolExecutor

    batches = [_targets(50_000, seed=10 + k) for k in range(4)]
    expected = [adesa(s, y, backend="compiled", threads=1) for s, y in batches]
    with ThreadPoolExecutor(max_workers=4) as callers:
        got = list(callers.map(lambda b: adesa(*b, backend="compiled", threads=2), batches * 2))
    for k, result in enumerate(got):
        _assert_same(result, expected[k % 4], rtol=0.0)


def _child_solves(queue) -> None:  # runs in a forked child
    steer, yaw = _targets(50_000, seed=21)
    result = adesa(steer, yaw, backend="compiled", threads=2)
    queue.put((float(np.nansum(result.roll_rad)), int(result.converged.sum())))


def test_a_forked_child_starts_its_own_helper_threads():
    import multiprocessing

    steer, yaw = _targets(50_000, seed=21)
    parent = adesa(steer, yaw, backend="compiled", threads=2)  # the parent's helpers exist now
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_child_solves, args=(queue,))
    child.start()
    child.join(timeout=120)
    if child.is_alive():
        child.terminate()
        pytest.fail("the forked child hung in the ADESA kernel")
    assert child.exitcode == 0
    roll_sum, converged = queue.get(timeout=5)
    assert roll_sum == pytest.approx(float(np.nansum(parent.roll_rad)), rel=1e-15)
    assert converged == int(parent.converged.sum())
