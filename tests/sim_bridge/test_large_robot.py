"""The second shipped robot (a larger motorcycle) by configuration alone: the MuJoCo servos, the
virtual bike's ODrives and the robot's axes follow its parameters, and the default scenarios hold
on it as on the paper's robot, directly and through frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.odrive_axis import axes_from_tables
from sim_bridge.plant import Plant
from sim_bridge.scenarios import SCENARIOS, run_scenario
from sim_bridge.virtual_bike import TORQUE_CONSTANT_NM_A, VirtualBikeOptions, odrive_gains
from sttw_stack.actuators import TABLE_ONE_ACTUATORS, derive_actuator_limits
from sttw_stack.config import load_config
from sttw_stack.params import DEFAULT_PARAMS, load_params
from sttw_stack.telemetry import Topics

BIG = load_params("large-motorcycle")
#: The issue's acceptance: yaw rate within 5 % of its target, steer std over the last 5 s below 1 deg.
YAW_TOLERANCE_PCT = 5.0
STEER_STD_MAX_DEG = 1.0


def test_every_actuator_model_uses_the_derived_limits():
    lim = derive_actuator_limits(BIG)
    assert lim.steer_kp_nm_rad > 4 * TABLE_ONE_ACTUATORS.steer_kp_nm_rad  # a fork ~4.3 x as heavy
    # the MuJoCo servos of the direct plant
    plant = Plant(BIG)
    steer = plant.model.actuator("steer")
    assert plant.limits == lim
    assert steer.gainprm[0] == pytest.approx(lim.steer_kp_nm_rad)
    assert steer.forcerange[1] == pytest.approx(lim.steer_torque_max_nm)
    assert plant.model.actuator("rear_drive").forcerange[1] == pytest.approx(lim.rear_torque_max_nm)
    assert Plant(DEFAULT_PARAMS).limits == TABLE_ONE_ACTUATORS
    # the virtual bike's ODrives reproduce the same servos (and the run configuration's bike gets them)
    options = VirtualBikeOptions(params=BIG)
    assert options.limits == lim
    steer_axis = options.axis("steer")
    gains = odrive_gains(lim.steer_kp_nm_rad, lim.steer_kv_nms_rad, steer_axis.gear_ratio, lim.steer_torque_max_nm,
                         lim.steer_rate_max_rad_s, TORQUE_CONSTANT_NM_A)
    assert gains["pos_gain"] == pytest.approx(TABLE_ONE_ACTUATORS.steer_kp_nm_rad / TABLE_ONE_ACTUATORS.steer_kv_nms_rad)
    # the robot's axes clamp where the servos do
    axes = {a.name: a for a in axes_from_tables(None, limits=lim)}
    assert axes["steer"].max_velocity_rad_s == lim.steer_rate_max_rad_s
    assert axes["steer"].max_angle_rad == lim.steer_max_rad
    assert axes["rear"].max_velocity_rad_s == lim.rear_wheel_max_rad_s
    paper = {a.name: a for a in axes_from_tables(None)}
    assert paper["steer"].max_velocity_rad_s == 6.0 and paper["rear"].max_velocity_rad_s == 200.0
    # a [actuators] override reaches them all
    config = load_config("steady-drift").replace(vehicle=BIG, actuators={"steer_rate_max_rad_s": 4.0})
    assert config.actuator_limits.steer_rate_max_rad_s == 4.0
    assert config.actuator_limits.steer_kp_nm_rad == lim.steer_kp_nm_rad


def test_summary_reports_the_steady_state_spread_and_target_error():
    outcome = run_scenario("steady-drift", duration_s=3.0, params=BIG)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    truths = outcome.sink.messages(Topics.TRUTH)
    assert s["steer_std_last5s_deg"] == pytest.approx(math.degrees(np.std([t.steer_rad for t in truths])), rel=1e-9)
    assert set(s["steady_state_std"]) == set(s["steady_state"])
    assert s["target_error"]["yaw_rate_rad_s"] == pytest.approx(1.5)
    assert s["target_error"]["yaw_rate_error_pct"] == pytest.approx(
        (s["steady_state"]["yaw_rate_rad_s"] / 1.5 - 1) * 100, rel=1e-9)


def _assert_holds(s: dict, name: str) -> None:
    assert s["survived"], s["stop_reason"]
    # the full duration, to within one control period (24 ms here: 20 s is not a whole number of them)
    period_s = load_config(name).replace(vehicle=BIG).controller_mpc.dt_s
    assert abs(s["duration_s"] - load_config(name).run.duration_s) <= period_s
    assert abs(s["target_error"]["yaw_rate_error_pct"]) < YAW_TOLERANCE_PCT, s["target_error"]
    assert s["steer_std_last5s_deg"] < STEER_STD_MAX_DEG, s["steady_state_std"]
    # every RTI step solves, on the tiles too: a failed eigenvalue clipping is retried regularised
    assert s["mpc"]["failures"] == 0, s["mpc"]


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_large_motorcycle_holds_every_scenario_directly(name):
    s = run_scenario(name, params=BIG).summary
    _assert_holds(s, name)


@pytest.mark.slow
def test_large_motorcycle_holds_the_transition_through_frames():
    """The real drivers, CAN frames and MAVLink bytes; the ODrive gains derived from the vehicle."""
    s = run_scenario("transition", params=BIG, io="frames").summary
    assert s["io"] == "frames"
    _assert_holds(s, "transition")
    c = s["io_counters"]
    assert c["can_bad_frames"] == 0 and c["mavlink_bad_frames"] == 0


@pytest.mark.slow
def test_large_motorcycle_holds_variable_friction_through_frames():
    """Issue 12's criterion through frames on the tiles: yaw within 5 %, steer std below 1 deg, every
    RTI step solved. Measured (seed 0): 0.65 deg, -0.14 %, 0 failed of 833. Before the MPC's
    input-change term the steer's std was 2.86 deg, from a 20.8 Hz period-2 alternation through
    the drives (docs/mpc.md, "The Nyquist alternation"); before the regularised retry 8 of 833
    steps failed, each moving the steer by 3-5 deg."""
    s = run_scenario("variable-friction", params=BIG, io="frames").summary
    assert s["io"] == "frames"
    _assert_holds(s, "variable-friction")
    c = s["io_counters"]
    assert c["can_bad_frames"] == 0 and c["mavlink_bad_frames"] == 0
