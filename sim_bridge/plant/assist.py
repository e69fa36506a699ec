"""The launch / landing assist: a roll-holding moment on the frame below a forward speed.

A bicycle cannot balance by steering at walking pace: the steer-into-the-fall law needs the
centripetal roll moment m h v^2 / b * delta to beat gravity's m g h phi, i.e. delta > g b / v^2
phi, and at v = 0.6 m/s that is 11 deg of steer per degree of roll (the steer saturates at
45 deg). A real robot starts from a stand or a launch assist and ends on one (a kickstand,
retractable training wheels, a person's hand). :class:`LaunchAssist` is the simulator's
version of that: while the forward speed (front wheel speed x radius; the front always
rolls) is below ``speed_m_s``, a PD moment about the heading axis,

    tau = -(k phi + c phidot) * heading_axis,

holds the frame upright, the way training wheels would; above it the assist is up and the
bike is on its own. It acts through ``data.xfrc_applied`` on the frame body (the rear tyre
owns ``qfrc_applied``), every physics step. The stiffness is ~20 times gravity's roll
stiffness m g h (10.4 N m/rad for Table I), so the assisted bike leans < 0.1 deg under the
launch's steer.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim_bridge.plant.indices import RobotIndex

#: Roll stiffness (N m/rad) and damping (N m s/rad) of the assist.
ASSIST_STIFFNESS_NM_RAD = 200.0
ASSIST_DAMPING_NMS_RAD = 10.0


class LaunchAssist:
    """The roll-holding moment of the module docstring for one MjData.

    Args:
        data: the plant's MjData (the assist writes the frame's ``xfrc_applied`` row).
        index: the model's :class:`~sim_bridge.plant.indices.RobotIndex`.
        wheel_radius_m: the front wheel's radius (the forward speed is |omega_f| r).
        speed_m_s: the assist holds the frame below this forward speed (m/s); > 0.

    Attributes:
        active: whether the last :meth:`apply` held the frame.
    """

    def __init__(
        self, data: mujoco.MjData, index: RobotIndex, wheel_radius_m: float, speed_m_s: float
    ) -> None:
        if not (math.isfinite(speed_m_s) and speed_m_s > 0.0):
            raise ValueError(f"speed_m_s: expected a positive speed, got {speed_m_s!r}")
        self.speed_m_s = speed_m_s
        self._radius = wheel_radius_m
        self._rot, self._qvel = data.xmat[index.frame], data.qvel
        self._xfrc = data.xfrc_applied[index.frame]
        self._spin_dof = index.vadr["front_spin"]
        self._root_dof = index.vadr["root"]
        self.active = False

    def apply(self) -> None:
        """Between mj_step1 and mj_step2: set (or clear) the frame's assist moment for this physics step."""
        speed = abs(float(self._qvel[self._spin_dof])) * self._radius
        if speed >= self.speed_m_s:
            if self.active:
                self._xfrc[:] = 0.0
                self.active = False
            return
        rot = self._rot.reshape(3, 3)
        # Heading axis: the frame's forward axis projected on the floor (MuJoCo world, z up).
        fwd = np.array([rot[0, 0], rot[1, 0], 0.0])
        fwd /= max(np.linalg.norm(fwd), 1e-9)
        # Paper roll (right lean positive) = the frame's left (+y local) axis rising: sin(phi) = R[2, 1].
        roll = math.asin(max(-1.0, min(1.0, float(rot[2, 1]))))
        omega_world = rot @ self._qvel[self._root_dof + 3 : self._root_dof + 6]
        roll_rate = float(omega_world @ fwd)
        # A positive rotation about the forward axis is a right lean (both worlds share x forward).
        self._xfrc[3:6] = -(ASSIST_STIFFNESS_NM_RAD * roll + ASSIST_DAMPING_NMS_RAD * roll_rate) * fwd
        self._xfrc[0:3] = 0.0
        self.active = True
