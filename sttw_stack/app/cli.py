"""The ``sttw`` command.

Command groups live next to the code they drive and are found through a registry of
``"module:function"`` strings. Only the group named on the command line is imported (``sttw
--help`` imports none), so ``sttw equilibrium ...`` never imports MuJoCo. Each
``register(subparsers)`` function adds one sub-command group and sets ``func`` on its leaf
parsers; ``func(args)`` returns the process exit code. A group whose optional dependency is
missing is listed as unavailable with the reason; any other error importing it is a bug
and is raised as such.

User mistakes raise :class:`~sttw_stack.core.errors.UserError` (:class:`CliError` here,
``ParamsError``, ``EquilibriumInputError``, ...): one line on stderr, exit code 2, no
traceback.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Callable, Sequence

from sttw_stack.core.errors import UserError
from sttw_stack.core.params import VehicleParams, load_params

#: name -> (one line of help, "module:register"); a group's module is imported only when it is used.
COMMAND_GROUPS: dict[str, tuple[str, str]] = {
    "equilibrium": (
        "drifting equilibria: NDESA/ADESA points, curves, comparisons, C code",
        "sttw_stack.app.commands.equilibrium:register",
    ),
    "sim": (
        "MuJoCo virtual bike: closed-loop scenarios, shipped configurations, MJCF, render, model fidelity",
        "sttw_stack.app.commands.sim:register",
    ),
    "run": (
        "run a run configuration (TOML): simulator, virtual bike or robot",
        "sttw_stack.app.commands.run:register",
    ),
    "bike": (
        "the virtual bike as its own process: emulated ODrives on CAN, a flight controller on MAVLink",
        "sttw_stack.app.commands.bike:register",
    ),
    "log": (
        "MCAP logs: what a log holds (info), its figure (plot), recovering a truncated one (recover)",
        "sttw_stack.app.commands.log:register",
    ),
    "replay": (
        "rerun a logged run's estimator and controller on its recorded sensors, compare with the log",
        "sttw_stack.app.commands.replay:register",
    ),
    "tune": (
        "grid/random search of --set values over logs and scenarios, in parallel on Ray, ranked by a cost",
        "sttw_stack.app.commands.tune:register",
    ),
    "bench": (
        "will the stack fit on this computer: its CPU time per control period on a fixed workload",
        "sttw_stack.app.commands.bench:register",
    ),
    "check": (
        "bring-up check of a robot or `sttw bike`: listens only, reports nodes, IMU and signs (pass/fail)",
        "sttw_stack.app.commands.check:register",
    ),
}
#: Our own packages: a missing module among these is a bug, not a missing optional dependency.
_OWN_PACKAGES = frozenset({"sttw_stack", "drivers", "estimators", "sim_bridge"})

EXIT_USAGE = 2


class CliError(UserError):
    """A user mistake on the command line; printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line on stderr (the usage is in ``--help``)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def finite_float(name: str = "") -> Callable[[str], float]:
    """An argparse ``type`` that accepts finite decimal numbers only.

    argparse itself prefixes the error with the flag (``argument --yaw-rate: ...``);
    ``name`` only labels the parser in ``--help`` listings of types.
    """

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        return value

    parse.__name__ = name.lstrip("-") or "number"

    return parse


def seeds(text: str) -> list[int]:
    """An argparse ``type`` for a set of seeds: ranges (both ends in) and single seeds, comma-separated:
    ``"0-9"``, ``"0,3,5"``, ``"1-3,7"``; each >= 0, in the order given. argparse prefixes its error with
    the flag (``argument --seeds: ...``)."""
    chosen: list[int] = []
    try:
        for part in text.split(","):
            first, dash, last = part.strip().partition("-")
            lo = int(first)
            chosen.extend(range(lo, int(last) + 1) if dash else [lo])
    except ValueError:
        chosen = []
    if not chosen or min(chosen) < 0:
        raise argparse.ArgumentTypeError(f"expected seeds as 0-9, 0,3,5 or 1-3,7 (each >= 0), got {text!r}")
    return chosen


def add_params_argument(parser: argparse.ArgumentParser, *, inherit: bool = False) -> None:
    """The shared ``--params FILE`` option (TOML with a ``[vehicle]`` table).

    ``inherit=True`` for a sub-command whose parent group also takes ``--params``: the
    sub-command's option then has no default of its own, so ``sttw sim --params F xml``
    and ``sttw sim xml --params F`` both reach it (argparse would otherwise let the
    sub-parser's default overwrite the parent's value).
    """
    parser.add_argument(
        "--params",
        metavar="FILE",
        default=argparse.SUPPRESS if inherit else None,
        help="TOML file whose [vehicle] table overrides the paper's Table I parameters, or a shipped "
        "robot's name (large-motorcycle); actuators and MPC tuning follow the vehicle",
    )


def params_from_args(args: argparse.Namespace) -> VehicleParams:
    """The vehicle parameters selected by ``--params`` (defaults without it)."""
    return load_params(getattr(args, "params", None))


def _placeholder_group(name: str, help_text: str) -> Callable[[argparse._SubParsersAction], None]:
    """A group listed in ``sttw --help`` without importing it."""

    def register(subparsers: argparse._SubParsersAction) -> None:
        subparsers.add_parser(name, help=help_text, add_help=False)

    return register


def _unavailable_group(name: str, reason: str) -> Callable[[argparse._SubParsersAction], None]:
    def register(subparsers: argparse._SubParsersAction) -> None:
        parser = subparsers.add_parser(name, help=f"(unavailable: {reason})")
        parser.add_argument("rest", nargs=argparse.REMAINDER)

        def fail(_args: argparse.Namespace) -> int:
            raise CliError(f"'{name}' commands are unavailable: {reason}")

        parser.set_defaults(func=fail)

    return register


def _load_group(name: str, target: str) -> Callable[[argparse._SubParsersAction], None]:
    module_name, _, func_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if not missing or missing in _OWN_PACKAGES:
            raise  # a bug in the project, not a missing optional dependency
        return _unavailable_group(
            name, f"missing the {missing!r} package (install the project's dependencies)"
        )
    return getattr(module, func_name)


def _requested_group(argv: Sequence[str]) -> str | None:
    """The command group named on the command line (the first argument that is one), if any."""
    for arg in argv:
        if not arg.startswith("-"):
            return arg if arg in COMMAND_GROUPS else None
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``sttw`` parser; only the group named in ``argv`` is imported (None: every group)."""
    parser = _Parser(
        prog="sttw",
        description=(
            "STTW drift stack: drifting equilibria (NDESA/ADESA), the MuJoCo virtual bike, the drift "
            "MPC and run configurations. SI units inside; degrees only where a flag says so (--steer-deg)."
        ),
    )
    subparsers = parser.add_subparsers(dest="group", metavar="COMMAND", parser_class=_Parser)
    wanted = None if argv is None else _requested_group(argv)
    for name, (help_text, target) in COMMAND_GROUPS.items():
        if argv is None or name == wanted:
            _load_group(name, target)(subparsers)
        else:
            _placeholder_group(name, help_text)(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sttw`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error already printed on one line
        return int(exc.code or 0)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(func(args) or 0)
    except UserError as exc:
        print(f"sttw: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sttw: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
