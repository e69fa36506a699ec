"""PlantIO (``--io direct``): ideal encoders, one IMU and one attitude sample per control period."""

from __future__ import annotations

import math

from sim_bridge import Plant
from sim_bridge.plant.sim_io import IMU_DEVICE_ID, PlantIO
from sttw_stack.core.msgs import AttitudeSample, AxisFeedback, ImuSample, MotorCommand
from sttw_stack.equilibrium import ndesa

EQ = ndesa(math.radians(-15), 1.5)


def _commands(n: int) -> list[MotorCommand]:
    return [MotorCommand(k, 0.2 * math.sin(0.5 * k), EQ.rear_wheel_rad_s) for k in range(n)]


def test_each_period_reads_encoders_and_one_imu_and_attitude_sample_of_its_end_state() -> None:
    io = PlantIO(Plant())
    io.open()
    io.reset_to_equilibrium(EQ)
    for k, command in enumerate([None, *_commands(5)]):
        if command is not None:
            io.write(command)
        frame = io.read()
        (imu,), (attitude,) = frame.of_type(ImuSample), frame.of_type(AttitudeSample)
        assert [m.axis for m in frame.of_type(AxisFeedback)] == ["steer", "rear", "front"]
        assert len(frame.messages) == 5
        assert imu.t_ns == imu.sample_time_ns == frame.t_ns == k * io.plant.control_period_ns
        assert imu.device_id == attitude.device_id == IMU_DEVICE_ID
        # Both of the plant's state at the end of the period, the one the truth describes.
        assert imu == io.plant.imu_sample(IMU_DEVICE_ID)
        assert attitude == io.plant.attitude_sample(IMU_DEVICE_ID)
        (truth,) = io.read_truth()
        assert (truth.t_ns, truth.roll_rad) == (imu.t_ns, attitude.roll_rad)
    assert io.read().messages == ()  # nothing new without a write


def test_reading_the_imu_leaves_the_trajectory_as_the_bare_plant_steps_it() -> None:
    bare = Plant()
    bare.reset_to_equilibrium(EQ)
    expected = [bare.step(command) for command in _commands(20)]
    io = PlantIO(Plant())
    io.open()
    io.reset_to_equilibrium(EQ)
    io.read_truth()
    for command in _commands(20):
        io.write(command)
        io.read()
    assert list(io.read_truth()) == expected
