"""``sttw sim ...``: write the MJCF, render a picture, measure model-vs-simulator fidelity.

Registered through ``sttw_stack.app.cli.COMMAND_GROUPS["sim"]``. The ``sim`` group's
subcommand is optional (``dest="sim_command"``) so that the group itself takes options such as
``--scenario`` (:mod:`sttw_stack.app.commands.sim_scenario`); with no subcommand it prints its help, exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from sttw_stack.app.cli import CliError, add_params_argument, finite_float, params_from_args
from sttw_stack.core.fileio import atomic_write, check_output_path


def _floor_from_args(args: argparse.Namespace, default_mu: float):
    from sim_bridge.plant.floors import PatchFloor, TileFloor, UniformFloor

    try:
        if args.floor == "uniform":
            return UniformFloor(args.mu if args.mu is not None else default_mu)
        if args.floor == "tiles":
            return TileFloor(mu_min=args.friction_min, mu_max=args.friction_max, seed=args.seed)
        return PatchFloor(mu_before=args.mu if args.mu is not None else default_mu, mu_after=args.mu_after)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _add_floor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--floor", choices=["uniform", "tiles", "patch"], default="uniform", help="friction floor"
    )
    parser.add_argument(
        "--mu",
        type=finite_float("--mu"),
        default=None,
        help="uniform floor mu (patch: mu before the line); default: params' friction_coefficient",
    )
    parser.add_argument(
        "--mu-after", type=finite_float("--mu-after"), default=0.2, help="patch floor: mu beyond x = 2 m"
    )
    parser.add_argument(
        "--friction-min", type=finite_float("--friction-min"), default=0.25, help="tiles: lower mu bound"
    )
    parser.add_argument(
        "--friction-max", type=finite_float("--friction-max"), default=0.35, help="tiles: upper mu bound"
    )
    parser.add_argument("--seed", type=int, default=0, help="tiles: seed of the mu draw")


def _cmd_show(args: argparse.Namespace) -> int:
    from sttw_stack.app.config import shipped_config_text, shipped_configs

    if args.name is None:
        print("\n".join(shipped_configs()))
        return 0
    print(shipped_config_text(args.name), end="")
    return 0


def _cmd_xml(args: argparse.Namespace) -> int:
    from sim_bridge.plant.mjcf import build_model, robot_xml, scene_xml

    params = params_from_args(args)
    floor = _floor_from_args(args, params.friction_coefficient)
    out = Path(args.out)
    try:
        build_model(params, floor)  # refuse to write something that does not compile
        robot = robot_xml(params)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    for name, text in (("robot.xml", robot), ("scene.xml", scene_xml(floor))):
        with atomic_write(out / name, "w", encoding="utf-8") as handle:
            handle.write(text)
    print(f"wrote {out / 'robot.xml'} and {out / 'scene.xml'} (open scene.xml in MuJoCo's viewer)")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    import numpy as np

    from sim_bridge.plant.mujoco_plant import Plant

    out = check_output_path(args.out)
    params = params_from_args(args)
    plant = Plant(params, _floor_from_args(args, params.friction_coefficient))
    plant.set_state(
        np.array([math.radians(args.steer_deg), math.radians(args.roll_deg), 0.0, 0.0, 0.0]), np.zeros(2)
    )
    if not (16 <= args.width <= 4096 and 16 <= args.height <= 4096):
        raise CliError(f"--width/--height: expected 16 to 4096 pixels, got {args.width}x{args.height}")
    # The plant's physics model has no visual floor tiles: draw its pose in the full model.
    model = plant.visual_model()
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, args.width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, args.height)
    data = mujoco.MjData(model)
    data.qpos[:] = plant.data.qpos
    mujoco.mj_forward(model, data)
    try:
        renderer = mujoco.Renderer(model, height=args.height, width=args.width)
    except Exception as exc:  # no GL context: a user-environment problem, one line
        raise CliError(f"offscreen rendering unavailable ({exc}); try MUJOCO_GL=egl or osmesa") from None
    camera = mujoco.MjvCamera()
    camera.lookat[:] = [0.2, 0.0, 0.15]
    camera.distance, camera.azimuth, camera.elevation = 1.1, 135.0, -20.0
    renderer.update_scene(data, camera)
    pixels = renderer.render()
    renderer.close()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with atomic_write(out, "wb") as handle:
        plt.imsave(handle, pixels, format="png")
    print(f"wrote {out}")
    return 0


def _cmd_fidelity(args: argparse.Namespace) -> int:
    from sim_bridge.experiments import fidelity

    if args.samples < 1:
        raise CliError(f"--samples: expected a positive count, got {args.samples}")
    if not (1.0 <= args.window_ms <= 500.0):
        raise CliError(f"--window-ms: expected 1 to 500 ms, got {args.window_ms}")
    plot = check_output_path(args.plot) if args.plot else None
    params = params_from_args(args)
    modes = fidelity.REAR_FRICTION_MODELS if args.rear_friction == "both" else (args.rear_friction,)
    report = fidelity.fidelity_report(params, args.samples, args.seed, args.window_ms * 1e-3, modes)
    if args.json:
        print(json.dumps(fidelity.as_json(report), indent=2))
    else:
        for mode, (rows, sliding) in report.items():
            _print_fidelity(mode, rows, sliding, args.window_ms)
    if plot:
        _plot_fidelity(plot, report)
        print(f"wrote {args.plot}", file=sys.stderr if args.json else sys.stdout)
    return 0


_ACC_NAMES = ("phiddot", "psiddot", "omegadot_f")


def _print_fidelity(mode: str, rows, sliding, window_ms: float) -> None:
    print(f"=== rear tyre: {mode} ===")
    print(
        f"MuJoCo accelerations (rad/s^2) at NDESA equilibria (the model says 0 at the placed state); "
        f"window = mean over the first {window_ms:g} ms, model = its accelerations along that trajectory;"
    )
    print("N/mg = (N_f + N_r) / (m g)")
    print(
        f"{'steer':>5} {'yaw':>4} | {'instant phidd psidd  wfdot':>26} | {'window phidd psidd  wfdot':>25} |"
        f" {'model phidd psidd  wfdot':>24} | {'N/mg inst':>9} {'window':>6}"
    )
    for r in rows:
        if r.probe is None:
            print(f"{r.steer_deg:5.1f} {r.yaw_rate_rad_s:4.2f}   (NDESA failed)")
            continue
        q = r.probe
        fmt = lambda v: " ".join(f"{x:6.2f}" for x in v)  # noqa: E731
        print(
            f"{r.steer_deg:5.1f} {r.yaw_rate_rad_s:4.2f} | {'':5}{fmt(q.mujoco_instant)} | "
            f"{'':4}{fmt(q.mujoco_window)} | {'':3}{fmt(q.model_window)} | "
            f"{q.normal_instant:9.3f} {q.normal_window:6.3f}"
        )
    ok = [r.probe for r in rows if r.probe is not None]
    if ok:
        gap = np.array([np.subtract(q.mujoco_window, q.model_window) for q in ok])
        inst = np.array([q.mujoco_instant for q in ok])
        print(
            "  mean |MuJoCo - model|: instant "
            + " ".join(f"{n} {v:.2f}" for n, v in zip(_ACC_NAMES, np.abs(inst).mean(0)))
            + "; window "
            + " ".join(f"{n} {v:.2f}" for n, v in zip(_ACC_NAMES, np.abs(gap).mean(0)))
        )
    print(f"Random sliding states ({sliding.samples}, seed {sliding.seed}): RMS over samples")
    rel_i = sliding.relative(sliding.rms_difference_instant, sliding.rms_model_instant)
    rel_w = sliding.relative(sliding.rms_difference_window, sliding.rms_model_window)
    for k, name in enumerate(_ACC_NAMES):
        print(
            f"  {name:10s} instant: model {sliding.rms_model_instant[k]:6.2f} diff "
            f"{sliding.rms_difference_instant[k]:6.2f} ({100 * rel_i[k]:3.0f} %)   window: model "
            f"{sliding.rms_model_window[k]:6.2f} diff {sliding.rms_difference_window[k]:6.2f} "
            f"({100 * rel_w[k]:3.0f} %)"
        )
    print()


def _plot_fidelity(path: Path, report) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(14, 8))
    titles = ["roll acc phiddot", "yaw acc psiddot", "front wheel omegadot_f"]
    styles = {"coulomb": "-", "contact": "--"}
    for mode, (rows, sliding) in report.items():
        for k in range(3):
            ax = axes[0, k]
            for n, angle in enumerate(sorted({r.steer_deg for r in rows})):
                sel = [r for r in rows if r.steer_deg == angle and r.probe is not None]
                gap = [r.probe.mujoco_window[k] - r.probe.model_window[k] for r in sel]
                ax.plot(
                    [r.yaw_rate_rad_s for r in sel],
                    gap,
                    styles.get(mode, ":"),
                    marker="o",
                    ms=3,
                    color=f"C{n}",
                    label=f"{mode} {angle:g} deg",
                )
            ax = axes[1, k]
            a = np.array([q.mujoco_window[k] for q in sliding.probes])
            b = np.array([q.model_window[k] for q in sliding.probes])
            ax.plot(b, a, "o" if mode == "coulomb" else "x", ms=3, label=mode)
    for k in range(3):
        ax = axes[0, k]
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set(
            title=f"{titles[k]}\nMuJoCo - model, NDESA eq. (window)",
            xlabel="yaw rate rad/s",
            ylabel="rad/s^2",
        )
        ax.legend(fontsize=7)
        ax = axes[1, k]
        lo, hi = ax.get_xlim()
        ax.plot([lo, hi], [lo, hi], "k-", lw=0.8)
        ax.set(title=f"{titles[k]}\nsliding states (window)", xlabel="model rad/s^2", ylabel="MuJoCo rad/s^2")
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, dpi=110, format="png")
    plt.close(fig)


from sttw_stack.app.commands.sim_scenario import (  # noqa: E402
    add_scenario_arguments,
    run_compare_command,
    run_scenario_command,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``sim`` command group."""
    sim = subparsers.add_parser(
        "sim",
        help="MuJoCo virtual bike: closed-loop scenarios, MJCF, render, model fidelity",
        description="The MuJoCo virtual bike. Run a closed-loop scenario with --scenario NAME, "
        "or use a sub-command.",
    )
    add_scenario_arguments(sim)
    add_params_argument(sim)
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", parser_class=type(sim))
    sim_sub.required = False

    def no_subcommand(args: argparse.Namespace) -> int:
        if getattr(args, "scenario", None):
            return run_scenario_command(args)
        sim.print_help(sys.stderr)
        return 2

    sim.set_defaults(func=no_subcommand)

    show = sim_sub.add_parser(
        "show",
        help="print a shipped run configuration (the starting point for your own)",
        description="Print a shipped run configuration with its comments. Save it, edit it, and run it with "
        "`sttw run FILE.toml` or `sttw sim --scenario FILE.toml`.",
    )
    show.add_argument(
        "name", nargs="?", default=None, metavar="NAME", help="a shipped configuration (omit to list them)"
    )
    show.set_defaults(func=_cmd_show)

    xml = sim_sub.add_parser("xml", help="write robot.xml and scene.xml (built from --params)")
    xml.add_argument("--out", required=True, metavar="DIR", help="output directory")
    add_params_argument(xml, inherit=True)
    _add_floor_arguments(xml)
    xml.set_defaults(func=_cmd_xml)

    render = sim_sub.add_parser("render", help="offscreen PNG of the robot (MUJOCO_GL=egl)")
    render.add_argument("--out", required=True, metavar="FILE.png")
    render.add_argument(
        "--steer-deg", type=finite_float("--steer-deg"), default=-15.0, help="steer angle, degrees"
    )
    render.add_argument(
        "--roll-deg", type=finite_float("--roll-deg"), default=15.0, help="roll angle, degrees"
    )
    render.add_argument("--width", type=int, default=960)
    render.add_argument("--height", type=int, default=720)
    add_params_argument(render, inherit=True)
    _add_floor_arguments(render)
    render.set_defaults(func=_cmd_render)

    fid = sim_sub.add_parser(
        "fidelity", help="MuJoCo vs the drift model: accelerations at equilibria and sliding states"
    )
    fid.add_argument("--plot", metavar="FILE.png", default=None)
    fid.add_argument("--json", action="store_true", help="machine-readable output")
    fid.add_argument("--samples", type=int, default=60, help="random sliding states")
    fid.add_argument("--seed", type=int, default=0)
    fid.add_argument(
        "--rear-friction",
        choices=["coulomb", "contact", "both"],
        default="both",
        help="rear tyre friction model(s) to measure (SimOptions.rear_friction)",
    )
    fid.add_argument(
        "--window-ms",
        type=finite_float("--window-ms"),
        default=30.0,
        help="averaging window after placement, ms",
    )
    add_params_argument(fid, inherit=True)
    fid.set_defaults(func=_cmd_fidelity)

    cmp = sim_sub.add_parser(
        "compare-equilibria",
        help="the paper's Fig. 5: MuJoCo's steady drifts (MPC in the loop) against NDESA and ADESA",
        description="Hold counter-steer at several yaw rates in closed loop, record MuJoCo's steady states, "
        "and compare NDESA and ADESA there (errors and solve times).",
    )
    cmp.add_argument(
        "--steer-deg",
        type=finite_float("--steer-deg"),
        nargs="+",
        default=[15.0],
        metavar="D",
        help="counter-steer magnitudes in degrees (default: 15)",
    )
    cmp.add_argument(
        "--yaw-rates",
        type=finite_float("--yaw-rates"),
        nargs="+",
        default=[0.6, 0.8, 1.0, 1.2, 1.5],
        metavar="W",
        help="target yaw rates in rad/s (default: 0.6 0.8 1.0 1.2 1.5)",
    )
    cmp.add_argument(
        "--duration", type=finite_float("--duration"), default=12.0, help="seconds per run (default 12)"
    )
    cmp.add_argument("--seed", type=int, default=0)
    cmp.add_argument("--plot", metavar="FILE.png", default=None)
    cmp.add_argument("--json", action="store_true", help="print one JSON object")
    add_params_argument(cmp, inherit=True)
    cmp.set_defaults(func=run_compare_command)
