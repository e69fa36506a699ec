"""Registries: a name -> ``"module:attribute"`` table, imported only when a name is used.

The pattern python-can uses for its bus interfaces: ``import sttw_stack`` never needs a
back-end's dependencies (MuJoCo, python-can, pymavlink); only the one that is chosen is
imported, and a missing dependency is a one-line user error naming it.
"""

from __future__ import annotations

import importlib
from typing import Any

from sttw_stack.core.errors import UserError


def resolve(registry: dict[str, str], name: str, what: str, error: type[UserError] = UserError) -> Any:
    """The attribute ``registry[name]`` names; ``error`` (naming ``what``) if unknown or not importable."""
    if name not in registry:
        raise error(f"{what} {name!r}: unknown (expected one of {', '.join(sorted(registry))})")
    module_name, _, attribute = registry[name].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise error(
            f"{what} {name!r}: cannot import {module_name} ({exc}; install its dependencies)"
        ) from None
    return getattr(module, attribute)
