"""The vehicle I/O interface and the registry of its back-ends.

A :class:`VehicleIO` is where frames come from and commands go to: the real robot (CAN
motor controllers and a MAVLink IMU), the MuJoCo virtual bike, or a recorded log. The
loop only sees this interface. Back-ends are named in :data:`IO_BACKENDS` as
``"module:Class"`` strings (extendable through the ``sttw_stack.io`` entry-point group)
and imported only when created, so ``import sttw_stack`` never needs MuJoCo, python-can
or pymavlink -- the pattern python-can uses for its bus interfaces.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from importlib import metadata
from typing import Any

from sttw_stack.clock import Clock
from sttw_stack.errors import UserError
from sttw_stack.msgs import MotorCommand, SensorFrame

#: name -> "module:Class" of the built-in back-ends.
IO_BACKENDS: dict[str, str] = {
    "sim": "sim_bridge.io:PlantIO",
}
ENTRY_POINT_GROUP = "sttw_stack.io"


class VehicleIO(ABC):
    """One vehicle: ``open()``, then ``read()``/``write()`` each control period, ``close()``.

    Contract:
        - ``clock`` is the source's time base; every message it returns is stamped from it.
        - ``read()`` returns every message that arrived since the previous ``read()``.
        - ``write(cmd)`` sends a command and returns what was applied (after clipping to
          the actuator limits). On a lock-step simulator it also advances time by one
          control period.
        - ``close()`` is idempotent; the object is a context manager.
    """

    clock: Clock

    @abstractmethod
    def open(self) -> None:
        """Connect (or build the simulator); ``read``/``write`` are valid afterwards."""

    @abstractmethod
    def close(self) -> None:
        """Release the connection; safe to call more than once."""

    @abstractmethod
    def read(self) -> SensorFrame:
        """All messages since the last read, in arrival order, stamped with ``clock``."""

    @abstractmethod
    def write(self, cmd: MotorCommand) -> MotorCommand:
        """Send ``cmd``; return the command actually applied (clipped to limits)."""

    def __enter__(self) -> "VehicleIO":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def available_backends() -> dict[str, str]:
    """Built-in and entry-point back-ends, name -> "module:Class"."""
    backends = dict(IO_BACKENDS)
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        backends.setdefault(ep.name, ep.value)
    return backends


def create_io(name: str, **kwargs: Any) -> VehicleIO:
    """Instantiate back-end ``name`` with ``kwargs`` (not opened yet)."""
    backends = available_backends()
    if name not in backends:
        raise UserError(f"io backend {name!r}: unknown (expected one of {', '.join(sorted(backends))})")
    module_name, _, class_name = backends[name].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise UserError(f"io backend {name!r}: cannot import {module_name} ({exc})") from None
    return getattr(module, class_name)(**kwargs)
