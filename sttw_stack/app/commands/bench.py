"""``sttw bench``: will the stack fit on this computer? A fixed workload and its compute table.

``sttw bench stack`` runs the stack's real control path (the drivers decoding the virtual bike's
CAN frames and MAVLink bytes, the EKF, the MPC with its references, the failsafe ladder, the
telemetry sinks) on a fixed workload: a steady drift through frames with the EKF, lock-step, so
that the machine's speed, not its load or the simulator's pace, decides the figures. It prints
the run summary's ``compute`` table (CPU time per control period, part by part, p50 / p99 /
max, and the p99's share of the period) and a verdict: the stack fits when its total p99 is
at most :data:`FITS_SHARE` of the period. The in-process simulator's own time is measured
apart and is not in the total: on the robot there is none. Run it on the robot's computer.
"""

from __future__ import annotations

import argparse
import json
import sys

from sttw_stack.app.cli import CliError, finite_float

#: The stack "fits" a computer when its CPU time per period (p99) is at most this share of the
#: period: the rest is the operating system's, the drivers' I/O waits and room for a transient.
FITS_SHARE = 0.5
#: The share the project aims for on its own machines (docs/results.md).
TARGET_SHARE = 0.2


def verdict(compute: dict) -> str:
    """One line: the total p99 against the period, and whether it fits (:data:`FITS_SHARE`)."""
    share = compute["total"]["p99_ms"] / compute["period_ms"]
    fits = "fits" if share <= FITS_SHARE else "does NOT fit"
    room = (
        "with room"
        if share <= TARGET_SHARE
        else "without much room"
        if share <= FITS_SHARE
        else "overruns likely"
    )
    return (
        f"the stack {fits} this computer at {compute['period_ms']:g} ms ({room}): total p99 "
        f"{compute['total']['p99_ms']:.2f} ms = {100 * share:.0f} % of the period "
        f"(fits at <= {100 * FITS_SHARE:.0f} %, the project's target <= {100 * TARGET_SHARE:.0f} %)"
    )


def _cmd_stack(args: argparse.Namespace) -> int:
    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.commands.run import compute_lines
    from sttw_stack.app.run import run

    if not args.duration > 0:
        raise CliError(f"--duration: expected a positive number of seconds, got {args.duration:g}")
    config = scenario_config(
        args.config, duration_s=args.duration, seed=args.seed, io="frames", estimator="ekf"
    )
    label = f"bench stack ({config.run.name})"

    def progress(step: int, steps: int) -> None:
        if sys.stderr.isatty() and (step % 50 == 0 or step == steps):
            print(f"\r{label}: {step}/{steps} periods", end="", file=sys.stderr, flush=True)

    outcome = run(
        config,
        progress,
        announce=lambda text: print(f"{label}: {text} ...", file=sys.stderr),
        confirm_arm=lambda: True,
    )
    if sys.stderr.isatty():
        print(file=sys.stderr)
    s = outcome.summary
    compute = s["compute"]
    if args.json:
        print(
            json.dumps(
                {
                    "scenario": s["scenario"],
                    "survived": s["survived"],
                    "duration_s": s["duration_s"],
                    "compute": compute,
                    "fits": compute["total"]["p99_ms"] <= FITS_SHARE * compute["period_ms"],
                    "mpc": s["mpc"],
                }
            )
        )
    else:
        print(
            f"{label}: {s['duration_s']:.1f} s of steady drift through frames with the EKF, lock-step "
            f"({'held' if s['survived'] else 'FAILED: ' + s['stop_reason']})"
        )
        for line in compute_lines(compute):
            print(line)
        print(verdict(compute))
    return 0 if s["survived"] else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``bench`` command group."""
    parser = subparsers.add_parser(
        "bench",
        help="will the stack fit on this computer: a fixed workload and its compute table",
        description="Will the stack fit on this computer? A fixed workload and its compute table.",
    )
    sub = parser.add_subparsers(dest="bench_command", metavar="COMMAND", required=True)
    stack = sub.add_parser(
        "stack",
        help="the stack's CPU time per control period, part by part, on a fixed workload",
        description=" ".join(__doc__.split("\n\n")[1].split()),
    )
    stack.add_argument(
        "--config",
        default="steady-drift",
        metavar="NAME|FILE.toml",
        help="the workload's run configuration (default: steady-drift; a 100 Hz one shows the "
        "10 ms period's figures); always through frames with the EKF",
    )
    stack.add_argument(
        "--duration",
        type=finite_float("--duration"),
        default=10.0,
        metavar="S",
        help="seconds of drift (default 10)",
    )
    stack.add_argument("--seed", type=int, default=0, help="the workload's seed (default 0)")
    stack.add_argument(
        "--json", action="store_true", help="one JSON object: the compute table and the verdict"
    )
    stack.set_defaults(func=_cmd_stack)
