"""``sttw sim --scenario NAME ...`` and ``sttw sim compare-equilibria``: closed-loop runs on the virtual bike."""

from __future__ import annotations

import argparse
import json
import math
import sys

from sttw_stack.cli import CliError, finite_float, params_from_args
from sttw_stack.fileio import check_output_path


def add_scenario_arguments(sim: argparse.ArgumentParser) -> None:
    """The ``--scenario`` options of the ``sim`` group (a run without a sub-command)."""
    from sim_bridge.scenarios import SCENARIOS

    group = sim.add_argument_group(
        "closed-loop scenarios (sttw sim --scenario NAME)",
        "; ".join(f"{spec.name}: {spec.description}" for spec in SCENARIOS.values()),
    )
    group.add_argument("--scenario", choices=list(SCENARIOS), default=None, help="run a named closed-loop scenario")
    group.add_argument("--duration", type=finite_float("--duration"), default=None, metavar="S",
                       help="seconds of simulated time (default: the scenario's)")
    group.add_argument("--seed", type=int, default=0, help="seed of the initial perturbation and the friction tiles")
    group.add_argument("--steer-deg", type=finite_float("--steer-deg"), default=None, metavar="D",
                       help="steady scenarios: target steer in degrees (default -15)")
    group.add_argument("--yaw-rate", type=finite_float("--yaw-rate"), default=None, metavar="W",
                       help="steady scenarios: target yaw rate in rad/s (default 1.5)")
    group.add_argument("--friction-min", type=finite_float("--friction-min"), default=0.25,
                       help="variable-friction: lowest tile mu (default 0.25)")
    group.add_argument("--friction-max", type=finite_float("--friction-max"), default=0.35,
                       help="variable-friction: highest tile mu (default 0.35)")
    group.add_argument("--solver", choices=["rti", "fatrop", "ipopt"], default="rti",
                       help="MPC solver (default rti: real-time-iteration SQP, compiled)")
    group.add_argument("--controller-model", choices=["extended", "paper"], default="extended",
                       help="the MPC's model: extended (default; adds the front wheel's gyroscopic moment and "
                            "the trail's motion of the front contact, which the bike has) or paper")
    group.add_argument("--enforce-deadline", action="store_true",
                       help="replace late solves (wall time > MPC interval) by the fallback; makes runs "
                            "depend on machine load")
    group.add_argument("--plot", metavar="FILE.png", default=None, help="state trajectories against references")
    group.add_argument("--json", action="store_true", help="print one JSON summary object")


def run_scenario_command(args: argparse.Namespace) -> int:
    """Run ``args.scenario``; print a summary (or JSON) and optionally plot."""
    from dataclasses import replace

    from sttw_stack.control.mpc import MPCConfig
    from sim_bridge.scenarios import run_scenario

    plot = check_output_path(args.plot) if args.plot else None
    if args.seed < 0:
        raise CliError(f"--seed: expected a non-negative integer, got {args.seed}")
    for flag, value in (("--steer-deg", args.steer_deg),):
        if value is not None and abs(value) >= 90.0:
            raise CliError(f"{flag}: expected |steer| < 90 deg, got {value:g}")
    if args.yaw_rate is not None and args.yaw_rate == 0.0:
        raise CliError("--yaw-rate: a drift needs a non-zero yaw rate, got 0")
    params = params_from_args(args)
    config = replace(MPCConfig(), solver=args.solver)
    def progress(step: int, steps: int) -> None:
        if sys.stderr.isatty() and (step % 50 == 0 or step == steps):
            print(f"\r{args.scenario}: {step}/{steps} steps", end="", file=sys.stderr, flush=True)

    print(f"{args.scenario}: building the MPC (the first build compiles it, about two minutes; later runs load it) ...",
          file=sys.stderr)
    result = run_scenario(
        args.scenario,
        duration_s=args.duration,
        seed=args.seed,
        steer_rad=None if args.steer_deg is None else math.radians(args.steer_deg),
        yaw_rate_rad_s=args.yaw_rate,
        friction_min=args.friction_min,
        friction_max=args.friction_max,
        params=params,
        mpc_config=config,
        controller_model=args.controller_model,
        enforce_deadline=args.enforce_deadline,
        progress=progress,
    )
    if sys.stderr.isatty():
        print(file=sys.stderr)
    if plot:
        from sim_bridge.scenario_plots import plot_scenario

        plot_scenario(result, plot)
    s = result.summary
    if args.json:
        print(json.dumps(s))
    else:
        _print_summary(s)
        if plot:
            print(f"wrote {plot}")
    return 0 if s["survived"] else 1


def _print_summary(s: dict) -> None:
    print(f"scenario {s['scenario']} (seed {s['seed']}): "
          + ("survived" if s["survived"] else f"FAILED: {s['stop_reason']}")
          + f", {s['duration_s']:.2f} s simulated, {s['realtime_factor']:.1f}x real time")
    if s["steady_state"]:
        ss = s["steady_state"]
        print(f"  steady state (last 5 s): steer {math.degrees(ss['steer_rad']):.2f} deg, "
              f"roll {math.degrees(ss['roll_rad']):.2f} deg, yaw rate {ss['yaw_rate_rad_s']:.3f} rad/s, "
              f"omega_f {ss['front_wheel_rad_s']:.2f}, omega_r {ss['rear_wheel_rad_s']:.2f} rad/s")
    for key, model in (("equilibrium_error_pct", "extended"), ("equilibrium_error_pct_paper_model", "paper")):
        for solver, errs in s[key].items():
            print(f"  {solver.upper()} ({model} model) vs MuJoCo: roll {errs['roll']:.2f} %, "
                  f"front wheel {errs['front_wheel']:.2f} %, rear wheel {errs['rear_wheel']:.2f} %")
    m = s["mpc"]
    print(f"  MPC ({m['solver']}): solve p50 {m['solve_ms_p50']:.2f} ms, p99 {m['solve_ms_p99']:.2f} ms, "
          f"{m['failures']} failures, {m['fallback_steps']} fallback steps in {m['steps']} steps")


def run_compare_command(args: argparse.Namespace) -> int:
    """``sttw sim compare-equilibria``: table (or JSON) and optional plot."""
    from sim_bridge.compare import compare_equilibria, plot_comparison

    plot = check_output_path(args.plot) if args.plot else None
    for s in args.steer_deg:
        if not 0.0 < s < 90.0:
            raise CliError(f"--steer-deg: expected counter-steer magnitudes in (0, 90) deg, got {s:g}")
    for w in args.yaw_rates:
        if w <= 0.0:
            raise CliError(f"--yaw-rates: expected positive yaw rates in rad/s, got {w:g}")
    if args.duration < 6.0:
        raise CliError(f"--duration: expected at least 6 s (the steady state is the mean of the last 5 s), "
                       f"got {args.duration:g}")
    params = params_from_args(args)
    comparison = compare_equilibria(tuple(args.steer_deg), tuple(args.yaw_rates), args.duration, params, args.seed,
                                    progress=lambda msg: print(msg, file=sys.stderr))
    summary = comparison.summary()
    if plot:
        plot_comparison(comparison, plot)
    if args.json:
        print(json.dumps(summary))
        return 0
    print("MuJoCo steady drifts (MPC in the loop) against the equilibrium solvers at MuJoCo's mean steer and yaw rate")
    print(f"{'target':>14} {'measured':>16} | error % (roll / front / rear): "
          "NDESA ext | ADESA ext | NDESA paper | ADESA paper")
    for r in summary["rows"]:
        m = r["mujoco"]
        head = f"{-r['target_steer_deg']:6.1f} deg {r['target_yaw_rate_rad_s']:4.2f}"
        if not r["survived"]:
            print(f"{head}  FELL")
            continue
        cells = [r["error_pct"][model][solver] for model in ("extended", "paper") for solver in ("ndesa", "adesa")]
        print(f"{head} {math.degrees(m['steer_rad']):6.1f} deg {m['yaw_rate_rad_s']:4.2f} | "
              + " | ".join(f"{c['roll']:4.1f}/{c['front_wheel']:4.1f}/{c['rear_wheel']:4.1f}" for c in cells))
    for model in ("extended", "paper"):
        for solver in ("ndesa", "adesa"):
            e = summary["error_pct"][model][solver]
            print(f"  mean {solver.upper()} ({model} model): roll {e['roll']['mean']:.2f} %, "
                  f"front wheel {e['front_wheel']['mean']:.2f} %, rear wheel {e['rear_wheel']['mean']:.2f} %")
    t = summary["solve_time_s"]
    print(f"  solve time per equilibrium (median): NDESA {t['ndesa'] * 1e6:.1f} us, ADESA {t['adesa'] * 1e6:.1f} us")
    if plot:
        print(f"wrote {plot}")
    return 0 if summary["all_survived"] else 1
