"""The emulated position sources (sim_bridge.plant.position): rates, latency, noise, dropouts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.plant.position import PositionEmulator, PositionSourceSettings
from sttw_stack.core.config import ConfigError
from sttw_stack.core.msgs import GroundTruth


def _truths(seconds: float, period_s: float = 0.02):
    for k in range(int(seconds / period_s)):
        t = k * period_s
        yield GroundTruth(
            int(round(t * 1e9)), 0.0, 0.0, 0.0, 1.5, -17.0, -23.0, x_m=t, y_m=2 * t, heading_rad=0.3
        )


def _fixes(settings, seconds=10.0, seed=0):
    emulator = PositionEmulator(settings, np.random.default_rng(seed))
    fixes = []
    for truth in _truths(seconds):
        emulator.observe(truth)
        fixes += emulator.due(truth.t_ns)
    return emulator, fixes


def test_gnss_comes_at_its_rate_late_by_its_latency_without_a_heading():
    emulator, fixes = _fixes(PositionSourceSettings.for_source("gnss"))
    assert len(fixes) == pytest.approx(100, abs=2)  # 10 Hz for 10 s
    assert all(f.t_ns - f.sample_time_ns == 100_000_000 for f in fixes)
    assert all(math.isnan(f.heading_rad) and f.fix_type == 6 for f in fixes)
    errors = np.array([(f.x_m - f.sample_time_ns / 1e9, f.y_m - 2 * f.sample_time_ns / 1e9) for f in fixes])
    assert errors.std() == pytest.approx(0.02, rel=0.25)


def test_motion_capture_is_sampled_once_a_lock_step_period_with_its_heading():
    _, fixes = _fixes(PositionSourceSettings.for_source("mocap"), seconds=4.0)
    assert len(fixes) == pytest.approx(200, abs=2)  # 100 Hz wanted, one truth every 20 ms
    heading = np.array([f.heading_rad for f in fixes])
    assert np.degrees(np.std(heading - 0.3)) == pytest.approx(0.3, rel=0.25)


def test_dropouts_lose_their_share_of_fixes():
    emulator, fixes = _fixes(PositionSourceSettings.for_source("gnss", dropout_percent=30.0), seconds=60.0)
    assert emulator.dropped / (emulator.dropped + len(fixes)) == pytest.approx(0.3, abs=0.06)


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        ({"rate_hz": 0.0}, "position_rate_hz"),
        ({"position_std_m": -1.0}, "position_std_m"),
        ({"dropout_percent": 100.0}, "position_dropout_percent"),
    ],
)
def test_settings_out_of_range_name_their_key(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        PositionSourceSettings.for_source("mocap", **kwargs)
    with pytest.raises(ConfigError, match="position"):
        PositionSourceSettings.for_source("lidar")
