"""The drift circle's geometry and the outer loop that places it (sttw_stack.control.path.circle)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.app.path_summary import PathStatistics
from sttw_stack.control.path.circle import (
    CircleTracker,
    CircleTrackerConfig,
    DriftCircle,
    drift_centre,
    fit_circle,
)
from sttw_stack.core.msgs import GroundTruth, StateEstimate
from sttw_stack.telemetry import Topics


def test_the_centre_of_a_body_turning_about_a_known_point_is_that_point():
    # A frame turning at psidot about c: its rear contact p has velocity psidot z x (p - c) (world), the
    # paper's world frame X forward, Y right, z down; seen in body axes at heading psi.
    c, psidot, psi = np.array([2.0, -1.0]), 1.3, 0.7
    p = np.array([0.5, 0.4])
    r = p - c
    v_world = psidot * np.array([-r[1], r[0]])
    cos, sin = math.cos(psi), math.sin(psi)
    v_body = np.array([cos * v_world[0] + sin * v_world[1], -sin * v_world[0] + cos * v_world[1]])
    circle = drift_centre(p[0], p[1], psi, v_body, psidot)
    assert circle is not None
    assert circle.centre == pytest.approx(c, abs=1e-12)
    assert circle.radius_m == pytest.approx(np.linalg.norm(r), abs=1e-12)


def test_a_right_hand_drift_from_the_origin_turns_about_a_point_on_the_right():
    # the default drift's kinematics at heading 0: v_rx > 0 forward, turning right: centre at Y > 0
    circle = drift_centre(0.0, 0.0, 0.0, np.array([1.72, -1.02]), 1.5)
    assert circle.centre_y_m > 0 and circle.centre_x_m > 0
    assert drift_centre(0.0, 0.0, 0.0, np.array([1.0, 0.0]), 0.01) is None  # barely turning: no centre


def test_the_fit_finds_the_circle_of_points_on_an_arc():
    t = np.linspace(0.2, 2.5, 40)
    circle = fit_circle(0.3 + 1.4 * np.cos(t), -0.8 + 1.4 * np.sin(t))
    assert (circle.centre_x_m, circle.centre_y_m, circle.radius_m) == pytest.approx((0.3, -0.8, 1.4))
    assert fit_circle(np.array([0.0, 1.0]), np.array([0.0, 1.0])) is None


def _kinematic_drift(tracker: CircleTracker, start_centre, seconds: float, lag_s: float) -> list[float]:
    """A point running at 2 m/s on a circle whose radius follows the tracker's commanded radius
    (R0 + slope * yaw offset) with a first-order lag: the inner loop as the outer loop sees it.
    Returns the centre error every period."""
    dt, speed, r0, slope = 0.02, 2.0, 1.33, tracker.slope
    radius = r0
    heading = 0.0
    centre = np.array(start_centre, dtype=float)
    p = centre + radius * np.array([math.sin(heading), -math.cos(heading)])  # centre on the right
    errors = []
    for k in range(int(seconds / dt)):
        yaw_rate = speed / radius
        est = StateEstimate(
            k * 20_000_000, 0.0, 0.0, 0.0, yaw_rate, -speed, x_m=p[0], y_m=p[1], heading_rad=heading
        )
        offset = tracker.update(est, est.t_ns)
        commanded = r0 + slope * offset
        radius += dt / lag_s * (commanded - radius)
        # move along the arc of the instantaneous circle (exactly: Euler steps would spiral outward)
        centre_now, turn = _centre_of(p, heading, radius), dt * speed / radius
        cos, sin = math.cos(turn), math.sin(turn)
        r = p - centre_now
        p = centre_now + np.array([cos * r[0] - sin * r[1], sin * r[0] + cos * r[1]])
        heading += turn
        errors.append(float(np.linalg.norm(tracker.target - _centre_of(p, heading, radius))))
    return errors


def _centre_of(p, heading, radius):
    return p + radius * np.array([-math.sin(heading), math.cos(heading)])


def _tracker(centre, gain=0.5, lead=0.45) -> CircleTracker:
    return CircleTracker(
        CircleTrackerConfig(centre_m=centre, gain_1_s=gain, lead_s=lead),
        lambda x: np.array([-x[4], 0.0]),  # the test's kinematics: forward at -omega_f, no sideslip
        radius_slope_m_per_rad_s=-1.7,
    )


def test_the_loop_moves_the_circle_onto_the_target_from_half_a_metre_away():
    start = (0.0, 1.33)
    for target in ((0.4, 1.6), (-0.3, 1.0), (0.0, 1.83)):
        errors = _kinematic_drift(_tracker(target), start, seconds=40.0, lag_s=0.4)
        assert errors[0] > 0.3
        assert max(errors[-250:]) < 0.03, target  # the last 5 s: within 3 cm


def test_without_the_loop_the_circle_stays_where_it_began():
    errors = _kinematic_drift(_tracker((0.4, 1.6), gain=0.0), (0.0, 1.33), seconds=20.0, lag_s=0.4)
    assert errors[-1] == pytest.approx(errors[0], abs=0.02)


def test_the_radius_offset_is_limited():
    tracker = _tracker((5.0, 5.0))  # far away: the offset saturates
    _kinematic_drift(tracker, (0.0, 1.33), seconds=10.0, lag_s=0.4)
    assert abs(tracker.radius_offset_m) <= tracker.config.max_radius_offset_m + 1e-12


def test_a_pose_less_estimate_leaves_the_offset_alone():
    tracker = _tracker((0.4, 1.6))
    assert tracker.update(StateEstimate(0, 0.0, 0.0, 0.0, 1.5, -17.0), 0) == 0.0
    assert tracker.centre is None


def test_bad_settings_are_refused_naming_the_setting():
    with pytest.raises(ValueError, match="centre_m"):
        CircleTrackerConfig(centre_m=(0.0, math.nan))
    with pytest.raises(ValueError, match="gain_1_s"):
        CircleTrackerConfig(centre_m=(0.0, 0.0), gain_1_s=-1.0)


def test_path_statistics_of_laps_on_the_target_circle():
    target = DriftCircle(0.3, 1.6, 1.33)
    lap_s = 2 * math.pi / 1.5
    stats = PathStatistics(target, lap_s, "truth")
    for k in range(int(3 * lap_s / 0.02)):
        t = k * 0.02
        angle = 1.5 * t
        x, y = 0.3 + 1.33 * math.sin(angle), 1.6 - 1.33 * math.cos(angle)
        heading = math.remainder(angle, 2 * math.pi)
        stats.write(
            Topics.TRUTH,
            GroundTruth(int(t * 1e9), 0.0, 0.0, 0.0, 1.5, -17.0, -23.0, x_m=x, y_m=y, heading_rad=heading),
        )
    summary = stats.summary()
    assert summary["centre_error_rms_m"] == pytest.approx(0.0, abs=1e-9)
    assert summary["radius_error_rms_m"] == pytest.approx(0.0, abs=1e-9)
    assert summary["settle_s"] == pytest.approx(lap_s, abs=0.05)  # the first fit needs a lap
    assert summary["laps"] == pytest.approx(3.0, abs=0.02)
    assert summary["measured_on"] == "truth"
