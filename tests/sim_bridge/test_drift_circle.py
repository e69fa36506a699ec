"""The drift circle placed in the world: the shipped drift-circle scenario, in-process, on the truth.

The outer loop (sttw_stack.control.path.circle) moves the default drift's circle from where it begins
(centre at (0.68, 1.15) m) onto the one the file asks for ((0.3, 1.6) m, 0.59 m away). The circle is
measured as a person on the floor would: the circle fitted to the rear contact's last lap.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from sim_bridge.experiments.scenarios import ScenarioError, run_scenario, scenario_config
from sttw_stack.app.cli import main
from sttw_stack.app.commands.run import print_summary
from sttw_stack.app.run import run
from sttw_stack.app.run_plots import plot_run


def _with_io(config, **keys):
    """``config`` with these ``[io]`` keys set."""
    return config.replace(io=replace(config.io, options={**config.io.options, **keys}))


#: The issue's bar on a uniform floor: the centre within 0.10 m RMS after settling; the yaw-rate
#: target (1.5 rad/s) still met within 3 %.
CENTRE_RMS_M = 0.10
YAW_RATE_TOLERANCE = 0.03


@pytest.mark.slow
def test_the_drift_circle_settles_on_the_target_and_keeps_its_yaw_rate(tmp_path, capsys):
    outcome = run_scenario("drift-circle", duration_s=25.0)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    path = s["path"]
    assert path["measured_on"] == "truth" and path["target"]["centre_m"] == [0.3, 1.6]
    assert path["settle_s"] is not None and path["settle_s"] < 15.0
    assert path["centre_error_rms_m"] < CENTRE_RMS_M
    assert path["final_centre_error_m"] < CENTRE_RMS_M
    assert path["laps"] > 5
    assert s["steady_state"]["yaw_rate_rad_s"] == pytest.approx(1.5, rel=YAW_RATE_TOLERANCE)
    # what a person reads and sees: the summary's path line, the figure with the circle from above
    print_summary(s)
    assert "drift circle: centre within" in capsys.readouterr().out
    plot_run(outcome, tmp_path / "circle.png")
    assert (tmp_path / "circle.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_without_the_outer_loop_the_drift_stays_where_it_began():
    # the same start with the loop's gain at 0: the circle stays about 0.59 m from the target
    config = scenario_config("drift-circle", duration_s=12.0)
    config = config.replace(controller=replace(config.controller, path_gain_1_s=0.0))
    s = run(config, confirm_arm=lambda: True).summary
    assert s["survived"], s["stop_reason"]
    assert s["path"]["settle_s"] is None and s["path"]["final_centre_error_m"] > 0.4


def test_a_radius_is_turned_into_the_yaw_rate_of_that_drift():
    config = scenario_config("drift-circle", radius_m=1.5)
    assert config.targets.radius_m == 1.5 and config.targets.centre_m == (0.3, 1.6)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--centre", "1", "nan"], "--centre"),
        (["--radius", "-1"], "--radius: expected a positive number of metres"),
    ],
)
def test_bad_circle_flags_are_one_line_errors(flags, message, capsys):
    assert main(["sim", "--scenario", "drift-circle", "--duration", "1", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_a_radius_without_a_centre_is_refused():
    with pytest.raises(ScenarioError, match="--radius: needs --centre X Y"):
        scenario_config("steady-drift", radius_m=1.5)


#: ... and 0.20 m on the paper's tiles (0.25-0.35).
TILES_CENTRE_RMS_M = 0.20


@pytest.mark.slow
def test_on_the_papers_tiles_the_circle_stays_within_0_2_m():
    # seed 1: the seed the proportional law alone left 0.27 m off (docs/drift_circle.md, "Measured")
    config = scenario_config("drift-circle", seed=1)
    config = _with_io(config, floor="tiles")
    s = run(config, confirm_arm=lambda: True).summary
    assert s["survived"], s["stop_reason"]
    assert s["path"]["centre_error_rms_m"] < TILES_CENTRE_RMS_M
    assert s["path"]["final_centre_error_m"] < TILES_CENTRE_RMS_M


@pytest.mark.slow
def test_without_a_pose_the_drift_stays_a_state_space_drift_and_the_summary_says_so():
    # through frames with the EKF: no position source yet, so the loop has no pose
    s = run_scenario("drift-circle", duration_s=5.0, io="frames", estimator="ekf").summary
    assert s["survived"], s["stop_reason"]
    assert s["path"]["placed"] is False and s["path"]["position_source"] == "none"
    assert "state-space drift" in s["path"]["mode"]


@pytest.mark.slow
@pytest.mark.parametrize("source", ["mocap", "gnss"])
def test_with_the_ekf_and_an_emulated_position_source_the_circle_is_placed(source):
    # the pose filter beside the EKF, on the in-process simulator's emulated fixes
    s = run_scenario("drift-circle", duration_s=20.0, estimator="ekf", position=source).summary
    assert s["survived"], s["stop_reason"]
    path = s["path"]
    assert path["placed"] and path["position_source"] == source and path["measured_on"] == "truth"
    assert path["centre_error_rms_m"] < CENTRE_RMS_M and path["final_centre_error_m"] < CENTRE_RMS_M
    pose = s["estimator_health"]["pose"]
    assert pose["source"] == source and pose["accepted"] > 0 and pose["rejected"] <= 0.01 * pose["accepted"]


@pytest.mark.slow
@pytest.mark.parametrize("source", ["mocap", "gnss"])
def test_through_the_virtual_bikes_frames_the_circle_is_placed_on_mavlink_fixes(source):
    # the path: frames, the EKF, the position source's MAVLink frames decoded by the drivers
    s = run_scenario("drift-circle", duration_s=20.0, io="frames", estimator="ekf", position=source).summary
    assert s["survived"], s["stop_reason"]
    path = s["path"]
    assert path["placed"] and path["position_source"] == source
    assert path["centre_error_rms_m"] < CENTRE_RMS_M and path["final_centre_error_m"] < CENTRE_RMS_M
    assert s["estimator_health"]["pose"]["accepted"] > 100


@pytest.mark.slow
def test_through_frames_motion_capture_may_arrive_as_odometry():
    # [io] mocap_message: the bike's flight controller sends ODOMETRY (MAV_FRAME_LOCAL_NED, the pose
    # covariance from the source's noise) and the robot side decodes that message, and only it
    config = scenario_config("drift-circle", duration_s=10.0, io="frames", estimator="ekf", position="mocap")
    config = _with_io(config, mocap_message="odometry")
    s = run(config, confirm_arm=lambda: True).summary
    assert s["survived"], s["stop_reason"]
    assert s["path"]["placed"] and s["path"]["position_source"] == "mocap"
    assert s["path"]["final_centre_error_m"] < CENTRE_RMS_M
    assert s["estimator_health"]["pose"]["accepted"] > 400
    assert s["io_counters"]["mavlink_bad_frames"] == 0


@pytest.mark.slow
@pytest.mark.parametrize(
    ("source", "faults", "back"),
    [
        ("mocap", {"position_silent_at_s": 9.0, "position_silent_s": 2.0}, True),
        ("gnss", {"gnss_fix_type_at_s": 9.0, "gnss_fix_type": 3}, False),
    ],
)
def test_a_position_source_that_fails_loses_the_pose_and_the_drift_goes_on(source, faults, back):
    # [io.faults]: motion capture silent for 2 s, GNSS down from RTK to a plain 3D fix. The pose is
    # dropped 1 s after the last accepted fix (a /health record), the loop holds its offset, the drift
    # goes on; motion capture's pose comes back when its fixes do.
    config = scenario_config("drift-circle", duration_s=14.0, io="frames", estimator="ekf", position=source)
    config = _with_io(config, faults=faults)
    outcome = run(config, confirm_arm=lambda: True)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    assert s["estimator_health"]["pose"]["lost"] == 1
    assert any(f"position source {source}" in e for e in s["sim_events"])
    pose_health = [m for m in outcome.sink.messages("/health") if m.source == "estimator/pose"]
    assert [m.ok for m in pose_health] == ([True, False, True] if back else [True, False])


@pytest.mark.slow
def test_on_the_tiles_through_frames_the_lap_over_the_low_tile_holds():
    # seed 0: every lap the rear tyre steps from a mu 0.34 tile onto a 0.25 one at the same place and
    # the yaw rate leaps 40 %; with the MPC's default input-change weight its commands alternated there
    # and the drift was lost at 29.2 s; the shipped file's s_diag = [1, 0.5] rides it through
    # (docs/drift_circle.md, "Through the virtual bike's MAVLink")
    config = scenario_config("drift-circle", duration_s=32.0, io="frames", estimator="ekf", position="mocap")
    config = _with_io(config, floor="tiles")
    s = run(config, confirm_arm=lambda: True).summary
    assert s["survived"], s["stop_reason"]
    assert s["path"]["centre_error_rms_m"] < TILES_CENTRE_RMS_M
