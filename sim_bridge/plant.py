"""The MuJoCo plant: the STTW robot as independent ground truth, in the paper's convention.

Frames. MuJoCo's world is z up (x forward at qpos0, y left); the paper's world O-XYZ is
z down with Y to the right: X = x, Y = -y, Z = -z. The paper's body frame o-xyz sits at
the rear contact point, yaws with the robot and does not roll.

Attitude. The frame body's MuJoCo rotation is decomposed as R = Rz(psi) Rx(phi) Ry(theta)
(yaw about the vertical, then roll about the yawed x axis, then pitch about the rolled
axle): phi is then exactly the lean of the rear wheel plane and psi the heading of the rear
wheel on the ground, which is what the paper calls roll and yaw. Paper signs: roll
phi_p = phi (leaning right is +x rotation in both worlds), yaw psi_p = -psi (z flips),
pitch theta_p = -theta. Rates come from the frame's world angular velocity w through
w' = Rz(psi)^T w = (phidot, thetadot cos phi, psidot + thetadot sin phi).

Wheel speeds are the spin joints' velocities (spin relative to the frame/fork, about the
paper's +y: forward rolling is negative); the steer angle is the steer joint's position
(positive steers right). Contact forces are the tyre-floor forces *on the tyre*, in the
paper's body axes (x forward, y right); normal forces are positive pushing up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import mujoco
import numpy as np

from sttw_stack.msgs import MotorCommand
from sttw_stack.params import VehicleParams

from sim_bridge.floors import Floor, UniformFloor
from sim_bridge.measure import tire_contact_point
from sim_bridge.mjcf import ActuatorLimits, SimOptions, build_model


class EquilibriumLike(Protocol):
    """What :meth:`Plant.reset_to_equilibrium` reads (duck-typed; SI units, paper signs)."""

    steer_rad: float
    roll_rad: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float


@dataclass(frozen=True)
class PlantTruth:
    """Ground truth of the plant, in the paper's frames and signs, SI units.

    Attributes:
        t_ns: simulation time, integer nanoseconds since the last reset.
        steer_rad, roll_rad, roll_rate_rad_s, yaw_rate_rad_s, front_wheel_rad_s: the
            paper's state x = [delta, phi, phidot, psidot, omega_f].
        rear_wheel_rad_s: omega_r (the second input, as realised by the servo).
        steer_rate_rad_s: deltadot.
        steer_setpoint_rad: the steering servo's setpoint (integral of the commanded rate).
        pitch_rad: frame pitch about the rear axle (paper sign; the paper takes it rigid).
        x_m, y_m: rear contact point in the paper's world frame (X = MuJoCo x, Y = -MuJoCo y).
        heading_rad: paper yaw psi (0 along world +X, positive turning right).
        rear_contact_vx_m_s, rear_contact_vy_m_s: the paper's (v_rx, v_ry), velocity of the
            frame-fixed point at the rear contact, body axes.
        rear_slip_angle_rad: the paper's delta_r, the angle about body z from body +x to
            the direction opposing the rear tyre's slip velocity [v_rx + omega_r r, v_ry]
            (the direction of Coulomb friction; +-pi/2 is pure rolling).
        rear_normal_n, rear_friction_x_n, rear_friction_y_n: N_r, f_rx, f_ry (on the tyre).
        front_normal_n, front_friction_x_n, front_friction_y_n: N_f, f_fx, f_fy.
        front_slip_m_s: speed of the front tyre's material at its contact point (the paper
            assumes 0; MuJoCo's soft contact lets it creep).
        mu_rear, mu_front: the floor's friction coefficient under each tyre (nan off the
            floor).
    """

    t_ns: int
    steer_rad: float
    roll_rad: float
    roll_rate_rad_s: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float
    steer_rate_rad_s: float
    steer_setpoint_rad: float
    pitch_rad: float
    x_m: float
    y_m: float
    heading_rad: float
    rear_contact_vx_m_s: float
    rear_contact_vy_m_s: float
    rear_slip_angle_rad: float
    rear_normal_n: float
    rear_friction_x_n: float
    rear_friction_y_n: float
    front_normal_n: float
    front_friction_x_n: float
    front_friction_y_n: float
    front_slip_m_s: float
    mu_rear: float
    mu_front: float

    @property
    def state(self) -> np.ndarray:
        """The paper's state vector x = [delta, phi, phidot, psidot, omega_f]."""
        return np.array(
            [self.steer_rad, self.roll_rad, self.roll_rate_rad_s, self.yaw_rate_rad_s, self.front_wheel_rad_s]
        )


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def attitude_zxy(rot: np.ndarray) -> tuple[float, float, float]:
    """(yaw, roll, pitch) in MuJoCo signs from R = Rz(yaw) Rx(roll) Ry(pitch)."""
    roll = math.asin(max(-1.0, min(1.0, float(rot[2, 1]))))
    pitch = math.atan2(-float(rot[2, 0]), float(rot[2, 2]))
    yaw = math.atan2(-float(rot[0, 1]), float(rot[1, 1]))
    return yaw, roll, pitch


def _mat_to_quat(rot: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.reshape(9))
    return quat


class Plant:
    """The virtual bike's physics: one MuJoCo model and data, stepped per control period.

    Deterministic: no wall clock, no hidden randomness; the same construction arguments
    and command sequence give bit-identical trajectories. ``seed`` seeds :attr:`rng`,
    the generator for anything random a caller asks of the plant (e.g. sampling states).

    Args:
        params: vehicle parameters (Table I defaults); they build the MJCF.
        floor: friction floor (default: uniform at ``params.friction_coefficient``).
        seed: seed of :attr:`rng`.
        control_period_s: duration of one :meth:`step`; a whole number of timesteps.
        timestep_s: MuJoCo physics timestep.
        limits: actuator gains and limits.
    """

    #: Pre-load of the tyres at a reset: MuJoCo ignores contacts at exactly zero distance,
    #: and with the stiff solimp the static sink under the robot's weight is ~4 um, so the
    #: robot is placed with both tyres this deep to start with its weight already carried.
    RESET_SINK_M = 4e-6

    def __init__(
        self,
        params: VehicleParams | None = None,
        floor: Floor | None = None,
        seed: int = 0,
        control_period_s: float = 0.01,
        timestep_s: float = 0.001,
        limits: ActuatorLimits | None = None,
    ) -> None:
        self.params = params or VehicleParams()
        self.floor: Floor = floor if floor is not None else UniformFloor(self.params.friction_coefficient)
        self.limits = limits or ActuatorLimits()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.timestep_ns = int(round(timestep_s * 1e9))
        self.control_period_ns = int(round(control_period_s * 1e9))
        if self.timestep_ns <= 0 or self.control_period_ns <= 0:
            raise ValueError("timestep_s and control_period_s must be positive")
        if self.control_period_ns % self.timestep_ns:
            raise ValueError(
                f"control_period_s ({control_period_s}) must be a whole number of timesteps ({timestep_s})"
            )
        self.substeps = self.control_period_ns // self.timestep_ns
        self.model = build_model(self.params, self.floor, self.limits, SimOptions(timestep_s=timestep_s))
        self.data = mujoco.MjData(self.model)
        m = self.model
        name = mujoco.mj_name2id
        self._frame = name(m, mujoco.mjtObj.mjOBJ_BODY, "frame")
        self._front_body = name(m, mujoco.mjtObj.mjOBJ_BODY, "front_wheel")
        self._rear_body = name(m, mujoco.mjtObj.mjOBJ_BODY, "rear_wheel")
        self._front_geom = name(m, mujoco.mjtObj.mjOBJ_GEOM, "front_tire")
        self._rear_geom = name(m, mujoco.mjtObj.mjOBJ_GEOM, "rear_tire")
        joints = {j: name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in ("root", "steer", "front_spin", "rear_spin")}
        self._qadr = {j: int(m.jnt_qposadr[i]) for j, i in joints.items()}
        self._vadr = {j: int(m.jnt_dofadr[i]) for j, i in joints.items()}
        self._act_steer = name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "steer")
        self._act_rear = name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "rear_drive")
        self._steer_act_adr = int(m.actuator_actadr[self._act_steer])
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self.t_ns = 0
        self.last_command = MotorCommand(0, 0.0, 0.0)
        self.reset()

    # ----------------------------------------------------------------- resets
    def reset(self) -> PlantTruth:
        """Upright at rest at the origin, heading +x, steer zero, time zero."""
        return self.set_state(np.zeros(5), np.zeros(2))

    def reset_to_equilibrium(self, eq: Any) -> PlantTruth:
        """Place the robot in the steady drift ``eq`` describes (duck-typed, see EquilibriumLike).

        phidot = deltadot = 0; the whole robot rotates rigidly about a vertical axis at
        psidot, the front tyre rolling without slip on its actual (MuJoCo) contact point,
        the rear tyre spinning at omega_r. See :meth:`set_state`.

        Raises:
            ValueError: if ``eq.converged`` is false.
        """
        if not getattr(eq, "converged", True):
            raise ValueError("reset_to_equilibrium: the equilibrium did not converge")
        x = np.array([eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s], dtype=float)
        return self.set_state(x, np.array([0.0, eq.rear_wheel_rad_s], dtype=float))

    def set_state(
        self,
        x: np.ndarray,
        u: np.ndarray,
        position_m: tuple[float, float] = (0.0, 0.0),
        heading_rad: float = 0.0,
    ) -> PlantTruth:
        """Set the plant to the paper's state x and input u, both tyres on the ground.

        Positions: roll phi about the heading axis, steer delta; the pitch and height are
        solved (Newton) so that both tyres' lowest points sit :attr:`RESET_SINK_M` below
        the floor; then the robot is shifted so the rear contact is at ``position_m``
        (paper world X, Y) with paper heading ``heading_rad``.

        Velocities: the frame's angular velocity is psidot about the vertical plus phidot
        about the heading axis plus a pitch rate; the steer joint turns at deltadot and the
        wheels spin at omega_f, omega_r. The frame's linear velocity and pitch rate are
        solved (one 4x4 linear system on MuJoCo's Jacobians) so that the front tyre's
        material at its contact is at rest (pure rolling, no lateral slip, no vertical
        velocity) and the rear contact has no vertical velocity. The rear contact velocity
        (v_rx, v_ry) follows; it matches the paper's constraint up to the paper's
        simplification that the front contact sits at (b, 0) with heading delta_f.

        Time restarts at zero; the steering setpoint is delta, the commands are u.
        Returns the truth after ``mj_forward``.
        """
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        delta, phi, phidot, psidot_p, omega_f = (float(v) for v in x)
        deltadot, omega_r = float(u[0]), float(u[1])
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q, v = self._qadr, self._vadr
        yaw = -heading_rad  # MuJoCo sign
        d.qpos[q["steer"]] = delta

        # --- pose: solve (height z, pitch theta) for both tyres on the floor.
        def place(z: float, theta: float) -> np.ndarray:
            rot = _rot_z(yaw) @ _rot_x(phi) @ _rot_y(theta)
            d.qpos[q["root"] : q["root"] + 3] = (0.0, 0.0, z)
            d.qpos[q["root"] + 3 : q["root"] + 7] = _mat_to_quat(rot)
            mujoco.mj_kinematics(m, d)
            low_r = tire_contact_point(m, d, self._rear_geom)[2]
            low_f = tire_contact_point(m, d, self._front_geom)[2]
            return np.array([low_r, low_f]) + self.RESET_SINK_M

        z, theta = self.params.wheel_radius_m * math.cos(phi), 0.0
        for _ in range(30):
            res = place(z, theta)
            if np.max(np.abs(res)) < 1e-13:
                break
            eps = 1e-7
            jac = np.column_stack([(place(z + eps, theta) - res) / eps, (place(z, theta + eps) - res) / eps])
            z, theta = np.array([z, theta]) - np.linalg.solve(jac, res)
        else:
            raise RuntimeError("set_state: could not place both tyres on the floor")
        place(z, theta)
        rear_c = tire_contact_point(m, d, self._rear_geom)
        target = np.array([position_m[0], -position_m[1]])
        d.qpos[q["root"] : q["root"] + 2] += target - rear_c[:2]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)

        # --- velocities: qvel = base + A @ [vx, vy, vz, thetadot].
        rz = _rot_z(yaw)
        rot = rz @ _rot_x(phi) @ _rot_y(theta)
        omega_known = np.array([0.0, 0.0, -psidot_p]) + phidot * (rz @ np.array([1.0, 0.0, 0.0]))
        pitch_axis = rz @ _rot_x(phi) @ np.array([0.0, 1.0, 0.0])
        base = np.zeros(m.nv)
        base[v["root"] + 3 : v["root"] + 6] = rot.T @ omega_known  # free joint: local angular velocity
        base[v["steer"]] = deltadot
        base[v["front_spin"]] = omega_f
        base[v["rear_spin"]] = omega_r
        cols = np.zeros((m.nv, 4))
        for k in range(3):
            cols[v["root"] + k, k] = 1.0  # free joint: world linear velocity of the frame origin
        cols[v["root"] + 3 : v["root"] + 6, 3] = rot.T @ pitch_axis
        front_jac = self._point_jacobian(self._front_body, tire_contact_point(m, d, self._front_geom))
        rear_jac = self._point_jacobian(self._rear_body, tire_contact_point(m, d, self._rear_geom))[2:3]
        jac = np.vstack([front_jac, rear_jac])
        sol = np.linalg.solve(jac @ cols, -jac @ base)
        d.qvel[:] = base + cols @ sol

        # --- actuators: setpoint = delta, commands = u.
        d.act[self._steer_act_adr] = delta
        self.t_ns = 0
        self._apply(MotorCommand(0, deltadot, omega_r))
        mujoco.mj_forward(m, d)
        return self.truth()

    # ------------------------------------------------------------------ stepping
    def _apply(self, command: MotorCommand) -> MotorCommand:
        lim = self.limits
        rate = min(max(float(command.steer_rate_rad_s), -lim.steer_rate_max_rad_s), lim.steer_rate_max_rad_s)
        omega = min(max(float(command.rear_wheel_rad_s), -lim.rear_wheel_max_rad_s), lim.rear_wheel_max_rad_s)
        self.data.ctrl[self._act_steer] = rate
        self.data.ctrl[self._act_rear] = omega
        self.last_command = MotorCommand(command.t_ns, rate, omega)
        return self.last_command

    def step(self, command: MotorCommand) -> PlantTruth:
        """Apply ``command`` (clipped to the limits, held) for one control period.

        The steering rate is integrated by MuJoCo into the servo setpoint (clamped to
        +-steer_max_rad); the rear velocity servo tracks ``rear_wheel_rad_s`` within its
        torque limit. One ``mj_step(..., nstep)`` call. Returns the truth at the end.
        """
        self._apply(command)
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self.t_ns += self.control_period_ns
        return self.truth()

    # ------------------------------------------------------------------ reading
    def _point_jacobian(self, body: int, point: np.ndarray) -> np.ndarray:
        mujoco.mj_jac(self.model, self.data, self._jacp, self._jacr, point, body)
        return self._jacp.copy()

    def _point_velocity(self, body: int, point: np.ndarray) -> np.ndarray:
        """World velocity of the material point of ``body`` at ``point``."""
        return self._point_jacobian(body, point) @ self.data.qvel

    def _tire_force(self, geom: int) -> np.ndarray:
        """Sum of the floor's contact forces on the tyre ``geom``, MuJoCo world axes."""
        m, d = self.model, self.data
        total = np.zeros(3)
        local = np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            if con.efc_address < 0 or geom not in (con.geom1, con.geom2):
                continue
            mujoco.mj_contactForce(m, d, i, local)
            # mj_contactForce is the force geom1 exerts on geom2 in the contact frame
            # (rows of con.frame: normal from geom1 to geom2, then two tangents).
            world = con.frame.reshape(3, 3).T @ local[:3]
            total += world if con.geom2 == geom else -world
        return total

    def _mu(self, point: np.ndarray) -> float:
        try:
            return float(self.floor.mu_at(float(point[0]), float(point[1])))
        except ValueError:
            return math.nan

    def rates_zxy(self, omega_world: np.ndarray, rot: np.ndarray) -> tuple[float, float, float]:
        """(yawdot, rolldot, pitchdot), MuJoCo signs, from the frame's world angular velocity."""
        yaw, roll, _ = attitude_zxy(rot)
        w = _rot_z(yaw).T @ omega_world
        pitchdot = w[1] / math.cos(roll)
        return float(w[2] - pitchdot * math.sin(roll)), float(w[0]), float(pitchdot)

    def truth(self) -> PlantTruth:
        """Ground truth now, in the paper's convention (see :class:`PlantTruth`)."""
        m, d = self.model, self.data
        q, v = self._qadr, self._vadr
        rot = d.xmat[self._frame].reshape(3, 3)
        yaw, roll, pitch = attitude_zxy(rot)
        omega_world = rot @ d.qvel[v["root"] + 3 : v["root"] + 6]
        yawdot, rolldot, _ = self.rates_zxy(omega_world, rot)
        rear_c = tire_contact_point(m, d, self._rear_geom)
        front_c = tire_contact_point(m, d, self._front_geom)
        # Frame-fixed point at the rear contact (the paper's v_r) and the tyre's material there.
        v_frame = self._point_velocity(self._frame, rear_c)
        v_material = self._point_velocity(self._rear_body, rear_c)
        front_slip = self._point_velocity(self._front_body, front_c)
        to_body = _rot_z(yaw).T  # world -> yawed axes (MuJoCo signs); then flip y for the paper

        def body_xy(vec: np.ndarray) -> tuple[float, float]:
            local = to_body @ vec
            return float(local[0]), float(-local[1])

        vrx, vry = body_xy(v_frame)
        sx, sy = body_xy(v_material)
        f_rear = self._tire_force(self._rear_geom)
        f_front = self._tire_force(self._front_geom)
        frx, fry = body_xy(f_rear)
        ffx, ffy = body_xy(f_front)
        return PlantTruth(
            t_ns=self.t_ns,
            steer_rad=float(d.qpos[q["steer"]]),
            roll_rad=roll,
            roll_rate_rad_s=rolldot,
            yaw_rate_rad_s=-yawdot,
            front_wheel_rad_s=float(d.qvel[v["front_spin"]]),
            rear_wheel_rad_s=float(d.qvel[v["rear_spin"]]),
            steer_rate_rad_s=float(d.qvel[v["steer"]]),
            steer_setpoint_rad=float(d.act[self._steer_act_adr]),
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
            mu_rear=self._mu(rear_c),
            mu_front=self._mu(front_c),
        )
