"""Frame conversions between MuJoCo's world and the paper's frames (public; pure functions).

Worlds. MuJoCo's world is z up with y to the left (x forward at qpos0); the paper's world
O-XYZ is z down with Y to the right. The two share the x axis:

    X = x,  Y = -y,  Z = -z          (:func:`mujoco_to_paper_world`, its own inverse)

Body frames.

* The paper's body frame o-xyz sits at the rear contact point, x forward along the
  wheel-base line, y right, z down; it yaws with the robot but does *not* roll
  (:func:`world_to_body_xy` gives a vector's components along its x and y).
* The robot's frame body (MuJoCo body ``frame``) has local axes x forward, y left, z up at
  qpos0 and rolls and pitches with the robot. A sensor fixed to it (the IMU) reports in
  FRD axes, x forward, y right, z down, fixed to the frame: FRD = (x, -y, -z) of the
  frame's local components (:func:`local_to_frd`). At zero roll and pitch the FRD axes
  are the paper's body axes.

Attitude. The frame body's MuJoCo rotation (local -> world) is decomposed as

    R = Rz(psi) Rx(phi) Ry(theta)

yaw about the vertical, then roll about the yawed x axis, then pitch about the rolled
axle (:func:`attitude_zxy`). phi is then exactly the lean of the rear wheel plane and psi
the heading of the rear wheel on the ground: the paper's roll and yaw. Conjugating by
diag(1, -1, -1) (both worlds and both body frames flip y and z) keeps Rx and negates the
angles of Rz and Ry, so in the paper's signs (:func:`paper_attitude`)

    roll phi_p = phi,  pitch theta_p = -theta,  yaw psi_p = -psi,

with R_p = Rz(psi_p) Rx(phi_p) Ry(theta_p) the FRD axes in the paper's world: roll is
positive leaning right, yaw positive turning right (clockwise seen from above).

Rates. With w the frame's world angular velocity, w' = Rz(psi)^T w = (phidot,
thetadot cos phi, psidot + thetadot sin phi) (:func:`rates_zxy`). The same rates seen by a
frame-fixed FRD gyro, paper signs (what :func:`body_rates_from_euler` returns):

    w_frd = Ry(theta_p)^T [(phidot, 0, 0) + Rx(phi_p)^T (0, 0, psidot_p)] + (0, thetadot_p, 0)
          = (cos(theta_p) phidot - sin(theta_p) cos(phi) psidot_p,
             sin(phi) psidot_p + thetadot_p,
             sin(theta_p) phidot + cos(theta_p) cos(phi) psidot_p),

i.e. (phidot, psidot sin phi, psidot cos phi) at zero pitch: leaning right in a right
turn, the FRD y axis tilts down and picks up psidot sin phi.

Angles are radians; vectors are 3-sequences of floats; rotations 3x3 arrays (row major,
like MuJoCo's ``xmat``). The arithmetic of :func:`attitude_zxy`, :func:`rates_zxy` and
:func:`world_to_body_xy` is the plant's since its first version, kept operation for
operation so trajectories and truths stay bit-identical.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: diag(1, -1, -1): MuJoCo world <-> paper world, and frame-local (FLU) <-> FRD.
_FLIP_YZ = np.array([1.0, -1.0, -1.0])


def rot_x(angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about x, right-handed (3x3)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about y, right-handed (3x3)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about z, right-handed (3x3)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mujoco_to_paper_world(vec: Sequence[float]) -> np.ndarray:
    """A MuJoCo world vector (x fwd, y left, z up) in the paper's world: (X, Y, Z) = (x, -y, -z).

    The map is its own inverse, so it also takes paper-world vectors back to MuJoCo's.
    Works for positions, velocities, accelerations and forces alike (same units out as in).
    """
    return np.asarray(vec, dtype=float) * _FLIP_YZ


#: The inverse of :func:`mujoco_to_paper_world` (the same map).
paper_to_mujoco_world = mujoco_to_paper_world


def local_to_frd(vec: Sequence[float]) -> np.ndarray:
    """A vector in the frame body's MuJoCo local axes (x fwd, y left, z up at qpos0) in FRD: (x, -y, -z).

    FRD: x forward, y right, z down, fixed to the robot's frame (rolls and pitches with it).
    """
    return np.asarray(vec, dtype=float) * _FLIP_YZ


_FLIP_YZ_VALUES = tuple(_FLIP_YZ.tolist())


def local_to_frd_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`local_to_frd` of one vector given and returned as three floats: the same products, bit
    for bit, without numpy's per-call cost (for readers that run at a sensor's rate)."""
    fx, fy, fz = _FLIP_YZ_VALUES
    return x * fx, y * fy, z * fz


def attitude_zxy(rot: np.ndarray) -> tuple[float, float, float]:
    """(yaw, roll, pitch) in MuJoCo signs (rad) from the frame's rotation R = Rz(yaw) Rx(roll) Ry(pitch).

    ``rot``: 3x3 local -> world (MuJoCo's ``xmat`` reshaped). Roll in [-pi/2, pi/2].
    """
    roll = math.asin(max(-1.0, min(1.0, float(rot[2, 1]))))
    pitch = math.atan2(-float(rot[2, 0]), float(rot[2, 2]))
    yaw = math.atan2(-float(rot[0, 1]), float(rot[1, 1]))
    return yaw, roll, pitch


def paper_attitude(rot: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in the paper's signs (rad) from the frame's MuJoCo rotation ``rot``.

    Roll positive leaning right, yaw positive turning right (0 along world +X), pitch the
    frame's pitch about the rear axle; the angles of :class:`~sttw_stack.core.msgs.GroundTruth`.
    """
    yaw, roll, pitch = attitude_zxy(rot)
    return roll, -pitch, -yaw


def rates_zxy(omega_world: Sequence[float], rot: np.ndarray) -> tuple[float, float, float]:
    """(yawdot, rolldot, pitchdot), MuJoCo signs (rad/s), from the frame's world angular velocity.

    With w' = Rz(yaw)^T w = (rolldot, pitchdot cos(roll), yawdot + pitchdot sin(roll));
    singular at roll = +-pi/2 (the robot lies on the floor).
    """
    yaw, roll, _ = attitude_zxy(rot)
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy, oz = (float(v) for v in omega_world)
    w0, w1 = c * ox + s * oy, -s * ox + c * oy
    pitchdot = w1 / math.cos(roll)
    return oz - pitchdot * math.sin(roll), w0, pitchdot


def body_rates_from_euler(
    roll: float, pitch: float, roll_rate: float, pitch_rate: float, yaw_rate: float
) -> np.ndarray:
    """The FRD angular velocity (rad/s) of a frame at the paper-sign Z-X-Y attitude and Euler rates.

    All arguments in the paper's signs (roll phi_p, pitch theta_p, their rates, and the yaw
    rate psidot_p); see the module docstring for the formula. The inverse view of
    :func:`rates_zxy`, for checks and for estimators that need the sensor model.
    """
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    return np.array(
        [
            cp * roll_rate - sp * cr * yaw_rate,
            sr * yaw_rate + pitch_rate,
            sp * roll_rate + cp * cr * yaw_rate,
        ]
    )


def world_to_body_xy(vec: Sequence[float], yaw: float) -> tuple[float, float]:
    """A MuJoCo world vector's components along the paper's body x (forward) and y (right) axes.

    ``yaw``: the MuJoCo-sign yaw of :func:`attitude_zxy` (the paper's heading is -yaw). The
    paper's body frame yaws but does not roll, so only the floor-plane part of ``vec``
    matters (its z component is ignored).
    """
    local = rot_z(yaw).T @ np.asarray(vec, dtype=float)
    return float(local[0]), float(-local[1])
