"""The control loop: io -> estimator -> controller (with its reference) -> io, every message to the sinks.

One period of :meth:`ControlLoop.step`:

1. ``frame = io.read()``: everything that arrived since the last period, stamped by the
   I/O source's clock; each message goes to the sinks under its topic.
2. ``estimate = estimator.update(frame)``.
3. ``out = controller.step(estimate, t_ns)``: a command, the controller's statistics and
   the reference it tracked. With no estimate yet the controller's ``safe_command`` is sent.
4. ``applied = io.write(out.command)``: what the actuators were given (after clipping).
5. The loop waits for the next period on the I/O's clock (a no-op in lock-step simulation,
   where ``write`` itself advances time).

The loop never reads the wall clock for its own timing; the clock comes with the I/O, so
simulation and replay are deterministic. The EKF, the hardware I/O and the Rerun/MCAP
sinks slot in through the same three interfaces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Protocol

from sttw_stack.io import VehicleIO
from sttw_stack.msgs import (
    ControlReference,
    GroundTruth,
    LoopEvent,
    MotorCommand,
    SensorFrame,
    SolverStats,
    StateEstimate,
)
from sttw_stack.telemetry.sinks import Sink, Topics

#: Topic of each message type read from the I/O.
FRAME_TOPICS: dict[type, str] = {GroundTruth: Topics.TRUTH}


class Estimator(Protocol):
    """Turns sensor frames into a state estimate."""

    def reset(self) -> None: ...

    def update(self, frame: SensorFrame) -> StateEstimate | None:
        """The estimate after ``frame``; None while there is not enough data yet."""
        ...


@dataclass(frozen=True)
class ControllerOutput:
    """One controller step: the command, how it was obtained, and what it tracked."""

    command: MotorCommand
    stats: SolverStats | None = None
    reference: ControlReference | None = None


class Controller(Protocol):
    """Turns a state estimate into a motor command (tracking its own reference)."""

    def reset(self) -> None: ...

    def step(self, estimate: StateEstimate, t_ns: int) -> ControllerOutput:
        """The command for the state ``estimate`` at time ``t_ns``; never raises for a failed solve."""
        ...

    def safe_command(self, t_ns: int) -> MotorCommand:
        """What to send when there is no estimate to act on."""
        ...


@dataclass
class StepResult:
    """What one period did."""

    t_ns: int
    estimate: StateEstimate | None
    output: ControllerOutput | None
    applied: MotorCommand
    frame: SensorFrame


@dataclass
class RunResult:
    """The outcome of :meth:`ControlLoop.run`."""

    steps: int
    duration_s: float  # simulated/robot time covered
    stopped_early: bool
    stop_reason: str
    events: list[LoopEvent] = field(default_factory=list)


class ControlLoop:
    """Runs an estimator and a controller against a :class:`~sttw_stack.io.VehicleIO`.

    Args:
        io: the vehicle (opened by the caller, or by :meth:`run` as a context).
        estimator: turns frames into :class:`~sttw_stack.msgs.StateEstimate`.
        controller: turns estimates into commands (see :class:`Controller`).
        period_s: control period; with a lock-step simulator it must equal the
            simulator's step (``write`` advances time by one period).
        sinks: telemetry sinks; every message is written to each.
        stop: optional ``stop(step_result) -> reason | None``; a reason ends the run.
    """

    def __init__(
        self,
        io: VehicleIO,
        estimator: Estimator,
        controller: Controller,
        period_s: float,
        sinks: Iterable[Sink] = (),
        stop: Callable[[StepResult], str | None] | None = None,
    ) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s: expected a positive period, got {period_s!r}")
        self.io = io
        self.estimator = estimator
        self.controller = controller
        self.period_ns = int(round(period_s * 1e9))
        self.sinks = list(sinks)
        self.stop = stop
        self.events: list[LoopEvent] = []
        self._last_mode: str | None = None

    def publish(self, topic: str, msg: Any) -> None:
        """Write ``msg`` under ``topic`` to every sink."""
        for sink in self.sinks:
            sink.write(topic, msg)

    def _event(self, t_ns: int, kind: str, detail: str) -> None:
        event = LoopEvent(t_ns, kind, detail)
        self.events.append(event)
        self.publish(Topics.EVENT, event)

    def step(self) -> StepResult:
        """One control period (see the module docstring)."""
        frame = self.io.read()
        t_ns = frame.t_ns
        for msg in frame.messages:
            self.publish(FRAME_TOPICS.get(type(msg), Topics.FRAME), msg)
        estimate = self.estimator.update(frame)
        output: ControllerOutput | None = None
        if estimate is None:
            command = self.controller.safe_command(t_ns)
            self._event(t_ns, "no-estimate", "no state estimate yet: sent the controller's safe command")
        else:
            self.publish(Topics.ESTIMATE, estimate)
            output = self.controller.step(estimate, t_ns)
            command = output.command
            if output.reference is not None:
                self.publish(Topics.REFERENCE, output.reference)
            if output.stats is not None:
                self.publish(Topics.SOLVER, output.stats)
                self._note_mode(t_ns, output.stats)
        self.publish(Topics.COMMAND, command)
        applied = self.io.write(command)
        self.publish(Topics.APPLIED, applied)
        self.io.clock.sleep_until(t_ns + self.period_ns)
        return StepResult(t_ns, estimate, output, applied, frame)

    def _note_mode(self, t_ns: int, stats: SolverStats) -> None:
        """An event whenever the command's source changes (MPC <-> fallback), and for late solves."""
        if stats.mode != self._last_mode:
            if self._last_mode is not None or stats.mode != "mpc":
                self._event(t_ns, "fallback" if stats.mode != "mpc" else "recovered",
                            f"command source {self._last_mode or 'start'} -> {stats.mode} "
                            f"(solver status {stats.status!r})")
            self._last_mode = stats.mode
        if stats.late:
            self._event(t_ns, "late", f"solve took {stats.solve_time_s * 1e3:.2f} ms, past the deadline")

    def run(self, duration_s: float, progress: Callable[[int, int], None] | None = None) -> RunResult:
        """Run for ``duration_s`` of I/O time (or until ``stop`` says so).

        ``progress(step, total)`` is called every period if given.
        """
        total = int(round(duration_s * 1e9 / self.period_ns))
        start_ns = self.io.clock.now_ns()
        reason = ""
        done = 0
        for done in range(1, total + 1):
            result = self.step()
            if progress is not None:
                progress(done, total)
            if self.stop is not None:
                reason = self.stop(result) or ""
                if reason:
                    self._event(result.t_ns, "stop", reason)
                    break
        elapsed = (self.io.clock.now_ns() - start_ns) / 1e9
        return RunResult(done, elapsed, bool(reason), reason, list(self.events))
