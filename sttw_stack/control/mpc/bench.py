"""Closed-loop MPC timing on the nominal model (``benchmarks/bench_mpc.py``, ``benchmarks/mpc_ab.py``).

The plant is the drift model itself, integrated by RK4 at ``plant_dt_s`` with each command
held for one control period, starting from a perturbed steady drift. Solve times are the
wall time of each solver call (2 shared cores here: read the median and p99, never one
sample).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from sttw_stack.control.mpc.controller import DriftMPC, MPCConfig
from sttw_stack.control.mpc.reference import ReferenceGenerator, Schedule, steady
from sttw_stack.core.params import VehicleParams
from sttw_stack.model.discrete import rk4_function
from sttw_stack.model.drift import param_vector

#: Default initial perturbation of [delta, phi, phidot, psidot, omega_f] from the equilibrium.
DEFAULT_PERTURBATION = (0.0, 0.05, 0.0, 0.1, 1.0)


@dataclass(frozen=True)
class TimingReport:
    """Closed-loop timing of one solver configuration (times in seconds)."""

    solver: str
    jit: bool
    steps: int
    build_s: float
    solve_p50_s: float
    solve_p99_s: float
    solve_max_s: float
    iterations_mean: float
    iterations_max: int
    fallback_steps: int
    late_steps: int
    final_error: tuple[float, ...]  # |x - x_ss| at the end, per state component

    def as_dict(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        """One human-readable summary line."""
        return (
            f"{self.solver:11s} jit={int(self.jit)}  p50 {self.solve_p50_s * 1e3:6.2f} ms  "
            f"p99 {self.solve_p99_s * 1e3:6.2f} ms  max {self.solve_max_s * 1e3:6.2f} ms  iter "
            f"{self.iterations_mean:4.1f} (max {self.iterations_max})  fallback "
            f"{self.fallback_steps}/{self.steps}  late {self.late_steps}  build {self.build_s:.1f} s  final "
            f"|roll err| {self.final_error[1]:.1e} rad"
        )


def closed_loop_timing(
    config: MPCConfig | None = None,
    *,
    params: VehicleParams | None = None,
    schedule: Schedule | None = None,
    seconds: float = 4.0,
    perturbation: tuple[float, ...] = DEFAULT_PERTURBATION,
    plant_dt_s: float = 0.005,
    plant_mu: float | None = None,
    mpc: DriftMPC | None = None,
) -> TimingReport:
    """Run the MPC in closed loop on the nominal model and report its solve times.

    ``schedule`` defaults to the steady drift at counter-steer 15 deg, yaw rate 1.5 rad/s;
    ``plant_mu`` lets the plant's friction differ from the MPC's (model mismatch).
    Pass a built ``mpc`` to reuse it (its config wins over ``config``).
    """
    params = params or VehicleParams()
    t0 = time.perf_counter()
    if mpc is None:
        mpc = DriftMPC(params, config or MPCConfig())
    build_s = time.perf_counter() - t0
    cfg = mpc.config
    mpc.reset()
    schedule = schedule or steady(math.radians(-15.0), 1.5)
    generator = ReferenceGenerator(schedule, cfg.horizon, cfg.dt_s, params)
    F = rk4_function(plant_dt_s)
    p = param_vector(params, plant_mu)
    substeps = max(1, round(cfg.dt_s / plant_dt_s))
    x = generator.reference(0.0).x_target + np.asarray(perturbation, dtype=float)
    times, iters, fallback, late = [], [], 0, 0
    steps = round(seconds / cfg.dt_s)
    for k in range(steps):
        result = mpc.step(x, generator.reference(k * cfg.dt_s))
        times.append(result.solve_time_s)
        iters.append(result.iterations)
        fallback += result.fallback
        late += result.late
        for _ in range(substeps):
            x = np.asarray(F(x, result.u, p)).ravel()
    err = np.abs(x - generator.reference(steps * cfg.dt_s).x_ref[0])
    t = np.array(times)
    return TimingReport(
        solver=cfg.solver,
        jit=cfg.jit,
        steps=steps,
        build_s=build_s,
        solve_p50_s=float(np.median(t)),
        solve_p99_s=float(np.percentile(t, 99)),
        solve_max_s=float(t.max()),
        iterations_mean=float(np.mean(iters)),
        iterations_max=int(np.max(iters)),
        fallback_steps=int(fallback),
        late_steps=int(late),
        final_error=tuple(float(e) for e in err),
    )


def compare_solvers(
    solvers=("rti", "rti-riccati", "fatrop", "ipopt"), seconds: float = 4.0, **kwargs
) -> list[TimingReport]:
    """:func:`closed_loop_timing` for each solver with the default configuration otherwise."""
    base = kwargs.pop("config", None) or MPCConfig()
    return [closed_loop_timing(replace(base, solver=s), seconds=seconds, **kwargs) for s in solvers]


if __name__ == "__main__":  # python -m sttw_stack.control.mpc.bench [SOLVER ...]
    import sys

    for report in compare_solvers(*(tuple(sys.argv[1:]),) if len(sys.argv) > 1 else ()):
        print(report.line())
