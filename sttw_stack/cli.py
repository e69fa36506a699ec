"""The ``sttw`` command.

Command groups live next to the code they drive and are found through a registry of
``"module:function"`` strings, imported lazily, so ``sttw_stack`` never imports the
optional back-end packages (``sim_bridge`` needs MuJoCo) unless their commands are used.
Each ``register(subparsers)`` function adds one sub-command group and sets ``func`` on
its leaf parsers; ``func(args)`` returns the process exit code.

User mistakes raise :class:`~sttw_stack.errors.UserError` (:class:`CliError` here,
``ParamsError``, ``EquilibriumInputError``, ...): one line on stderr, exit code 2, no
traceback.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from typing import Callable, Sequence

from sttw_stack.errors import UserError
from sttw_stack.params import VehicleParams, load_params

#: name -> "module:register"; the group's module is imported only when the CLI is built.
COMMAND_GROUPS: dict[str, str] = {
    "equilibrium": "sttw_stack.equilibrium.cli:register",
    "sim": "sim_bridge.cli:register",
}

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


def add_params_argument(parser: argparse.ArgumentParser) -> None:
    """The shared ``--params FILE`` option (TOML with a ``[vehicle]`` table)."""
    parser.add_argument(
        "--params",
        metavar="FILE",
        default=None,
        help="TOML file whose [vehicle] table overrides the paper's Table I parameters",
    )


def params_from_args(args: argparse.Namespace) -> VehicleParams:
    """The vehicle parameters selected by ``--params`` (defaults without it)."""
    return load_params(getattr(args, "params", None))


def _unavailable_group(name: str, reason: str) -> Callable[[argparse._SubParsersAction], None]:
    def register(subparsers: argparse._SubParsersAction) -> None:
        parser = subparsers.add_parser(name, help=f"(unavailable: {reason})")

        def fail(_args: argparse.Namespace) -> int:
            raise CliError(f"'{name}' commands are unavailable: {reason}")

        parser.set_defaults(func=fail)

    return register


def _load_group(name: str, target: str) -> Callable[[argparse._SubParsersAction], None]:
    module_name, _, func_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        return _unavailable_group(name, f"{exc} (install the package's dependencies)")
    return getattr(module, func_name)


def build_parser() -> argparse.ArgumentParser:
    """The full ``sttw`` parser with every registered command group."""
    parser = _Parser(
        prog="sttw",
        description=(
            "STTW drift stack: drifting equilibria (NDESA/ADESA), the MuJoCo virtual bike and "
            "the drift MPC. SI units inside; degrees only where a flag says so (--steer-deg)."
        ),
    )
    subparsers = parser.add_subparsers(dest="group", metavar="COMMAND", parser_class=_Parser)
    for name, target in COMMAND_GROUPS.items():
        _load_group(name, target)(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sttw`` console script; returns the exit code."""
    parser = build_parser()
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
