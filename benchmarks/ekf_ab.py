"""The EKF's period, this tree against another checkout's, in one process, interleaved period by period.

A replayed-period benchmark (benchmarks/bench_ekf.py) moves with the machine's load by more
than the change being measured; two filters in one process, each fed the same period in turn,
see the same load. The other tree's ``estimators`` package is copied into a temporary folder as
``estimators_other`` (its imports rewritten), both filters are built with this tree's options
and warmed up on the same 30 periods of a steady drift through frames, then each replayed
period (bench_ekf's: the last frame, its times shifted) goes to both, in alternating order.
Prints the median period of each, the ratio, the share of this tree's period spent in the
compiled calls, and the largest difference between the two filters' estimates (0: the same
bits). Run from the repository:

    MUJOCO_GL=egl python benchmarks/ekf_ab.py --tree /tmp/base --periods 1500
"""

from __future__ import annotations

import argparse
import re
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_ekf import PERIOD_NS, _shifted  # noqa: E402


def other_filter_class(tree: Path, folder: Path) -> type:
    """``tree``'s EkfEstimator, imported as ``estimators_other.ekf.filter``."""
    target = folder / "estimators_other"
    shutil.copytree(tree / "estimators", target)
    for path in target.rglob("*.py"):
        text = path.read_text()
        text = re.sub(r"\bestimators\.", "estimators_other.", text)
        text = re.sub(r"\bfrom estimators import\b", "from estimators_other import", text)
        path.write_text(text)
    sys.path.insert(0, str(folder))
    from estimators_other.ekf.filter import EkfEstimator

    return EkfEstimator


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", type=Path, required=True, help="the other checkout")
    parser.add_argument("--periods", type=int, default=1500, help="replayed periods (default 1500)")
    args = parser.parse_args(argv)

    from estimators.ekf.filter import EkfEstimator
    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import build_run

    config = scenario_config("steady-drift", io="frames", estimator="ekf", duration_s=1.0, seed=0)
    parts = build_run(config, confirm_arm=lambda: True)
    est, frames = parts.estimator, []
    try:
        for _ in range(30):
            result = parts.loop.step()
            frames.append((result.frame, result.applied))
    finally:
        parts.close()

    with tempfile.TemporaryDirectory() as tmp:
        Other = other_filter_class(args.tree.resolve(), Path(tmp))

        def warmed(cls: type):
            f = cls(est.params, est.options, imu_mount_m=est.imu_mount_m)
            previous = None
            for frame, applied in frames:
                f.update(frame, previous)
                previous = applied
            return f

        this, other = warmed(EkfEstimator), warmed(Other)
        frame, applied = frames[-1]
        times: dict[str, list[int]] = {"this": [], "other": []}
        diff = 0.0
        for i in range(1, args.periods + 1):
            f, a = _shifted(frame, i * PERIOD_NS), replace(applied, t_ns=applied.t_ns + i * PERIOD_NS)
            order = (("this", this), ("other", other)) if i % 2 else (("other", other), ("this", this))
            out = {}
            for name, filt in order:
                t0 = time.thread_time_ns()
                out[name] = filt.update(f, a)
                times[name].append(time.thread_time_ns() - t0)
            a_est, b_est = out["this"], out["other"]
            diff = max(
                diff,
                float(np.max(np.abs(np.subtract(a_est.covariance, b_est.covariance)))),
                float(np.max(np.abs(np.subtract(a_est.x, b_est.x)))),
            )
        # the compiled calls' share of this tree's period (their evaluations timed apart)
        compiled = [0]

        def timed(fn):
            def call():
                t0 = time.thread_time_ns()
                fn()
                compiled[0] += time.thread_time_ns() - t0

            return call

        this._model._eval = timed(this._model._eval)
        for update in {
            id(u): u
            for u in [*this._updates.values(), this._pair.update, *(s.update for s in this.sources)]
            if u is not None
        }.values():
            update._eval = timed(update._eval)
        spent = 0
        n = min(args.periods, 500)
        for i in range(args.periods + 1, args.periods + n + 1):
            f, a = _shifted(frame, i * PERIOD_NS), replace(applied, t_ns=applied.t_ns + i * PERIOD_NS)
            t0 = time.thread_time_ns()
            this.update(f, a)
            spent += time.thread_time_ns() - t0
    m_this, m_other = statistics.median(times["this"]), statistics.median(times["other"])
    print(
        f"EKF period (10 IMU + 2 ATTITUDE + 6 encoders), median of {args.periods}: "
        f"this {m_this / 1e3:.1f} us, other {m_other / 1e3:.1f} us, ratio {m_this / m_other:.3f}; "
        f"this tree's compiled calls {100 * compiled[0] / spent:.0f} % of its period; "
        f"largest difference of the estimates {diff:.3g}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
