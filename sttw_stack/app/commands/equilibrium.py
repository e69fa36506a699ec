"""``sttw equilibrium ...``: one equilibrium, the Fig. 4 curves, and the ADESA/NDESA comparison."""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from sttw_stack.app.cli import CliError, add_params_argument, finite_float, params_from_args
from sttw_stack.core.fileio import atomic_write, check_output_path
from sttw_stack.equilibrium import SOLVERS, with_stability
from sttw_stack.equilibrium.sweeps import (
    Comparison,
    compare_solvers,
    equilibrium_curves,
)
from sttw_stack.equilibrium.types import ERROR_QUANTITIES


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``equilibrium`` command group."""
    group = subparsers.add_parser(
        "equilibrium",
        help="drifting equilibria: one point, the paper's curves (Fig. 4), ADESA vs NDESA (Fig. 5d)",
        description="Steady-state drifting equilibria of the paper's model (Sec. III).",
    )
    commands = group.add_subparsers(dest="equilibrium_command", metavar="COMMAND")
    group.set_defaults(func=lambda args: _help(group))

    point = commands.add_parser(
        "point",
        help="one equilibrium for a steer angle and yaw rate",
        description=(
            "Solve one drifting equilibrium. Signs follow the paper: positive yaw rate turns right, "
            "counter-steer has the opposite sign (e.g. --steer-deg -15 --yaw-rate 1.5)."
        ),
    )
    point.add_argument(
        "--steer-deg",
        required=True,
        type=finite_float("--steer-deg"),
        metavar="D",
        help="steering angle delta in degrees (|D| < 90)",
    )
    point.add_argument(
        "--yaw-rate",
        required=True,
        type=finite_float("--yaw-rate"),
        metavar="W",
        help="yaw rate psidot in rad/s (non-zero; positive turns right)",
    )
    point.add_argument(
        "--method",
        choices=sorted(SOLVERS),
        default="ndesa",
        help="ndesa: Newton on the full model (default); adesa: the paper's analytical Algorithm 1",
    )
    point.add_argument(
        "--mu", type=finite_float("--mu"), default=None, help="override the friction coefficient"
    )
    point.add_argument("--json", action="store_true", help="print one JSON object")
    add_params_argument(point)
    point.set_defaults(func=run_point)

    curves = commands.add_parser(
        "curves",
        help="the paper's Fig. 4: rear slip, roll, rear wheel speed against yaw rate",
        description=(
            "Trace counter- and positive-steer equilibrium branches with NDESA (continuation in yaw rate)."
        ),
    )
    curves.add_argument(
        "--out",
        metavar="FILE.png",
        default="logs/equilibrium_curves.png",
        help="plot file (default: logs/equilibrium_curves.png)",
    )
    curves.add_argument("--csv", metavar="FILE", default=None, help="also write every point as CSV")
    curves.add_argument(
        "--steer-deg",
        type=finite_float("--steer-deg"),
        nargs="+",
        default=[5.0, 10.0, 15.0],
        metavar="D",
        help="steer magnitudes in degrees (default: 5 10 15)",
    )
    curves.add_argument(
        "--yaw-min", type=finite_float("--yaw-min"), default=0.2, help="lowest yaw rate, rad/s"
    )
    curves.add_argument(
        "--yaw-max", type=finite_float("--yaw-max"), default=3.0, help="highest yaw rate, rad/s"
    )
    curves.add_argument(
        "--yaw-step", type=finite_float("--yaw-step"), default=0.05, help="yaw-rate step, rad/s"
    )
    add_params_argument(curves)
    curves.set_defaults(func=run_curves)

    compare = commands.add_parser(
        "compare",
        help="ADESA against NDESA over a counter-steer grid: errors and time per solve (Fig. 5d)",
        description=(
            "Relative errors of ADESA against NDESA on roll and wheel speeds, and both solvers' speed."
        ),
    )
    compare.add_argument(
        "--steer-deg",
        type=finite_float("--steer-deg"),
        nargs="+",
        default=[5.0, 10.0, 15.0],
        metavar="D",
        help="counter-steer magnitudes in degrees (default: 5 10 15)",
    )
    compare.add_argument(
        "--yaw-min", type=finite_float("--yaw-min"), default=0.6, help="lowest yaw rate, rad/s"
    )
    compare.add_argument(
        "--yaw-max", type=finite_float("--yaw-max"), default=1.5, help="highest yaw rate, rad/s"
    )
    compare.add_argument("--yaw-count", type=int, default=10, help="yaw rates in the grid (default 10)")
    compare.add_argument(
        "--repeats",
        type=int,
        default=21,
        help="timing rounds (each times every solver once, interleaved); medians are reported",
    )
    compare.add_argument("--plot", metavar="FILE.png", default=None, help="draw the comparison")
    compare.add_argument("--json", action="store_true", help="print one JSON object")
    add_params_argument(compare)
    compare.set_defaults(func=run_compare)

    codegen = commands.add_parser(
        "codegen",
        help="write ADESA as dependency-free C (source + header) for a robot's computer",
        description=(
            "Write sttw_adesa.c, sttw_adesa.h and README.txt into DIR: ADESA generated by CasADi from the "
            "same closed forms as the Python solver, needing only libm. Vehicle parameters, mu and the "
            "tolerance are run-time inputs (README.txt gives the order); --params only checks a file."
        ),
    )
    codegen.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    codegen.add_argument(
        "--with-ndesa-residual",
        action="store_true",
        help="also write sttw_ndesa_residual: the full model's accelerations at a candidate "
        "equilibrium and their Jacobian (NDESA's Newton refinement)",
    )
    add_params_argument(codegen)
    codegen.set_defaults(func=run_codegen)


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def run_point(args: argparse.Namespace) -> int:
    if abs(args.steer_deg) >= 90.0:
        raise CliError(f"--steer-deg: expected |steer| < 90 deg, got {args.steer_deg:g}")
    if args.yaw_rate == 0.0:
        raise CliError("--yaw-rate: a drift needs a non-zero yaw rate, got 0")
    if args.mu is not None and not 0.0 < args.mu <= 2.0:
        raise CliError(f"--mu: expected a friction coefficient in (0, 2], got {args.mu:g}")
    params = params_from_args(args)
    solver = SOLVERS[args.method]
    solver(math.radians(args.steer_deg), args.yaw_rate, params, mu=args.mu)  # build/warm, not timed
    start = time.perf_counter()
    eq = solver(math.radians(args.steer_deg), args.yaw_rate, params, mu=args.mu)
    solve_time = time.perf_counter() - start
    if not eq.converged:
        raise CliError(
            f"no drift equilibrium at --steer-deg {args.steer_deg:g} --yaw-rate {args.yaw_rate:g} "
            f"({args.method}; try counter-steer, sign(steer) = -sign(yaw rate), or a higher yaw rate)"
        )
    eq = with_stability(eq, params, mu=args.mu)
    record = eq.to_dict()
    record["solve_time_s"] = solve_time
    if args.json:
        print(json.dumps(record))
        return 0
    rows = [
        ("method", eq.method),
        ("steer", f"{math.degrees(eq.steer_rad):.4f} deg"),
        ("yaw rate", f"{eq.yaw_rate_rad_s:.4f} rad/s"),
        ("roll", f"{math.degrees(eq.roll_rad):.4f} deg"),
        ("front wheel", f"{eq.front_wheel_rad_s:.4f} rad/s"),
        ("rear wheel", f"{eq.rear_wheel_rad_s:.4f} rad/s"),
        ("rear slip angle delta_r", f"{math.degrees(eq.rear_slip_angle_rad):.4f} deg (90 = pure rolling)"),
        ("residual", f"{eq.residual:.2e}"),
        ("solve time", f"{solve_time * 1e6:.1f} us"),
        (
            "stable (steer, omega_r held)",
            f"{eq.stable}  eigenvalues: " + ", ".join(f"{z.real:.3f}{z.imag:+.3f}j" for z in eq.eigenvalues),
        ),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    return 0


def _yaw_grid(lo: float, hi: float, step: float) -> np.ndarray:
    if lo <= 0.0 or hi <= lo:
        raise CliError(f"--yaw-min/--yaw-max: expected 0 < min < max, got {lo:g} and {hi:g}")
    if step <= 0.0 or (hi - lo) / step > 10_000:
        raise CliError(f"--yaw-step: expected a positive step giving at most 10000 points, got {step:g}")
    return np.round(np.arange(lo, hi + 0.5 * step, step), 9)


def _check_steers(values: list[float]) -> None:
    for s in values:
        if not 0.0 < s < 90.0:
            raise CliError(f"--steer-deg: expected magnitudes in (0, 90) deg, got {s:g}")


def run_curves(args: argparse.Namespace) -> int:
    _check_steers(args.steer_deg)
    yaw_rates = _yaw_grid(args.yaw_min, args.yaw_max, args.yaw_step)
    out = check_output_path(args.out)
    csv_path = check_output_path(args.csv) if args.csv else None
    params = params_from_args(args)
    print(f"tracing {2 * len(args.steer_deg)} branches over {yaw_rates.size} yaw rates ...", file=sys.stderr)
    branches = equilibrium_curves(tuple(args.steer_deg), yaw_rates, params)
    from sttw_stack.equilibrium.plots import plot_curves

    plot_curves(branches, out)
    print(f"wrote {out}")
    if csv_path:
        fields = [
            "branch",
            "steer_deg",
            "yaw_rate_rad_s",
            "steer_rad",
            "roll_rad",
            "front_wheel_rad_s",
            "rear_wheel_rad_s",
            "rear_slip_angle_rad",
            "converged",
            "stable",
            "max_real_eigenvalue_1_s",
        ]
        with atomic_write(csv_path, newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(fields)
            for br in branches:
                for w, eq in zip(br.yaw_rates, br.equilibria):
                    max_re = (
                        float(np.max(eq.eigenvalues.real)) if eq.eigenvalues is not None else float("nan")
                    )
                    writer.writerow(
                        [
                            br.branch,
                            br.steer_deg,
                            w,
                            eq.steer_rad,
                            eq.roll_rad,
                            eq.front_wheel_rad_s,
                            eq.rear_wheel_rad_s,
                            eq.rear_slip_angle_rad,
                            eq.converged,
                            eq.stable,
                            max_re,
                        ]
                    )
        print(f"wrote {csv_path}")
    for br in branches:
        ok = br.yaw_rates[[eq.converged for eq in br.equilibria]]
        span = f"{ok.min():.2f}-{ok.max():.2f} rad/s" if ok.size else "none"
        print(f"  {br.branch:<15} {br.steer_deg:5.1f} deg: equilibria at yaw rates {span}")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    _check_steers(args.steer_deg)
    if args.yaw_count < 1 or args.yaw_count > 1000:
        raise CliError(f"--yaw-count: expected 1-1000, got {args.yaw_count}")
    if args.repeats < 1:
        raise CliError(f"--repeats: expected at least 1, got {args.repeats}")
    if not 0.0 < args.yaw_min <= args.yaw_max:
        raise CliError(
            f"--yaw-min/--yaw-max: expected 0 < min <= max, got {args.yaw_min:g} and {args.yaw_max:g}"
        )
    plot = check_output_path(args.plot) if args.plot else None
    params = params_from_args(args)
    yaw_rates = np.linspace(args.yaw_min, args.yaw_max, args.yaw_count)
    comparison = compare_solvers(tuple(args.steer_deg), yaw_rates, params, repeats=args.repeats)
    summary = comparison.summary()
    if plot:
        from sttw_stack.equilibrium.plots import plot_comparison

        plot_comparison(comparison, plot)
    if args.json:
        print(json.dumps(summary))
        return 0
    _print_comparison(comparison, summary)
    if plot:
        print(f"wrote {plot}")
    return 0


def run_codegen(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: exists and is not a folder")
    params = params_from_args(args)  # a bad --params file is refused before anything is written
    from sttw_stack.equilibrium.export import write_c
    from sttw_stack.model.drift import PARAM_NAMES, param_vector

    for path in write_c(out, with_ndesa_residual=args.with_ndesa_residual):
        print(f"wrote {path}")
    values = ", ".join(f"{v:.10g}" for v in param_vector(params))
    print(f"p for these parameters ({len(PARAM_NAMES)} values, README.txt order): {{{values}}}")
    return 0


def _print_comparison(comparison: Comparison, summary: dict) -> None:
    names = list(ERROR_QUANTITIES)
    print(
        "ADESA relative error against NDESA, % (mean / max over yaw rates "
        f"{comparison.yaw_rates[0]:g}-{comparison.yaw_rates[-1]:g} rad/s, counter-steer)"
    )
    print(f"{'steer':>8}  " + "  ".join(f"{n:>17}" for n in names))
    for s in comparison.steer_deg:
        cells = summary["error_pct"][f"{s:g}"]
        print(f"{s:>6g}deg  " + "  ".join(f"{cells[n]['mean']:8.2f} /{cells[n]['max']:7.2f}" for n in names))
    print(
        f"{'all':>8}  "
        + "  ".join(f"{summary['error_pct_mean'][n]:8.2f} /{summary['error_pct_max'][n]:7.2f}" for n in names)
    )
    print(
        f"time per solve (median): NDESA {summary['ndesa_solve_s'] * 1e6:.1f} us, "
        f"ADESA {summary['adesa_solve_s'] * 1e6:.1f} us scalar (NDESA / ADESA = {summary['ratio_adesa']:.1f})"
    )
    print(f"ADESA batched over {summary['adesa_batch_size']} points, per point (NDESA's solve over it):")
    for label, key in (("numpy", "adesa_batched"), ("CasADi-generated C", "adesa_batched_c")):
        print(f"  {label:20s} {summary[f'{key}_point_s'] * 1e9:8.1f} ns  ({summary[f'ratio_{key}']:.0f}x)")
