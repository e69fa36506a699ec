"""The virtual bike's ATTITUDE and encoder noise, against the one sensor table
(sttw_stack.core.sensor_noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.odrive import cansimple as odrive
from sim_bridge.bike.imu_noise import ImuNoise, NoiseTable
from sim_bridge.bike.odrive_node import EmulatedOdrive, OdriveNodeConfig
from sim_bridge.bike.virtual_bike import BikeIoOptions
from sim_bridge.errors import SimConfigError
from sttw_stack.app.config import ConfigError, table_from_mapping
from sttw_stack.core import sensor_noise as sn


def test_the_attitude_error_wanders_and_has_white_noise_as_the_table_says() -> None:
    # a short correlation time so that 20000 samples (200 s at 100 Hz) see ~1000 of them
    table = NoiseTable(attitude_wander_time_s=0.2)
    noise = ImuNoise(table, seed=3)
    n, dt = 20000, 0.01
    angles = np.empty((n, 2))
    rates = np.empty((n, 3))
    for k in range(n):
        angles[k], rates[k] = noise.apply_attitude((0.1, -0.02), (0.5, 0.0, 1.5), dt if k else 0.0)
    err = angles - (0.1, -0.02)
    total = math.hypot(table.attitude_wander_std_rad, table.attitude_white_std_rad)
    np.testing.assert_allclose(err.std(axis=0), total, rtol=0.1)
    # consecutive samples: the wander moves by sqrt(2 (1 - a)) sigma_w, the white part by sqrt(2) sigma
    a = math.exp(-dt / table.attitude_wander_time_s)
    step = math.sqrt(
        2.0 * (1.0 - a) * table.attitude_wander_std_rad**2 + 2.0 * table.attitude_white_std_rad**2
    )
    np.testing.assert_allclose(np.diff(err, axis=0).std(axis=0), step, rtol=0.05)
    np.testing.assert_allclose(
        (rates - (0.5, 0.0, 1.5)).std(axis=0), table.attitude_rate_std_rad_s, rtol=0.05
    )
    # seeded: the same seed gives the same numbers
    again = ImuNoise(table, seed=3)
    assert np.array_equal(again.apply_attitude((0.1, -0.02), (0.5, 0.0, 1.5), 0.0)[0], angles[0])


def test_the_pll_noise_is_what_the_firmware_loop_makes_of_the_quantisation() -> None:
    """The Lyapunov solution against the ODrive loop itself, run on uniform quantisation errors."""
    cpr, bw, rate = 8192, 1000.0, 8000.0
    dt, kp = 1.0 / rate, 2.0 * bw
    ki = 0.25 * kp * kp
    rng = np.random.default_rng(0)
    noise = (rng.random(200_000) - 0.5) / cpr  # turns
    e_p = e_v = 0.0
    errs = np.empty((noise.size, 2))
    for k, n in enumerate(noise):
        e_p += dt * e_v
        innovation = n - e_p
        e_p += dt * kp * innovation
        e_v += dt * ki * innovation
        errs[k] = e_p, e_v
    measured = np.cov(errs[5000:].T) * (2.0 * math.pi) ** 2
    expected = sn.encoder_noise_covariance(cpr, bw, rate)
    np.testing.assert_allclose(np.sqrt(np.diag(measured)), np.sqrt(np.diag(expected)), rtol=0.05)
    # the front wheel's velocity estimate (gear 1): ~0.04 rad/s; the steer's position (gear 10): ~9 urad
    assert 0.03 < sn.encoder_std("front")[1] < 0.06 and 5e-6 < sn.encoder_std("steer")[0] < 2e-5
    with pytest.raises(ValueError, match="unstable"):
        sn.encoder_noise_covariance(cpr, 20000.0, rate)


def test_the_emulated_encoder_reports_the_pll_noise() -> None:
    config = OdriveNodeConfig(encoder_cpr=8192, encoder_rate_ms=10)
    node = EmulatedOdrive(0, config, seed=5)
    samples = []
    for k in range(3000):
        t = k * 10_000_000
        node.torque_nm(1.25, -3.0, t)
        for msg in node.poll(t):
            decoded = odrive.decode(msg)
            if isinstance(decoded, odrive.EncoderEstimates):
                samples.append((decoded.pos_turns, decoded.vel_turns_s))
    err = np.array(samples) - (1.25, -3.0)
    expected = np.sqrt(np.diag(sn.encoder_noise_covariance(8192))) / (2.0 * math.pi)
    # float32 on the wire: 1.25 turns carries ~6e-8 turns of rounding, far below the noise
    np.testing.assert_allclose(err.std(axis=0), expected, rtol=0.1)
    assert abs(err.mean(axis=0)[1]) < 4.0 * expected[1] / math.sqrt(len(err))
    exact = EmulatedOdrive(0, OdriveNodeConfig(encoder_cpr=0))
    exact.torque_nm(1.25, -3.0, 0)
    decoded = odrive.decode(exact.poll(0)[-1])
    assert (decoded.pos_turns, decoded.vel_turns_s) == (1.25, -3.0)


def test_the_encoder_keys_are_checked_by_name() -> None:
    with pytest.raises(SimConfigError, match="encoder_cpr"):
        OdriveNodeConfig(encoder_cpr=-1)
    with pytest.raises(ConfigError, match=r"\[io\] encoder_cpr: expected an integer"):
        table_from_mapping(BikeIoOptions, {"encoder_cpr": 8192.5}, "io")
    with pytest.raises(SimConfigError, match="attitude_wander_time_s"):
        NoiseTable(attitude_wander_time_s=0.0)
