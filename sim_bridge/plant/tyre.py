"""The rear tyre's Coulomb friction, applied by the plant every physics step.

MuJoCo's soft contact turns a *sliding* contact's wish to stop the slip into extra normal
force, so with ``SimOptions(rear_friction="coulomb")`` (the default) the rear tyre's floor
contact is normal-only (condim 1) and :class:`RearTyre` applies the paper's Coulomb
friction itself, every physics step, between ``mj_step1`` (positions, velocities and
contacts of the current state are computed) and ``mj_step2`` (forces, solver,
integration):

    f = -mu(x, y) N s / sqrt(|s|^2 + eps^2),

at the rear tyre's lowest point p, where s is the floor-plane velocity of the tyre
material at p (frame origin velocity + wheel angular velocity x (p - axle)), mu the floor
map's coefficient under p and N the rear contact's normal force from the *previous*
physics step (MuJoCo's touch sensor ``rear_touch``; one step = 1 ms of lag, measured to
change accelerations by well under 1 %, see docs/virtual_bike.md). The force enters
``data.qfrc_applied`` as J(p)^T f, written in closed form for the free joint and the rear
spin hinge (the rear wheel's body origin is the frame's, at the rear axle), so
``data.qfrc_applied`` belongs to the tyre.

With ``rear_friction="contact"`` the hook instead sets the rear pair's mu from the floor
under the contact, which MuJoCo's own friction then uses from the next step's collision on.

A Python loop of mj_step1/hook/mj_step2 measured faster than a global ``mjcb_control``
callback (13.0 vs 13.6 us per step), and it keeps several plants in one process independent.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from sim_bridge.plant.floors import Floor, OffFloorError
from sim_bridge.plant.indices import RobotIndex
from sim_bridge.plant.mjcf import SimOptions


def floor_mu(floor: Floor, point: np.ndarray) -> float:
    """The floor's friction coefficient under ``point`` (MuJoCo world x, y), NaN off the floor."""
    try:
        return float(floor.mu_at(float(point[0]), float(point[1])))
    except ValueError:  # OffFloorError is a ValueError
        return math.nan


class RearTyre:
    """The rear tyre's friction hook for one MjData (see the module docstring).

    State between physics steps (SI units, MuJoCo world axes):

    Attributes:
        normal_n: N_r of the previous physics step (N), the Coulomb force's normal load.
        force_xy: the Coulomb force applied by the last :meth:`apply` (N; (0, 0) for "contact").
        mu: the floor's coefficient under the contact at the last :meth:`apply`.

    Args:
        model, data: the compiled robot and the MjData the hook writes to.
        index: the model's :class:`~sim_bridge.plant.indices.RobotIndex`.
        floor: the friction map.
        options: the rear friction model and its regularisation.
        sets_pair_friction: in the "contact" model, write the floor's mu into the model's
            rear pair. False for a hook on a scratch MjData that evaluates a state without
            changing what the plant's next physics step sees (the model is shared).

    Raises:
        RuntimeError: if the MJCF's rear tyre layout is not the one the closed form assumes.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        index: RobotIndex,
        floor: Floor,
        options: SimOptions,
        sets_pair_friction: bool = True,
    ) -> None:
        self.model, self.data, self.floor = model, data, floor
        semi = model.geom_size[index.rear_geom]
        # The closed form relies on the MJCF's layout: the rear tyre is an ellipsoid centred
        # on the rear axle = the frame body's origin, round in its wheel plane (so its
        # lowest point depends on the frame's orientation only, not on the spin angle).
        if not (
            semi[0] == semi[2]
            and np.all(model.body_pos[index.rear_body] == 0.0)
            and np.all(model.geom_pos[index.rear_geom] == 0.0)
            and int(model.body_parentid[index.rear_body]) == index.frame
        ):
            raise RuntimeError("rear tyre layout differs from the one the Coulomb hook assumes")
        self._r2, self._w2 = float(semi[0]) ** 2, float(semi[1]) ** 2
        self._slip_eps2 = options.coulomb_slip_eps_m_s**2
        self._spin_dof = index.vadr["rear_spin"]
        self._pair = index.rear_pair
        self._coulomb = options.rear_friction == "coulomb"
        self._sets_pair_friction = sets_pair_friction
        # Views into MjData (stable for its lifetime): the hook runs every physics step
        # and each `data.<field>` access builds a new numpy wrapper.
        self._rot, self._org = data.xmat[index.frame], data.xpos[index.frame]
        self._qvel, self._qfrc = data.qvel, data.qfrc_applied
        self.reset(math.nan)

    def reset(self, mu: float) -> None:
        """Start from scratch (no previous physics step): no load, no force, coefficient ``mu``."""
        self.normal_n = 0.0
        self.force_xy = (0.0, 0.0)
        self.mu = mu

    def apply(self) -> None:
        """The hook: once per physics step, between mj_step1 and mj_step2 (kinematics and velocities current).

        Coulomb: write J(p)^T f of the rear tyre's friction into qfrc_applied. Contact:
        set the rear pair's mu from the floor under the contact (used from the next
        step's collision on, i.e. one physics step of lag).
        Pure-Python float arithmetic: for 3-vectors it is several times faster than numpy.
        """
        rot = self._rot.tolist()
        org = self._org.tolist()
        # Lowest point of the ellipsoid (semi-axes r, w, r in the frame's axes): with
        # l = R^T (0, 0, -1), p - axle = R S^2 l / sqrt(l^T S^2 l).
        lx, ly, lz = -rot[6], -rot[7], -rot[8]
        r2, w2 = self._r2, self._w2
        k = 1.0 / math.sqrt(r2 * (lx * lx + lz * lz) + w2 * ly * ly)
        ex, ey, ez = r2 * lx * k, w2 * ly * k, r2 * lz * k
        ax = rot[0] * ex + rot[1] * ey + rot[2] * ez
        ay = rot[3] * ex + rot[4] * ey + rot[5] * ez
        az = rot[6] * ex + rot[7] * ey + rot[8] * ez
        try:
            mu = self.floor.mu_at(org[0] + ax, org[1] + ay)
        except OffFloorError:
            # Past a finite floor's edge (the collision plane goes on): keep the last
            # coefficient on the floor; the truth reports mu_rear = nan there.
            mu = self.mu
        self.mu = mu
        if not self._coulomb:
            if self._sets_pair_friction:
                self.model.pair_friction[self._pair, 0:2] = mu
            return
        qv = self._qvel.tolist()
        # Wheel angular velocity: the frame's (free joint, local axes) plus the spin about
        # local -y; then world axes.
        w0, w1, w2_ = qv[3], qv[4] - qv[self._spin_dof], qv[5]
        wx = rot[0] * w0 + rot[1] * w1 + rot[2] * w2_
        wy = rot[3] * w0 + rot[4] * w1 + rot[5] * w2_
        wz = rot[6] * w0 + rot[7] * w1 + rot[8] * w2_
        # Material velocity at p: free-joint linear velocity (world, at the frame origin =
        # the axle) + w x (p - axle); only its floor-plane part slips.
        sx = qv[0] + wy * az - wz * ay
        sy = qv[1] + wz * ax - wx * az
        gain = -mu * self.normal_n / math.sqrt(sx * sx + sy * sy + self._slip_eps2)
        fx, fy = gain * sx, gain * sy
        self.force_xy = (fx, fy)
        # Torque about the axle a x f (f has no z part), then the generalized force:
        # free joint [f; R^T (a x f)], rear spin (axis local -y) -(R^T (a x f))_y.
        tx, ty, tz = -az * fy, az * fx, ax * fy - ay * fx
        t0 = rot[0] * tx + rot[3] * ty + rot[6] * tz
        t1 = rot[1] * tx + rot[4] * ty + rot[7] * tz
        t2 = rot[2] * tx + rot[5] * ty + rot[8] * tz
        qfrc = self._qfrc
        qfrc[0:6] = (fx, fy, 0.0, t0, t1, t2)
        qfrc[self._spin_dof] = -t1
