"""The pose filter (estimators.pose): dead reckoning on the drift's kinematics fused with
motion-capture or GNSS fixes, on an exact drift circle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators.pose import PoseFilter, PoseOptions, wrap_angle
from sttw_stack.core.msgs import PositionFix

V_BODY = np.array([1.72, -1.02])  # the default drift's rear contact velocity, body axes (m/s)
YAW_RATE = 1.5
CENTRE = np.array([0.3, 1.6])


def _truth(t_s: float, psi0: float = 0.2) -> tuple[np.ndarray, float]:
    """The rear contact and heading of a frame turning about CENTRE at YAW_RATE with body velocity V_BODY."""
    psi = psi0 + YAW_RATE * t_s
    r = np.array([-V_BODY[1] / YAW_RATE, V_BODY[0] / YAW_RATE])  # the centre in body axes from the contact
    c, s = math.cos(psi), math.sin(psi)
    return CENTRE - np.array([c * r[0] - s * r[1], s * r[0] + c * r[1]]), psi


def _run(source: str, rate_hz: float, std_m: float, seconds: float, seed: int = 0, latency_s: float = 0.0):
    rng = np.random.default_rng(seed)
    f = PoseFilter()
    errors, heading_errors = [], []
    fix_every = int(round(100 / rate_hz))
    for k in range(int(seconds * 100)):  # 100 Hz ticks; the loop's estimates every other tick (50 Hz)
        t_s = k * 0.01
        t_ns = int(round(t_s * 1e9))
        if k % 2 == 0:
            # the EKF's velocity and yaw rate, a little off (the model against the robot)
            f.predict(t_ns, V_BODY + rng.normal(0, 0.02, 2), YAW_RATE + rng.normal(0, 0.005))
        if k % fix_every == 0 and t_s >= latency_s:
            p, psi = _truth(t_s - latency_s)
            heading = psi + rng.normal(0, 0.005) if source == "mocap" else math.nan
            fix = PositionFix(
                t_ns,
                source,
                t_ns - int(latency_s * 1e9),
                *(p + rng.normal(0, std_m, 2)),
                wrap_angle(heading) if source == "mocap" else math.nan,
                std_m,
                0.005 if source == "mocap" else math.nan,
            )
            f.fuse(fix, fix.sample_time_ns, V_BODY, YAW_RATE)
        if k % 2 == 0 and t_s > 2.0:
            x, y, psi_hat = f.pose(t_ns)
            p, psi = _truth(t_s)
            errors.append(math.hypot(x - p[0], y - p[1]))
            heading_errors.append(abs(wrap_angle(psi_hat - psi)))
    return f, np.array(errors), np.array(heading_errors)


def test_motion_capture_gives_the_pose_within_millimetres():
    f, errors, heading = _run("mocap", 100.0, 0.002, 10.0, latency_s=0.01)
    assert np.all(np.isfinite(errors))
    assert np.sqrt(np.mean(errors**2)) < 0.004 and np.degrees(heading.max()) < 1.0
    assert f.rejected == 0


def test_gnss_alone_finds_the_heading_from_the_course_and_keeps_the_pose_within_centimetres():
    f, errors, heading = _run("gnss", 10.0, 0.02, 15.0)
    assert np.all(np.isfinite(errors))  # the heading was initialised from the course within 2 s
    assert np.sqrt(np.mean(errors**2)) < 0.03
    assert np.degrees(np.median(heading)) < 2.0


def test_a_fix_far_off_is_refused_and_changes_nothing():
    f, _, _ = _run("mocap", 100.0, 0.002, 3.0)
    before = f.s.copy()
    t_ns = f.t_ns
    wild = PositionFix(t_ns, "mocap", t_ns, before[0] + 1.0, before[1], before[2], 0.002, 0.005)
    assert f.fuse(wild, t_ns) is False
    assert f.rejected == 1 and np.array_equal(f.s, before)


def test_without_fixes_the_pose_is_dropped_after_the_timeout():
    f, _, _ = _run("mocap", 100.0, 0.002, 3.0)
    t = f.t_ns
    for k in range(1, 80):  # 1.6 s of dead reckoning alone
        f.predict(t + k * 20_000_000, V_BODY, YAW_RATE)
        if k == 25:
            assert math.isfinite(f.pose(f.t_ns)[0])  # 0.5 s: still reported
    assert math.isnan(f.pose(f.t_ns)[0])


def test_bad_options_are_refused_by_name():
    with pytest.raises(ValueError, match="timeout_s"):
        PoseOptions(timeout_s=0.0)
