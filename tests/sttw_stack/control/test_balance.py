"""The rolling bike's balance controller: the linear design, and riding the MuJoCo bike with it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.control.full_run.balance import (
    SPEED_GRID_M_S,
    BalanceController,
    expm,
    rolling_bike_matrices,
    turn_lean,
    zoh,
)
from sttw_stack.core.params import VehicleParams


def test_the_lqr_stabilises_the_linear_rolling_bike_at_every_design_speed():
    params = VehicleParams()
    ctl = BalanceController(params, dt_s=0.02)
    for v, K in zip(SPEED_GRID_M_S, ctl.gains):
        A, B = rolling_bike_matrices(params, float(v))
        assert max(np.linalg.eigvals(A).real) > 0  # the open-loop capsize: the bike falls on its own
        Ad, Bd = zoh(A, B, 0.02)
        assert max(abs(np.linalg.eigvals(Ad - Bd @ K[None, :]))) < 1.0, v


def test_the_numpy_matrix_exponential_matches_scipys():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    A, B = rolling_bike_matrices(VehicleParams(), 2.0)
    block = np.zeros((4, 4))
    block[:3, :3], block[:3, 3:] = A, B
    for scale in (0.02, 1.0):
        assert np.allclose(expm(block * scale), scipy_linalg.expm(block * scale), rtol=1e-12, atol=1e-12)


def test_it_steers_into_the_fall_and_a_right_turn_leans_right():
    ctl = BalanceController(VehicleParams(), dt_s=0.02)
    # leaning right (roll > 0): steer right (steer rate > 0) to bring the contacts back under the COM
    assert ctl.steer_rate(math.radians(2.0), 0.0, 0.0, 2.0) > 0
    roll, steer = turn_lean(VehicleParams(), 2.0, 1.0)
    assert roll == pytest.approx(math.atan(2.0 / 9.81)) and steer > 0
    assert ctl.steer_rate(math.radians(60.0), 0.0, 0.0, 2.0) == ctl.steer_rate_max_rad_s  # clipped


@pytest.mark.parametrize("speed", [1.2, 2.4, 3.4])
def test_the_mujoco_bike_rides_upright_on_its_rolling_rear_tyre(speed):
    from sim_bridge.plant.mujoco_plant import Plant
    from sttw_stack.core.msgs import MotorCommand

    params = VehicleParams()
    r = params.wheel_radius_m
    plant = Plant(params, control_period_s=0.02)
    truth = plant.set_state(
        np.array([0.0, math.radians(2.0), 0.0, 0.0, -speed / r]), np.array([0.0, -speed / r])
    )
    ctl = BalanceController(params, dt_s=0.02)
    steer, roll, slip = [], [], []
    for _ in range(300):  # 6 s
        v = -truth.front_wheel_rad_s * r
        rate = ctl.steer_rate(truth.roll_rad, truth.roll_rate_rad_s, truth.steer_rad, v)
        truth = plant.step(MotorCommand(0, rate, -speed / r))
        steer.append(truth.steer_rad), roll.append(truth.roll_rad), slip.append(truth.rear_slip_angle_rad)
    # the 2 deg start is caught and the last 3 s are straight and upright: no weave (the weights
    # with a steer-rate allowance of 3 rad/s weave at +-5 deg above 2.6 m/s)
    assert max(abs(np.degrees(roll[150:]))) < 0.5
    assert max(abs(np.degrees(steer[150:]))) < 0.5
    # the rear tyre rolls: its friction force is perpendicular to the wheel (delta_r = +-90 deg)
    assert np.all(np.abs(np.abs(np.degrees(slip[150:])) - 90.0) < 2.0)
