"""The control loop: io -> estimator -> controller (with its reference) -> io, every message to the sinks.

One period of :meth:`ControlLoop.step`:

1. ``frame = io.read(timeout)``: every sensor message that arrived since the last period,
   stamped by the I/O source's clock; each goes to the sinks under its registered topic.
   A simulator's ground truth comes from ``io.read_truth()`` and goes to its own topic
   (never into the frame).
2. ``estimate = estimator.update(frame, applied)``, with the command applied last period
   (an EKF's predict step needs it). The estimator's ``drain_messages()`` hands over its
   own records (the EKF's health: a friction change it detected), published under their topics.
3. The estimate is checked: none yet, older than ``max_estimate_age_s`` or not ``valid``
   means the controller's ``safe_command`` is sent (and an event says so once, when it
   starts). A friction estimate whose standard deviation is within ``friction_std_max``
   is handed to the controller (``set_mu``: no rebuild).
4. ``out = controller.step(estimate, t_ns)``: a command, the controller's statistics and
   the reference it tracked. The estimator's ``observe(msg)`` is handed each of the
   controller's messages (the full-run supervisor's phase: the EKF holds mu while the tyre
   rolls by design); it applies from the next update.
5. ``applied = io.write(out.command)``: what the actuators were given (after clipping).
6. The loop waits for the next period on the I/O's clock (a no-op in lock-step simulation,
   where ``write`` itself advances time).

With a failsafe configuration (``failsafe=``, the ``[safety]`` table; :mod:`sttw_stack.loop.failsafe`)
the watchdogs see every period between steps 3 and 4 (the frame, the estimate, the previous
solve, the period's start time) and the ladder chooses the command: normal and warn as
above; hold: the controller's ``hold`` (its fallback about the last good reference, no
solve); controlled stop: the controller's own exit where it has one (``has_own_stop``, the
full-run supervisor: back to upright riding, then braking to rest, while the estimate is
usable), else the loop's exit manoeuvre; Estop: ``io.estop()`` and the run ends. Its
state goes to ``/failsafe/state`` every period, each move is a "failsafe" event, and
:attr:`RunResult.failsafe` reports the highest step reached. Ctrl-C during a run is an
operator Estop.

:meth:`ControlLoop.run` always ends with ``io.safe_stop()``, whatever ends it (its
duration, the stop condition, an exception, Ctrl-C). The loop never reads the wall clock
for its own timing; the clock comes with the I/O, so simulation and replay are
deterministic.
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from sttw_stack.control.mpc.reference import ScheduleError
from sttw_stack.control.output import ControllerOutput
from sttw_stack.core.msgs import (
    AppliedCommand,
    GroundTruth,
    LoopEvent,
    MotorCommand,
    SensorFrame,
    SolverStats,
    SourceHealth,
    StateEstimate,
    topic_of,
)
from sttw_stack.core.running_stats import HeadTailLog, LogHistogram
from sttw_stack.loop.failsafe import OVERRUN_FACTOR, ExitManoeuvre, FailsafeConfig, FailsafeLadder, Step
from sttw_stack.loop.interfaces import Controller, Estimator, VehicleIO
from sttw_stack.telemetry.sinks import Sink, Topics

#: How the run's stop reason begins once the ladder's controlled stop is complete (the cause follows).
STOP_COMPLETE = "failsafe: controlled stop complete"
#: The loop's young-generation collection (every period, in its slack) takes the middle generation
#: along every this many young collections (CPython's own ratio).
GC_MIDDLE_EVERY = 10


@dataclass
class StepResult:
    """What one period did."""

    t_ns: int
    estimate: StateEstimate | None
    output: ControllerOutput | None
    applied: AppliedCommand
    frame: SensorFrame
    truths: tuple[GroundTruth, ...] = ()  # the simulator's truth this period (empty on hardware)


class PeriodStatistics:
    """The loop's period on the I/O clock, accumulated as it runs (bounded memory,
    :mod:`sttw_stack.core.running_stats`).

    ``add(start_ns)`` at the start of every step; :meth:`as_dict` gives p50 of the period and
    p50/p99 of its jitter |actual - nominal| (ms, to 1 %), the longest period and the overruns
    (periods longer than ``OVERRUN_FACTOR`` = 1.5 nominal, as the failsafe ladder counts them).
    A lock-step simulator's clock gives exactly the nominal period (jitter 0); the wall clock
    shows the machine's real scheduling.
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._last_ns: int | None = None
        self.periods_s = LogHistogram()
        self.jitter_s = LogHistogram(low=1e-7)
        self.overruns = 0

    def add(self, start_ns: int) -> None:
        if self._last_ns is not None:
            period = (start_ns - self._last_ns) / 1e9
            self.periods_s.add(period)
            self.jitter_s.add(abs(period - self.period_s))
            if period > OVERRUN_FACTOR * self.period_s:
                self.overruns += 1
        self._last_ns = start_ns

    def as_dict(self) -> dict:
        """``period_ms_p50``, ``period_ms_max``, ``jitter_ms_p50``, ``jitter_ms_p99``, ``overruns`` (NaN
        before two steps)."""

        def ms(value: float) -> float:
            return value * 1e3 if value == value and math.isfinite(value) else math.nan

        return {
            "period_ms_p50": ms(self.periods_s.quantile(50)),
            "period_ms_max": ms(self.periods_s.max),
            "jitter_ms_p50": ms(self.jitter_s.quantile(50)),
            "jitter_ms_p99": ms(self.jitter_s.quantile(99)),
            "overruns": self.overruns,
        }


#: The parts of a period whose CPU time :class:`ComputeBudget` accounts for.
COMPUTE_PARTS = ("drivers", "estimator", "controller", "failsafe", "telemetry", "gc")


class ComputeBudget:
    """Where a control period's CPU time goes, part by part, accumulated in bounded memory.

    The parts (:data:`COMPUTE_PARTS`): ``drivers`` (the I/O back-end's read and write: decoding
    and encoding frames; in an in-process simulation also the simulator's own step, which
    ``write`` advances), ``estimator`` (its update), ``controller`` (its step, hold, safe command
    or the loop's exit manoeuvre), ``failsafe`` (the watchdogs and the ladder), ``telemetry``
    (every sink's write) and ``gc`` (the young collections the loop makes in its slack). An
    in-process simulator's own CPU time (the plant and the emulated hardware inside the
    back-end's read and write: :attr:`~sttw_stack.loop.interfaces.VehicleIO.simulation_cpu_ns`) is taken out
    of ``drivers`` and reported as ``simulator``, outside ``total``: a robot does not run it. Times
    are the loop thread's CPU time (``time.thread_time_ns``): what the computer spends, not the
    waiting for frames nor the time other processes take the core. :meth:`as_dict` is the
    summary's ``compute`` object: ``period_ms``, and for each part and for ``total`` (their
    sum per period) ``p50_ms``, ``p99_ms``, ``max_ms`` (to 1 %, :class:`LogHistogram`).
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.parts = {name: LogHistogram(low=1e-7) for name in (*COMPUTE_PARTS, "total", "simulator")}
        self._simulated = 0  # this period's simulator CPU time (ns), already taken out of drivers
        self._spent = dict.fromkeys(COMPUTE_PARTS, 0)
        self._part: str | None = None
        self._since = 0

    def enter(self, part: str | None) -> str | None:
        """From now on the time goes to ``part`` (None: to no part); returns the part it went to before."""
        now = time.thread_time_ns()
        before = self._part
        if before is not None:
            self._spent[before] += now - self._since
        self._part, self._since = part, now
        return before

    def simulated(self, ns: int) -> None:
        """``ns`` of this period's ``drivers`` time was the simulator's (the back-end's ``simulation_cpu_ns``:
        it runs inside read and write)."""
        self._spent["drivers"] -= ns
        self._simulated += ns

    def end_period(self) -> None:
        """Close the period: each part's time so far goes into its statistics."""
        self.enter(None)
        spent = self._spent
        total = 0
        for name, ns in spent.items():
            self.parts[name].add(max(ns, 0) / 1e9)
            total += max(ns, 0)
            spent[name] = 0
        self.parts["total"].add(total / 1e9)
        self.parts["simulator"].add(self._simulated / 1e9)
        self._simulated = 0

    def as_dict(self) -> dict:
        """The summary's ``compute`` object (see the class docstring); NaN before a period."""

        def stats(h: LogHistogram) -> dict:
            return {
                "p50_ms": h.quantile(50) * 1e3,
                "p99_ms": h.quantile(99) * 1e3,
                "max_ms": h.max * 1e3 if h.count else math.nan,
            }

        return {
            "period_ms": self.period_s * 1e3,
            "periods": self.parts["total"].count,
            **{name: stats(h) for name, h in self.parts.items()},
        }


@contextlib.contextmanager
def collector_outside_the_loop(collect_first: bool = True) -> Iterator[None]:
    """Keep the garbage collector's pauses out of the control loop's periods while inside.

    Python's automatic collection runs wherever an allocation crosses its threshold, and a
    full (oldest-generation) collection walks every live object: over a run's heap it took
    18-59 ms here, more than half a period. Inside this context everything alive at the start
    (the built MPC, the model, the plant: they live for the run) is frozen out of the
    collector's sight (``gc.freeze``), automatic collection is off, and the loop collects the
    young generations itself in each period's slack, after the command is written
    (:meth:`ControlLoop.step`). Cyclic garbage that outlives that reaches the oldest
    generation, which is collected after the run; the run's own records are freed by
    reference counting (bounded histories), so nothing piles up there.

    ``collect_first``: a full collection before the freeze (what is garbage now would stay
    frozen); 20-70 ms, so a caller that arms drives makes it before arming and passes False.
    """
    enabled = gc.isenabled()
    if collect_first:
        gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if enabled:
            gc.enable()


def collect_young_garbage() -> None:
    """The young generation's collection, and every :data:`GC_MIDDLE_EVERY`-th time the middle one's.

    The loop calls it every period, not when ``gc.get_count()`` crosses CPython's threshold of 700:
    that count is allocations minus deallocations, and a run's bounded records (the last 30 s of
    the loop's topics, :class:`~sttw_stack.telemetry.sinks.MemorySink`) free an old message for
    every new one, so the count stayed under the threshold for tens of seconds while the young
    generation's list grew to 30 s of records (26 000 objects), and the one collection that came
    took 10-28 ms, more than half a period (a half-hour soak on the wall clock; 20 ms in 600 s of
    the same drift in lock-step). Every period the young generation holds one period's objects
    (a few hundred): its collection takes tens of microseconds.
    """
    _, middle, _ = gc.get_count()
    gc.collect(1 if middle >= GC_MIDDLE_EVERY else 0)


@dataclass
class RunResult:
    """The outcome of :meth:`ControlLoop.run`."""

    steps: int
    duration_s: float  # simulated/robot time covered
    stopped_early: bool
    stop_reason: str
    #: the run's events (the first and last 500 where there were more:
    #: :class:`~sttw_stack.core.running_stats.HeadTailLog`)
    events: list[LoopEvent] = field(default_factory=list)
    #: the loop's period on the I/O clock (:class:`PeriodStatistics`; None before a run)
    timing: PeriodStatistics | None = None
    #: the failsafe ladder's report (:meth:`sttw_stack.loop.failsafe.LadderReport.as_dict`; {} without a
    #: ladder)
    failsafe: dict = field(default_factory=dict)


class ControlLoop:
    """Runs an estimator and a controller against a :class:`~sttw_stack.loop.interfaces.VehicleIO`.

    Args:
        io: the vehicle (opened by the caller).
        estimator: turns frames into :class:`~sttw_stack.core.msgs.StateEstimate`.
        controller: turns estimates into commands (see :class:`Controller`).
        period_s: control period; with a lock-step simulator it must equal the
            simulator's step (``write`` advances time by one period).
        sinks: telemetry sinks; every message is written to each.
        stop: optional ``stop(step_result) -> reason | None``; a reason ends the run.
        max_estimate_age_s: an estimate older than this (I/O clock) is stale: the safe
            command is sent. Default: three periods.
        friction_std_max: a friction estimate reaches the controller only when its standard
            deviation is at most this (None: never hand friction to the controller).
        read_timeout_s: how long ``read`` may wait for the period's first message.
        failsafe: the watchdogs' thresholds and the ladder's (the ``[safety]`` table); None:
            no ladder (the safe command on an unusable estimate is all the loop does).
    """

    def __init__(
        self,
        io: VehicleIO,
        estimator: Estimator,
        controller: Controller,
        period_s: float,
        sinks: Iterable[Sink] = (),
        stop: Callable[[StepResult], str | None] | None = None,
        max_estimate_age_s: float | None = None,
        friction_std_max: float | None = None,
        read_timeout_s: float = 0.0,
        failsafe: FailsafeConfig | None = None,
    ) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s: expected a positive period, got {period_s!r}")
        self.io = io
        self.estimator = estimator
        self.controller = controller
        self.period_ns = int(round(period_s * 1e9))
        age = 3 * period_s if max_estimate_age_s is None else max_estimate_age_s
        if not age > 0:
            raise ValueError(f"max_estimate_age_s: expected a positive age, got {max_estimate_age_s!r}")
        self.max_estimate_age_ns = int(round(age * 1e9)) if math.isfinite(age) else None
        self.friction_std_max = friction_std_max
        self.read_timeout_s = read_timeout_s
        self.sinks = list(sinks)
        self.stop = stop
        self.events: HeadTailLog[LoopEvent] = HeadTailLog()
        #: where each period's CPU time went (the summary's ``compute``)
        self.compute = ComputeBudget(period_s)
        #: the loop collects young garbage in each period's slack (set by :meth:`run`: see
        #: :func:`collector_outside_the_loop`)
        self.collects_garbage = False
        self._last_mode: str | None = None
        self._holding: str | None = None  # why the safe command is being sent, if it is
        self._applied: AppliedCommand | None = None
        self.mu_handed: float | None = None  # the friction last handed to the controller
        self.ladder = FailsafeLadder(failsafe, period_s) if failsafe is not None else None
        self._last_stats: SolverStats | None = None  # of the last controller step that solved
        self._stop_handed = False  # the controlled stop went to the controller's own exit (request_stop)

    def publish(self, topic: str, msg: Any) -> None:
        """Write ``msg`` under ``topic`` to every sink."""
        self._publish_all(((topic, msg),))

    def _publish_all(self, records: Iterable[tuple[str, Any]]) -> None:
        """Write each (topic, message) to every sink, the time on the telemetry's account."""
        before = self.compute.enter("telemetry")
        for topic, msg in records:
            for sink in self.sinks:
                sink.write(topic, msg)
        self.compute.enter(before)

    def _event(self, t_ns: int, kind: str, detail: str) -> None:
        event = LoopEvent(t_ns, kind, detail)
        self.events.append(event)
        self.publish(Topics.EVENT, event)

    def _unusable(self, estimate: StateEstimate | None, t_ns: int) -> tuple[str, str] | None:
        """(event kind, detail) when ``estimate`` must not be controlled on, else None."""
        if estimate is None:
            return "no-estimate", "no state estimate yet: sending the controller's safe command"
        if not estimate.valid:
            return "invalid-estimate", "the estimator flags its estimate invalid: sending the safe command"
        if self.max_estimate_age_ns is not None and t_ns - estimate.t_ns > self.max_estimate_age_ns:
            return "stale-estimate", (
                f"estimate is {(t_ns - estimate.t_ns) / 1e6:.0f} ms old "
                f"(limit {self.max_estimate_age_ns / 1e6:.0f} ms): sending the safe command"
            )
        return None

    def _hand_friction(self, estimate: StateEstimate) -> None:
        mu, std = estimate.friction_coefficient, estimate.friction_std
        if self.friction_std_max is None or not (math.isfinite(mu) and math.isfinite(std)):
            return
        if std <= self.friction_std_max:
            self.controller.set_mu(mu)
            self.mu_handed = mu

    def step(self) -> StepResult:
        """One control period (see the module docstring)."""
        compute = self.compute
        compute.enter("drivers")
        simulated = self.io.simulation_cpu_ns
        try:
            return self._step()
        finally:
            # the simulator ran inside read/write (drivers' time): its own account, outside the total
            compute.simulated(self.io.simulation_cpu_ns - simulated)
            compute.end_period()

    def _step(self) -> StepResult:
        compute = self.compute
        start_ns = self.io.clock.now_ns()
        frame = self.io.read(self.read_timeout_s)
        t_ns = frame.t_ns
        truths = self.io.read_truth()
        self._publish_all((topic_of(msg), msg) for msg in frame.messages)
        for truth in truths:
            self.publish(Topics.TRUTH, truth)
        compute.enter("estimator")
        estimate = self.estimator.update(frame, self._applied)
        drained = self.estimator.drain_messages()
        if estimate is not None:
            self.publish(Topics.ESTIMATE, estimate)
        self._publish_all((topic_of(msg), msg) for msg in drained)
        problem = self._unusable(estimate, t_ns)
        step = Step.NORMAL
        if self.ladder is not None:
            compute.enter("failsafe")
            moves = list(
                self.ladder.observe(
                    t_ns, start_ns, frame, estimate, problem[0] if problem else None, self._last_stats
                )
            )
            for move in moves:
                self._event(move.t_ns, "failsafe", f"{move.before.label} -> {move.after.label}: {move.cause}")
            step = self.ladder.step
            self.publish(Topics.FAILSAFE, self.ladder.state(t_ns))
        if step == Step.ESTOP:
            compute.enter("drivers")
            self._estop(t_ns)
            return StepResult(
                t_ns, estimate, None, self._applied or AppliedCommand(t_ns, 0.0, 0.0), frame, truths
            )
        compute.enter("controller")
        output: ControllerOutput | None = None
        if problem is not None:
            if self._holding != problem[0]:
                self._event(t_ns, *problem)
            self._holding = problem[0]
        elif self._holding is not None:
            self._event(t_ns, "estimate-ok", f"usable estimate again after {self._holding}")
            self._holding = None
        if step == Step.STOP and problem is None and self._controller_stops():
            # A controller with its own exit (the full-run supervisor: back to upright riding, then
            # braking to rest) performs the controlled stop while its estimate is usable.
            if not self._stop_handed:
                self.controller.request_stop(t_ns, f"failsafe: {self.ladder.report.highest_cause}")
                self._stop_handed = True
            output = self.controller.step(estimate, t_ns)
            command = output.command
        elif step == Step.STOP:
            command = self._exit_command(t_ns, estimate if problem is None else None)
        elif (
            step == Step.HOLD
            and (held := self.controller.hold(estimate if problem is None else None, t_ns)) is not None
        ):
            output = held  # a controller without a hold of its own (None) goes on as below
            command = output.command
        elif problem is not None:
            command = self.controller.safe_command(t_ns)
        else:
            self._hand_friction(estimate)
            try:
                output = self.controller.step(estimate, t_ns)
            except ScheduleError as exc:
                if self.ladder is None:
                    raise
                self._no_equilibrium(t_ns, exc)
                command = self._exit_command(t_ns, estimate)
            else:
                command = output.command
                self._last_stats = output.stats
        if output is not None:
            if output.reference is not None:
                self.publish(Topics.REFERENCE, output.reference)
            if output.stats is not None:
                self.publish(Topics.SOLVER, output.stats)
                self._note_mode(t_ns, output.stats)
            for msg in output.messages:
                self.publish(topic_of(msg), msg)
                self.estimator.observe(msg)
            for event in output.events:
                self.events.append(event)
                self.publish(Topics.EVENT, event)
        self.publish(Topics.COMMAND, command)
        compute.enter("drivers")
        manoeuvre = self.ladder.manoeuvre if step == Step.STOP else None
        torque = manoeuvre.steer_torque_nm if manoeuvre is not None else None
        if torque is None:
            applied = self.io.write(command)
        else:
            # The steer in torque control: no rate went on the wire; what it did is the measured rate
            # (the estimator's input).
            applied = self.io.write_steer_torque(command, torque)
            applied = AppliedCommand(applied.t_ns, command.steer_rate_rad_s, applied.rear_wheel_rad_s)
        self._applied = applied
        self.publish(Topics.APPLIED, applied)
        if (
            step == Step.STOP
            and self.ladder.ended is None
            and (
                (self.ladder.manoeuvre is not None and self.ladder.manoeuvre.done)
                or (self._stop_handed and self.ladder.manoeuvre is None and self.controller.finished)
            )
        ):
            self.ladder.ended = f"{STOP_COMPLETE} ({self.ladder.report.highest_cause})"
        if self.collects_garbage:
            compute.enter("gc")
            collect_young_garbage()  # in the slack: the command is out, the next period not yet due
        compute.enter(None)
        self.io.clock.sleep_until(t_ns + self.period_ns)
        return StepResult(t_ns, estimate, output, applied, frame, truths)

    def _controller_stops(self) -> bool:
        """The controller does the controlled stop itself (``has_own_stop``: ``request_stop`` and
        ``finished``), unless the loop's exit manoeuvre has already taken over (an estimate lost
        during the stop)."""
        return self.controller.has_own_stop and self.ladder.manoeuvre is None

    def _no_equilibrium(self, t_ns: int, exc: ScheduleError) -> None:
        """The target has no drift equilibrium at the mu the controller was handed (a floor too
        slippery for it): say so and begin the controlled stop, the loop's exit manoeuvre (the
        controller cannot plan a drift, so not its own stop)."""
        move = self.ladder.force(
            t_ns, Step.STOP, f"no drift equilibrium for the target at the estimated mu ({exc})"
        )
        if move is not None:
            self._event(t_ns, "failsafe", f"{move.before.label} -> {move.after.label}: {move.cause}")
            self.publish(Topics.FAILSAFE, self.ladder.state(t_ns))

    def _exit_command(self, t_ns: int, estimate: StateEstimate | None) -> MotorCommand:
        """The controlled stop's command: from the measured steer and the last rear command, on the
        attitude's roll while the IMU is trusted (once it is not: the free-steer exit where the
        back-end's steer takes a torque, with an event, a ``failsafe/exit`` health record and the
        summary's ``failsafe.exit`` when it begins, else open loop; the estimate's roll where there is
        no IMU stream at all)."""
        ladder = self.ladder
        seen = ladder.watchdogs  # the newest measurements, kept as it watches the frames
        steer = seen.steer_rad
        if not math.isfinite(steer) and estimate is not None:
            steer = estimate.steer_rad
        roll = None
        if "imu" not in ladder.watchdogs.last_seen:
            # No IMU stream at all (a back-end without one): the estimate is the only roll there is.
            if estimate is not None:
                roll = (estimate.roll_rad, estimate.roll_rate_rad_s)
        elif ladder.watchdogs.imu_trusted() and seen.attitude is not None:
            roll = (seen.attitude.roll_rad, seen.attitude.roll_rate_rad_s)
        # else: an IMU that is stuck or silent; an estimate built on it is no better: the free-steer
        # exit (its lean-out on the side of the last lean measured), or open loop
        lean = seen.attitude.roll_rad if seen.attitude is not None else math.nan
        if ladder.manoeuvre is None:
            # Ramp down from what the rear wheel measures (else what it was told last): no step in
            # what the wheel does. The last command can be far from it (an MPC fed corrupted
            # values): a ramp from -2.6 rad/s with the wheel at -23 would be "done" at once.
            rear = seen.rear_rad_s
            if not math.isfinite(rear):
                rear = self._applied.rear_wheel_rad_s if self._applied is not None else math.nan
            ladder.manoeuvre = ExitManoeuvre(
                ladder.config,
                self.period_ns / 1e9,
                steer,
                rear,
                free_steer=self.io.supports_steer_torque,
                lean_rad=lean,
            )
        manoeuvre = ladder.manoeuvre
        began = manoeuvre.free_steer_since_ns
        command = manoeuvre.command(t_ns, steer, roll, seen.steer_rate_rad_s)
        if began is None and manoeuvre.free_steer_since_ns is not None:
            detail = (
                "no trusted roll measurement (the only IMU stuck or silent): the steer in torque "
                f"control on the steer encoder (free-steer exit), {manoeuvre.free_steer_ramp_text()}"
            )
            ladder.report.exit_mode = detail
            self._event(t_ns, "failsafe-exit", detail)
            health = SourceHealth(t_ns, "failsafe/exit", False, int(Step.STOP), 0, detail)
            self.publish(topic_of(health), health)
        return command

    def _estop(self, t_ns: int) -> None:
        """Estop every axis (the back-end's ``estop``; one without drives does nothing, and the run's
        end brings it to its safe stop), once; the run ends."""
        ladder = self.ladder
        if ladder.ended is not None:
            return
        self.io.estop()
        ladder.ended = f"failsafe: Estop ({ladder.report.highest_cause})"

    def _note_mode(self, t_ns: int, stats: SolverStats) -> None:
        """An event whenever the command's source changes (MPC <-> fallback), and for late solves."""
        if stats.mode != self._last_mode:
            if self._last_mode is not None or stats.mode != "mpc":
                self._event(
                    t_ns,
                    "fallback" if stats.mode != "mpc" else "recovered",
                    f"command source {self._last_mode or 'start'} -> {stats.mode} "
                    f"(solver status {stats.status!r})",
                )
            self._last_mode = stats.mode
        if stats.late:
            self._event(t_ns, "late", f"solve took {stats.solve_time_s * 1e3:.2f} ms, past the deadline")

    def run(
        self,
        duration_s: float,
        progress: Callable[[int, int], None] | None = None,
        *,
        collect_first: bool = True,
    ) -> RunResult:
        """Run for ``duration_s`` of I/O time (or until ``stop`` says so), then ``io.safe_stop()``.

        ``progress(step, total)`` is called every period if given. The garbage collector is kept
        out of the periods (:func:`collector_outside_the_loop`; ``collect_first`` as there). Whatever ends the
        run (an exception and Ctrl-C included, which are re-raised), the vehicle is left in its
        safe state and a "stop" event records why.
        """
        total = int(round(duration_s * 1e9 / self.period_ns))
        start_ns = self.io.clock.now_ns()
        reason = ""
        done = 0
        ended = "duration reached"
        timing = PeriodStatistics(self.period_ns / 1e9)
        try:
            with collector_outside_the_loop(collect_first):
                self.collects_garbage = True
                for done in range(1, total + 1):
                    timing.add(self.io.clock.now_ns())
                    result = self.step()
                    if progress is not None:
                        progress(done, total)
                    if self.ladder is not None and self.ladder.ended:
                        ended = reason = self.ladder.ended
                        break
                    if self.stop is not None:
                        reason = self.stop(result) or ""
                        if reason:
                            ended = reason
                            break
        except KeyboardInterrupt:
            ended = reason = "interrupted (Ctrl-C)"
            if self.ladder is not None:
                now = self.io.clock.now_ns()
                move = self.ladder.force(now, Step.ESTOP, "operator interrupt (Ctrl-C)")
                if move is not None:
                    self._event(now, "failsafe", f"{move.before.label} -> {move.after.label}: {move.cause}")
                    self.publish(Topics.FAILSAFE, self.ladder.state(now))
                self._estop(now)
            raise
        except BaseException as exc:
            ended = reason = f"error: {type(exc).__name__}: {exc}"
            raise
        finally:
            self.collects_garbage = False
            self.io.safe_stop()
            self._event(self.io.clock.now_ns(), "stop", f"{ended}; vehicle brought to its safe state")
        if self.ladder is not None and self.ladder.step >= Step.STOP and not reason:
            # the time ran out during a controlled stop: the run did not survive its fault
            reason = (
                f"failsafe: {self.ladder.step.label} not complete at the end of the run "
                f"({self.ladder.report.highest_cause})"
            )
        elapsed = (self.io.clock.now_ns() - start_ns) / 1e9
        report = self.ladder.report.as_dict(start_ns) if self.ladder is not None else {}
        return RunResult(done, elapsed, bool(reason), reason, self.events.items(), timing, report)
