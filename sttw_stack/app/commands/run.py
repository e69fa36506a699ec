"""``sttw run CONFIG.toml``: run any run configuration (simulator, virtual bike, robot) and summarise it."""

from __future__ import annotations

import argparse
import json
import math
import sys

from sttw_stack.app.cli import CliError, add_params_argument, finite_float, params_from_args
from sttw_stack.core.fileio import check_output_path


def add_output_arguments(group) -> None:
    """``--plot``, ``--json`` and the telemetry flags, shared by ``sttw sim --scenario`` and ``sttw run``."""
    group.add_argument(
        "--plot", metavar="FILE.png", default=None, help="state trajectories against references"
    )
    group.add_argument("--json", action="store_true", help="print one JSON summary object")
    group.add_argument(
        "--log",
        metavar="FILE.mcap",
        default=None,
        help="write every message to an MCAP log (Foxglove; `sttw log info FILE`)",
    )
    group.add_argument(
        "--rerun", metavar="FILE.rrd", default=None, help="write a Rerun recording (`rerun FILE.rrd`)"
    )
    group.add_argument(
        "--rerun-live",
        action="store_true",
        help="serve the run live to a Rerun viewer (127.0.0.1 only; port: [telemetry] rerun_port)",
    )


def with_telemetry_flags(config, args: argparse.Namespace):
    """``config`` with ``--log``/``--rerun``/``--rerun-live`` applied; output folders checked before the
    run."""
    from dataclasses import replace

    table = config.telemetry
    sinks = list(table.sinks)
    changes: dict = {}
    if args.log:
        changes["mcap_path"] = str(check_output_path(args.log))
        sinks.append("mcap")
    if args.rerun or args.rerun_live:
        if args.rerun:
            changes["rerun_path"] = str(check_output_path(args.rerun))
        changes["rerun_live"] = table.rerun_live or args.rerun_live
        sinks.append("rerun")
    if not changes:
        return config
    return config.replace(telemetry=replace(table, sinks=tuple(dict.fromkeys(sinks)), **changes))


def ask_to_arm() -> bool:
    """Ask on the terminal whether to arm the drives; False without a terminal (scripts pass --arm)."""
    if not sys.stdin.isatty():
        return False
    answer = input("arm the drives? The robot will move. [y/N] ")
    return answer.strip().lower() in ("y", "yes")


#: Exit codes of `sttw run` beyond 0 (survived), 1 (did not survive) and 2 (bad input).
EXIT_PREARM_REFUSED = 3
EXIT_ESTOP = 4


def run_config_command(config, plot, as_json: bool, arm: bool = False, dry_run: bool = False) -> int:
    """Run a configuration, print its summary (or JSON), plot it.

    Exit 0 if it survived, 1 if not, 3 when a pre-arm check refused arming (one reason per
    line on stderr; the drives stay IDLE), 4 after an emergency stop (Ctrl-C, SIGTERM, the
    ``[safety] estop_key``: the reason on one line).
    """
    from sttw_stack.app.run import PrearmError, run
    from sttw_stack.loop.estop import EmergencyStop, EstopSwitch, estop_signals

    label = config.run.name
    if config.telemetry.rerun_live and "rerun" in config.telemetry.sinks:
        from sttw_stack.telemetry.rerun_sink import live_url

        print(
            f"{label}: Rerun live at {live_url(config.telemetry.rerun_port)} "
            f"(`rerun --connect {live_url(config.telemetry.rerun_port)}`)",
            file=sys.stderr,
        )

    def progress(step: int, steps: int) -> None:
        if sys.stderr.isatty() and (step % 50 == 0 or step == steps):
            print(f"\r{label}: {step}/{steps} steps", end="", file=sys.stderr, flush=True)

    tty = sys.stdin.isatty()
    switch = EstopSwitch(
        key=config.safety.estop_key if tty else "", key_fd=sys.stdin.fileno() if tty else None
    )
    if switch.key:
        print(f"{label}: press {switch.key!r} (or Ctrl-C) for an emergency stop", file=sys.stderr)
    try:
        with estop_signals(switch):
            result = run(
                config,
                progress,
                announce=lambda text: print(f"{label}: {text} ...", file=sys.stderr),
                confirm_arm=(lambda: True) if arm else ask_to_arm,
                dry_run=dry_run,
                estop=switch,
            )
    except PrearmError as exc:
        for reason in exc.reasons:
            print(f"sttw run: pre-arm: {reason}", file=sys.stderr)
        print(
            f"sttw run: arming refused ({len(exc.reasons)} pre-arm check(s) failed); the drives stay IDLE",
            file=sys.stderr,
        )
        if as_json:
            print(
                json.dumps(
                    {
                        "scenario": label,
                        "armed": False,
                        "survived": False,
                        "stop_reason": "arming refused by the pre-arm checks",
                        "prearm": exc.report.to_dict(),
                        "refused": exc.reasons,
                    }
                )
            )
        return EXIT_PREARM_REFUSED
    except (EmergencyStop, KeyboardInterrupt) as exc:
        # before the loop ran (building, pre-arm, arming): the build left every drive stopped
        reason = switch.reason or (str(exc) if isinstance(exc, EmergencyStop) else "interrupted")
        print(
            f"sttw run: emergency stop: {reason}: Estop sent to "
            f"{', '.join(switch.sent_to) or 'no drive (none was open yet)'} before the run started",
            file=sys.stderr,
        )
        return EXIT_ESTOP
    if sys.stderr.isatty():
        print(file=sys.stderr)
    if plot:
        from sttw_stack.app.run_plots import plot_run

        plot_run(result, plot)
    s = result.summary
    if as_json:
        print(json.dumps(s))
    else:
        print_summary(s)
        if plot:
            print(f"wrote {plot}")
    drives = s.get("drives_after_stop") or {}
    not_idle = {name: state for name, state in drives.items() if state != "IDLE"}
    if not_idle:
        print(
            "sttw run: warning: drives not confirmed IDLE after the stop: "
            + ", ".join(f"{n} {st}" for n, st in not_idle.items()),
            file=sys.stderr,
        )
    if s.get("estop"):
        e = s["estop"]
        print(
            f"sttw run: emergency stop: {e['reason']}: Estop sent to "
            f"{', '.join(e['sent_to']) or 'no drive (none to stop)'} at t = {s['duration_s']:.2f} s; drives "
            + (", ".join(f"{n} {st}" for n, st in drives.items()) or "unknown"),
            file=sys.stderr,
        )
        return EXIT_ESTOP
    return 0 if s["survived"] else 1


def friction_lines(s: dict) -> list[str]:
    """The summary's friction estimate (``friction``: mu_hat at the end against the mu under the rear
    tyre, how long it took to settle) and the friction changes the estimator detected
    (``estimator_health``), as lines for a person; [] when the run has neither."""
    lines = []
    fr = s.get("friction") or {}
    if fr.get("mu_hat_final") is not None:
        settle = fr.get("settle_s")
        since = "the change" if fr.get("change_t_s") is not None else "the start"
        lines.append(
            f"friction: mu_hat {fr['mu_hat_final']:.3f} (std {fr['mu_std_final']:.3f}) at the end, "
            f"{fr['mu_true_mean']:.3f} under the rear tyre; "
            + (f"within 5 % {settle:.2f} s after {since}" if settle is not None else "not settled within 5 %")
        )
    changes = (s.get("estimator_health") or {}).get("friction_changes")
    if changes:  # none is no news (the detection is off by default)
        lines.append(
            f"friction changes detected: {len(changes)}"
            + "".join(
                f"{'; ' if i else ': '}at {c['t_s']:.3f} s mu {c['mu_before']:.3f} -> {c['mu_after']:.3f}"
                for i, c in enumerate(changes)
            )
        )
    return lines


def path_lines(path: dict | None) -> list[str]:
    """The drift circle's line of the text summary (none without ``[targets] centre_m``)."""
    if not path:
        return []
    centre, radius = path["target"]["centre_m"], path["target"]["radius_m"]
    wanted = f"({centre[0]:g}, {centre[1]:g}) m, radius {radius:.3f} m"
    if not path.get("placed", True):
        return [
            f"drift circle: not placed ({path['mode']}; wanted {wanted}, "
            f"position source {path['position_source']})"
        ]
    if "circles" in path:
        return figure_eight_lines(path)
    if path["settle_s"] is None:
        return [
            f"drift circle: never within {path['settle_threshold_m']:g} m of the wanted centre {wanted}; "
            f"{path['final_centre_error_m']:.3f} m off at the end ({path['laps']:.1f} laps, "
            f"pose from {path['position_source']})"
        ]
    return [
        f"drift circle: centre within {path['centre_error_rms_m']:.3f} m RMS of {wanted} after "
        f"{path['settle_s']:.1f} s (radius {path['radius_error_rms_m']:.3f} m RMS, "
        f"{path['final_centre_error_m']:.3f} m off at the end, {path['laps']:.1f} laps, "
        f"pose from {path['position_source']})"
    ]


def figure_eight_lines(path: dict) -> list[str]:
    """The figure-8's lines of the text summary: the laps, then each circle's."""
    lines = [
        f"figure-8: {path['laps']} laps; the worse circle's centre within "
        f"{path['centre_error_rms_m']:.3f} m RMS "
        f"(radius {path['radius_error_rms_m']:.3f} m RMS), pose from {path['position_source']}"
    ]
    for name, one in zip("AB", path["circles"]):
        centre = one["target"]["centre_m"]
        settled = (
            f"never within {one['settle_threshold_m']:g} m"
            if one["settle_s"] is None
            else f"within {one['centre_error_rms_m']:.3f} m RMS, settled {one['settle_s']:.1f} s "
            "after its first drift began"
        )
        lines.append(
            f"  circle {name} ({centre[0]:.2f}, {centre[1]:.2f}) m: centre {settled} (radius "
            f"{one['radius_error_rms_m']:.3f} m RMS, {one['final_centre_error_m']:.3f} m off at the end; "
            f"{one['visits']} visits, {one['laps']:.1f} laps)"
        )
    return lines


def imu_lines(s: dict) -> list[str]:
    """Which IMU the estimator used from when (``estimator_health.imu_selection``), as a line for a
    person when it switched; [] when it never did (one IMU, or the primary throughout)."""
    selection = (s.get("estimator_health") or {}).get("imu_selection") or []
    if len(selection) < 2:
        return []
    parts = [f"IMU {selection[0]['to']} from the start"] + [
        f"{'none' if e['to'] is None else 'IMU ' + str(e['to'])} from {e['t_s']:.3f} s ({e['reason']})"
        for e in selection[1:]
    ]
    return ["imu: " + "; ".join(parts)]


def print_summary(s: dict) -> None:
    if s.get("prearm"):
        checks = s["prearm"]["checks"]
        fails = [c for c in checks if c["status"] == "fail"]
        print(
            f"pre-arm: {len(checks) - len(fails)}/{len(checks)} checks passed"
            + "".join(f"\n  FAIL {c['name']}: {c['detail']}" for c in fails)
            + (" (dry run: not armed, no command frame sent)" if s.get("dry_run") else "")
        )
    elif s.get("dry_run"):
        print("dry run: not armed, no command frame sent")
    print(
        f"scenario {s['scenario']} (seed {s['seed']}, io {s['io']}, estimator {s['estimator']}): "
        + ("survived" if s["survived"] else f"FAILED: {s['stop_reason']}")
        + f", {s['duration_s']:.2f} s simulated, {s['realtime_factor']:.1f}x real time"
    )
    if s["steady_state"]:
        ss = s["steady_state"]
        print(
            f"  steady state (last 5 s): steer {math.degrees(ss['steer_rad']):.2f} deg, "
            f"roll {math.degrees(ss['roll_rad']):.2f} deg, yaw rate {ss['yaw_rate_rad_s']:.3f} rad/s, "
            f"omega_f {ss['front_wheel_rad_s']:.2f}, omega_r {ss['rear_wheel_rad_s']:.2f} rad/s"
        )
    at_mu = f", mu {s['equilibrium_mu']:.3g}" if s.get("equilibrium_mu") is not None else ""
    for key, model in (("equilibrium_error_pct", "extended"), ("equilibrium_error_pct_paper_model", "paper")):
        for solver, errs in s[key].items():
            print(
                f"  {solver.upper()} ({model} model{at_mu}) vs MuJoCo: roll {errs['roll']:.2f} %, "
                f"front wheel {errs['front_wheel']:.2f} %, rear wheel {errs['rear_wheel']:.2f} %"
            )
    if s.get("friction_adaptation"):
        print(f"  friction: {s['friction_adaptation']}")
    for line in friction_lines(s) + imu_lines(s):
        print(f"  {line}")
    for line in path_lines(s.get("path")):
        print(f"  {line}")
    f = s.get("failsafe") or {}
    if f.get("highest_step_level"):
        print(f"  failsafe: highest step {f['highest_step']} at {f['reached_at_s']:.2f} s: {f['cause']}")
        if f.get("exit"):
            print(f"  failsafe exit: {f['exit']}")
    m = s["mpc"]
    print(
        f"  MPC ({m['solver']}): solve p50 {m['solve_ms_p50']:.2f} ms, p99 {m['solve_ms_p99']:.2f} ms, "
        f"{m['failures']} failures, {m['fallback_steps']} fallback steps in {m['steps']} steps"
    )
    if s.get("scheduling", "normal") != "normal":
        print(f"  scheduler: {s['scheduling']}")
    for line in compute_lines(s.get("compute") or {}):
        print(f"  {line}")


def compute_lines(compute: dict) -> list[str]:
    """The summary's ``compute`` object as a table: each part's CPU time per period (p50 / p99 / max, ms)
    and its p99's share of the period; empty without one."""
    from sttw_stack.loop.control_loop import COMPUTE_PARTS

    if not compute.get("periods"):
        return []
    period = compute["period_ms"]
    lines = [f"compute per {period:g} ms period (CPU ms)   p50     p99     max   p99 share"]
    for part in (*COMPUTE_PARTS, "total"):
        c = compute[part]
        lines.append(
            f"  {part:<36}{c['p50_ms']:7.3f} {c['p99_ms']:7.3f} {c['max_ms']:7.2f}   "
            f"{100.0 * c['p99_ms'] / period:5.1f} %"
        )
    sim = compute.get("simulator") or {}
    if sim.get("max_ms", 0.0) > 0.0:
        lines.append(
            f"  (the in-process simulator, not in the total: p50 {sim['p50_ms']:.3f}, "
            f"p99 {sim['p99_ms']:.3f} ms)"
        )
    return lines


def _cmd_run(args: argparse.Namespace) -> int:
    from sttw_stack.app.config import load_config

    plot = check_output_path(args.plot) if args.plot else None
    config = load_config(args.config)
    overrides = {}
    if args.duration is not None:
        if not args.duration > 0:
            raise CliError(f"--duration: expected a positive number of seconds, got {args.duration:g}")
        overrides["run__duration_s"] = args.duration
    if args.seed is not None:
        overrides["run__seed"] = args.seed
    config = config.with_overrides(**overrides)
    if args.params is not None:
        config = config.replace(vehicle=params_from_args(args))
    if args.dry_run and args.arm:
        raise CliError("--dry-run and --arm: a dry run never arms (choose one)")
    return run_config_command(
        with_telemetry_flags(config, args), plot, args.json, arm=args.arm, dry_run=args.dry_run
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``run`` command."""
    parser = subparsers.add_parser(
        "run",
        help="run a run configuration (TOML): simulator, virtual bike or robot",
        description="Run the stack as a run configuration describes it ([run], [vehicle], [io], [estimator], "
        "[controller], [targets], [telemetry], [safety]). `sttw sim show NAME` prints a shipped one to start "
        "from. Drives are armed only after the pre-arm checks pass ([safety]; docs/deploy.md). Ctrl-C, "
        "SIGTERM or the [safety] estop_key (at a terminal) send Estop to every drive. Exit 0 when the run "
        "survived, 1 when it did not, 2 for a bad configuration, 3 when a pre-arm check refused arming "
        "(one reason per line), 4 after an emergency stop.",
    )
    parser.add_argument(
        "config", metavar="CONFIG", help="a .toml file, or the name of a shipped configuration"
    )
    parser.add_argument(
        "--duration",
        type=finite_float("--duration"),
        default=None,
        metavar="S",
        help="seconds of I/O time (default: [run] duration_s)",
    )
    parser.add_argument("--seed", type=int, default=None, help="override [run] seed")
    parser.add_argument(
        "--arm",
        action="store_true",
        help="arm the drives without asking (scripts, the virtual bike); without it a terminal is "
        "asked and a script is refused; the pre-arm checks run first either way",
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="run the whole stack (estimator, controller, telemetry) on the live frames, but send no "
        "command frame and arm nothing; the pre-arm checks are run and reported only",
    )
    add_params_argument(parser)
    add_output_arguments(parser)
    parser.set_defaults(func=_cmd_run)
