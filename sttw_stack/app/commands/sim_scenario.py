"""``sttw sim --scenario NAME ...`` and ``sttw sim compare-equilibria``: closed-loop runs on the virtual
bike."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace

from sim_bridge.bike.fault_flags import add_fault_argument, with_fault_flags
from sttw_stack.app.cli import CliError, finite_float, params_from_args
from sttw_stack.app.commands.run import add_output_arguments, run_config_command, with_telemetry_flags
from sttw_stack.core.fileio import check_output_path

#: ``--io`` choices -> the [io] back-end they select (the floor and other [io] keys are kept).
IO_FLAGS = {"direct": "sim", "frames": "frames"}


def add_scenario_arguments(sim: argparse.ArgumentParser) -> None:
    """The ``--scenario`` options of the ``sim`` group (a run without a sub-command)."""
    from sim_bridge.experiments.scenarios import SCENARIOS
    from sttw_stack.app.config import shipped_configs

    group = sim.add_argument_group(
        "closed-loop scenarios (sttw sim --scenario NAME|FILE.toml)",
        f"shipped: {', '.join(SCENARIOS)} (and "
        f"{', '.join(n for n in shipped_configs() if n not in SCENARIOS) or 'none'}); `sttw sim show NAME` "
        "prints one as a starting point for your own file. The flags below override the file.",
    )
    group.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|FILE.toml",
        help="run a shipped scenario or a run configuration file",
    )
    group.add_argument(
        "--duration",
        type=finite_float("--duration"),
        default=None,
        metavar="S",
        help="seconds of simulated time (default: the scenario's)",
    )
    group.add_argument(
        "--seed", type=int, default=None, help="seed of the initial perturbation and the friction tiles"
    )
    group.add_argument(
        "--steer-deg",
        type=finite_float("--steer-deg"),
        default=None,
        metavar="D",
        help="hold a steady drift at this steer, degrees (default: the scenario's targets)",
    )
    group.add_argument(
        "--centre",
        type=finite_float("--centre"),
        nargs=2,
        default=None,
        metavar=("X", "Y"),
        help="place the drift circle's centre here in the world, metres (X forward at the start, Y right; "
        "[targets] centre_m; the drift-circle scenario's default: 0.3 1.6)",
    )
    group.add_argument(
        "--radius",
        type=finite_float("--radius"),
        default=None,
        metavar="R",
        help="the drift circle's radius, metres (with --centre or a scenario that has one; default: the "
        "target drift's own radius)",
    )
    group.add_argument(
        "--yaw-rate",
        type=finite_float("--yaw-rate"),
        default=None,
        metavar="W",
        help="hold a steady drift at this yaw rate, rad/s (default: the scenario's targets)",
    )
    group.add_argument(
        "--friction-min",
        type=finite_float("--friction-min"),
        default=None,
        help="tiles: lowest tile mu (variable-friction: 0.25)",
    )
    group.add_argument(
        "--friction-max",
        type=finite_float("--friction-max"),
        default=None,
        help="tiles: highest tile mu (variable-friction: 0.35)",
    )
    group.add_argument(
        "--solver",
        choices=["rti", "rti-riccati", "fatrop", "ipopt"],
        default=None,
        help="MPC solver (default rti-riccati: the real-time-iteration SQP step on the stage "
        "structure with a Riccati QP, builds in seconds; rti: the same step on the whole NLP, "
        "its reference, several minutes to build; fatrop, ipopt: to convergence)",
    )
    group.add_argument(
        "--controller-model",
        choices=["extended", "paper"],
        default=None,
        help="the MPC's model: extended (default; adds the front wheel's gyroscopic moment and "
        "the trail's motion of the front contact, which the bike has) or paper",
    )
    group.add_argument(
        "--io",
        choices=["direct", "frames"],
        default=None,
        help="direct (default): the plant behind VehicleIO, no wire; frames: the virtual bike's emulated "
        "ODrive nodes and flight controller through the real drivers, CAN frames and MAVLink bytes",
    )
    group.add_argument(
        "--position",
        choices=["none", "mocap", "gnss"],
        default=None,
        help="the emulated position source ([io] position): mocap (100 Hz, 2 mm, with heading) or gnss (RTK, "
        "10 Hz, 2 cm, no heading), fused beside the estimator; none: no pose (default: the scenario's)",
    )
    group.add_argument(
        "--estimator",
        default=None,
        metavar="NAME",
        help="truth (the simulator's state), sensors (each state from its sensor), ekf or any "
        "registered estimator (default: the scenario's). Another estimator than the scenario's "
        "drops the file's keys for the scenario's own (e.g. the EKF's friction_change_sigma); "
        "truth and sensors estimate no mu, so the controller keeps its prior (friction-step then "
        "falls) and the file's friction_std_max is dropped; ekf adapts mu unless --no-adapt",
    )
    group.add_argument(
        "--drift-s",
        type=finite_float("--drift-s"),
        default=None,
        metavar="S",
        help="full-run: hold the drift this many seconds before the exit (default: the file's "
        "[controller] drift_s, 10)",
    )
    group.add_argument(
        "--adapt",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="friction adaptation: hand the estimator's mu to the controller (ADESA references and "
        "the MPC's mu) once its std is at most [estimator] friction_std_max (the scenario's, "
        "else 0.02); --no-adapt: the controller keeps its prior mu. Default: on with an estimator "
        "that estimates mu (ekf), off with one that does not (truth, sensors: --adapt is refused); "
        "the summary's 'friction:' line says which ran",
    )
    add_fault_argument(group)
    group.add_argument(
        "--enforce-deadline",
        action="store_true",
        default=None,
        help="replace late solves (wall time > MPC interval) by the fallback; makes runs "
        "depend on machine load",
    )
    add_output_arguments(group)


def run_scenario_command(args: argparse.Namespace) -> int:
    """Run ``args.scenario`` with the flags' overrides; print a summary (or JSON) and optionally plot."""
    from sim_bridge.experiments.scenarios import scenario_config

    plot = check_output_path(args.plot) if args.plot else None
    if args.seed is not None and args.seed < 0:
        raise CliError(f"--seed: expected a non-negative integer, got {args.seed}")
    if args.steer_deg is not None and abs(args.steer_deg) >= 90.0:
        raise CliError(f"--steer-deg: expected |steer| < 90 deg, got {args.steer_deg:g}")
    if args.yaw_rate is not None and args.yaw_rate == 0.0:
        raise CliError("--yaw-rate: a drift needs a non-zero yaw rate, got 0")
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration: expected a positive number of seconds, got {args.duration:g}")
    if args.drift_s is not None and not args.drift_s > 0:
        raise CliError(f"--drift-s: expected a positive number of seconds, got {args.drift_s:g}")
    config = scenario_config(
        args.scenario,
        duration_s=args.duration,
        seed=args.seed,
        steer_rad=None if args.steer_deg is None else math.radians(args.steer_deg),
        yaw_rate_rad_s=args.yaw_rate,
        friction_min=args.friction_min,
        friction_max=args.friction_max,
        controller_model=args.controller_model,
        enforce_deadline=args.enforce_deadline,
        io=None if args.io is None else IO_FLAGS[args.io],
        estimator=args.estimator,
        drift_s=args.drift_s,
        adapt=args.adapt,
        centre_m=None if args.centre is None else (args.centre[0], args.centre[1]),
        position=args.position,
        radius_m=args.radius,
    )
    if args.params is not None:
        config = config.replace(vehicle=params_from_args(args))
    if args.fault:
        if config.io.name != "frames":
            raise CliError("--fault: faults are injected by the virtual bike; add --io frames")
        config = with_fault_flags(config, args.fault)
    if args.solver is not None:
        config = config.replace(controller_mpc=replace(config.controller_mpc, solver=args.solver))
    config = with_telemetry_flags(config, args)
    return run_config_command(config, plot, args.json, arm=True)  # a simulation: nothing real moves


def run_compare_command(args: argparse.Namespace) -> int:
    """``sttw sim compare-equilibria``: table (or JSON) and optional plot."""
    from sim_bridge.experiments.compare import compare_equilibria, plot_comparison

    plot = check_output_path(args.plot) if args.plot else None
    for s in args.steer_deg:
        if not 0.0 < s < 90.0:
            raise CliError(f"--steer-deg: expected counter-steer magnitudes in (0, 90) deg, got {s:g}")
    for w in args.yaw_rates:
        if w <= 0.0:
            raise CliError(f"--yaw-rates: expected positive yaw rates in rad/s, got {w:g}")
    if args.duration < 6.0:
        raise CliError(
            f"--duration: expected at least 6 s (the steady state is the mean of the last 5 s), "
            f"got {args.duration:g}"
        )
    params = params_from_args(args)
    comparison = compare_equilibria(
        tuple(args.steer_deg),
        tuple(args.yaw_rates),
        args.duration,
        params,
        args.seed,
        progress=lambda msg: print(msg, file=sys.stderr),
    )
    summary = comparison.summary()
    if plot:
        plot_comparison(comparison, plot)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(
        "MuJoCo steady drifts (MPC in the loop) against the equilibrium solvers at MuJoCo's mean steer and "
        "yaw rate"
    )
    print(
        f"{'target':>14} {'measured':>16} | error % (roll / front / rear): "
        "NDESA ext | ADESA ext | NDESA paper | ADESA paper"
    )
    for r in summary["rows"]:
        m = r["mujoco"]
        head = f"{-r['target_steer_deg']:6.1f} deg {r['target_yaw_rate_rad_s']:4.2f}"
        if not r["survived"]:
            print(f"{head}  FELL")
            continue
        cells = [
            r["error_pct"][model][solver] for model in ("extended", "paper") for solver in ("ndesa", "adesa")
        ]
        print(
            f"{head} {math.degrees(m['steer_rad']):6.1f} deg {m['yaw_rate_rad_s']:4.2f} | "
            + " | ".join(f"{c['roll']:4.1f}/{c['front_wheel']:4.1f}/{c['rear_wheel']:4.1f}" for c in cells)
        )
    for model in ("extended", "paper"):
        for solver in ("ndesa", "adesa"):
            e = summary["error_pct"][model][solver]
            print(
                f"  mean {solver.upper()} ({model} model): roll {e['roll']['mean']:.2f} %, "
                f"front wheel {e['front_wheel']['mean']:.2f} %, rear wheel {e['rear_wheel']['mean']:.2f} %"
            )
    t = summary["solve_time_s"]
    print(
        f"  solve time per equilibrium (median): NDESA {t['ndesa'] * 1e6:.1f} us, ADESA "
        f"{t['adesa'] * 1e6:.1f} us"
    )
    if plot:
        print(f"wrote {plot}")
    return 0 if summary["all_survived"] else 1
