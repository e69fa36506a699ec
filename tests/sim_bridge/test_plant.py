"""The plant: reset/readback in the paper's convention, steady drift placement, determinism."""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest

from sim_bridge import Plant, SimOptions, TileFloor
from sim_bridge.plant.measure import tire_contact_point
from sttw_stack.core.msgs import GroundTruth, MotorCommand
from sttw_stack.core.params import VehicleParams


@dataclass(frozen=True)
class FakeEquilibrium:
    """Duck-typed stand-in for sttw_stack.equilibrium's Equilibrium."""

    steer_rad: float
    roll_rad: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float
    rear_slip_angle_rad: float = 0.0
    converged: bool = True


# Counter-steered right-hand drift: psidot > 0 (turning right), delta < 0, leaning right.
RIGHT_DRIFT = FakeEquilibrium(-math.radians(15), 0.45, 1.2, -28.0, -45.0)
LEFT_DRIFT = FakeEquilibrium(math.radians(10), -0.35, -0.9, -25.0, -38.0)


@pytest.fixture(scope="module")
def plant() -> Plant:
    return Plant()


@pytest.mark.parametrize("eq", [RIGHT_DRIFT, LEFT_DRIFT], ids=["right", "left"])
def test_reset_to_equilibrium_reads_back(plant: Plant, eq: FakeEquilibrium) -> None:
    truth = plant.reset_to_equilibrium(eq)
    expected = [eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s]
    np.testing.assert_allclose(truth.state, expected, atol=1e-6, rtol=0)
    assert truth.rear_wheel_rad_s == pytest.approx(eq.rear_wheel_rad_s, abs=1e-6)
    assert truth.steer_rate_rad_s == pytest.approx(0.0, abs=1e-9)
    assert truth.t_ns == 0
    assert (truth.x_m, truth.y_m, truth.heading_rad) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


@pytest.mark.parametrize("eq", [RIGHT_DRIFT, LEFT_DRIFT], ids=["right", "left"])
def test_equilibrium_placement_is_a_rigid_vertical_rotation(plant: Plant, eq: FakeEquilibrium) -> None:
    truth = plant.reset_to_equilibrium(eq)
    d = plant.data
    # Both tyres in contact, barely touching (no landing impulse from a deep overlap).
    assert d.ncon == 2
    assert all(-1e-5 < d.contact[i].dist < 0 for i in range(d.ncon))
    # No vertical motion, no roll or pitch rate: a rigid rotation about the vertical.
    assert abs(d.qvel[2]) < 1e-9
    omega_world = d.xmat[1].reshape(3, 3) @ d.qvel[3:6]
    np.testing.assert_allclose(omega_world, [0.0, 0.0, -eq.yaw_rate_rad_s], atol=1e-9)
    assert truth.front_slip_m_s < 1e-9
    # The rear contact velocity is close to the paper's pure-rolling front constraint.
    p = VehicleParams()
    delta_f = math.atan(math.tan(eq.steer_rad) * math.cos(p.caster_rad) / math.cos(eq.roll_rad))
    vrx = -eq.front_wheel_rad_s * p.wheel_radius_m * math.cos(delta_f)
    vry = -eq.yaw_rate_rad_s * p.wheelbase_m - eq.front_wheel_rad_s * p.wheel_radius_m * math.sin(delta_f)
    assert truth.rear_contact_vx_m_s == pytest.approx(vrx, rel=0.05)
    assert truth.rear_contact_vy_m_s == pytest.approx(vry, abs=0.05 * math.hypot(vrx, vry))
    # Slip angle: direction opposing [v_rx + omega_r r, v_ry]; the thin ellipsoid tyre's
    # rolling radius at a lean is r (1 - O((w/r)^2 tan^2 phi)), hence a few mrad.
    slip = (truth.rear_contact_vx_m_s + eq.rear_wheel_rad_s * p.wheel_radius_m, truth.rear_contact_vy_m_s)
    assert truth.rear_slip_angle_rad == pytest.approx(math.atan2(-slip[1], -slip[0]), abs=5e-3)
    # Normal forces carry the weight (within the centripetal/gyroscopic load shifts).
    total = truth.rear_normal_n + truth.front_normal_n
    assert 0.5 * p.mass_kg * p.gravity_m_s2 < total < 3.0 * p.mass_kg * p.gravity_m_s2


def test_set_state_general_reads_back(plant: Plant) -> None:
    x = np.array([0.12, -0.3, 0.4, -0.7, -20.0])
    u = np.array([0.5, -31.0])
    truth = plant.set_state(x, u, position_m=(1.5, -2.0), heading_rad=2.0)
    np.testing.assert_allclose(truth.state, x, atol=1e-6, rtol=0)
    assert truth.rear_wheel_rad_s == pytest.approx(u[1], abs=1e-6)
    assert truth.steer_rate_rad_s == pytest.approx(u[0], abs=1e-6)
    assert (truth.x_m, truth.y_m, truth.heading_rad) == pytest.approx((1.5, -2.0, 2.0), abs=1e-9)
    assert truth.front_slip_m_s < 1e-9


def test_signs_straight_rolling_forward() -> None:
    """Rolling forward along +X: wheel speeds negative, x increases, no yaw."""
    plant = Plant()
    plant.set_state(np.array([0.0, 0.0, 0.0, 0.0, -20.0]), np.array([0.0, -20.0]))
    for k in range(20):
        truth = plant.step(MotorCommand(k, 0.0, -20.0))
    assert truth.x_m == pytest.approx(0.2 * 2.0, rel=0.05)  # 2 m/s for 0.2 s
    assert truth.front_wheel_rad_s < 0 and truth.rear_wheel_rad_s < 0
    assert abs(truth.yaw_rate_rad_s) < 0.05 and abs(truth.y_m) < 0.01
    assert truth.t_ns == 20 * plant.control_period_ns


def test_steer_rate_is_integrated_and_clipped() -> None:
    plant = Plant()
    plant.set_state(np.array([0.0, 0.0, 0.0, 0.0, -20.0]), np.array([0.0, -20.0]))
    for k in range(10):
        truth = plant.step(MotorCommand(k, 1.0, -20.0))
    # 0.1 s at 1 rad/s: setpoint 0.1 rad, positive steer turns right -> yaw rate > 0.
    assert truth.steer_setpoint_rad == pytest.approx(0.1, rel=1e-6)
    assert truth.steer_rad > 0.05
    applied = plant.apply_command(MotorCommand(0, 1e3, -1e4))
    assert applied.steer_rate_rad_s == plant.limits.steer_rate_max_rad_s
    assert applied.rear_wheel_rad_s == -plant.limits.rear_wheel_max_rad_s


def test_refuses_unconverged_equilibrium(plant: Plant) -> None:
    with pytest.raises(ValueError):
        plant.reset_to_equilibrium(FakeEquilibrium(0.1, 0.1, -0.5, -20.0, -30.0, converged=False))


def _rollout(seed: int) -> list[GroundTruth]:
    plant = Plant(floor=TileFloor(extent_m=6.0, seed=seed), seed=seed)
    plant.reset_to_equilibrium(RIGHT_DRIFT)
    out = []
    for k in range(30):
        out.append(plant.step(MotorCommand(k, 0.3 * math.sin(0.2 * k), -45.0 + k * 0.1)))
    return out


def test_deterministic_bit_for_bit() -> None:
    a, b = _rollout(4), _rollout(4)
    assert a == b  # dataclass equality compares every float exactly
    assert _rollout(5) != a


def test_coulomb_force_opposes_the_slip_and_enters_as_jacobian_transpose(plant: Plant) -> None:
    truth = plant.reset_to_equilibrium(RIGHT_DRIFT)
    m, d = plant.model, plant.data
    # Paper body axes: the force points along the slip angle (opposing the material slip).
    assert math.atan2(truth.rear_friction_y_n, truth.rear_friction_x_n) == pytest.approx(
        truth.rear_slip_angle_rad, abs=1e-9
    )
    assert math.hypot(truth.rear_friction_x_n, truth.rear_friction_y_n) == pytest.approx(
        0.3 * truth.rear_normal_n, rel=1e-5
    )
    # The closed-form generalized force equals MuJoCo's own J(p)^T f at the contact point.
    expected = np.zeros(m.nv)
    point = tire_contact_point(m, d, plant.index.rear_geom)
    mujoco.mj_applyFT(
        m, d, np.array([*plant.tyre.force_xy, 0.0]), np.zeros(3), point, plant.index.rear_body, expected
    )
    np.testing.assert_allclose(d.qfrc_applied, expected, atol=1e-12)


@pytest.mark.parametrize("steer_deg, yaw_rate", [(15.0, 1.0), (5.0, -0.6)])
def test_equilibrium_normal_forces_carry_the_weight(plant: Plant, steer_deg: float, yaw_rate: float) -> None:
    """Coulomb rear tyre: at an NDESA equilibrium N_f + N_r = m g within 2 % (contact model: +6..24 %; the
    rest is the COM's vertical acceleration under the free servos)."""
    from sttw_stack.equilibrium import ndesa

    truth = plant.reset_to_equilibrium(ndesa(-math.copysign(math.radians(steer_deg), yaw_rate), yaw_rate))
    p = VehicleParams()
    assert truth.rear_normal_n + truth.front_normal_n == pytest.approx(p.mass_kg * p.gravity_m_s2, rel=0.02)
    assert plant.data.sensordata[plant.index.touch_adr] == pytest.approx(truth.rear_normal_n, rel=1e-9)


def test_plants_in_one_process_are_independent() -> None:
    """No process-global hook: interleaved plants step exactly as they do alone."""
    alone = _rollout(4)
    a = Plant(floor=TileFloor(extent_m=6.0, seed=4), seed=4)
    b = Plant(options=SimOptions(rear_friction="contact"))
    a.reset_to_equilibrium(RIGHT_DRIFT)
    b.reset_to_equilibrium(LEFT_DRIFT)
    mixed = []
    for k in range(30):
        mixed.append(a.step(MotorCommand(k, 0.3 * math.sin(0.2 * k), -45.0 + k * 0.1)))
        b.step(MotorCommand(k, 0.0, -38.0))
    assert mixed == alone


def test_no_warnings_in_a_drift_rollout() -> None:
    plant = Plant(floor=TileFloor(extent_m=6.0))
    plant.reset_to_equilibrium(RIGHT_DRIFT)
    for k in range(100):
        truth = plant.step(MotorCommand(k, 0.0, RIGHT_DRIFT.rear_wheel_rad_s))
    assert np.all(plant.data.warning.number == 0)
    assert np.all(np.isfinite(truth.state))


def test_without_front_gyroscope_mujoco_matches_the_model() -> None:
    """The paper's roll/yaw equations omit the front wheel's gyroscopic moment (and trail).

    With I_f and the trail ~0 on both sides, MuJoCo's mean accelerations over 30 ms after
    placement at an NDESA equilibrium agree with the model's along the same trajectory to
    better than 1.5 rad/s^2 (measured: 0.3, 0.9, 0.4), where the full robot differs by
    7, 6, 3 rad/s^2. Guards the Coulomb rear tyre and the placement.
    """
    from sim_bridge.experiments.fidelity import probe
    from sttw_stack.equilibrium import ndesa
    from sttw_stack.model import DriftModel

    p = VehicleParams(front_wheel_inertia_kg_m2=2e-4, trail_m=1e-4)
    eq = ndesa(-math.radians(15), 1.0, p)
    plant = Plant(p)
    plant.reset_to_equilibrium(eq)
    result = probe(plant, DriftModel(p), np.array([0.0, eq.rear_wheel_rad_s]), 0.03)
    gap = np.subtract(result.mujoco_window, result.model_window)
    assert np.all(np.abs(gap) < 1.5), gap


def test_step_is_apply_command_plus_step_physics_bit_for_bit() -> None:
    """The public finer stepping (e.g. an emulated 500 Hz IMU inside a period) is step()'s own."""
    whole = Plant(floor=TileFloor(extent_m=6.0, seed=4), control_period_s=0.02)
    split = Plant(floor=TileFloor(extent_m=6.0, seed=4), control_period_s=0.02)
    whole.reset_to_equilibrium(RIGHT_DRIFT)
    split.reset_to_equilibrium(RIGHT_DRIFT)
    for k in range(10):
        command = MotorCommand(k, 0.3 * math.sin(0.2 * k), -45.0 + k * 0.1)
        expected = whole.step(command)
        assert split.apply_command(command) == whole.last_command
        for _ in range(split.substeps // 2):  # 2 ms ticks
            split.step_physics(2)
        assert split.truth() == expected
    assert split.t_ns == 10 * split.control_period_ns


def test_step_physics_keeps_time() -> None:
    plant = Plant()
    plant.step_physics(3)
    assert plant.t_ns == 3 * plant.timestep_ns == plant.truth().t_ns
    plant.step_physics(0)
    assert plant.t_ns == 3 * plant.timestep_ns
    with pytest.raises(ValueError):
        plant.step_physics(-1)
