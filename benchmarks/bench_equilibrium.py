"""Equilibrium solver speed, side by side in one run (pytest-benchmark).

Run: ``pytest benchmarks/bench_equilibrium.py --benchmark-enable``. NDESA and ADESA are
measured one scalar solve at a time, and ADESA batched over 100 000 targets three ways:
the default (compiled kernel, every core), the kernel on one thread, and numpy. Each
batched benchmark's time divided by ``extra_info['points']`` is its time per point; at the
end of the run the terminal summary prints the medians per point and the ratio of NDESA's
scalar solve to each (benchmarks/conftest.py). ``sttw equilibrium compare`` measures the
same figures without pytest.
"""

import numpy as np
import pytest

from sttw_stack.equilibrium import adesa, adesa_kernel, ndesa

BATCH = 100_000


@pytest.fixture(scope="module")
def batch():
    """The paper's comparison range: counter-steer 5-15 deg, yaw rates 0.6-1.5 rad/s."""
    rng = np.random.default_rng(0)
    yaw = rng.uniform(0.6, 1.5, BATCH)
    return -np.radians(rng.uniform(5.0, 15.0, BATCH)), yaw


def _record(benchmark, name: str, points: int, record_median) -> None:
    benchmark.extra_info["points"] = points
    record_median(name, benchmark, points)


def test_ndesa_scalar(benchmark, record_median):
    ndesa(-0.2618, 1.5)  # build before timing
    eq = benchmark(ndesa, -0.2618, 1.5)
    assert eq.converged
    _record(benchmark, "ndesa_scalar", 1, record_median)


def test_adesa_scalar(benchmark, record_median):
    eq = benchmark(adesa, -0.2618, 1.5)
    assert eq.converged
    _record(benchmark, "adesa_scalar", 1, record_median)


def test_adesa_batched(benchmark, batch, record_median):
    adesa(*batch)  # compile or load the kernel before timing
    eq = benchmark(adesa, *batch)
    assert eq.converged.all()
    _record(benchmark, "adesa_batched", BATCH, record_median)


def test_adesa_batched_one_thread(benchmark, batch, record_median, monkeypatch):
    monkeypatch.setattr(adesa_kernel, "THREADS", 1)
    eq = benchmark(adesa, *batch)
    assert eq.converged.all()
    _record(benchmark, "adesa_batched_one_thread", BATCH, record_median)


def test_adesa_batched_numpy(benchmark, batch, record_median):
    eq = benchmark(adesa, *batch, backend="numpy")
    assert eq.converged.all()
    _record(benchmark, "adesa_batched_numpy", BATCH, record_median)


def test_ndesa_batched(benchmark, batch, record_median):
    steer, yaw = batch[0][:2000], batch[1][:2000]
    eq = benchmark(ndesa, steer, yaw)
    assert eq.converged.all()
    _record(benchmark, "ndesa_batched", steer.size, record_median)
