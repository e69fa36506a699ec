"""Table I figures measured from a compiled model (not from the builder's arithmetic).

Everything here reads MuJoCo's own compiled quantities (``body_mass``, ``body_inertia``,
``ximat``, ``xipos``, ``subtree_com``, joint axes and anchors, tyre geom sizes) after
``mj_kinematics`` at qpos0, so a bug in :mod:`sim_bridge.plant.mjcf` shows up as a mismatch.
Coordinates are MuJoCo world (z up); inertias are about world-aligned axes through the
robot's COM, which at qpos0 (upright, heading +x) are the paper's body axes up to the
signs of y and z, which do not change Ixx, Iyy, Izz.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np


def _body(model: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def _world_inertia(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> np.ndarray:
    """Body inertia about its own COM, in world axes."""
    rot = data.ximat[body].reshape(3, 3)
    return rot @ np.diag(model.body_inertia[body]) @ rot.T


def tire_contact_point(model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> np.ndarray:
    """Lowest point of an ellipsoid tyre geom (its support point in world -z), MuJoCo world.

    With the geom's rotation R and semi-axes S: l = R^T (0, 0, -1), point = centre +
    R S^2 l / sqrt(l^T S^2 l). Plain float arithmetic (several times faster than numpy on
    3-vectors; the plant calls this every control period).
    """
    rot = data.geom_xmat[geom].tolist()
    sa, sb, sc = model.geom_size[geom].tolist()
    lx, ly, lz = -rot[6], -rot[7], -rot[8]
    ex, ey, ez = sa * sa * lx, sb * sb * ly, sc * sc * lz
    k = 1.0 / math.sqrt(lx * ex + ly * ey + lz * ez)
    ex, ey, ez = ex * k, ey * k, ez * k
    cx, cy, cz = data.geom_xpos[geom].tolist()
    return np.array(
        [
            cx + rot[0] * ex + rot[1] * ey + rot[2] * ez,
            cy + rot[3] * ex + rot[4] * ey + rot[5] * ez,
            cz + rot[6] * ex + rot[7] * ey + rot[8] * ez,
        ]
    )


def measure_table_one(model: mujoco.MjModel) -> dict[str, float]:
    """The Table I quantities of the compiled robot at qpos0, keyed like VehicleParams.

    Also returns ``iyy_kg_m2`` (not in Table I), ``ixz_kg_m2`` (the paper assumes 0) and
    ``rear_wheel_radius_m`` next to ``wheel_radius_m`` (the front tyre's).
    """
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    robot = _body(model, "frame")
    bodies = [b for b in range(model.nbody) if b != 0 and model.body_rootid[b] == robot]
    mass = float(sum(model.body_mass[b] for b in bodies))
    com = data.subtree_com[robot].copy()
    inertia = np.zeros((3, 3))
    for b in bodies:
        d = data.xipos[b] - com
        inertia += _world_inertia(model, data, b) + model.body_mass[b] * (
            float(d @ d) * np.eye(3) - np.outer(d, d)
        )

    def geom(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def joint(name: str) -> int:
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)

    rear_c = tire_contact_point(model, data, geom("rear_tire"))
    front_c = tire_contact_point(model, data, geom("front_tire"))

    def spin_inertia(wheel: str, spin_joint: str) -> float:
        axis = data.xaxis[joint(spin_joint)]
        return float(axis @ _world_inertia(model, data, _body(model, wheel)) @ axis)

    steer_axis = data.xaxis[joint("steer")]  # points down along the steering axis
    anchor = data.xanchor[joint("steer")]
    t = -anchor[2] / steer_axis[2]
    ground_hit = anchor + t * steer_axis
    return {
        "mass_kg": mass,
        "com_to_rear_contact_m": float(com[0] - rear_c[0]),
        "com_height_m": float(com[2] - rear_c[2]),
        "ixx_kg_m2": float(inertia[0, 0]),
        "iyy_kg_m2": float(inertia[1, 1]),
        "izz_kg_m2": float(inertia[2, 2]),
        "ixz_kg_m2": float(inertia[0, 2]),
        "front_wheel_inertia_kg_m2": spin_inertia("front_wheel", "front_spin"),
        "rear_wheel_inertia_kg_m2": spin_inertia("rear_wheel", "rear_spin"),
        "wheel_radius_m": float(data.geom_xpos[geom("front_tire")][2] - front_c[2]),
        "rear_wheel_radius_m": float(data.geom_xpos[geom("rear_tire")][2] - rear_c[2]),
        "wheelbase_m": float(np.linalg.norm((front_c - rear_c)[:2])),
        "trail_m": float(ground_hit[0] - front_c[0]),
        "caster_deg": math.degrees(math.acos(min(1.0, abs(float(steer_axis[2]))))),
    }
