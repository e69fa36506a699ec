"""``sttw bench stack`` of this tree and another checkout, run alternately: the compute table of both,
and the ratio, in the same minutes.

On a shared machine the per-period CPU times move with the load (every part of a period slows
down together when another process takes the core's caches), so a figure is only comparable to
one taken in the same minutes. This runs the fixed workload (``sttw bench stack --json``: 10 s
of steady drift through frames with the EKF, lock-step) ``--rounds`` times for each tree,
alternating, and prints per part the median over the rounds of each round's p50 and p99, and
the median of the per-round p50 ratios (this tree / the other). Run from the repository:

    MUJOCO_GL=egl python benchmarks/stack_ab.py --tree /tmp/base --rounds 4
    MUJOCO_GL=egl python benchmarks/stack_ab.py --tree /tmp/base --rounds 3 --config steady-drift-100hz

``--tree``: another checkout, e.g. ``git worktree add /tmp/base main`` (or ``git archive main |
tar -x -C /tmp/base``); each run imports its own tree (``cwd`` and ``PYTHONPATH``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PARTS = ("drivers", "estimator", "controller", "failsafe", "telemetry", "gc", "total")


def bench(tree: Path, config: str) -> dict:
    """One ``sttw bench stack --json`` of ``tree`` (its summary's JSON object)."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(tree))
    code = "import sys\nfrom sttw_stack.app.cli import main\nsys.exit(main(sys.argv[1:]))"
    # cwd: `python -c` puts the working directory first on the path, before PYTHONPATH
    out = subprocess.run(
        [sys.executable, "-c", code, "bench", "stack", "--config", config, "--json"],
        env=env,
        cwd=tree,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    return json.loads(out.stdout)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", type=Path, required=True, help="the other checkout")
    parser.add_argument("--config", default="steady-drift", help="the workload (default steady-drift)")
    parser.add_argument("--rounds", type=int, default=4, help="runs of each tree (default 4)")
    args = parser.parse_args(argv)
    runs: dict[str, list[dict]] = {"this": [], "other": []}
    for i in range(args.rounds):
        for name, tree in (
            (("other", args.tree), ("this", REPO)) if i % 2 == 0 else (("this", REPO), ("other", args.tree))
        ):
            s = bench(tree, args.config)
            runs[name].append(s["compute"])
            load = os.getloadavg()[0]
            print(
                f"round {i + 1} {name:5s}: total p50 {s['compute']['total']['p50_ms']:.2f} ms, "
                f"p99 {s['compute']['total']['p99_ms']:.2f} ms (load {load:.1f})",
                flush=True,
            )
    period = runs["this"][0]["period_ms"]
    print(
        f"\n{args.config}, {period:g} ms period, {args.rounds} rounds each; "
        "p50 / p99 (ms), medians over the rounds"
    )
    print(f"{'part':12s} {'other':>14s} {'this':>14s}   p50 ratio")
    for part in PARTS:
        cells = []
        for name in ("other", "this"):
            p50 = statistics.median(c[part]["p50_ms"] for c in runs[name])
            p99 = statistics.median(c[part]["p99_ms"] for c in runs[name])
            cells.append(f"{p50:.2f} / {p99:.2f}")
        ratios = [
            t[part]["p50_ms"] / o[part]["p50_ms"]
            for t, o in zip(runs["this"], runs["other"])
            if o[part]["p50_ms"] > 0
        ]
        ratio = f"{statistics.median(ratios):.2f}" if ratios else "-"
        print(f"{part:12s} {cells[0]:>14s} {cells[1]:>14s}   {ratio}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
