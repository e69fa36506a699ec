"""The EKF's cost per control period at the default sensor rates.

Run: PYTHONPATH=. MUJOCO_GL=egl python -m pytest benchmarks/bench_ekf.py --benchmark-enable -s
(the figures are also printed at the end of the run by conftest.py).

- cost per period. Target: <= 2 ms (10 % of a core at 50 Hz). One 20 ms period carries 10
  IMU samples (each a gyro and an accelerometer measurement), 2 ATTITUDE samples and 6 encoder
  messages (3 axes at 100 Hz): the frame is a real one from a steady drift through frames,
  replayed period after period with its times shifted, into an EKF warmed up on the same run.
- real-time factor of a frames + EKF steady drift (goal >= 3x): benchmarks/bench_frames.py,
  ``test_realtime_factor[frames + EKF]``, beside the direct and sensor-direct runs of the same
  session. Both figures move with the machine's load: say how loaded it was.
"""

from __future__ import annotations

from dataclasses import replace

from sim_bridge.experiments.scenarios import scenario_config
from sttw_stack.app.run import build_run
from sttw_stack.core.msgs import AttitudeSample, AxisFeedback, ImuSample, SensorFrame

PERIOD_NS = 20_000_000


def _shifted(frame: SensorFrame, dt_ns: int) -> SensorFrame:
    out = []
    for m in frame.messages:
        if isinstance(m, (ImuSample, AttitudeSample)):
            out.append(replace(m, t_ns=m.t_ns + dt_ns, sample_time_ns=m.sample_time_ns + dt_ns))
        elif isinstance(m, AxisFeedback):
            out.append(replace(m, t_ns=m.t_ns + dt_ns))
    return SensorFrame(frame.t_ns + dt_ns, tuple(out))


def test_ekf_update_per_period(benchmark, record_figure) -> None:
    config = scenario_config("steady-drift", io="frames", estimator="ekf", duration_s=1.0, seed=0)
    parts = build_run(config, confirm_arm=lambda: True)
    try:
        for _ in range(30):
            result = parts.loop.step()
    finally:
        parts.close()
    est, frame, applied = parts.estimator, result.frame, result.applied
    kinds = [
        type(m).__name__ for m in frame.messages if isinstance(m, (ImuSample, AttitudeSample, AxisFeedback))
    ]
    assert (kinds.count("ImuSample"), kinds.count("AttitudeSample"), kinds.count("AxisFeedback")) == (
        10,
        2,
        6,
    ), kinds
    counter = iter(range(1, 10**9))

    def setup():
        # the command is re-applied every period too (the EKF's rate noise follows its time)
        dt_ns = next(counter) * PERIOD_NS
        return (_shifted(frame, dt_ns), replace(applied, t_ns=applied.t_ns + dt_ns)), {}

    rejected = est.health["gyro"].rejected
    estimate = benchmark.pedantic(est.update, setup=setup, rounds=300, warmup_rounds=10)
    # the replayed samples are fused, not gated away (the cost measured is the accepted path); the
    # same frame replayed while the model moves on is not a drift, and late in a period the rates'
    # process noise is small, so a rare gyro sample fails the gate (measured: 1 of 3100)
    assert (
        estimate.valid
        and est.health["gyro"].rejected - rejected <= 0.01 * 310 * 10
        and est.health["accel"].accepted > 0
    )
    stats = getattr(benchmark, "stats", None)
    if stats is not None:  # None under --benchmark-disable
        median = stats.stats.median
        print(
            "\nEKF update, one 20 ms period (10 IMU + 2 ATTITUDE + 6 encoders): median "
            f"{median * 1e3:.3f} ms, {median / 0.02 * 100:.1f} % of a core at 50 Hz"
        )
        record_figure("EKF update per 20 ms period, ms (median)", median * 1e3)
        record_figure("EKF share of one core at 50 Hz, %", median / 0.02 * 100)


# The real-time factor of a frames + EKF steady drift: benchmarks/bench_frames.py::test_realtime_factor[frames
# + EKF].
