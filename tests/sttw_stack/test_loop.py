"""The control loop on the real MuJoCo plant: order of work, telemetry, stops, clipping."""

from dataclasses import dataclass

import numpy as np
import pytest

from estimators import GroundTruthEstimator
from sttw_stack.equilibrium import ndesa
from sttw_stack.io import create_io
from sttw_stack.loop import ControlLoop, ControllerOutput
from sttw_stack.msgs import GroundTruth, MotorCommand, SolverStats, StateEstimate
from sttw_stack.telemetry import MemorySink, Topics
from sttw_stack.errors import UserError


@dataclass
class HoldController:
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
    loop = ControlLoop(io, GroundTruthEstimator(), HoldController(eq.rear_wheel_rad_s), 0.01, [sink])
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
    topics = [t for t, _ in sink.records[:6]]
    assert topics.index(Topics.ESTIMATE) < topics.index(Topics.COMMAND) < topics.index(Topics.APPLIED)


def test_applied_command_is_clipped_to_the_actuator_limits(drifting_io):
    io, eq = drifting_io
    sink = MemorySink()
    loop = ControlLoop(io, GroundTruthEstimator(), HoldController(-1e4, steer_rate_rad_s=1e3), 0.01, [sink])
    loop.step()
    asked, applied = sink.messages(Topics.COMMAND)[0], sink.messages(Topics.APPLIED)[0]
    assert abs(applied.rear_wheel_rad_s) < abs(asked.rear_wheel_rad_s)
    assert abs(applied.steer_rate_rad_s) < abs(asked.steer_rate_rad_s)


def test_stop_condition_ends_the_run_and_is_reported(drifting_io):
    io, eq = drifting_io
    # without a controller the drift is unstable: stop when |roll| passes 0.5 rad
    loop = ControlLoop(io, GroundTruthEstimator(), HoldController(eq.rear_wheel_rad_s), 0.01,
                       stop=lambda r: "fell" if r.estimate and abs(r.estimate.roll_rad) > 0.5 else None)
    result = loop.run(5.0)
    assert result.stopped_early and result.stop_reason == "fell" and result.steps < 500
    assert result.events[-1].kind == "stop"


def test_fallback_mode_changes_are_events(drifting_io):
    io, eq = drifting_io
    sink = MemorySink()
    controller = HoldController(eq.rear_wheel_rad_s)
    loop = ControlLoop(io, GroundTruthEstimator(), controller, 0.01, [sink])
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
