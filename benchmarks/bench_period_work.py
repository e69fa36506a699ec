"""The MPC controller's per-period work (docs/mpc.md, "Per-period work"): the full solves against the warm
ones.

A steady drift (the steady-drift scenario's controller: its model, MPC configuration and target
integrator) in closed loop on the nominal model, with the friction handed to the controller
changing a little every period as the EKF's does (a seeded random walk, 2.5e-4 per period;
measured on frames + EKF: median 2.0e-4, p99 7.8e-4). Two controllers run side by side, their
steps interleaved (the order alternating every period) so the machine's drifting speed hits both
alike:

- old: ``WARM_DARE`` and ``CONTINUATION`` False (sttw_stack.control.mpc.controller / .reference): every
  DARE by the full doubling solve on the virtual machine's Jacobians, every held target by NDESA
  from ADESA, bit for bit as before;
- new: the defaults: the DARE warm-started by Newton-Kleinman in one compiled call
  (:class:`~sttw_stack.model.discrete.WarmDare`), the held target's equilibrium continued from
  the last one (:class:`~sttw_stack.equilibrium.numerical.NdesaContinuation`).

The switches are module constants read per call, so each controller's steps run with its own
setting (set just before the step).

Printed per variant, median and p99 over the periods: (a) the terminal weight
(``DriftMPC.terminal_weight``: the DARE when it misses), (b) the references
(``ReferenceGenerator.reference``: NDESA when it misses), (c) the whole ``MPCController.step``;
the old/new ratios; the warm and full DAREs and the continued and NDESA references; the largest
difference of the two loops' Qf (relative) and references, and of their commands.

Run: ``PYTHONPATH=. python benchmarks/bench_period_work.py [--periods 500]`` or
``pytest benchmarks/bench_period_work.py --benchmark-enable -s``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

#: The EKF's friction change per period the benchmark imitates (std of the random walk).
MU_STEP_STD = 2.5e-4
OLD, NEW = "old (full)", "new (warm)"
PARTS = ("terminal weight", "references", "MPCController.step")


def _timed(record: list[float], fn):
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            record.append(time.perf_counter() - t0)

    return wrapper


def measure(periods: int = 500, seed: int = 0) -> dict:
    """Run both controllers for ``periods`` periods; {variant: {part: seconds per period (array)}, ...}."""
    from dataclasses import replace

    import sttw_stack.control.mpc.controller as mpc_module
    import sttw_stack.control.mpc.reference as reference_module
    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.control.loop_controller import MPCController
    from sttw_stack.control.mpc.controller import DriftMPC
    from sttw_stack.control.mpc.reference import ReferenceGenerator
    from sttw_stack.core.msgs import StateEstimate
    from sttw_stack.model.discrete import rk4_function
    from sttw_stack.model.drift import param_vector

    config = scenario_config("steady-drift")
    params = config.model_params
    mpc_config = replace(config.controller_mpc, deadline_s=math.inf)
    schedule = config.targets.schedule()
    integral = config.controller.target_integral_time_s or None
    warm = {OLD: False, NEW: True}

    def switch(name: str) -> None:
        mpc_module.WARM_DARE = reference_module.CONTINUATION = warm[name]

    loops = {}
    for name in (OLD, NEW):
        switch(name)
        references = ReferenceGenerator(schedule, mpc_config.horizon, mpc_config.dt_s, params)
        mpc = DriftMPC(params, mpc_config)
        controller = MPCController(
            mpc, references, mu=params.friction_coefficient, target_integral_time_s=integral
        )
        times = {part: [] for part in PARTS}
        qf: list[np.ndarray] = []
        refs: list[np.ndarray] = []

        def terminal_weight(reference, mu, _fn=mpc.terminal_weight, _qf=qf):
            out = _fn(reference, mu)
            _qf.append(out)
            return out

        def reference_of(t_s, mu=None, _fn=references.reference, _refs=refs):
            out = _fn(t_s, mu)
            _refs.append(np.concatenate([out.x_target, out.u_target]))
            return out

        mpc.terminal_weight = _timed(times["terminal weight"], terminal_weight)
        references.reference = _timed(times["references"], reference_of)
        x0 = references.reference(0.0).x_target + np.array([0.01, 0.02, 0.0, 0.05, 0.3])
        times["references"].clear()
        refs.clear()
        loops[name] = dict(controller=controller, times=times, x=x0, u=[], qf=qf, refs=refs)
    dt_ns = round(mpc_config.dt_s * 1e9)
    F, substeps = rk4_function(0.005), max(1, round(mpc_config.dt_s / 0.005))
    rng = np.random.default_rng(seed)
    mu = params.friction_coefficient
    for k in range(periods):
        mu += rng.normal(0.0, MU_STEP_STD)
        order = (OLD, NEW) if k % 2 == 0 else (NEW, OLD)
        for name in order:
            switch(name)
            loop = loops[name]
            controller = loop["controller"]
            controller.set_mu(mu)
            estimate = StateEstimate.from_x(k * dt_ns, loop["x"])
            t0 = time.perf_counter()
            out = controller.step(estimate, k * dt_ns)
            loop["times"]["MPCController.step"].append(time.perf_counter() - t0)
            u = np.array([out.command.steer_rate_rad_s, out.command.rear_wheel_rad_s])
            loop["u"].append(u)
            p, x = param_vector(params, mu), loop["x"]
            for _ in range(substeps):
                x = np.asarray(F(x, u, p)).ravel()
            loop["x"] = x
    switch(NEW)
    result = {name: {part: np.array(v) for part, v in loop["times"].items()} for name, loop in loops.items()}
    result["solves"] = {
        name: (
            loop["controller"].mpc.dare_solves,
            loop["controller"].mpc._dare.warm,
            loop["controller"].references.solves,
            loop["controller"].references.continued,
        )
        for name, loop in loops.items()
    }
    n = min(len(loops[OLD]["qf"]), len(loops[NEW]["qf"]))
    result["max_qf_difference"] = max(
        np.max(np.abs(a - b)) / np.max(np.abs(a)) for a, b in zip(loops[OLD]["qf"][:n], loops[NEW]["qf"][:n])
    )
    result["max_reference_difference"] = max(
        np.max(np.abs(a - b)) for a, b in zip(loops[OLD]["refs"], loops[NEW]["refs"])
    )
    result["max_command_difference"] = np.max(
        np.abs(np.array(loops[OLD]["u"]) - np.array(loops[NEW]["u"])), axis=0
    )
    return result


def report(result: dict) -> str:
    lines = [f"{'part':22s} {'variant':14s} {'median ms':>10s} {'p99 ms':>8s}   old/new: median  p99"]
    for part in PARTS:
        old, new = result[OLD][part], result[NEW][part]
        for name, t in ((OLD, old), (NEW, new)):
            ratio = (
                (
                    f"{np.median(old) / np.median(new):12.1f} "
                    f"{np.percentile(old, 99) / np.percentile(new, 99):5.1f}"
                )
                if name == NEW
                else ""
            )
            lines.append(
                f"{part:22s} {name:14s} {np.median(t) * 1e3:10.3f} {np.percentile(t, 99) * 1e3:8.3f} {ratio}"
            )
    for name, (dares, warm, solves, continued) in result["solves"].items():
        lines.append(
            f"{name}: {dares} DAREs ({warm} warm-started), {solves + continued} held-target equilibria "
            f"({continued} continued) in {len(result[name]['MPCController.step'])} periods"
        )
    lines.append(
        f"largest difference between the two loops: Qf {result['max_qf_difference']:.2e} (relative), "
        f"references {result['max_reference_difference']:.2e}"
    )
    steer, rear = result["max_command_difference"]
    lines.append(
        f"largest command difference between the two loops: steer rate {steer:.2e} rad/s, rear wheel "
        f"{rear:.2e} rad/s"
    )
    return "\n".join(lines)


def test_period_work(benchmark):
    result = benchmark.pedantic(measure, kwargs={"periods": 500}, rounds=1, iterations=1)
    for part in PARTS:
        for name in (OLD, NEW):
            benchmark.extra_info[f"{part}, {name}, median ms"] = float(np.median(result[name][part]) * 1e3)
            benchmark.extra_info[f"{part}, {name}, p99 ms"] = float(
                np.percentile(result[name][part], 99) * 1e3
            )
    print("\n" + report(result))
    assert np.median(result[NEW]["MPCController.step"]) < np.median(result[OLD]["MPCController.step"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--periods", type=int, default=500, help="control periods (default 500: 10 s)")
    parser.add_argument("--seed", type=int, default=0, help="the friction walk's seed (default 0)")
    args = parser.parse_args(argv)
    print(report(measure(args.periods, args.seed)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
