"""The composition root: a run configuration in, every part built from the plug-in table, run, summarised.

:func:`build_run` turns a :class:`~sttw_stack.app.config.RunConfig` into the parts of a run,
each chosen by name from the plug-in table (:mod:`sttw_stack.app.plugins`): the I/O back-end,
the estimator, the telemetry sinks and the controller (with its references and MPC); then the
loop. :func:`run` runs it and summarises. The CLI (``sttw run``,
``sttw sim --scenario``), the scenarios, the tests and the benchmarks all come through here,
so a hardware run and a replay are wired exactly like a simulation (the Drake hardware_sim
idea: one flat function that applies a configuration in order).

The table imports a part only when it is used, so ``import sttw_stack`` needs none of the
back-ends' dependencies. Each part is built from its own table plus what it must know of the
run, handed over explicitly (:func:`~sttw_stack.app.plugins.run_facts`); it validates its own keys.
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sttw_stack.app.config import ConfigError, RunConfig
from sttw_stack.app.path_summary import FigureEightPathStatistics, PathStatistics
from sttw_stack.app.plugins import (
    controller_from_config,
    io_and_estimator_from_config,
    io_from_config,  # noqa: F401 -- part of this module's interface (tests, tools)
    prearm_spec,
    sink_from_config,
)
from sttw_stack.app.summary import (
    RunStatistics,
    estimator_errors,
    friction_summary,
    predict_equilibria,
    run_identity,
    steady_floor_mu,
    steady_state_means,
    steady_state_source,
    summarise,
    target_error,
)
from sttw_stack.control.loop_controller import MPCController, ShiftedSchedule
from sttw_stack.control.mpc.reference import Schedule
from sttw_stack.core.checks import CheckReport
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import GroundTruth, PathState, SourceHealth, topic_of
from sttw_stack.core.params import VehicleParams
from sttw_stack.loop.control_loop import ControlLoop, RunResult, StepResult
from sttw_stack.loop.estop import EstopSwitch
from sttw_stack.loop.interfaces import Controller, Estimator, VehicleIO
from sttw_stack.loop.scheduling import realtime_priority
from sttw_stack.telemetry import MemorySink, Topics
from sttw_stack.telemetry.sinks import Sink

#: The topics a run keeps in its in-memory record (:func:`run_record`): the loop's own, one message
#: or so a period, which its figure and callers read. Sensor samples, raw frames and the MPC's
#: predicted horizons (90 % of the bytes: 0.9 of 1.0 MB/s through frames with the EKF) go to the
#: log and the viewer only.
RECORD_TOPICS = frozenset(
    {
        Topics.TRUTH,
        Topics.ESTIMATE,
        Topics.REFERENCE,
        Topics.COMMAND,
        Topics.APPLIED,
        Topics.SOLVER,
        Topics.EVENT,
        Topics.PHASE,
        Topics.FAILSAFE,
        topic_of(SourceHealth),
        topic_of(PathState),
    }
)


def run_record(config: RunConfig) -> MemorySink:
    """The run's in-memory record: the last ``[telemetry] memory_history_s`` of :data:`RECORD_TOPICS`,
    or every message when ``[telemetry] sinks`` names "memory" (tests of the logs compare with it)."""
    if "memory" in config.telemetry.sinks:
        return MemorySink()
    return MemorySink(RECORD_TOPICS, config.telemetry.memory_history_s)


#: A fall: |roll| at or beyond this.
FALL_ROLL_RAD = math.radians(60.0)
#: A tyre off the ground: its normal force below this fraction of the weight ...
UNLOADED_FRACTION = 0.01
#: ... for at least this long (a single unloaded physics sample is contact noise, not a lift).
UNLOADED_MAX_S = 0.1


def survival_check(params: VehicleParams, period_s: float) -> Callable[[StepResult], str | None]:
    """A loop stop condition: a fall (|roll| >= 60 deg) or a tyre off the ground for 0.1 s.

    Reads the simulator's truth where there is truth (:func:`truth_fall_check`); elsewhere (a robot,
    a bike in another process) the estimate's roll, and only the fall (no normal forces are measured).
    """
    truth_check = truth_fall_check(params, period_s)

    def check(result: StepResult) -> str | None:
        if not result.truths:
            est = result.estimate
            if est is not None and est.valid and abs(est.roll_rad) >= FALL_ROLL_RAD:
                return (
                    f"fell: estimated |roll| {math.degrees(abs(est.roll_rad)):.1f} deg at t = "
                    f"{est.t_ns / 1e9:.2f} s"
                )
            return None
        return truth_check(result.truths[-1])

    return check


def truth_fall_check(params: VehicleParams, period_s: float) -> Callable[[GroundTruth], str | None]:
    """The simulator's truth, one sample a period of ``period_s``, -> why the bike fell (|roll| >= 60
    deg, or a tyre off the ground for 0.1 s), None while it has not (it counts the unloaded periods)."""
    weight = params.mass_kg * params.gravity_m_s2
    limit = max(1, math.ceil(UNLOADED_MAX_S / period_s))
    unloaded = {"front": 0, "rear": 0}

    def check(truth: GroundTruth) -> str | None:
        if not math.isfinite(truth.roll_rad) or abs(truth.roll_rad) >= FALL_ROLL_RAD:
            return f"fell: |roll| {math.degrees(abs(truth.roll_rad)):.1f} deg at t = {truth.t_ns / 1e9:.2f} s"
        for tyre, force in (("front", truth.front_normal_n), ("rear", truth.rear_normal_n)):
            unloaded[tyre] = unloaded[tyre] + 1 if force < UNLOADED_FRACTION * weight else 0
            if unloaded[tyre] >= limit:
                return (
                    f"fell: {tyre} tyre off the ground for {UNLOADED_MAX_S:g} s at t = "
                    f"{truth.t_ns / 1e9:.2f} s"
                )
        return None

    return check


@dataclass
class RunAssembly:
    """The built parts of a run (the I/O is open)."""

    config: RunConfig
    io: VehicleIO
    estimator: Estimator
    controller: Controller
    loop: ControlLoop
    sink: MemorySink
    schedule: Schedule
    stats: RunStatistics
    sinks: list[Sink] = field(default_factory=list)
    #: the drift circle against the wanted one (None: no ``[targets] centre_m``)
    path: PathStatistics | None = None
    #: the pre-arm checks' report (None: not run: no drives, or ``[safety] prearm = false``)
    prearm: CheckReport | None = None

    def close(self) -> None:
        """Close the sinks and the I/O (idempotent)."""
        for sink in self.sinks:
            sink.close()
        self.io.close()


@dataclass
class RunOutcome:
    """Everything a run produced: the JSON summary and the telemetry for plots."""

    config: RunConfig
    summary: dict
    sink: MemorySink = field(repr=False)
    schedule: Schedule = field(repr=False)
    result: RunResult | None = field(default=None, repr=False)
    #: model ("extended" / "paper") -> solver ("ndesa" / "adesa") -> the solver's equilibrium at
    #: the simulator's mean steer and yaw rate (empty without truth or after a fall)
    predictions: dict = field(default_factory=dict, repr=False)

    @property
    def name(self) -> str:
        return self.config.run.name


class NotArmedError(UserError):
    """A run on drives that need arming was not allowed to arm them."""


class PrearmError(UserError):
    """A pre-arm check failed: the drives were not armed (they stay IDLE).

    ``report`` holds every check; ``reasons`` one line per failed check ("name: detail").
    """

    def __init__(self, source: str, report: CheckReport) -> None:
        self.report = report
        self.reasons = report.failures()
        super().__init__(
            f"{source}: arming refused: {len(self.reasons)} pre-arm check(s) failed: "
            + "; ".join(self.reasons)
        )


def prearm_checks(config: RunConfig, io: VehicleIO, estimator: Estimator) -> CheckReport:
    """The back-end's pre-arm checks (``io.prearm``) plus the estimator's: a report (nothing is armed).

    The configured estimator runs on every frame of the window (``update(frame, None)``: no
    command has been applied); the ``estimator`` check passes when its last estimate is
    valid and finite. The estimator is reset afterwards, so the run starts from its prior.
    """
    estimates: list = []

    def feed(frame) -> None:
        estimates.append(estimator.update(frame, None))

    report = io.prearm(prearm_spec(config), feed)
    last = next((e for e in reversed(estimates) if e is not None), None)
    name = config.estimator.name
    window = config.safety.prearm_window_s
    if last is None:
        report.add("estimator", False, f"{name!r}: no estimate from {len(estimates)} frames in {window:g} s")
    elif not last.valid:
        report.add(
            "estimator", False, f"{name!r}: its estimate is flagged invalid after {window:g} s of frames"
        )
    elif not all(math.isfinite(v) for v in last.x):
        report.add(
            "estimator",
            False,
            f"{name!r}: its estimate is not finite ({', '.join(f'{v:g}' for v in last.x)})",
        )
    else:
        report.add(
            "estimator",
            True,
            f"{name!r}: valid; roll {math.degrees(last.roll_rad):+.1f} deg, steer "
            f"{math.degrees(last.steer_rad):+.1f} deg, yaw rate {last.yaw_rate_rad_s:+.2f} rad/s",
        )
    estimator.reset()
    return report


def build_run(
    config: RunConfig,
    announce: Callable[[str], None] | None = None,
    confirm_arm: Callable[[], bool] | None = None,
    *,
    dry_run: bool = False,
    estop: EstopSwitch | None = None,
) -> RunAssembly:
    """Build every part of ``config``'s run; the I/O is opened (the vehicle placed, the link up).

    ``announce(text)`` hears about slow steps before they start (the first MPC build
    compiles it). Drives that need arming (``io.requires_arming``) are armed only when
    ``confirm_arm()`` says yes, then the pre-arm checks pass (:func:`prearm_checks`, unless
    ``[safety] prearm = false``), as the last step before the run; otherwise
    :class:`NotArmedError` / :class:`PrearmError`, and every drive is left IDLE.
    ``dry_run``: no command frame is ever sent and nothing is armed (back-ends with drives
    only); the pre-arm checks still run and are reported, but do not stop the run.
    ``estop``: the emergency-stop switch, attached to the I/O as soon as it is open. A
    refused ``[io]``/``[estimator]`` table raises :class:`ConfigError` naming the
    configuration's source.
    """
    try:
        return _build(config, announce or (lambda _text: None), confirm_arm, dry_run, estop)
    except ConfigError as exc:
        raise with_source(exc, config.source) from None


def with_source(exc: ConfigError, source: str) -> ConfigError:
    """``exc`` naming the configuration's ``source`` first (unchanged if it already does)."""
    return exc if str(exc).startswith(f"{source}: ") else ConfigError(f"{source}: {exc}")


def _build(
    config: RunConfig,
    announce: Callable[[str], None],
    confirm_arm: Callable[[], bool] | None,
    dry_run: bool = False,
    estop: EstopSwitch | None = None,
) -> RunAssembly:
    schedule = config.targets.schedule()
    period_s = config.controller_mpc.dt_s
    # The I/O and the estimator are built (their [io] / [estimator] keys checked) before any sink:
    # a refused key must not leave an empty log behind, nor replace the user's earlier log at that path.
    io, estimator = io_and_estimator_from_config(config)
    extra_sinks: list[Sink] = []
    try:
        for name in config.telemetry.sinks:
            if name == "memory":
                continue  # the run's own record keeps everything then (run_record)
            extra_sinks.append(sink_from_config(name, config))
        if dry_run:
            if not io.supports_dry_run:
                raise UserError(
                    f"--dry-run: [io] backend {config.io.name!r} has no drives to keep silent "
                    "(expected a back-end with drives: hardware, frames)"
                )
            io.dry_run = True  # before open: not even an arming frame can leave
        io.open()
        if estop is not None:
            estop.attach(io)
    except BaseException:
        _close_all(extra_sinks)  # a log already opened is finished, a live server stopped
        raise
    try:
        controller = controller_from_config(config, io.clock.now_ns(), announce)
        survival = survival_check(config.vehicle, period_s)

        def ended(result: StepResult) -> str | None:
            # a controller with its own stop (the full-run supervisor) ends the run once it has stopped
            return survival(result) or (FULL_RUN_DONE if controller.finished else None)

        sink = run_record(config)
        stats = RunStatistics()
        sinks = [sink, stats, *extra_sinks]
        tracker = tracking(controller).path
        path = None
        if tracker is not None:
            # the pose: the simulator's truth with the truth estimator, else the back-end's fixes (or none)
            source = "truth" if config.estimator.name == "truth" else io.position_source
            trackers = getattr(controller, "trackers", None)  # the figure-8's: one per circle
            path = (
                FigureEightPathStatistics(tuple(t.circle for t in trackers), tracker.lap_s, source)
                if trackers is not None
                else PathStatistics(tracker.circle, tracker.lap_s, source)
            )
            sinks.append(path)
        stop = ended if estop is None else (lambda result: estop.stop_reason() or ended(result))
        loop = ControlLoop(
            io,
            estimator,
            controller,
            period_s,
            sinks,
            stop=stop,
            max_estimate_age_s=config.estimator.max_age_s,
            friction_std_max=config.estimator.friction_std_max,
            failsafe=config.safety,
        )
        report = None
        if io.requires_arming:
            if not dry_run and (confirm_arm is None or not confirm_arm()):
                raise NotArmedError(
                    f"{config.source}: the drives were not armed (pass --arm once the robot is "
                    "safe to move, or answer the prompt)"
                )
            if config.safety.prearm:
                announce(f"pre-arm checks ({config.safety.prearm_window_s:g} s of listening)")
                report = prearm_checks(config, io, estimator)
                if not report.passed and not dry_run:
                    raise PrearmError(config.source, report)
            if not dry_run:
                # the loop's full collection (sttw_stack.loop.control_loop.collector_outside_the_loop),
                # before the drives move
                gc.collect()
                announce("arming the drives")
                io.arm()
            if isinstance(controller, MPCController):  # (a supervisor restarts its MPC's schedule itself)
                controller.start_ns = io.clock.now_ns()  # the schedule starts when the drives are live
    except BaseException:
        io.safe_stop()  # arming may have got part of the way: leave every drive idle
        io.close()
        _close_all(extra_sinks)
        raise
    return RunAssembly(
        config, io, estimator, controller, loop, sink, schedule, stats, sinks, prearm=report, path=path
    )


#: The loop's stop reason when the full-run supervisor has stopped the bike (a success, not a fall).
FULL_RUN_DONE = "full run done: stopped at rest, upright"


def tracking(controller: Controller) -> MPCController:
    """The MPC whose schedule the run tracks: the controller itself, or the one a supervisor wraps."""
    return controller if isinstance(controller, MPCController) else controller.mpc


def _held_schedule(parts: RunAssembly):
    """The schedule of the drift the steady state was held on: the run's, or its mirror where the
    figure-8 ended on its mirrored circle (the MPC's schedule's ``sign``)."""
    sign = tracking(parts.controller).shifted.sign
    if sign == 1.0:
        return parts.schedule
    mirrored = ShiftedSchedule(parts.schedule)
    mirrored.sign = sign
    return mirrored


def _close_all(sinks: list[Sink]) -> None:
    for sink in sinks:
        sink.close()


def run(
    config: RunConfig,
    progress: Callable[[int, int], None] | None = None,
    announce: Callable[[str], None] | None = None,
    confirm_arm: Callable[[], bool] | None = None,
    *,
    dry_run: bool = False,
    estop: EstopSwitch | None = None,
) -> RunOutcome:
    """Build and run ``config`` for ``[run] duration_s``; summarise (see
    :func:`sttw_stack.app.summary.summarise`).

    The summary also says what ran: ``scenario`` (the run's name), ``seed``, ``io``,
    ``estimator``, ``requested_duration_s``, ``controller_model``, ``controller_mu``; with the
    simulator's truth, ``estimator_errors`` (:func:`sttw_stack.app.summary.estimator_errors`) and
    ``friction`` (:func:`sttw_stack.app.summary.friction_summary`); ``estimator_health``: the
    estimator's ``health_summary()`` ({} for one without a record of its own). Back-ends with drives add
    ``prearm`` (the pre-arm report, or None), ``dry_run``, ``estop`` (the emergency stop's
    reason and the drives it went to, or None) and ``drives_after_stop`` (each drive's
    reported state once the loop ended: "IDLE" when the disarm or Estop took).
    ``dry_run`` and ``estop``: see :func:`build_run`.
    """
    parts = build_run(config, announce, confirm_arm, dry_run=dry_run, estop=estop)
    drives: dict[str, str] = {}
    try:
        wall = time.perf_counter()
        with (
            estop.running() if estop is not None else contextlib.nullcontext(),
            realtime_priority(config.run.realtime_priority) as scheduling,
        ):
            # a run with drives collected its garbage before arming them (_build)
            result = parts.loop.run(
                config.run.duration_s, progress, collect_first=not (parts.io.requires_arming and not dry_run)
            )
        wall = time.perf_counter() - wall
        if parts.io.requires_arming and not dry_run:
            drives = parts.io.confirm_idle()  # the loop's safe stop (or the Estop) took: every drive IDLE
        counters = dict(parts.io.counters)
        sim_events = list(parts.io.sim_events)
    finally:
        parts.close()
    stats = parts.stats
    # a full run's steady state is its drift's (the statistics know the phases): none without a drift
    steady_state = steady_state_means(stats) if parts.controller.has_steady_state() else {}
    source = steady_state_source(stats)
    failure = "" if result.stop_reason == FULL_RUN_DONE else result.stop_reason
    # The equilibria at the mu the tyre had (friction-step's 0.2, friction-mismatch's 0.4), not at
    # [vehicle] friction_coefficient: against the wrong mu the errors read ~50 % for a drift the
    # model predicts within 2 %. On tiles (no one mu) the vehicle's, as before.
    floor_mu = steady_floor_mu(stats) if source == "truth" else None
    equilibrium_mu = floor_mu if floor_mu is not None else config.vehicle.friction_coefficient
    predictions = (
        predict_equilibria(steady_state, config.vehicle.replace(friction_coefficient=equilibrium_mu))
        if source == "truth" and steady_state and not failure
        else {}
    )
    summary = summarise(stats, steady_state, predictions, result.duration_s, wall, failure)
    if predictions:
        summary["equilibrium_mu"] = equilibrium_mu
    # the schedule's clock: the MPC's start (a full run's supervisor restarts it at the drift)
    mpc_start_ns = tracking(parts.controller).start_ns
    summary.update(
        {
            **run_identity(config),
            # frames received, bad, sent, dropped on the wire (back-ends that have a wire)
            "steady_state_source": source,
            "io_counters": counters,
            # the simulator's own log (the virtual bike's faults, releases, node states), where it has one
            "sim_events": sim_events,
            "loop": result.timing.as_dict(),
            # where each period's CPU time went, part by part (sttw_stack.loop.control_loop.ComputeBudget)
            "compute": parts.loop.compute.as_dict(),
            # the scheduler the loop ran under ([run] realtime_priority; sttw_stack.loop.scheduling)
            "scheduling": scheduling,
            # the failsafe ladder: highest step reached, when (s from the run's start) and why; every move
            "failsafe": result.failsafe,
            # how well the estimator did against the truth, and the friction estimate ({} without truth)
            "estimator_errors": estimator_errors(stats),
            "friction": friction_summary(stats),
            # the estimator's own record (the EKF: sensor counts, friction changes detected; {} without one)
            "estimator_health": parts.estimator.health_summary(),
            "prearm": parts.prearm.to_dict() if parts.prearm is not None else None,
            "dry_run": dry_run,
            "estop": (
                {"reason": estop.reason, "sent_to": list(estop.sent_to)}
                if estop is not None and estop.reason
                else None
            ),
            "drives_after_stop": drives,
            # how well the targets were held over the steady-state window ({} without a steady state)
            "target_error": target_error(stats, _held_schedule(parts), mpc_start_ns, steady_state),
        }
    )
    if parts.path is not None:
        # where the drift circle lay against the wanted one (sttw_stack.app.path_summary); whether the
        # loop placed it, or had no pose and left the drift where it began (a state-space drift)
        tracker = tracking(parts.controller).path
        placed = tracker is not None and tracker.centre is not None
        summary["path"] = {
            **parts.path.summary(),
            "placed": placed,
            "mode": "placed in the world" if placed else "no pose: a state-space drift, where it began",
        }
    summary.update(parts.controller.summary())  # the full-run supervisor: phases, stopped, figures
    return RunOutcome(config, summary, parts.sink, parts.schedule, result, predictions)
