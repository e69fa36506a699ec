"""Placing the robot at the paper's state x and input u, both tyres on the floor.

:func:`place` writes ``qpos``, ``qvel`` and the steering servo's setpoint of an MjData
(after ``mj_resetData``); the plant then applies the command, resets the rear tyre and
makes the rear normal force consistent (:meth:`sim_bridge.plant.mujoco_plant.Plant.set_state`).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim_bridge.plant.frames import paper_to_mujoco_world, rot_x, rot_y, rot_z
from sim_bridge.plant.indices import RobotIndex
from sim_bridge.plant.measure import tire_contact_point

#: Newton iterations allowed for the pose (converges in ~5) and its residual goal (m).
_POSE_ITERATIONS = 30
_POSE_TOL_M = 1e-13
#: Finite-difference step of the pose's Jacobian (m, rad).
_POSE_FD_STEP = 1e-7


def mat_to_quat(rot: np.ndarray) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of the 3x3 rotation ``rot``."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(9))
    return quat


def point_jacobian(model: mujoco.MjModel, data: mujoco.MjData, body: int, point: np.ndarray) -> np.ndarray:
    """3 x nv translational Jacobian of the material point of ``body`` at world ``point`` (current
    kinematics)."""
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, jacp, None, point, body)
    return jacp


def place(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    index: RobotIndex,
    x: np.ndarray,
    u: np.ndarray,
    position_m: tuple[float, float],
    heading_rad: float,
    sink_m: float,
    wheel_radius_m: float,
) -> None:
    """Reset ``data`` and set the paper's state ``x`` and input ``u`` with both tyres on the floor.

    Positions: roll phi about the heading axis, steer delta; the pitch and height are
    solved (Newton) so that both tyres' lowest points sit ``sink_m`` below the floor;
    then the robot is shifted so the rear contact is at ``position_m`` (paper world X, Y)
    with paper heading ``heading_rad``.

    Velocities: the frame's angular velocity is psidot about the vertical plus phidot
    about the heading axis plus a pitch rate; the steer joint turns at deltadot and the
    wheels spin at omega_f, omega_r. The frame's linear velocity and pitch rate are
    solved (one 4x4 linear system on MuJoCo's Jacobians) so that the front tyre's
    material at its contact is at rest (pure rolling, no lateral slip, no vertical
    velocity) and the rear contact has no vertical velocity.

    The steering servo's setpoint is delta. Leaves the kinematics (``mj_kinematics``,
    ``mj_comPos``) at the placed pose; velocities are not propagated (``cvel`` is stale).

    Raises:
        RuntimeError: if the pose does not converge (never observed).
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    delta, phi, phidot, psidot_p, omega_f = (float(v) for v in x)
    deltadot, omega_r = float(u[0]), float(u[1])
    m, d = model, data
    mujoco.mj_resetData(m, d)
    q, v = index.qadr, index.vadr
    yaw = -heading_rad  # MuJoCo sign
    d.qpos[q["steer"]] = delta

    # --- pose: solve (height z, pitch theta) for both tyres on the floor.
    def residual(z: float, theta: float) -> np.ndarray:
        rot = rot_z(yaw) @ rot_x(phi) @ rot_y(theta)
        d.qpos[q["root"] : q["root"] + 3] = (0.0, 0.0, z)
        d.qpos[q["root"] + 3 : q["root"] + 7] = mat_to_quat(rot)
        mujoco.mj_kinematics(m, d)
        low_r = tire_contact_point(m, d, index.rear_geom)[2]
        low_f = tire_contact_point(m, d, index.front_geom)[2]
        return np.array([low_r, low_f]) + sink_m

    z, theta = wheel_radius_m * math.cos(phi), 0.0
    for _ in range(_POSE_ITERATIONS):
        res = residual(z, theta)
        if np.max(np.abs(res)) < _POSE_TOL_M:
            break
        eps = _POSE_FD_STEP
        jac = np.column_stack(
            [(residual(z + eps, theta) - res) / eps, (residual(z, theta + eps) - res) / eps]
        )
        z, theta = np.array([z, theta]) - np.linalg.solve(jac, res)
    else:
        raise RuntimeError("set_state: could not place both tyres on the floor")
    residual(z, theta)
    rear_c = tire_contact_point(m, d, index.rear_geom)
    target = paper_to_mujoco_world((position_m[0], position_m[1], 0.0))[:2]
    d.qpos[q["root"] : q["root"] + 2] += target - rear_c[:2]
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)

    # --- velocities: qvel = base + A @ [vx, vy, vz, thetadot].
    rz = rot_z(yaw)
    rot = rz @ rot_x(phi) @ rot_y(theta)
    omega_known = np.array([0.0, 0.0, -psidot_p]) + phidot * (rz @ np.array([1.0, 0.0, 0.0]))
    pitch_axis = rz @ rot_x(phi) @ np.array([0.0, 1.0, 0.0])
    base = np.zeros(m.nv)
    base[v["root"] + 3 : v["root"] + 6] = rot.T @ omega_known  # free joint: local angular velocity
    base[v["steer"]] = deltadot
    base[v["front_spin"]] = omega_f
    base[v["rear_spin"]] = omega_r
    cols = np.zeros((m.nv, 4))
    for k in range(3):
        cols[v["root"] + k, k] = 1.0  # free joint: world linear velocity of the frame origin
    cols[v["root"] + 3 : v["root"] + 6, 3] = rot.T @ pitch_axis
    front_jac = point_jacobian(m, d, index.front_body, tire_contact_point(m, d, index.front_geom))
    rear_jac = point_jacobian(m, d, index.rear_body, tire_contact_point(m, d, index.rear_geom))[2:3]
    jac = np.vstack([front_jac, rear_jac])
    sol = np.linalg.solve(jac @ cols, -jac @ base)
    d.qvel[:] = base + cols @ sol
    if index.steer_act_adr >= 0:  # a torque-actuated steer (motor actuation) has no setpoint
        d.act[index.steer_act_adr] = delta
