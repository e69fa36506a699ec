"""The sink interface (:class:`Sink`), the loop's topic names, and the in-memory sink."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import defaultdict, deque
from collections.abc import Collection
from typing import Any

from sttw_stack.core.msgs import (
    AppliedCommand,
    ControlReference,
    FailsafeState,
    GroundTruth,
    LoopEvent,
    MotorCommand,
    PhaseState,
    SolverStats,
    StateEstimate,
    topic_of,
)


class Topics:
    """Topic names of the loop's own messages (from the message registry, :mod:`sttw_stack.core.msgs`).

    Sensor messages are published under their registered topics too (:func:`~sttw_stack.core.msgs.topic_of`).
    """

    TRUTH = topic_of(GroundTruth)  # simulator state (sim only)
    ESTIMATE = topic_of(StateEstimate)
    REFERENCE = topic_of(ControlReference)
    COMMAND = topic_of(MotorCommand)  # what the controller asked for
    APPLIED = topic_of(AppliedCommand)  # what the I/O applied (after clipping)
    SOLVER = topic_of(SolverStats)  # one per step
    EVENT = topic_of(LoopEvent)  # fallbacks, late solves, stale estimates, failsafe moves, stops
    PHASE = topic_of(PhaseState)  # the full-run supervisor's phase (full runs only)
    FAILSAFE = topic_of(FailsafeState)  # the failsafe ladder's step, every period


#: Loop event kinds a viewer shows as warnings (the rest as information): the Rerun sink's
#: TextLog levels and the MCAP log's foxglove.Log levels.
WARNING_EVENTS = frozenset(
    {"fallback", "late", "no-estimate", "stale-estimate", "invalid-estimate", "failsafe"}
)


class Sink(ABC):
    """Where telemetry goes (the loop's interface for it; gathered in :mod:`sttw_stack.loop.interfaces`).

    Encoding comes from the message registry (:mod:`sttw_stack.core.msgs`), never from per-type
    code in a sink. A sink is a context manager: ``close()`` on leaving.
    """

    @abstractmethod
    def write(self, topic: str, msg: Any) -> None:
        """Record ``msg`` (a registered message with ``t_ns`` first) under ``topic``."""

    def close(self) -> None:
        """Flush and release; idempotent. Default: nothing to release."""
        return None

    def __enter__(self) -> Sink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MemorySink(Sink):
    """Keeps (topic, msg) in order; ``messages(topic)`` lists one topic's messages.

    Args:
        topics: keep only these topics (None: every topic).
        history_s: keep only the last this many seconds of each topic (by the messages' ``t_ns``;
            None: the whole run). A run's own record is bounded this way so that its memory
            does not grow with its length (:func:`sttw_stack.app.run.run_record`); the default keeps
            everything (tests, replays, sweeps of short runs).
    """

    def __init__(self, topics: Collection[str] | None = None, history_s: float | None = None) -> None:
        if history_s is not None and not history_s > 0:
            raise ValueError(f"history_s: expected a positive number of seconds or None, got {history_s!r}")
        self.topics_kept = None if topics is None else frozenset(topics)
        self.history_s = history_s
        self._history_ns = None if history_s is None else int(round(history_s * 1e9))
        self._records: deque[tuple[str, Any]] = deque()
        self._by_topic: dict[str, deque[Any]] = defaultdict(deque)

    @property
    def records(self) -> list[tuple[str, Any]]:
        """Every (topic, msg) kept, in the order written."""
        return list(self._records)

    def write(self, topic: str, msg: Any) -> None:
        if self.topics_kept is not None and topic not in self.topics_kept:
            return
        self._records.append((topic, msg))
        kept = self._by_topic[topic]
        kept.append(msg)
        if self._history_ns is not None:
            oldest = msg.t_ns - self._history_ns
            while kept[0].t_ns < oldest:
                kept.popleft()
            records = self._records
            while records[0][1].t_ns < oldest:
                records.popleft()

    def messages(self, topic: str) -> list[Any]:
        """The messages kept under ``topic``, oldest first."""
        return list(self._by_topic.get(topic, ()))

    def topics(self) -> list[str]:
        """The topics written so far, in first-written order."""
        return list(self._by_topic)

    def close(self) -> None:
        return None
