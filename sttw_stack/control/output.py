"""What a controller step returns to the loop."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sttw_stack.core.msgs import ControlReference, LoopEvent, MotorCommand, SolverStats


@dataclass(frozen=True)
class ControllerOutput:
    """One controller step: the command, how it was obtained, and what it tracked.

    ``events`` go to the loop's event log (e.g. a supervisor's phase changes); ``messages``
    are further registered messages the loop publishes under their own topics (e.g.
    :class:`~sttw_stack.core.msgs.PhaseState`).
    """

    command: MotorCommand
    stats: SolverStats | None = None
    reference: ControlReference | None = None
    events: tuple[LoopEvent, ...] = ()
    messages: tuple[Any, ...] = ()
