"""The control loop on the real MuJoCo plant: order of work, telemetry, stops, clipping."""

from dataclasses import dataclass

import numpy as np
import pytest

from estimators import GroundTruthEstimator
from sttw_stack.app.plugins import create_io
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import (
    AxisFeedback,
    GroundTruth,
    ImuSample,
    MotorCommand,
    PhaseState,
    SensorFrame,
    SolverStats,
    StateEstimate,
    topic_of,
)
from sttw_stack.equilibrium import ndesa
from sttw_stack.loop.control_loop import ControllerOutput, ControlLoop
from sttw_stack.loop.interfaces import Controller, Estimator
from sttw_stack.telemetry import MemorySink, Topics


@dataclass
class HoldController(Controller):
    """Holds the steer and a rear wheel speed; reports a chosen mode (a real, trivial controller)."""

    rear_wheel_rad_s: float
    steer_rate_rad_s: float = 0.0
    mode: str = "mpc"

    def reset(self) -> None:
        pass

    def step(self, estimate: StateEstimate, t_ns: int) -> ControllerOutput:
        stats = SolverStats(t_ns, 0.0, 0, "ok", True, False, self.mode, "hold")
        return ControllerOutput(MotorCommand(t_ns, self.steer_rate_rad_s, self.rear_wheel_rad_s), stats)

    def safe_command(self, t_ns: int) -> MotorCommand:
        return MotorCommand(t_ns, 0.0, self.rear_wheel_rad_s)

    mu: float | None = None

    def set_mu(self, mu: float | None) -> None:
        self.mu = mu


@pytest.fixture
def drifting_io():
    io = create_io("sim", control_period_s=0.01)
    io.open()
    eq = ndesa(np.radians(-15.0), 1.5)
    io.reset_to_equilibrium(eq)
    yield io, eq
    io.close()


def test_loop_runs_on_the_plant_clock_and_publishes_every_message(drifting_io):
    io, eq = drifting_io
    sink = MemorySink()
    loop = ControlLoop(io, GroundTruthEstimator(io), HoldController(eq.rear_wheel_rad_s), 0.01, [sink])
    result = loop.run(0.2)
    assert result.steps == 20 and result.duration_s == pytest.approx(0.2)
    truths = sink.messages(Topics.TRUTH)
    estimates = sink.messages(Topics.ESTIMATE)
    assert len(estimates) == 20 and len(sink.messages(Topics.APPLIED)) == 20
    assert [e.t_ns for e in estimates] == [k * 10_000_000 for k in range(20)]  # injected clock, not wall time
    assert all(isinstance(t, GroundTruth) for t in truths)
    # the first estimate is exactly the state the plant was placed in
    assert estimates[0].roll_rad == pytest.approx(eq.roll_rad, abs=1e-6)
    # order inside a period: estimate before command before applied
    topics = [t for t, _ in sink.records[:10]]
    assert topics.index(Topics.ESTIMATE) < topics.index(Topics.COMMAND) < topics.index(Topics.APPLIED)


def test_applied_command_is_clipped_to_the_actuator_limits(drifting_io):
    io, eq = drifting_io
    sink = MemorySink()
    loop = ControlLoop(io, GroundTruthEstimator(io), HoldController(-1e4, steer_rate_rad_s=1e3), 0.01, [sink])
    loop.step()
    asked, applied = sink.messages(Topics.COMMAND)[0], sink.messages(Topics.APPLIED)[0]
    assert abs(applied.rear_wheel_rad_s) < abs(asked.rear_wheel_rad_s)
    assert abs(applied.steer_rate_rad_s) < abs(asked.steer_rate_rad_s)


def test_stop_condition_ends_the_run_and_is_reported(drifting_io):
    io, eq = drifting_io
    # without a controller the drift is unstable: stop when |roll| passes 0.5 rad
    loop = ControlLoop(
        io,
        GroundTruthEstimator(io),
        HoldController(eq.rear_wheel_rad_s),
        0.01,
        stop=lambda r: "fell" if r.estimate and abs(r.estimate.roll_rad) > 0.5 else None,
    )
    result = loop.run(5.0)
    assert result.stopped_early and result.stop_reason == "fell" and result.steps < 500
    assert result.events[-1].kind == "stop"


def test_fallback_mode_changes_are_events(drifting_io):
    io, eq = drifting_io
    sink = MemorySink()
    controller = HoldController(eq.rear_wheel_rad_s)
    loop = ControlLoop(io, GroundTruthEstimator(io), controller, 0.01, [sink])
    loop.step()
    controller.mode = "lqr"
    loop.step()
    loop.step()
    controller.mode = "mpc"
    loop.step()
    kinds = [e.kind for e in sink.messages(Topics.EVENT)]
    assert kinds == ["fallback", "recovered"]


def test_unknown_io_backend_is_a_user_error():
    with pytest.raises(UserError, match="unknown"):
        create_io("can-bus-that-does-not-exist")


def test_truth_never_travels_in_the_frame(drifting_io):
    io, eq = drifting_io
    loop = ControlLoop(io, GroundTruthEstimator(io), HoldController(eq.rear_wheel_rad_s), 0.01)
    for _ in range(3):
        result = loop.step()
        assert result.truths and not result.frame.of_type(GroundTruth)
        assert {m.axis for m in result.frame.of_type(AxisFeedback)} == {"steer", "rear", "front"}
        assert len(result.frame.of_type(ImuSample)) == 1


class ScriptedEstimator(Estimator):
    """Returns the estimates it is given, one per update, and records the applied commands it saw."""

    def __init__(self, estimates):
        self.estimates = list(estimates)
        self.applied = []

    def reset(self) -> None:
        pass

    def update(self, frame: SensorFrame, applied):
        self.applied.append(applied)
        return self.estimates.pop(0)


def test_stale_invalid_and_missing_estimates_send_the_safe_command_once_each(drifting_io):
    io, eq = drifting_io
    good = eq.state
    estimates = [
        None,  # nothing yet
        StateEstimate.from_x(10_000_000, good),  # fresh
        StateEstimate.from_x(0, good),  # 20 ms old at t = 20 ms: within 3 periods
        StateEstimate.from_x(0, good),  # 30 ms
        StateEstimate.from_x(0, good),  # 40 ms: stale
        StateEstimate.from_x(50_000_000, good, valid=False),
        StateEstimate.from_x(60_000_000, good),
    ]
    controller = HoldController(eq.rear_wheel_rad_s, steer_rate_rad_s=0.05)
    sink = MemorySink()
    estimator = ScriptedEstimator(estimates)
    loop = ControlLoop(io, estimator, controller, 0.01, [sink])
    for _ in estimates:
        loop.step()
    sent = [c.steer_rate_rad_s for c in sink.messages(Topics.COMMAND)]
    assert sent == [0.0, 0.05, 0.05, 0.05, 0.0, 0.0, 0.05]  # 0.0 is the safe command
    kinds = [e.kind for e in sink.messages(Topics.EVENT)]
    assert kinds == ["no-estimate", "estimate-ok", "stale-estimate", "invalid-estimate", "estimate-ok"]
    # the estimator sees the command applied in the period before (None before the first)
    assert estimator.applied[0] is None
    assert [a.steer_rate_rad_s for a in estimator.applied[1:]] == sent[:-1]


def test_a_confident_friction_estimate_reaches_the_controller(drifting_io):
    io, eq = drifting_io
    estimates = [
        StateEstimate.from_x(0, eq.state, friction_coefficient=0.25, friction_std=0.2),
        StateEstimate.from_x(10_000_000, eq.state, friction_coefficient=0.27, friction_std=0.01),
    ]
    controller = HoldController(eq.rear_wheel_rad_s)
    loop = ControlLoop(io, ScriptedEstimator(estimates), controller, 0.01, friction_std_max=0.05)
    loop.step()
    assert controller.mu is None  # too uncertain
    loop.step()
    assert controller.mu == 0.27


class PhaseController(HoldController):
    """Publishes a PhaseState every step, as the full-run supervisor does."""

    def step(self, estimate: StateEstimate, t_ns: int) -> ControllerOutput:
        out = super().step(estimate, t_ns)
        return ControllerOutput(
            out.command, out.stats, messages=(PhaseState(t_ns, "upright", t_ns / 1e9, 1.0),)
        )


class ObservingEstimator(ScriptedEstimator):
    """Records what the loop hands to ``observe`` and when (the number of updates before)."""

    def __init__(self, estimates):
        super().__init__(estimates)
        self.observed = []

    def observe(self, msg) -> None:
        self.observed.append((len(self.applied), msg))


def test_an_estimator_that_observes_is_handed_the_controllers_messages_after_the_step(drifting_io):
    io, eq = drifting_io
    estimator = ObservingEstimator([StateEstimate.from_x(k * 10_000_000, eq.state) for k in range(3)])
    sink = MemorySink()
    loop = ControlLoop(io, estimator, PhaseController(eq.rear_wheel_rad_s), 0.01, [sink])
    for _ in range(3):
        loop.step()
    # each period's PhaseState, after that period's update (it applies from the next one), and published too
    assert [(n, m.phase, m.t_ns) for n, m in estimator.observed] == [
        (k + 1, "upright", k * 10_000_000) for k in range(3)
    ]
    assert [m.t_ns for m in sink.messages(topic_of(PhaseState))] == [0, 10_000_000, 20_000_000]


class ExplodingController(HoldController):
    def step(self, estimate, t_ns):
        raise RuntimeError("boom")


def test_the_run_ends_in_a_safe_state_on_an_exception(drifting_io):
    io, eq = drifting_io
    stops = []
    io.safe_stop = lambda: stops.append(io.clock.now_ns())  # observe the real call
    sink = MemorySink()
    loop = ControlLoop(io, GroundTruthEstimator(io), ExplodingController(eq.rear_wheel_rad_s), 0.01, [sink])
    with pytest.raises(RuntimeError, match="boom"):
        loop.run(1.0)
    assert len(stops) == 1
    last = sink.messages(Topics.EVENT)[-1]
    assert last.kind == "stop" and "RuntimeError: boom" in last.detail
