"""``sttw sim ...``: write the MJCF, render a picture, measure model-vs-simulator fidelity.

Registered through ``sttw_stack.cli.COMMAND_GROUPS["sim"]``. The ``sim`` group's
subcommand is optional (``dest="sim_command"``) so later issues can add options such as
``--scenario`` to the group itself; with no subcommand the group prints its help, exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path

from sttw_stack.cli import CliError, add_params_argument, finite_float, params_from_args


def _atomic_write(path: Path, data: bytes) -> None:
    """Write via a temp file in the same directory and os.replace: no half-written files."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; these are ordinary shareable files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _floor_from_args(args: argparse.Namespace, default_mu: float):
    from sim_bridge.floors import PatchFloor, TileFloor, UniformFloor

    try:
        if args.floor == "uniform":
            return UniformFloor(args.mu if args.mu is not None else default_mu)
        if args.floor == "tiles":
            return TileFloor(mu_min=args.friction_min, mu_max=args.friction_max, seed=args.seed)
        return PatchFloor(mu_before=args.mu if args.mu is not None else default_mu, mu_after=args.mu_after)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _add_floor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--floor", choices=["uniform", "tiles", "patch"], default="uniform", help="friction floor")
    parser.add_argument("--mu", type=finite_float("--mu"), default=None,
                        help="uniform floor mu (patch: mu before the line); default: params' friction_coefficient")
    parser.add_argument("--mu-after", type=finite_float("--mu-after"), default=0.2, help="patch floor: mu beyond x = 2 m")
    parser.add_argument("--friction-min", type=finite_float("--friction-min"), default=0.25, help="tiles: lower mu bound")
    parser.add_argument("--friction-max", type=finite_float("--friction-max"), default=0.35, help="tiles: upper mu bound")
    parser.add_argument("--seed", type=int, default=0, help="tiles: seed of the mu draw")


def _cmd_xml(args: argparse.Namespace) -> int:
    from sim_bridge.mjcf import build_model, robot_xml, scene_xml

    params = params_from_args(args)
    floor = _floor_from_args(args, params.friction_coefficient)
    out = Path(args.out)
    try:
        build_model(params, floor)  # refuse to write something that does not compile
        robot = robot_xml(params)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    _atomic_write(out / "robot.xml", robot.encode())
    _atomic_write(out / "scene.xml", scene_xml(floor).encode())
    print(f"wrote {out / 'robot.xml'} and {out / 'scene.xml'} (open scene.xml in MuJoCo's viewer)")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    import numpy as np

    from sim_bridge.plant import Plant

    params = params_from_args(args)
    plant = Plant(params, _floor_from_args(args, params.friction_coefficient))
    plant.set_state(np.array([math.radians(args.steer_deg), math.radians(args.roll_deg), 0.0, 0.0, 0.0]), np.zeros(2))
    out = Path(args.out)
    try:
        renderer = mujoco.Renderer(plant.model, height=args.height, width=args.width)
    except Exception as exc:  # no GL context: a user-environment problem, one line
        raise CliError(f"offscreen rendering unavailable ({exc}); try MUJOCO_GL=egl or osmesa") from None
    camera = mujoco.MjvCamera()
    camera.lookat[:] = [0.2, 0.0, 0.15]
    camera.distance, camera.azimuth, camera.elevation = 1.1, 135.0, -20.0
    renderer.update_scene(plant.data, camera)
    pixels = renderer.render()
    renderer.close()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fd, tmp = tempfile.mkstemp(dir=out.parent if str(out.parent) else ".", suffix=".png")
    os.close(fd)
    plt.imsave(tmp, pixels)
    os.replace(tmp, out)
    print(f"wrote {out}")
    return 0


def _cmd_fidelity(args: argparse.Namespace) -> int:
    from sim_bridge import fidelity

    if args.samples < 1:
        raise CliError(f"--samples: expected a positive count, got {args.samples}")
    params = params_from_args(args)
    rows = fidelity.equilibrium_table(params)
    sliding = fidelity.sliding_comparison(params, samples=args.samples, seed=args.seed)
    if args.json:
        print(json.dumps(fidelity.as_json(rows, sliding), indent=2))
    else:
        print("MuJoCo accelerations at NDESA equilibria (the model says 0):")
        print(f"{'steer deg':>9} {'yaw rad/s':>9} {'roll rad':>8} {'phidd rad/s2':>12} {'psidd rad/s2':>12} {'wfdot rad/s2':>12}")
        for r in rows:
            print(f"{r.steer_deg:9.1f} {r.yaw_rate_rad_s:9.2f} {r.roll_rad:8.3f} {r.mujoco_roll_acc:12.3f} "
                  f"{r.mujoco_yaw_acc:12.3f} {r.mujoco_front_acc:12.3f}" + ("" if r.converged else "  (NDESA failed)"))
        print(f"\nRandom sliding states ({sliding.samples}, seed {sliding.seed}): RMS over samples")
        for k, name in enumerate(["phiddot", "psiddot", "omegadot_f"]):
            print(f"  {name:10s} mujoco {sliding.rms_mujoco[k]:8.3f}  model {sliding.rms_model[k]:8.3f}  "
                  f"difference {sliding.rms_difference[k]:8.3f}  ({100 * sliding.relative_difference[k]:.0f} % of model RMS)")
    if args.plot:
        _plot_fidelity(Path(args.plot), rows, sliding)
        print(f"wrote {args.plot}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _plot_fidelity(path: Path, rows, sliding) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    names = ["roll acc phiddot", "yaw acc psiddot", "front wheel acc omegadot_f"]
    fields = ["mujoco_roll_acc", "mujoco_yaw_acc", "mujoco_front_acc"]
    for k in range(3):
        ax = axes[0, k]
        for angle in sorted({r.steer_deg for r in rows}):
            sel = [r for r in rows if r.steer_deg == angle and r.converged]
            ax.plot([r.yaw_rate_rad_s for r in sel], [getattr(r, fields[k]) for r in sel], "o-", label=f"{angle:g} deg")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set(title=f"MuJoCo {names[k]} at NDESA eq.", xlabel="yaw rate rad/s", ylabel="rad/s^2")
        ax.legend()
        ax = axes[1, k]
        a, b = np.array(sliding.mujoco)[:, k], np.array(sliding.model)[:, k]
        ax.plot(b, a, ".")
        lim = [min(a.min(), b.min()), max(a.max(), b.max())]
        ax.plot(lim, lim, "k-", lw=0.8)
        ax.set(title=f"sliding states: {names[k]}", xlabel="model rad/s^2", ylabel="MuJoCo rad/s^2")
    fig.tight_layout()
    fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".", suffix=".png")
    os.close(fd)
    fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    os.replace(tmp, path)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``sim`` command group."""
    sim = subparsers.add_parser("sim", help="MuJoCo virtual bike: MJCF, render, model fidelity")
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="SUBCOMMAND", parser_class=type(sim))
    sim_sub.required = False

    def no_subcommand(_args: argparse.Namespace) -> int:
        sim.print_help(sys.stderr)
        return 2

    sim.set_defaults(func=no_subcommand)

    xml = sim_sub.add_parser("xml", help="write robot.xml and scene.xml (built from --params)")
    xml.add_argument("--out", required=True, metavar="DIR", help="output directory")
    add_params_argument(xml)
    _add_floor_arguments(xml)
    xml.set_defaults(func=_cmd_xml)

    render = sim_sub.add_parser("render", help="offscreen PNG of the robot (MUJOCO_GL=egl)")
    render.add_argument("--out", required=True, metavar="FILE.png")
    render.add_argument("--steer-deg", type=finite_float("--steer-deg"), default=-15.0, help="steer angle, degrees")
    render.add_argument("--roll-deg", type=finite_float("--roll-deg"), default=15.0, help="roll angle, degrees")
    render.add_argument("--width", type=int, default=960)
    render.add_argument("--height", type=int, default=720)
    add_params_argument(render)
    _add_floor_arguments(render)
    render.set_defaults(func=_cmd_render)

    fid = sim_sub.add_parser("fidelity", help="MuJoCo vs the drift model: accelerations at equilibria and sliding states")
    fid.add_argument("--plot", metavar="FILE.png", default=None)
    fid.add_argument("--json", action="store_true", help="machine-readable output")
    fid.add_argument("--samples", type=int, default=60, help="random sliding states")
    fid.add_argument("--seed", type=int, default=0)
    add_params_argument(fid)
    fid.set_defaults(func=_cmd_fidelity)
