"""Two MPC solvers alternated in one run: the bench's closed loop (nominal model, the kick, 200
steps; :func:`sttw_stack.control.mpc.bench.closed_loop_timing`) ``ROUNDS`` times each, then the
medians of p50 / p99 and their ratios per round (the machine's speed drifts: compare within a
round). Run: ``python benchmarks/mpc_ab.py [ROUNDS] [SOLVER_A SOLVER_B]`` (default 5 rounds,
rti against rti-riccati; docs/mpc.md, "A structure-exploiting RTI").
"""

from __future__ import annotations

import sys

import numpy as np

from sttw_stack.control import DriftMPC, MPCConfig
from sttw_stack.control.mpc.bench import closed_loop_timing
from sttw_stack.core.params import VehicleParams


def main(argv: list[str]) -> None:
    rounds = int(argv[0]) if argv else 5
    a, b = argv[1:3] if len(argv) >= 3 else ("rti", "rti-riccati")
    mpcs = {s: DriftMPC(VehicleParams(), MPCConfig(solver=s)) for s in (a, b)}
    reports = {s: [] for s in mpcs}
    for _ in range(rounds):
        for s, mpc in mpcs.items():
            reports[s].append(closed_loop_timing(mpc=mpc, seconds=4.0))
            print(reports[s][-1].line(), flush=True)
    for s in mpcs:
        p50 = np.median([r.solve_p50_s for r in reports[s]]) * 1e3
        p99 = np.median([r.solve_p99_s for r in reports[s]]) * 1e3
        print(f"{s:12s} median over {rounds} rounds: p50 {p50:.3f} ms  p99 {p99:.3f} ms")
    for name in ("solve_p50_s", "solve_p99_s"):
        ratios = [getattr(x, name) / getattr(y, name) for x, y in zip(reports[a], reports[b])]
        print(
            f"{name[6:9]} ratio {a} / {b} per round: {np.round(ratios, 1)} (median {np.median(ratios):.1f})"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
