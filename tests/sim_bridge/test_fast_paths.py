"""The virtual bike's fast paths give the numbers and the frames of the plain code, bit for bit.

The frames run was made faster (issue 10) without changing what it produces: the IMU noise
and the FRD sign map in Python floats instead of numpy 3-vectors, and no python-can ``recv``
on a ``virtual`` bus whose queue is empty. A user relies on a seeded run being the same run:
these hold each fast path to the formula it replaced, and a frame sent between physics steps
to its delivery at the next one.
"""

from __future__ import annotations

import math
import struct

import can
import numpy as np
import pytest

from drivers.mavlink.imu import ByteLink
from drivers.odrive import cansimple as odrive
from drivers.odrive.cansimple import Cmd
from sim_bridge.bike.imu_noise import ImuNoise, NoiseTable
from sim_bridge.bike.virtual_bike import VirtualBike, VirtualBikeOptions
from sim_bridge.plant.frames import local_to_frd, local_to_frd_xyz

MS = 1_000_000


def _bits(values) -> list[bytes]:
    return [struct.pack("<d", float(v)) for v in values]


@pytest.mark.parametrize("walk", [0.0, 1e-3], ids=["no-walk", "bias-walk"])
def test_imu_noise_is_the_numpy_formula_bit_for_bit(walk: float) -> None:
    table = NoiseTable(gyro_bias_random_walk_rad_s2_sqrt_hz=walk)
    fast, ref = ImuNoise(table, seed=7), ImuNoise(table, seed=7)
    rng = np.random.default_rng(3)
    for k in range(200):
        gyro, accel = rng.normal(size=3) * 2.0, rng.normal(size=3) * 9.0
        dt = 0.0 if k == 0 else 0.002
        got = fast.apply_values(tuple(gyro.tolist()), tuple(accel.tolist()), dt)
        # the formula before the fast path, on the reference's own generator
        if walk > 0.0 and dt > 0.0:
            ref.gyro_bias_rad_s = ref.gyro_bias_rad_s + ref._rng.standard_normal(3) * (walk * math.sqrt(dt))
        n = ref._rng.standard_normal(6) * ref._sigma
        expected = np.concatenate([gyro + ref.gyro_bias_rad_s + n[:3], accel + ref.accel_bias_m_s2 + n[3:]])
        assert _bits(got) == _bits(expected)
    again = ImuNoise(table, seed=7)
    g, a = again.apply(tuple(gyro.tolist()), tuple(accel.tolist()), 0.0)
    assert isinstance(g, np.ndarray) and g.shape == (3,) and a.shape == (3,)


def test_frd_map_of_three_floats_is_local_to_frd_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    vectors = [rng.normal(size=3) * s for s in (1e-300, 1e-3, 1.0, 1e3, 1e300)] + [np.array([0.0, -0.0, 0.0])]
    for v in vectors:
        assert _bits(local_to_frd_xyz(*v.tolist())) == _bits(local_to_frd(v))


def test_a_frame_sent_between_steps_reaches_the_bike_at_the_next_step() -> None:
    """The empty-queue shortcut must not delay a frame: an RTR request sent after a step is
    delivered at the next physics step and answered there (frames out in the same step)."""
    channel = "test-fast-paths-bike"
    bike_bus, robot_bus = (
        can.Bus(interface="virtual", channel=channel),
        can.Bus(interface="virtual", channel=channel),
    )
    fc_end, _robot_end = ByteLink.pair()
    try:
        bike = VirtualBike(VirtualBikeOptions(), bike_bus, fc_end)
        assert bike._bus_queue is not None  # the virtual bus: the shortcut is in use
        bike.advance_to(5 * MS)
        while robot_bus.recv(0.0) is not None:
            pass
        received = bike.frames_received
        robot_bus.send(odrive.encode_request(1, Cmd.GET_BUS_VOLTAGE_CURRENT))
        bike.advance_to(6 * MS)
        assert bike.frames_received == received + 1
        answers = []
        while (msg := robot_bus.recv(0.0)) is not None:
            decoded = odrive.decode(msg)
            if isinstance(decoded, odrive.BusVoltageCurrent):
                answers.append(decoded)
        assert [a.node_id for a in answers] == [1]
        assert answers[0].voltage_v == pytest.approx(24.0)
    finally:
        bike_bus.shutdown()
        robot_bus.shutdown()
