"""The sink interface, the loop's topic names, and the in-memory sink."""

from __future__ import annotations

from collections import defaultdict
from typing import Any, Protocol


class Topics:
    """Topic names used by the control loop (one message type per topic)."""

    FRAME = "/sensors/frame"  # SensorFrame: everything read from the I/O in one period
    TRUTH = "/sim/truth"  # GroundTruth: simulator state (sim only)
    ESTIMATE = "/estimate"  # StateEstimate
    REFERENCE = "/reference"  # ControlReference
    COMMAND = "/command"  # MotorCommand the controller asked for
    APPLIED = "/command/applied"  # MotorCommand the I/O applied (after clipping)
    SOLVER = "/controller/stats"  # SolverStats, one per step
    EVENT = "/loop/event"  # LoopEvent: fallbacks, late solves, stops


class Sink(Protocol):
    """Where telemetry goes."""

    def write(self, topic: str, msg: Any) -> None:
        """Record ``msg`` (a message dataclass with ``t_ns`` first) under ``topic``."""
        ...

    def close(self) -> None:
        """Flush and release; idempotent."""
        ...


class MemorySink:
    """Keeps every (topic, msg) in order; ``messages(topic)`` lists one topic's messages."""

    def __init__(self) -> None:
        self.records: list[tuple[str, Any]] = []
        self._by_topic: dict[str, list[Any]] = defaultdict(list)

    def write(self, topic: str, msg: Any) -> None:
        self.records.append((topic, msg))
        self._by_topic[topic].append(msg)

    def messages(self, topic: str) -> list[Any]:
        """The messages written under ``topic``, oldest first."""
        return list(self._by_topic.get(topic, ()))

    def close(self) -> None:
        return None
