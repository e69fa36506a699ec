"""The controller's interface, :class:`Controller` (gathered in :mod:`sttw_stack.loop.interfaces`),
and what its step returns to the loop."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

from sttw_stack.core.msgs import ControlReference, LoopEvent, MotorCommand, SolverStats, StateEstimate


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


class Controller(ABC):
    """Turns a state estimate into a motor command (tracking its own reference).

    :meth:`step` and :meth:`safe_command` are required; the rest default to a controller with
    no friction model, no hold of its own, no exit of its own and nothing to add to the summary.
    """

    #: It performs the failsafe ladder's controlled stop itself (:meth:`request_stop`, then
    #: :attr:`finished`), while its estimate is usable; else the loop's exit manoeuvre does.
    has_own_stop: bool = False

    @abstractmethod
    def step(self, estimate: StateEstimate, t_ns: int) -> ControllerOutput:
        """The command for the state ``estimate`` at time ``t_ns``; never raises for a failed solve."""

    @abstractmethod
    def safe_command(self, t_ns: int) -> MotorCommand:
        """What to send when there is no estimate to act on."""

    def reset(self) -> None:
        """Start over (the next step is the first)."""
        return None

    def set_mu(self, mu: float | None) -> None:
        """Assume friction ``mu`` from the next step on (None: nominal), no rebuild; default: ignored."""
        return None

    def hold(self, estimate: StateEstimate | None, t_ns: int) -> ControllerOutput | None:
        """The failsafe ladder's hold: a command without a new solve (about the last good
        reference; ``estimate`` None: feed-forward only). None (the default): no hold of its
        own, and the loop carries on as in normal operation."""
        return None

    def request_stop(self, t_ns: int, reason: str) -> None:
        """Begin the controller's own controlled stop (only called when :attr:`has_own_stop`)."""
        return None

    @property
    def finished(self) -> bool:
        """The controller's own stop is complete (the vehicle at rest); default never."""
        return False

    def has_steady_state(self) -> bool:
        """Whether the run has a steady state to summarise: always for a controller that holds its
        drift the whole run; the full-run supervisor only once it has drifted."""
        return True

    def summary(self) -> dict[str, Any]:
        """What the controller adds to the run's summary (the full run's phases); default {}."""
        return {}
