"""``--fault KEY=VALUE``: set an ``[io.faults]`` key of the virtual bike from the command line.

The same keys as the configuration's ``[io.faults]`` table (:class:`~sim_bridge.bike.faults.BikeFaults`),
with VALUE written as in TOML (``frame_loss_percent=10``, ``silent_node="rear"`` or
``silent_node=rear``, ``gyro_bias_step_rad_s=[0, 0, 0.02]``). Flags override the file; the
bike validates the result (one line naming ``[io.faults] KEY``).
"""

from __future__ import annotations

import tomllib
from dataclasses import replace
from typing import Any, Protocol, Self, TypeVar

from sttw_stack.core.errors import UserError


class FaultFlagError(UserError):
    """A malformed ``--fault KEY=VALUE`` flag; one line naming the flag."""


def parse_fault_flag(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> (key, value), VALUE parsed as TOML (a bare word is a string)."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key or not raw:
        raise FaultFlagError(f"--fault: expected KEY=VALUE (e.g. frame_loss_percent=10), got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word: silent_node=rear
    return key, value


class WithIoTable(Protocol):
    """A run configuration (:class:`sttw_stack.app.config.RunConfig`) as far as this reads it: ``[io]``."""

    @property
    def io(self) -> Any: ...  # its ``options`` are the table's keys

    def replace(self, **tables: Any) -> Self: ...


Config = TypeVar("Config", bound=WithIoTable)


def with_fault_flags(config: Config, flags: list[str] | None) -> Config:
    """``config`` with each ``--fault KEY=VALUE`` set in ``[io.faults]`` (nothing else is read or changed)."""
    if not flags:
        return config
    io = dict(config.io.options)
    faults = dict(io.get("faults", {}))
    for flag in flags:
        key, value = parse_fault_flag(flag)
        faults[key] = value
    io["faults"] = faults
    return config.replace(io=replace(config.io, options=io))


def add_fault_argument(parser) -> None:
    """The repeatable ``--fault KEY=VALUE`` option."""
    parser.add_argument(
        "--fault",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="inject a virtual-bike fault ([io.faults] keys: frame_loss_percent, frame_delay_ms, "
        "corrupt_percent, silent_node + silent_at_s, motor_error_node + motor_error_at_s, "
        "imu_dropout_at_s + imu_dropout_s, imu_stuck_at_s, imu_nan_at_s + imu_nan_s, gyro_bias_step_at_s + "
        "gyro_bias_step_rad_s, imu_index: the IMU those hit; random_every_s + random_from_s + random_kinds: "
        "a seeded random schedule of the non-fatal faults); repeatable",
    )
