"""Ground truth: the plant's MjData read out in the paper's frames and signs.

Wheel speeds are the spin joints' velocities (spin relative to the frame/fork, about the
paper's +y: forward rolling is negative); the steer angle is the steer joint's position
(positive steers right). Contact forces are the tyre-floor forces *on the tyre*, in the
paper's body axes (x forward, y right); normal forces are positive pushing up. Forces are
those of the last physics step (computed at its start state, see
:meth:`sim_bridge.plant.mujoco_plant.Plant.step_physics`); positions and velocities are current.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim_bridge.plant.floors import Floor
from sim_bridge.plant.frames import attitude_zxy, rates_zxy, world_to_body_xy
from sim_bridge.plant.indices import RobotIndex
from sim_bridge.plant.measure import tire_contact_point
from sim_bridge.plant.tyre import RearTyre, floor_mu
from sttw_stack.core.msgs import GroundTruth


def point_velocity(model: mujoco.MjModel, data: mujoco.MjData, body: int, point: np.ndarray) -> np.ndarray:
    """World velocity (m/s, MuJoCo axes) of the material point of ``body`` at world ``point``.

    Needs current ``cvel`` (``mj_comVel`` after the last change of qpos/qvel).
    """
    res = np.zeros(6)
    # XBODY: velocity at the body frame origin xpos (mjOBJ_BODY would use the COM, xipos).
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, body, res, 0)
    wx, wy, wz, vx, vy, vz = res.tolist()
    ox, oy, oz = data.xpos[body].tolist()
    rx, ry, rz = float(point[0]) - ox, float(point[1]) - oy, float(point[2]) - oz
    return np.array([vx + wy * rz - wz * ry, vy + wz * rx - wx * rz, vz + wx * ry - wy * rx])


def tyre_contact_force(model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> np.ndarray:
    """Sum of the floor's contact forces on the tyre ``geom`` (N, MuJoCo world axes)."""
    total = np.zeros(3)
    local = np.zeros(6)
    for i in range(data.ncon):
        con = data.contact[i]
        if con.efc_address < 0 or geom not in (con.geom1, con.geom2):
            continue
        mujoco.mj_contactForce(model, data, i, local)
        # mj_contactForce is the force geom1 exerts on geom2 in the contact frame
        # (rows of con.frame: normal from geom1 to geom2, then two tangents).
        world = con.frame.reshape(3, 3).T @ local[:3]
        total += world if con.geom2 == geom else -world
    return total


def read_truth(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    index: RobotIndex,
    tyre: RearTyre,
    floor: Floor,
    t_ns: int,
) -> GroundTruth:
    """The truth of ``data`` at time ``t_ns`` (see :class:`~sttw_stack.core.msgs.GroundTruth`).

    Needs the kinematics and ``cvel`` of the current state; adds the rear tyre's applied
    Coulomb force (``tyre.force_xy``, zero in the "contact" model) to MuJoCo's contact force.
    """
    m, d = model, data
    q, v = index.qadr, index.vadr
    rot = d.xmat[index.frame].reshape(3, 3)
    yaw, roll, pitch = attitude_zxy(rot)
    omega_world = rot @ d.qvel[v["root"] + 3 : v["root"] + 6]
    yawdot, rolldot, _ = rates_zxy(omega_world, rot)
    rear_c = tire_contact_point(m, d, index.rear_geom)
    front_c = tire_contact_point(m, d, index.front_geom)
    # Frame-fixed point at the rear contact (the paper's v_r) and the tyre's material there.
    v_frame = point_velocity(m, d, index.frame, rear_c)
    v_material = point_velocity(m, d, index.rear_body, rear_c)
    front_slip = point_velocity(m, d, index.front_body, front_c)
    vrx, vry = world_to_body_xy(v_frame, yaw)
    sx, sy = world_to_body_xy(v_material, yaw)
    f_rear = tyre_contact_force(m, d, index.rear_geom)
    f_rear[:2] += tyre.force_xy
    f_front = tyre_contact_force(m, d, index.front_geom)
    frx, fry = world_to_body_xy(f_rear, yaw)
    ffx, ffy = world_to_body_xy(f_front, yaw)
    # Paper signs (see sim_bridge.plant.frames): roll as is, yaw/heading, pitch and Y negated.
    return GroundTruth(
        t_ns=t_ns,
        steer_rad=float(d.qpos[q["steer"]]),
        roll_rad=roll,
        roll_rate_rad_s=rolldot,
        yaw_rate_rad_s=-yawdot,
        front_wheel_rad_s=float(d.qvel[v["front_spin"]]),
        rear_wheel_rad_s=float(d.qvel[v["rear_spin"]]),
        steer_rate_rad_s=float(d.qvel[v["steer"]]),
        # A torque-actuated steer (motor actuation) has no setpoint inside MuJoCo.
        steer_setpoint_rad=float(d.act[index.steer_act_adr]) if index.steer_act_adr >= 0 else math.nan,
        pitch_rad=-pitch,
        x_m=float(rear_c[0]),
        y_m=float(-rear_c[1]),
        heading_rad=-yaw,
        rear_contact_vx_m_s=vrx,
        rear_contact_vy_m_s=vry,
        rear_slip_angle_rad=math.atan2(-sy, -sx),
        rear_normal_n=float(f_rear[2]),
        rear_friction_x_n=frx,
        rear_friction_y_n=fry,
        front_normal_n=float(f_front[2]),
        front_friction_x_n=ffx,
        front_friction_y_n=ffy,
        front_slip_m_s=float(np.linalg.norm(front_slip[:2])),
        mu_rear=floor_mu(floor, rear_c),
        mu_front=floor_mu(floor, front_c),
    )
