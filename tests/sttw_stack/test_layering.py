"""The house: sttw_stack imports none of the back-end packages, and each floor imports only downward.

Back-ends and estimators are reached through registries (``"module:attribute"`` strings), so
a plain import of drivers, estimators or sim_bridge anywhere in sttw_stack is a layering bug.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BACK_ENDS = ("drivers", "estimators", "sim_bridge")
#: Floors of the core, bottom first; a module may import its own floor and those below.
FLOORS = [
    {"errors", "msgs", "params", "actuators", "clock", "fileio", "registry", "compiled", "checks", "estop",
     "streaming", "scheduling"},
    {"model", "io", "telemetry"},
    {"equilibrium"},
    {"control"},
    {"loop", "config", "summary", "failsafe"},
    {"run", "run_plots", "replay"},
    {"tune"},
    {"cli", "run_cli"},
]


def _floor(name: str) -> int:
    for level, members in enumerate(FLOORS):
        if name in members:
            return level
    raise AssertionError(f"sttw_stack.{name}: not placed on a floor in this test (add it)")


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


CORE = sorted((ROOT / "sttw_stack").rglob("*.py"))


@pytest.mark.parametrize("path", CORE, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_core_imports_no_back_end_and_only_downward(path: Path):
    rel = path.relative_to(ROOT / "sttw_stack")
    own = rel.parts[0][:-3] if len(rel.parts) == 1 else rel.parts[0]
    if own == "__init__":
        return
    if path.stem == "cli" or path.stem.endswith("_cli"):
        own = "cli"  # a command group lives next to its code but is the CLI's floor
    for name in _imports(path):
        top = name.split(".")[0]
        assert top not in BACK_ENDS, f"{rel} imports {name}: reach back-ends through a registry"
        if top == "sttw_stack" and name.count(".") >= 1:
            other = name.split(".")[1]
            assert _floor(other) <= _floor(own), f"{rel} imports {name}, a floor above its own"
