"""``sttw tune`` on Ray against the same trials run one by one in this process.

Run: PYTHONPATH=. MUJOCO_GL=egl python -m pytest benchmarks/bench_tune.py -s

The sweep of the test (tests/sttw_stack/test_tune.py): 8 settings (the EKF with 8 yaw
acceleration noise densities) x 2 logs (steady-drift, 2 s each, direct simulator), cost
``yaw_rate_estimate_rms``. Measured: wall time of ``run_on_ray`` with 2 workers (a local
instance: starting it, ~5-8 s here, is inside the figure, as a user waits for it too), of
``run_serial`` in this process (the MPC and EKF already loaded: the serial run's best case),
the start and shutdown of the local instance alone, and the ratios. The ranking of both must be the same (a
trial is deterministic).

Measured here: see docs/results.md (a shared 2-core machine: the other helpers' load
decides how much a second worker gains).
"""

from __future__ import annotations

import time

import pytest

from sttw_stack.app.cli import main

NOISE = (0.3, 1, 3, 10, 30, 100, 300, 1000)


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    from sttw_stack.app import tune

    folder = tmp_path_factory.mktemp("bench-tune")
    logs = []
    for seed in (0, 1):
        path = folder / f"seed{seed}.mcap"
        assert (
            main(
                [
                    "sim",
                    "--scenario",
                    "steady-drift",
                    "--duration",
                    "2",
                    "--seed",
                    str(seed),
                    "--log",
                    str(path),
                    "--json",
                ]
            )
            == 0
        )
        logs.append(str(path))
    settings = tune.build_settings(
        ["estimator.name=ekf", "estimator.yaw_accel_noise_rad_s2_sqrt_hz=" + ",".join(map(str, NOISE))]
    )
    return tune.make_trials(settings, tune.targets_from(logs))


def test_ray_sweep_against_serial(trials, record_figure) -> None:
    from sttw_stack.app import tune

    tune.run_trial(trials[0])  # warm this process: the compiled MPC and EKF loaded once
    start = time.perf_counter()
    serial = tune.run_serial(trials)
    serial_s = time.perf_counter() - start
    start = time.perf_counter()
    on_ray = tune.run_on_ray(trials, workers=2)
    ray_s = time.perf_counter() - start
    start = time.perf_counter()
    tune.run_on_ray([], workers=2)  # the local instance alone: started and shut down, no trial
    ray_start_s = time.perf_counter() - start
    assert not any(r["error"] for r in serial + on_ray)
    cost = "yaw_rate_estimate_rms"
    assert [r.setting_index for r in tune.rank(serial, cost)] == [
        r.setting_index for r in tune.rank(on_ray, cost)
    ]
    record_figure("tune 8x2 trials, serial in-process wall s", serial_s)
    record_figure("tune 8x2 trials, Ray 2 workers wall s (start included)", ray_s)
    record_figure("tune Ray local instance start + shutdown s", ray_start_s)
    record_figure("tune serial / Ray wall-time ratio", serial_s / ray_s)
    record_figure("tune serial / (Ray - its start) wall-time ratio", serial_s / (ray_s - ray_start_s))
