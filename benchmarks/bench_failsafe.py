"""The failsafe ladder's cost per control period (sttw_stack.loop.failsafe).

Run: PYTHONPATH=. MUJOCO_GL=egl python -m pytest benchmarks/bench_failsafe.py --benchmark-enable -s

One period as the frames back-end delivers it at 50 Hz (10 HIGHRES_IMU, 2 ATTITUDE, 3 axes x 2
encoder estimates, 3 heartbeats' SourceHealth), a usable estimate and the previous solve's
statistics, through FailsafeLadder.observe (every watchdog and the ladder's decision).
Goal: <= 0.1 ms, a small part of the 20 ms period next to the ~15 ms MPC solve.
"""

from __future__ import annotations

from sttw_stack.core.msgs import (
    AttitudeSample,
    AxisFeedback,
    ImuSample,
    SensorFrame,
    SolverStats,
    SourceHealth,
    StateEstimate,
)
from sttw_stack.loop.failsafe import FailsafeConfig, FailsafeLadder

PERIOD_NS = 20_000_000


def _frame(k: int) -> SensorFrame:
    t = k * PERIOD_NS
    msgs = [
        ImuSample(t + i * 2_000_000, t, 1, 0.01 * i + 1e-6 * k, 0.0, 1.5, 0.1, 3.0, -9.8) for i in range(10)
    ]
    msgs += [AttitudeSample(t + i * 10_000_000, t, 1, 0.37, 0.0, 0.1 * k, 0.0, 0.0, 1.5) for i in range(2)]
    for axis in ("steer", "rear", "front"):
        msgs += [AxisFeedback(t + i * 10_000_000, axis, -0.26, 0.0, 8, 0) for i in range(2)]
        msgs.append(SourceHealth(t, f"axis/{axis}", True, 8, 0, "CLOSED_LOOP_CONTROL"))
    return SensorFrame(t + PERIOD_NS - 1, tuple(msgs))


def test_ladder_observe_one_period(benchmark, record_median):
    ladder = FailsafeLadder(FailsafeConfig(), PERIOD_NS / 1e9)
    frames = [_frame(k) for k in range(1, 201)]
    state = {"k": 0}

    def one_period():
        k = state["k"] % len(frames)
        frame = frames[k]
        t = frame.t_ns + (state["k"] // len(frames)) * len(frames) * PERIOD_NS
        stats = SolverStats(t, 0.015, 1, "ok", True, False, "mpc", "rti")
        ladder.observe(
            t, t - PERIOD_NS + 1, frame, StateEstimate(t, -0.26, 0.37, 0.0, 1.5, -18.0), None, stats
        )
        state["k"] += 1

    benchmark(one_period)
    record_median("failsafe ladder observe (one 20 ms period)", benchmark, 1)
