"""The sensor-direct estimator on the real MuJoCo plant's ideal sensors (``--io direct``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import SensorDirectEstimator
from sttw_stack.app.plugins import create_io
from sttw_stack.core.msgs import AxisFeedback, MotorCommand, SensorFrame
from sttw_stack.equilibrium import ndesa


@pytest.fixture
def drifting_io():
    io = create_io("sim", control_period_s=0.02)
    io.open()
    eq = ndesa(math.radians(-15.0), 1.5)
    io.reset_to_equilibrium(eq)
    yield io, eq
    io.close()


def test_it_reads_the_state_from_the_sensors_alone(drifting_io):
    io, eq = drifting_io
    est = SensorDirectEstimator()
    errors = []
    for k in range(25):
        estimate = est.update(io.read(), None)
        truth = io.latest_truth()
        assert estimate is not None and estimate.valid
        errors.append(estimate.x - truth.state)
        assert estimate.rear_wheel_rad_s == pytest.approx(truth.rear_wheel_rad_s, abs=1e-12)
        io.write(MotorCommand(truth.t_ns, 0.0, eq.rear_wheel_rad_s))
    errors = np.abs(errors).max(axis=0)
    # ideal sensors: encoders and attitude are exact; the gyro inversion is exact up to the
    # pitch rate it cannot see (the frame pitches a little on its suspension-free tyres)
    assert errors[0] < 1e-12 and errors[1] < 1e-12 and errors[4] < 1e-12
    assert errors[2] < 2e-3 and errors[3] < 2e-3, errors


def test_it_waits_for_every_source_and_flags_a_silent_one(drifting_io):
    io, _ = drifting_io
    est = SensorDirectEstimator()
    frame = io.read()
    only_axes = SensorFrame(frame.t_ns, tuple(m for m in frame.messages if isinstance(m, AxisFeedback)))
    assert est.update(only_axes, None) is None  # no IMU or attitude yet
    assert est.update(frame, None).valid
    later = SensorFrame(frame.t_ns + 200_000_000, only_axes.messages)  # 0.2 s on, no IMU heard
    assert not est.update(later, None).valid
