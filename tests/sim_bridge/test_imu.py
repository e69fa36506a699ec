"""Ideal IMU and attitude samples: FRD frame and signs, the state they belong to, drift physics."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sim_bridge import Plant, SimOptions, TileFloor
from sim_bridge.plant.frames import local_to_frd, paper_attitude, rot_x, rot_y, world_to_body_xy
from sttw_stack.core.msgs import GroundTruth, ImuSample, MotorCommand
from sttw_stack.equilibrium import ndesa

G = 9.81
#: Counter-steered drifts, turning right (leaning right) and left.
RIGHT = ndesa(math.radians(-15), 1.5)
LEFT = ndesa(math.radians(15), -1.5)


def _gyro(s: ImuSample) -> np.ndarray:
    return np.array([s.gyro_x_rad_s, s.gyro_y_rad_s, s.gyro_z_rad_s])


def _accel(s: ImuSample) -> np.ndarray:
    return np.array([s.accel_x_m_s2, s.accel_y_m_s2, s.accel_z_m_s2])


@pytest.fixture(scope="module")
def plant() -> Plant:
    return Plant()


def test_at_rest_the_specific_force_points_up(plant: Plant) -> None:
    """Upright at rest on the floor: specific force (0, 0, -g) in FRD (z down), no rotation."""
    plant.reset()
    sample = plant.imu_sample(device_id=3)
    assert sample.accel_z_m_s2 == pytest.approx(-G, rel=0.01)
    assert math.hypot(sample.accel_x_m_s2, sample.accel_y_m_s2) < 0.01 * G
    np.testing.assert_allclose(_gyro(sample), 0.0, atol=1e-9)
    assert (sample.t_ns, sample.sample_time_ns, sample.device_id) == (0, 0, 3)
    plant.step(MotorCommand(0, 0.0, 0.0))  # 10 ms later it still stands (an upright bike falls slowly)
    later = plant.imu_sample()
    assert later.t_ns == later.sample_time_ns == plant.t_ns == plant.control_period_ns
    assert later.accel_z_m_s2 == pytest.approx(-G, rel=0.01)


@pytest.mark.parametrize("rear_friction", ["coulomb", "contact"])
def test_a_sample_is_the_current_state_as_the_next_physics_step_computes_it(rear_friction: str) -> None:
    """Bit for bit: imu_sample() now == MuJoCo's own sensordata of the next physics step.

    mj_step2 computes the acceleration-stage sensors at the state the step starts from,
    so after one more physics step sensordata describes exactly the state sampled before
    it, under the command in effect (the rear velocity servo's torque depends on it).
    """
    plant = Plant(floor=TileFloor(extent_m=6.0, seed=2), options=SimOptions(rear_friction=rear_friction))
    plant.reset_to_equilibrium(RIGHT)
    index, sensors = plant.index, plant.data.sensordata
    for k in range(12):
        before = plant.imu_sample()
        plant.apply_command(MotorCommand(k, 0.4 * (-1) ** k, RIGHT.rear_wheel_rad_s + 3.0 * (-1) ** k))
        sample = plant.imu_sample()
        assert sample.accel_x_m_s2 != before.accel_x_m_s2  # a new rear command changes the drive torque
        plant.step_physics(1)
        assert tuple(_gyro(sample)) == tuple(local_to_frd(sensors[index.gyro_adr : index.gyro_adr + 3]))
        assert tuple(_accel(sample)) == tuple(local_to_frd(sensors[index.accel_adr : index.accel_adr + 3]))


def _rollout(rear_friction: str, sample_every_step: bool) -> list[GroundTruth]:
    plant = Plant(
        floor=TileFloor(extent_m=6.0, seed=4),
        control_period_s=0.02,
        options=SimOptions(rear_friction=rear_friction),
    )
    plant.reset_to_equilibrium(RIGHT)
    out = []
    for k in range(25):  # 0.5 s at ~2 m/s: the rear contact crosses several 0.5 m tiles
        plant.apply_command(MotorCommand(k, 0.3 * math.sin(0.3 * k), RIGHT.rear_wheel_rad_s))
        for _ in range(plant.substeps):
            if sample_every_step:
                plant.imu_sample()
                plant.attitude_sample()
            plant.step_physics(1)
        out.append(plant.truth())
    return out


@pytest.mark.parametrize("rear_friction", ["coulomb", "contact"])
def test_sampling_does_not_change_the_trajectory(rear_friction: str) -> None:
    """The scratch evaluation leaves the plant's data (and the contact model's pair mu) alone."""
    assert _rollout(rear_friction, True) == _rollout(rear_friction, False)


@pytest.mark.parametrize("eq", [RIGHT, LEFT], ids=["right", "left"])
def test_drift_gyro_is_the_yaw_rate_split_by_the_roll(plant: Plant, eq) -> None:
    """Placed in a drift the robot rotates about the vertical at psidot (phidot = thetadot = 0).

    A frame rolled by phi and pitched by theta (paper signs: R = Rz(psi) Rx(phi) Ry(theta))
    sees w_frd = Ry(theta)^T Rx(phi)^T (0, 0, psidot)
               = (-sin(theta) cos(phi) psidot, sin(phi) psidot, cos(theta) cos(phi) psidot):
    leaning into a right turn, the FRD y axis tilts down and picks up psidot sin(phi).
    Exact up to the placement's rate residual (1e-9 rad/s, test_plant).
    """
    truth = plant.reset_to_equilibrium(eq)
    phi, theta, psidot = truth.roll_rad, truth.pitch_rad, truth.yaw_rate_rad_s
    expected = psidot * np.array(
        [-math.sin(theta) * math.cos(phi), math.sin(phi), math.cos(theta) * math.cos(phi)]
    )
    gyro = _gyro(plant.imu_sample())
    np.testing.assert_allclose(gyro, expected, atol=1e-9, rtol=0)
    # Signs: y and z have the yaw rate's sign times that of the roll (right drift: both +).
    assert np.sign(gyro[1]) == np.sign(psidot * phi) and np.sign(gyro[2]) == np.sign(psidot)


def test_gyro_in_free_motion_follows_the_euler_rates(plant: Plant) -> None:
    """Off the equilibrium (rolling, pitching), against the truth's rates and a differenced pitch rate.

    w_frd = (cos(theta) phidot - sin(theta) cos(phi) psidot, sin(phi) psidot + thetadot,
             sin(theta) phidot + cos(theta) cos(phi) psidot); thetadot by central differences
    over +-1 physics step: its error (measured <= 1e-4 rad/s) sets the tolerance, which the
    pitch terms exceed (dropping them: 5e-3).
    """
    plant.reset_to_equilibrium(RIGHT)
    for k in range(5):
        plant.step(MotorCommand(k, -0.5, RIGHT.rear_wheel_rad_s))
    dt = plant.timestep_ns * 1e-9
    previous = plant.truth()
    plant.step_physics(1)
    for _ in range(20):
        now, gyro = plant.truth(), _gyro(plant.imu_sample())
        plant.step_physics(1)
        after = plant.truth()
        thetadot = (after.pitch_rad - previous.pitch_rad) / (2 * dt)
        phi, theta = now.roll_rad, now.pitch_rad
        phidot, psidot = now.roll_rate_rad_s, now.yaw_rate_rad_s
        expected = [
            math.cos(theta) * phidot - math.sin(theta) * math.cos(phi) * psidot,
            math.sin(phi) * psidot + thetadot,
            math.sin(theta) * phidot + math.cos(theta) * math.cos(phi) * psidot,
        ]
        np.testing.assert_allclose(
            gyro, expected, atol=3e-4, rtol=0
        )  # measured <= 1e-4; without the pitch terms 5e-3
        previous = now


def _site_acceleration(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """(world acceleration of the imu site, frame rotation) now, from the next physics step's qacc.

    Rigid-body kinematics: a_P = a_O + alpha x r + w x (w x r), with the free joint's qacc
    (linear: the frame origin's world acceleration; angular: local axes) and r = P - O.
    Steps the plant by one physics step.
    """
    d, index = plant.data, plant.index
    root = index.vadr["root"]
    rot = d.xmat[index.frame].reshape(3, 3).copy()
    r = d.site_xpos[index.imu_site] - d.xpos[index.frame]
    omega = rot @ d.qvel[root + 3 : root + 6]
    plant.step_physics(1)  # its mj_step2 computes qacc at the state it starts from, the sampled one
    alpha = rot @ d.qacc[root + 3 : root + 6]
    return d.qacc[root : root + 3] + np.cross(alpha, r) + np.cross(omega, np.cross(omega, r)), rot


def test_specific_force_is_the_site_acceleration_minus_gravity() -> None:
    """In a general sliding, rolling state: accel = R^T (a_P - g) of the IMU point, in FRD."""
    plant = Plant()
    plant.set_state(np.array([0.12, -0.3, 0.4, -0.7, -20.0]), np.array([0.5, -31.0]), heading_rad=2.0)
    gravity = plant.model.opt.gravity.copy()
    for k in range(10):
        sample = plant.imu_sample()
        a_site, rot = _site_acceleration(plant)
        expected = local_to_frd(rot.T @ (a_site - gravity))
        np.testing.assert_allclose(_accel(sample), expected, atol=1e-9 * G, rtol=0)
        assert np.linalg.norm(a_site) > 0.5  # a moving state, not a trivial one
        plant.step_physics(3)


@pytest.mark.parametrize("eq", [RIGHT, LEFT], ids=["right", "left"])
def test_drift_specific_force_is_gravity_plus_the_centripetal_term(plant: Plant, eq) -> None:
    """Placed in a drift, rotated back into the yawed (non-rolled) frame: f = (a_c, -g) with a_c = psidot z x
    v_P.

    v_P, the IMU point's velocity, comes from the truth: the rear contact's (v_rx, v_ry) plus
    psidot z x (P - contact) (a rigid rotation about the vertical). MuJoCo's robot is not in
    equilibrium at the model's NDESA state (the model omits the front wheel's gyroscopic
    moment and the trail; see test_plant/fidelity), so the IMU point also accelerates by
    ~0.7 m/s^2 beyond a_c: the tolerance is 1 m/s^2, against |a_c| ~ 2.7 m/s^2 and a roll
    sign error's 2 g sin(phi) ~ 6 m/s^2.
    """
    truth = plant.reset_to_equilibrium(eq)
    d, index = plant.data, plant.index
    heading, psidot = truth.heading_rad, truth.yaw_rate_rad_s
    rear_contact = np.array([truth.x_m, -truth.y_m, 0.0])  # MuJoCo world
    dx, dy = world_to_body_xy(d.site_xpos[index.imu_site] - rear_contact, -heading)
    vx, vy = truth.rear_contact_vx_m_s - psidot * dy, truth.rear_contact_vy_m_s + psidot * dx
    centripetal = psidot * np.array([-vy, vx])  # (0, 0, psidot) x (vx, vy, 0), paper body axes
    # FRD -> yawed frame: R_p = Rz(psi) Rx(phi) Ry(theta) maps FRD to the world.
    f = rot_x(truth.roll_rad) @ rot_y(truth.pitch_rad) @ _accel(plant.imu_sample())
    np.testing.assert_allclose(f, [*centripetal, -G], atol=1.0, rtol=0)
    assert np.linalg.norm(centripetal) == pytest.approx(math.hypot(vx, vy) * abs(psidot))
    assert np.linalg.norm(centripetal) > 2.5
    # Lateral + vertical magnitude (roll-invariant, the FRD y-z plane): sqrt(a_lat^2 + g^2),
    # within the transient's y-z part (~0.5 m/s^2).
    sample = plant.imu_sample()
    assert math.hypot(sample.accel_y_m_s2, sample.accel_z_m_s2) == pytest.approx(
        math.hypot(centripetal[1], G), abs=0.6
    )


def test_attitude_sample_is_the_truths_attitude_with_body_rates() -> None:
    plant = Plant()
    plant.reset_to_equilibrium(RIGHT)
    for k in range(4):
        truth = plant.step(MotorCommand(k, 0.5, RIGHT.rear_wheel_rad_s))
    att, imu = plant.attitude_sample(device_id=2), plant.imu_sample()
    assert (att.roll_rad, att.pitch_rad, att.yaw_rad) == (truth.roll_rad, truth.pitch_rad, truth.heading_rad)
    assert (att.t_ns, att.sample_time_ns, att.device_id) == (truth.t_ns, truth.t_ns, 2)
    # Body rates = the gyro (MuJoCo's sensor from cvel vs the free joint's qvel: rounding only).
    np.testing.assert_allclose(
        [att.roll_rate_rad_s, att.pitch_rate_rad_s, att.yaw_rate_rad_s], _gyro(imu), atol=1e-12
    )
    assert att.yaw_rate_rad_s != pytest.approx(truth.yaw_rate_rad_s, rel=0.02)  # cos(phi) psidot, not psidot
    # The MJCF's framequat sensor of the same state (after the next step's mj_step1) agrees.
    plant.step_physics(1)
    quat = plant.data.sensordata[plant.index.quat_adr : plant.index.quat_adr + 4]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    assert paper_attitude(rot.reshape(3, 3)) == pytest.approx(
        (att.roll_rad, att.pitch_rad, att.yaw_rad), abs=1e-12
    )
