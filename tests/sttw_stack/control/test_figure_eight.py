"""The figure-8 of drifts: its geometry, its settings, the mirrored schedule, and the summary's circles
(sttw_stack.control.full_run.figure_eight, sttw_stack.app.path_summary). The closed-loop run is the slow
test in tests/sim_bridge/test_figure_eight.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.app.config import ConfigError, load_config, parse_config
from sttw_stack.app.path_summary import FigureEightPathStatistics
from sttw_stack.control.full_run.figure_eight import FigureEight, FigureEightConfig, MinimumWatch
from sttw_stack.control.loop_controller import ShiftedSchedule
from sttw_stack.control.mpc.reference import Schedule
from sttw_stack.control.path.circle import DriftCircle
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import GroundTruth, PathState, PhaseState
from sttw_stack.telemetry import Topics


def test_the_circles_touch_at_the_tangent_point_and_opposite_turns_agree_there():
    figure = FigureEight((2.4, 1.9), 1.33, 90.0)
    a, b = figure.centres
    assert b == pytest.approx((2.4, 1.9 + 2 * 1.33))
    t = figure.tangent_point
    assert np.linalg.norm(t - a) == pytest.approx(1.33) and np.linalg.norm(t - b) == pytest.approx(1.33)
    # a point at T turning at w about A and at -w about B has the same velocity (w z x r, z down)
    w = 1.5

    def velocity(centre, yaw_rate):
        r = t - centre
        return yaw_rate * np.array([-r[1], r[0]])

    for direction in (0.0, 37.0, 90.0, 200.0):
        figure = FigureEight((0.0, 0.0), 1.2, direction)
        a, b = figure.centres
        t = figure.tangent_point
        assert velocity(a, w) == pytest.approx(velocity(b, -w))


def test_the_mirrored_schedule_negates_both_targets_before_the_offsets():
    shifted = ShiftedSchedule(Schedule(steer=((0.0, math.radians(-15.0)),), yaw_rate=((0.0, 1.5),)))
    shifted.path_yaw_rad_s = 0.05
    steer, yaw = shifted(np.array([0.0]))
    assert (math.degrees(steer[0]), yaw[0]) == pytest.approx((-15.0, 1.55))
    shifted.sign = -1.0
    steer, yaw = shifted(np.array([0.0]))
    assert (math.degrees(steer[0]), yaw[0]) == pytest.approx((15.0, -1.45))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"laps": 0}, "laps: expected a whole number"),
        ({"laps": 1.5}, "laps: expected a whole number"),
        ({"circle_laps": 0.0}, "circle_laps: expected a positive"),
        ({"transition": "jump"}, "transition: expected one of direct, upright"),
        ({"landing_m": (0.0, math.nan)}, "landing_m"),
        ({"switch_blend_s": -1.0}, "switch_blend_s"),
    ],
)
def test_bad_figure_eight_settings_are_refused_naming_the_setting(kwargs, message):
    with pytest.raises(UserError, match=message):
        FigureEightConfig(**kwargs)


def test_bad_geometry_is_refused():
    with pytest.raises(UserError, match="radius_m"):
        FigureEight((0.0, 0.0), -1.0)
    with pytest.raises(UserError, match="direction_deg"):
        FigureEight((0.0, 0.0), 1.0, math.inf)


def _document(controller: dict, targets: dict) -> dict:
    return {
        "controller": {"name": "figure-eight", **controller},
        "targets": {"centre_m": [2.4, 1.9], **targets},
    }


def test_the_shipped_figure_eight_parses_with_its_keys():
    config = load_config("figure-eight")
    assert config.controller.name == "figure-eight" and config.controller.figure_eight_laps == 3
    assert config.targets.centre_m == (2.4, 1.9) and config.targets.figure_eight_deg == 90.0
    assert parse_config(config.to_document(), "again") == config.replace(source="again")


@pytest.mark.parametrize(
    ("controller", "targets", "message"),
    [
        ({"figure_eight_laps": 0}, {}, "figure_eight_laps: expected a whole number of laps >= 1"),
        ({"figure_eight_circle_laps": -1.0}, {}, "figure_eight_circle_laps: expected a positive"),
        ({"figure_eight_transition": "hop"}, {}, "figure_eight_transition"),
        ({"figure_eight_switch_blend_s": -0.1}, {}, "figure_eight_switch_blend_s: expected a time >= 0 s"),
        ({}, {"figure_eight_deg": "north"}, "figure_eight_deg: expected a finite angle"),
    ],
)
def test_bad_figure_eight_keys_are_one_line_errors(controller, targets, message):
    with pytest.raises(ConfigError, match=message) as info:
        parse_config(_document(controller, targets), "eight.toml")
    assert "\n" not in str(info.value) and str(info.value).startswith("eight.toml: ")


def test_a_figure_eight_needs_its_first_centre_and_its_angle_needs_a_figure_eight():
    with pytest.raises(ConfigError, match="centre_m: .*figure-eight.* needs the first circle"):
        parse_config({"controller": {"name": "figure-eight"}}, "eight.toml")
    with pytest.raises(ConfigError, match="figure_eight_deg: only for"):
        parse_config({"targets": {"centre_m": [0.0, 1.0], "figure_eight_deg": 90.0}}, "circle.toml")


def test_the_summary_fits_each_circle_on_its_own_drift_phases_only():
    # A point runs round A (turning right), a "switch" stretch off both circles, then round B, A, B:
    # every fit is of a lap of one circle's drift; the stretch between them is in neither.
    lap_s = 2 * math.pi / 1.5
    a, b = DriftCircle(0.0, 1.33, 1.33), DriftCircle(0.0, 4.0, 1.33)
    stats = FigureEightPathStatistics((a, b), lap_s, "truth")
    t_ns, step_ns = 0, 20_000_000
    for circle, sign in ((a, 1.0), (b, -1.0), (a, 1.0), (b, -1.0)):
        for phase, laps in (("switch", 0.25), ("drift", 2.0)):
            for k in range(int(laps * lap_s / 0.02)):
                angle = sign * 1.5 * k * 0.02
                if phase == "switch":  # somewhere else entirely
                    x, y = 10.0 + k * 0.02, -5.0
                else:
                    x, y = (
                        circle.centre_x_m + 1.33 * math.sin(angle),
                        circle.centre_y_m - sign * 1.33 * math.cos(angle),
                    )
                stats.write(Topics.PHASE, PhaseState(t_ns, phase, 0.0, 2.0))
                stats.write(
                    Topics.TRUTH,
                    GroundTruth(
                        t_ns,
                        0.0,
                        0.0,
                        0.0,
                        1.5,
                        -17.0,
                        -23.0,
                        x_m=x,
                        y_m=y,
                        heading_rad=math.remainder(angle, 2 * math.pi),
                    ),
                )
                stats.write(
                    "/control/path",
                    PathState(
                        t_ns,
                        circle.centre_x_m,
                        circle.centre_y_m,
                        1.33,
                        circle.centre_x_m,
                        circle.centre_y_m,
                        0.0,
                        0.0,
                        0.0,
                    ),
                )
                t_ns += step_ns
    s = stats.summary()
    assert s["laps"] == 2
    assert [c["visits"] for c in s["circles"]] == [2, 2]
    assert s["centre_error_rms_m"] == pytest.approx(0.0, abs=1e-6)
    assert s["radius_error_rms_m"] == pytest.approx(0.0, abs=1e-6)
    assert s["target"]["centres_m"] == [[0.0, 1.33], [0.0, 4.0]]
    assert all(c["settle_s"] is not None for c in s["circles"])


def test_the_switch_waits_for_the_predicted_landings_real_minimum_not_a_wobble_near_its_maximum():
    # the predicted landing error swings once a lap (about 4 s, 0-5 m) with a centimetre of noise, as
    # through frames; armed on the way up, near the maximum: it must fire just after the minimum only
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 6.0, 0.02)
    error = 2.6 - 2.5 * np.cos(2 * np.pi * (t + 1.5) / 4.2) + rng.normal(0.0, 0.01, len(t))
    watch = MinimumWatch(0.03)
    fired = next(k for k, e in enumerate(error) if watch.passed(float(e)))
    true_min = int(np.argmin(error[: fired + 1]))
    assert error[true_min] < 0.2 and 0 < fired - true_min <= 10  # within 0.2 s after the minimum
    assert watch.low == pytest.approx(error[true_min])
