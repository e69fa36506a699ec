"""The house: every module of the four packages sits on a floor and imports only downward.

The floors are the folders (docs/architecture.md draws them), from the ground up. A module may
import any module on a lower floor, and modules of its own folder-package (its floor entry);
never a sibling package on its own floor, never a floor above. Function-local imports count
like module-level ones: an import hidden in a function is still a dependency.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("sttw_stack", "drivers", "estimators", "sim_bridge")

#: Floors, bottom first; each entry is a package prefix (a module belongs to its longest match).
FLOORS: list[tuple[str, ...]] = [
    ("sttw_stack.core", "sttw_stack"),
    ("sim_bridge.errors",),
    ("sttw_stack.model",),
    ("sttw_stack.equilibrium",),
    ("sttw_stack.control", "sttw_stack.telemetry"),
    ("sttw_stack.loop",),
    ("drivers", "estimators", "sim_bridge.plant", "sim_bridge"),
    ("sim_bridge.bike",),
    ("sttw_stack.app",),
    ("sim_bridge.experiments",),
    ("sttw_stack.app.commands",),
]
#: Packages whose ``__init__`` may gather its sub-packages' names for users (a facade, not a
#: dependency of anything inside the house).
FACADES = {"sttw_stack", "sim_bridge"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def placement(module: str) -> tuple[int, str]:
    """(floor, the floor entry ``module`` belongs to): its longest matching prefix."""
    best: tuple[int, str] | None = None
    for level, entries in enumerate(FLOORS):
        for entry in entries:
            if (module == entry or module.startswith(entry + ".")) and (
                best is None or len(entry) > len(best[1])
            ):
                best = (level, entry)
    if best is None:
        raise AssertionError(f"{module}: on no floor of this test (place its folder)")
    return best


def imports(path: Path) -> list[str]:
    """Every module of the four packages that ``path`` imports, anywhere in the file."""
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append(node.module)
            # ``from package import module`` imports the module
            found += [
                f"{node.module}.{alias.name}"
                for alias in node.names
                if (ROOT / node.module.replace(".", "/") / f"{alias.name}.py").exists()
                or (ROOT / node.module.replace(".", "/") / alias.name / "__init__.py").exists()
            ]
    return [name for name in found if name.split(".")[0] in PACKAGES]


def existing_module(name: str) -> str:
    """``name`` or its longest prefix that is a module file (an attribute path is cut back)."""
    parts = name.split(".")
    while parts:
        base = ROOT.joinpath(*parts)
        if base.with_suffix(".py").exists() or (base / "__init__.py").exists():
            return ".".join(parts)
        parts.pop()
    raise AssertionError(f"{name}: no such module")


SOURCES = sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))
GRAPH = {module_name(p): sorted({existing_module(n) for n in imports(p)} - {module_name(p)}) for p in SOURCES}


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_each_module_imports_only_downward(path: Path):
    own = module_name(path)
    if own in FACADES:
        return
    own_floor, own_entry = placement(own)
    for other in GRAPH[own]:
        floor, entry = placement(other)
        if entry == own_entry or other in PACKAGES and path.name != "__init__.py":
            # its own folder-package, or a package's facade ``__init__``, which must itself be downward
            if other in PACKAGES and other not in FACADES:
                assert placement(other)[0] <= own_floor
            continue
        assert floor < own_floor, (
            f"{own} (floor {own_floor}, {own_entry}) imports {other} (floor {floor}, {entry}): "
            "a module imports only from floors below its own"
        )


def _cycle() -> list[str] | None:
    """One import circle among the four packages' modules, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in GRAPH.get(node, []):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for start in sorted(GRAPH):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_no_import_circles():
    circle = _cycle()
    assert circle is None, "import circle: " + " -> ".join(circle)


def test_importing_the_stack_pulls_in_no_simulator_hardware_or_ray():
    code = (
        "import sys, sttw_stack, sttw_stack.app.cli; "
        "print(' '.join(m for m in ('mujoco', 'ray', 'can', 'pymavlink', 'rerun', 'sim_bridge', 'drivers') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""
