"""``sttw check CONFIG``: the bring-up check (listens only; see :mod:`drivers.bringup.check`).

Exit codes: 0 every check that ran passed, 1 one failed, 2 a bad configuration or an
unreachable bus (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys

from sttw_stack.app.cli import CliError, finite_float


def _run(args: argparse.Namespace) -> int:
    from drivers.bringup.check import POSES, CheckError, run_checks
    from sttw_stack.app.config import load_config
    from sttw_stack.app.plugins import run_facts

    if not args.duration > 0:
        raise CliError(f"--duration: expected a positive number of seconds, got {args.duration:g}")
    if args.expect_pose is not None and args.expect_pose not in POSES:  # argparse's choices catch it first
        raise CliError(f"--expect-pose: expected one of {', '.join(POSES)}")
    config = load_config(args.config)
    if config.io.name != "hardware":
        raise CheckError(
            "[io] backend: `sttw check` talks to a robot or `sttw bike`: "
            f'expected "hardware", got {config.io.name!r}'
        )
    # The hand checks need a person: asked for (--interactive), or a terminal and no --json.
    interactive = args.interactive or (not args.json and sys.stdin.isatty())
    report = run_checks(
        config.io.options,
        run_facts(config),
        args.duration,
        interactive=interactive,
        out=sys.stderr,
        min_bus_voltage_v=args.min_bus_voltage,
        expect_pose=args.expect_pose,
    )
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(report.table())
    return report.exit_code


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "check",
        help="bring-up check: listen to the robot (nothing moves) and report what works",
        description=(
            "Listen to the robot (or `sttw bike`) through the configuration's [io] and report every ODrive "
            "node (heartbeat rate, axis state, errors, encoder rate, bus voltage), the IMU (message rates "
            "against the requested ones, signing, gravity) and the sign checks. Nothing is armed and no "
            "setpoint is sent. Exit 0 when every check that ran passed, 1 when one failed, 2 for a bad "
            "configuration or an unreachable bus."
        ),
    )
    parser.add_argument(
        "config", help='a run configuration (TOML path or shipped name) with [io] backend = "hardware"'
    )
    parser.add_argument(
        "--duration",
        type=finite_float("--duration"),
        default=2.0,
        metavar="S",
        help="how long to listen (s, default 2)",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="one JSON object on stdout (checks, passed); hand checks are skipped unless --interactive",
    )
    parser.add_argument(
        "--interactive",
        action="store_true",
        help="offer the hand sign checks (lean right, bars right, rear wheel forward) even without a "
        "terminal",
    )
    parser.add_argument(
        "--expect-pose",
        choices=("drift",),
        default=None,
        help="also check the signs against a known pose: 'drift' = the virtual bike held in its start drift",
    )
    parser.add_argument(
        "--min-bus-voltage",
        type=finite_float("--min-bus-voltage"),
        default=10.0,
        metavar="V",
        help="the bus-voltage check passes above this (V, default 10)",
    )
    parser.set_defaults(func=_run)
