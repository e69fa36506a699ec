"""Does a run's memory grow with its length? The stack's RSS over a long in-process run.

Runs a shipped scenario in this process (default: steady-drift through the virtual bike's
frames with the EKF, lock-step, so the figure does not depend on the machine's load) and
reads this process's resident memory (``/proc/self/status`` VmRSS) every simulated second.
Prints RSS at ``--after`` seconds and at the end and the growth between them; the same
source tree's figure against another's is a matter of ``PYTHONPATH`` (the script imports
whatever ``sttw_stack`` is first on the path):

    MUJOCO_GL=egl PYTHONPATH=. python benchmarks/memory_growth.py --duration 120 --after 20
    MUJOCO_GL=egl PYTHONPATH=/path/to/old/tree python benchmarks/memory_growth.py --duration 120

The wall-clock figure (two processes, real time) is ``benchmarks/wallclock_pair.py``'s.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="steady-drift")
    parser.add_argument("--io", default="frames")
    parser.add_argument("--estimator", default="ekf")
    parser.add_argument("--duration", type=float, default=120.0, help="simulated seconds (default 120)")
    parser.add_argument(
        "--after", type=float, default=20.0, help="growth is measured from here (s, default 20)"
    )
    args = parser.parse_args(argv)

    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import run

    config = scenario_config(args.scenario, duration_s=args.duration, io=args.io, estimator=args.estimator)
    samples: dict[int, float] = {}
    per_second = int(round(1.0 / config.controller_mpc.dt_s))

    def progress(step: int, total: int) -> None:
        if step % per_second == 0:
            samples[step // per_second] = rss_mb()
            if step // per_second % 10 == 0:
                print(
                    f"  {step // per_second:4d} s: RSS {samples[step // per_second]:.1f} MB", file=sys.stderr
                )

    outcome = run(config, progress=progress, confirm_arm=lambda: True)
    after = samples.get(int(args.after))
    end = samples[max(samples)]
    print(
        json.dumps(
            {
                "survived": outcome.summary["survived"],
                "duration_s": outcome.summary["duration_s"],
                "rss_mb_after": after,
                "rss_mb_end": end,
                "rss_growth_pct": 100.0 * (end / after - 1.0) if after else None,
                "rss_mb_per_min": (end - after) / (max(samples) - args.after) * 60.0 if after else None,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
