"""The VehicleIO contract, run against every registered back-end (python-can's back-to-back idea).

A new back-end (hardware CAN + MAVLink, the virtual bike's frames, MCAP replay) registers in
``sttw_stack.app.plugins.IO_BACKENDS`` and gets these tests; ``CONTRACT_KWARGS`` gives the arguments
that let it run here (a virtual bus, a test log, ...).
"""

from collections.abc import Callable

import pytest

from sttw_stack.app.config import load_config
from sttw_stack.app.plugins import IO_BACKENDS, create_io, run_facts
from sttw_stack.core.msgs import AppliedCommand, GroundTruth, MotorCommand, SensorFrame, topic_of
from sttw_stack.loop.interfaces import VehicleIO


def _hardware_kwargs() -> dict:
    """A HardwareIO on its own virtual bus and byte link, with no robot on the far end: no lock-step."""
    from drivers.hardware_io import HardwareOptions
    from drivers.mavlink.imu import ByteLink

    _hardware_kwargs.count = getattr(_hardware_kwargs, "count", 0) + 1
    return {
        "options": HardwareOptions(
            can_interface="virtual", can_channel=f"contract-{_hardware_kwargs.count}", clock="wall"
        ),
        "mavlink_transport": ByteLink.pair()[0],
    }


def _replay_kwargs() -> dict:
    """A ReplayIO of a real log: a 0.2 s direct sim run written once per session by its MCAP sink."""
    import tempfile
    from dataclasses import replace
    from pathlib import Path

    from sttw_stack.app.replay import ReplayOptions
    from sttw_stack.app.run import run

    path = getattr(_replay_kwargs, "path", None)
    if path is None:
        path = Path(tempfile.mkdtemp(prefix="contract-replay-")) / "run.mcap"
        config = load_config("steady-drift").with_overrides(run__duration_s=0.2)
        run(config.replace(telemetry=replace(config.telemetry, sinks=("mcap",), mcap_path=str(path))))
        _replay_kwargs.path = path
    return {"options": ReplayOptions(str(path))}


#: Constructor arguments each back-end needs to run in the test environment (a callable: made fresh).
CONTRACT_KWARGS: dict[str, dict | Callable[[], dict]] = {
    "sim": {"control_period_s": 0.01},
    "hardware": _hardware_kwargs,
    "frames": lambda: {
        "options": load_config("steady-drift").io.options,
        "facts": run_facts(load_config("steady-drift")),
    },
    "replay": _replay_kwargs,
}


def _kwargs(name: str) -> dict:
    made = CONTRACT_KWARGS.get(name, {})
    return made() if callable(made) else made


BACKENDS = sorted(IO_BACKENDS)


@pytest.fixture(params=BACKENDS)
def io(request):
    backend = create_io(request.param, **_kwargs(request.param))
    backend.open()
    yield backend
    backend.close()


def test_every_backend_has_contract_arguments():
    assert set(BACKENDS) <= set(CONTRACT_KWARGS), "add the new back-end's test arguments to CONTRACT_KWARGS"


def test_is_a_vehicle_io(io):
    assert isinstance(io, VehicleIO)


def test_read_returns_stamped_frames_on_the_sources_clock(io):
    first = io.read()
    assert isinstance(first, SensorFrame) and isinstance(first.t_ns, int)
    assert first.t_ns <= io.clock.now_ns()  # a real clock moves on; a lock-step one does not
    assert all(isinstance(m.t_ns, int) and m.t_ns <= first.t_ns for m in first.messages)
    io.write(MotorCommand(first.t_ns, 0.0, 0.0))
    second = io.read()
    assert second.t_ns > first.t_ns
    assert all(first.t_ns <= m.t_ns <= second.t_ns for m in second.messages)


def test_read_returns_each_message_once(io):
    """No lock-step assumption: a real bus may deliver more between reads, but never the same message
    twice."""
    first = io.read()
    io.write(MotorCommand(first.t_ns, 0.0, 0.0))
    second = io.read(timeout_s=0.05)
    third = io.read()
    seen = [id(m) for m in first.messages + second.messages + third.messages]
    assert len(seen) == len(set(seen))
    assert all(m.t_ns >= first.t_ns for m in second.messages + third.messages)


def test_every_sensor_message_is_registered_and_never_truth(io):
    io.write(MotorCommand(0, 0.0, 0.0))
    frame = io.read(timeout_s=0.05)
    for msg in frame.messages:
        assert topic_of(msg).startswith("/")
        assert not isinstance(msg, GroundTruth)


def test_safe_stop_is_idempotent(io):
    io.safe_stop()
    io.safe_stop()
    assert isinstance(io.read(), SensorFrame)


def test_write_returns_the_applied_command_within_limits(io):
    if io.__class__.__name__ == "ReplayIO":
        pytest.skip("open loop by design: a replay's write returns the recorded run's applied command")
    applied = io.write(MotorCommand(0, 1e6, -1e6))
    assert isinstance(applied, AppliedCommand)
    assert abs(applied.steer_rate_rad_s) < 1e6 and abs(applied.rear_wheel_rad_s) < 1e6
    gentle = io.write(MotorCommand(0, 0.1, -5.0))
    # to the precision the wire carries (float32, the ODrive's 0.001 turn/s feed-forward steps)
    steer_step, rear_step = io.command_resolution
    assert gentle.steer_rate_rad_s == pytest.approx(0.1, rel=1e-6, abs=steer_step)
    assert gentle.rear_wheel_rad_s == pytest.approx(-5.0, rel=1e-6, abs=rear_step)


def test_close_is_idempotent_and_context_manager_works():
    for name in BACKENDS:
        with create_io(name, **_kwargs(name)) as backend:
            assert isinstance(backend.read(), SensorFrame)
        backend.close()


def test_the_declared_optional_parts_have_their_defaults(io):
    """What the loop and the run ask of every back-end, declared on VehicleIO (no probing)."""
    assert isinstance(io.counters, dict) and all(isinstance(v, int) for v in io.counters.values())
    assert isinstance(io.sim_events, list)
    assert isinstance(io.drive_names, tuple) and all(isinstance(n, str) for n in io.drive_names)
    assert io.drive_names or not io.requires_arming  # a back-end with drives names them (Estop)
    mount = io.imu_mount_m
    assert mount is None or (len(mount) == 2 and all(isinstance(v, float) for v in mount))
    assert io.confirm_idle(0.0) == {} or io.requires_arming
