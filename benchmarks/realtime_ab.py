"""Before/after realtime factors of two source trees, interleaved in the same minutes.

The machine is shared, so a factor measured at 06:10 and one at 07:00 are not comparable: this
runs the same 5 s steady drift through each tree in turn (A B A B ...; the order alternates
every round), each run in its own process with ``PYTHONPATH`` set to its tree, and prints per
tree and configuration the median ``realtime_factor`` of the run summary, the frames / direct
ratio (which the load moves less than the factors) and the load average before and after.

Run (from the repository; the "before" tree can be a git revision, extracted with git archive):

    PYTHONPATH=. MUJOCO_GL=egl python benchmarks/realtime_ab.py --base-rev main --rounds 5

or two trees: ``python benchmarks/realtime_ab.py --base /path/to/old --new /path/to/new``.
A child prints one JSON line: its realtime factor (the child is this file with ``--child``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: (label, [io] backend, [estimator] name)
CONFIGS = (("direct", "sim", "sensors"), ("frames", "frames", "sensors"), ("frames + EKF", "frames", "ekf"))


def _child(io: str, estimator: str, seconds: float) -> None:
    from dataclasses import replace

    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import run
    from sttw_stack.loop.control_loop import ControlLoop

    loop_run, cpu = ControlLoop.run, {}

    def timed_run(self, *args, **kwargs):  # the loop's CPU time: the wall time's share the load does not add
        t0 = time.process_time()
        try:
            return loop_run(self, *args, **kwargs)
        finally:
            cpu["s"] = time.process_time() - t0

    ControlLoop.run = timed_run
    config = scenario_config("steady-drift", duration_s=seconds)
    config = config.replace(
        io=replace(config.io, name=io), estimator=replace(config.estimator, name=estimator)
    )
    outcome = run(config, confirm_arm=lambda: True)
    if not outcome.summary["survived"]:
        raise SystemExit(f"the run did not survive: {outcome.summary['stop_reason']}")
    print(
        json.dumps(
            {
                "realtime_factor": outcome.summary["realtime_factor"],
                "cpu_factor": outcome.summary["duration_s"] / cpu["s"],
            }
        )
    )


def _one(tree: Path, io: str, estimator: str, seconds: float) -> tuple[float, float]:
    env = dict(os.environ, PYTHONPATH=str(tree), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", io, estimator, str(seconds)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=str(tree),
    )
    if out.returncode != 0:
        raise SystemExit(f"{tree} {io}/{estimator}: exit {out.returncode}: {out.stderr.strip()[-500:]}")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return float(result["realtime_factor"]), float(result["cpu_factor"])


def _extract(rev: str, into: Path) -> Path:
    """``git archive rev`` of this repository, unpacked into ``into``."""
    repo = Path(__file__).resolve().parents[1]
    archive = subprocess.run(["git", "-C", str(repo), "archive", rev], capture_output=True)
    if archive.returncode != 0:
        print(
            f"realtime_ab.py: --base-rev {rev!r}: not a revision of {repo} "
            f"({archive.stderr.decode(errors='replace').strip()})",
            file=sys.stderr,
        )
        raise SystemExit(2)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--base", type=Path, help="the 'before' source tree")
    group.add_argument(
        "--base-rev", help="the 'before' git revision of this repository (extracted to a temp dir)"
    )
    parser.add_argument(
        "--new",
        type=Path,
        default=Path(__file__).resolve().parents[1],
        help="the 'after' source tree (default: this file's repository)",
    )
    parser.add_argument("--rounds", type=int, default=5, help="runs per tree and configuration (default 5)")
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run (default 5)")
    args = parser.parse_args(argv)
    if args.rounds < 1 or not args.seconds > 0:
        parser.error("--rounds must be >= 1 and --seconds > 0")
    with tempfile.TemporaryDirectory(prefix="sttw-ab-") as tmp:
        base = args.base.resolve() if args.base else _extract(args.base_rev, Path(tmp))
        trees = {"before": base, "after": args.new.resolve()}
        load_start = os.getloadavg()
        factors: dict[tuple[str, str, str], list[float]] = {}
        for k in range(args.rounds):
            order = list(trees) if k % 2 == 0 else list(reversed(trees))
            for label, io, estimator in CONFIGS:
                for name in order:
                    wall, cpu = _one(trees[name], io, estimator, args.seconds)
                    factors.setdefault(("wall", name, label), []).append(wall)
                    factors.setdefault(("cpu", name, label), []).append(cpu)
                    print(
                        f"round {k + 1} {name:6s} {label:13s} realtime {wall:6.3f}x  (CPU {cpu:6.3f}x)",
                        flush=True,
                    )
        load_end = os.getloadavg()
    print(
        "\nload average (1/5/15 min) at the start "
        f"{load_start[0]:.1f}/{load_start[1]:.1f}/{load_start[2]:.1f}, at the end "
        f"{load_end[0]:.1f}/{load_end[1]:.1f}/{load_end[2]:.1f}; medians of {args.rounds} runs"
    )
    medians = {key: statistics.median(v) for key, v in factors.items()}
    for kind, what in (
        ("wall", "realtime factor (the summary's: simulated time / the loop's wall time)"),
        ("cpu", "CPU factor (simulated time / the loop's process CPU time: less moved by the load)"),
    ):
        print(f"\n{what}")
        print(
            f"{'':8s}"
            + "".join(f"{label:>14s}" for label, _, _ in CONFIGS)
            + f"{'frames/direct':>15s}{'EKF/direct':>12s}"
        )
        for name in trees:
            row = [medians[(kind, name, label)] for label, _, _ in CONFIGS]
            print(
                f"{name:8s}"
                + "".join(f"{v:13.2f}x" for v in row)
                + f"{row[1] / row[0]:15.3f}{row[2] / row[0]:12.3f}"
            )
        print(
            "after / before: "
            + ", ".join(
                f"{label} {medians[(kind, 'after', label)] / medians[(kind, 'before', label)]:.3f}"
                for label, _, _ in CONFIGS
            )
        )
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(sys.argv[2], sys.argv[3], float(sys.argv[4]))
    else:
        raise SystemExit(main())
