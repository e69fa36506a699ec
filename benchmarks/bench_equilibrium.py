"""Equilibrium solver speed (pytest-benchmark; run: pytest benchmarks/bench_equilibrium.py --benchmark-enable).

NDESA and ADESA are measured in the same run, one scalar solve at a time, and ADESA
batched over 100 000 targets (divide its time by ``extra_info['points']`` for the time
per point). ``sttw equilibrium compare`` prints the same figures and their ratios.
"""

import numpy as np
import pytest

from sttw_stack.equilibrium import adesa, ndesa

BATCH = 100_000


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    yaw = rng.uniform(0.6, 1.5, BATCH)
    return -np.radians(rng.uniform(5.0, 15.0, BATCH)), yaw


def test_ndesa_scalar(benchmark):
    ndesa(-0.2618, 1.5)
    eq = benchmark(ndesa, -0.2618, 1.5)
    assert eq.converged


def test_adesa_scalar(benchmark):
    eq = benchmark(adesa, -0.2618, 1.5)
    assert eq.converged


def test_adesa_batched(benchmark, batch):
    benchmark.extra_info["points"] = BATCH
    eq = benchmark(adesa, *batch)
    assert eq.converged.all()


def test_ndesa_batched(benchmark, batch):
    steer, yaw = batch[0][:2000], batch[1][:2000]
    benchmark.extra_info["points"] = steer.size
    eq = benchmark(ndesa, steer, yaw)
    assert eq.converged.all()
