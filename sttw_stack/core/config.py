"""Configuration types shared by every layer: the table machinery and the run's facts.

A run configuration (:mod:`sttw_stack.app.config`) is a set of TOML tables; each part of the
stack reads only its own table, as a dataclass built by :func:`table_from_mapping` (unknown keys
and wrong types refused by name: ``[io] floor: expected one of 'uniform', ...``). What a part
must know of the run beyond its own table (the vehicle, the control period, the seed, how the
controller starts) the composition root hands it explicitly, as a :class:`RunFacts` (the way
Drake hands each driver its own struct), so that no package below the application reads
another layer's table.
"""

from __future__ import annotations

import difflib
import math
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal

from sttw_stack.core.actuators import ActuatorLimits
from sttw_stack.core.errors import UserError
from sttw_stack.core.params import VehicleParams


class ConfigError(UserError):
    """A run configuration was refused; the message names the file, table and key."""


# ----------------------------------------------------------------------------------------
# Typed tables from TOML mappings


def _describe(kind: Any) -> str:
    if kind is float:
        return "a number"
    if kind is int:
        return "an integer"
    if kind is bool:
        return "true or false"
    if kind is str:
        return "a string"
    origin = typing.get_origin(kind)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(kind))
    if origin is tuple:
        return f"a list of {_describe(typing.get_args(kind)[0]).replace('a ', '', 1).replace('an ', '', 1)}s"
    return repr(kind)


def coerce(kind: Any, value: Any, where: str) -> Any:
    """``value`` as a value of the annotated type ``kind``; ConfigError naming ``where`` otherwise.

    Accepts int for float, a list for a tuple, None only where the annotation allows it.
    """
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(kind)
        if value is None and type(None) in options:
            return None
        inner = [o for o in options if o is not type(None)]
        if len(inner) == 1:
            return coerce(inner[0], value, where)
    ok = True
    if kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        value = float(value) if ok else value
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is bool or kind is str:
        ok = isinstance(value, kind)
    elif origin is Literal:
        ok = value in typing.get_args(kind)
    elif origin is tuple:
        ok = isinstance(value, (list, tuple))
        if ok:
            item = typing.get_args(kind)[0]
            return tuple(coerce(item, v, where) for v in value)
    if not ok:
        if kind is float and isinstance(value, float):  # nan / inf: TOML numbers, but no setting
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        raise ConfigError(f"{where}: expected {_describe(kind)}, got {value!r}")
    return value


def unknown_key_hint(key: str, known: Iterable[str]) -> str:
    """What to say about an unknown ``key``: the known key it is a typo of (``friction_change_sigmaa``:
    "did you mean friction_change_sigma?") or the one it is without its unit (``yaw_rate``:
    ``yaw_rate_rad_s``), else the list of the known keys."""
    known = sorted(known)
    with_unit = [k for k in known if k.startswith(f"{key}_")]
    close = with_unit if len(with_unit) == 1 else difflib.get_close_matches(key, known, n=1, cutoff=0.85)
    if close:
        return f"unknown key (did you mean {close[0]}?)"
    return f"unknown key (expected one of {', '.join(known)})"


def check_positive(
    options: Any,
    part: type,
    may_be_zero: Mapping[str, str] | None = None,
    names: Iterable[str] | None = None,
) -> None:
    """UserError naming the first field of options dataclass ``part`` whose value in ``options``
    (a ``part``, or a dataclass composed of it) is not a positive finite number; an optional field
    (``float | None``) may be None (not set). ``may_be_zero``: fields for which 0 is a choice too,
    with what the error says they expect. ``names``: only these fields (default: every field)."""
    may_be_zero = may_be_zero or {}
    chosen = None if names is None else set(names)
    for f in fields(part):
        if chosen is not None and f.name not in chosen:
            continue
        value = getattr(options, f.name)
        if value is None and "None" in str(f.type):
            continue
        ok = isinstance(value, (int, float)) and math.isfinite(value)
        if f.name in may_be_zero:
            if not (ok and value >= 0):
                raise UserError(f"{f.name}: expected {may_be_zero[f.name]}, got {value!r}")
        elif not (ok and value > 0):
            raise UserError(f"{f.name}: expected a positive number, got {value!r}")


def table_from_mapping(cls: type, data: Mapping[str, Any], table: str, ignore: tuple[str, ...] = ()) -> Any:
    """An instance of dataclass ``cls`` from the keys of ``[table]`` (``ignore``: keys handled elsewhere).

    Unknown keys and wrong types are refused by name; the dataclass' own validation
    (:class:`~sttw_stack.core.errors.UserError` from ``__post_init__``) is prefixed with the table.
    """
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls) if f.init}
    values = {}
    for key, value in data.items():
        if key in ignore:
            continue
        if key not in known:
            raise ConfigError(f"[{table}] {key}: {unknown_key_hint(key, known | set(ignore))}")
        values[key] = coerce(hints[key], value, f"[{table}] {key}")
    try:
        return cls(**values)
    except UserError as exc:  # the dataclass' own validation names the key; add the table
        raise ConfigError(f"[{table}] {exc}") from None


@dataclass(frozen=True)
class RunFacts:
    """What a vehicle back-end must know of the run beyond its own ``[io]`` table.

    Built by the composition root (:func:`sttw_stack.app.plugins.run_facts`) from the other
    tables; a back-end reads these and nothing else of the run.

    Attributes:
        vehicle: the vehicle's parameters (``[vehicle]``).
        limits: the actuators' limits (``[vehicle]`` laid under ``[actuators]``).
        period_s: the control period (s; ``[controller] dt_s``): a lock-step simulator steps by it.
        seed: the run's seed (``[run] seed``): the start's perturbation, friction tiles, noise.
        model_params: the controller's model of the vehicle (a simulator starting in the drift
            places the robot in that model's equilibrium of ``start_target``).
        start_target: the schedule's first (steer_rad, yaw_rate_rad_s) target.
        start_at_rest: the controller starts from rest, upright (the full run) rather than in
            the drift; a simulator's ``[io] start`` must agree.
        controller: the controller's name (``[controller] name``), for messages only.
        odrive_watchdog_timeout_s: the drives' watchdog (``[safety]``), which an emulated ODrive
            is configured with unless its own table says otherwise.
    """

    vehicle: VehicleParams
    limits: ActuatorLimits
    period_s: float
    seed: int = 0
    model_params: VehicleParams | None = None
    start_target: tuple[float, float] = (math.radians(-15.0), 1.5)
    start_at_rest: bool = False
    controller: str = "mpc"
    odrive_watchdog_timeout_s: float = 0.5
