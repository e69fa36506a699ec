"""MJCF for the STTW robot, built from :class:`~sttw_stack.core.params.VehicleParams`.

mujoco_menagerie layout: :func:`robot_xml` is the robot alone (options, defaults, bodies,
actuators, sensors), :func:`scene_xml` is the floor and the light and includes
``robot.xml``. :func:`build_model` compiles the pair from memory.

Geometry at qpos0 (MuJoCo world, z up, x forward, y left): the rear contact is the origin,
the rear axle at (0, 0, r), the front axle at (b, 0, r), the front contact at (b, 0, 0);
the steering axis meets the ground the trail c ahead of the front contact, at (b + c, 0, 0),
and leans back by the caster angle lambda.

Mass and inertia (how Table I is met): the wheels carry their Table I spin inertias as
real body inertia (so MuJoCo produces their gyroscopic moments) with a thin-disc diametral
inertia; the fork is a small rod on the steering axis; the frame takes the remaining mass,
placed so that the whole robot's COM is a ahead of and h above the rear contact, and an
inertia tensor chosen so that the whole robot's tensor about its COM has the Table I Ixx
and Izz and no xz product (the paper's model has none). Table I's wheel inertias are too
large for physical rings of a mass that leaves Ixx at 3.31e-2 kg m^2 (a 0.1 m ring needs
2 kg for 2e-2 kg m^2, and 4 kg of wheels 0.095 m below the COM alone give Ixx > 3.31e-2),
so the wheel masses are free design choices (``MassLayout``); MuJoCo only requires each
body's principal inertias to satisfy the triangle inequality, which they do.
Iyy is not in Table I: the frame's own Iyy is set equal to its own Izz (a frame long in x);
see :func:`mass_layout` for the resulting whole-robot figure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from sim_bridge.errors import SimConfigError
from sim_bridge.plant.floors import FLOOR_PRIORITY, Floor, UniformFloor
from sttw_stack.core.actuators import ActuatorLimits, derive_actuator_limits
from sttw_stack.core.params import VehicleParams

#: Geom priorities: rear tyre < floor < front tyre (MuJoCo uses the higher priority's
#: friction and condim for a contact). Front vs floor -> grip. The rear tyre meets the
#: floor only through an explicit pair (see :func:`scene_xml`), so its priority is moot.
REAR_TIRE_PRIORITY = 0
FRONT_TIRE_PRIORITY = FLOOR_PRIORITY + 1
#: Friction coefficient of the front tyre: high enough that the front never saturates in
#: a drift (the paper's assumption (i): the front rolls without slipping).
FRONT_TIRE_MU = 3.0


#: Rear-tyre friction models (:attr:`SimOptions.rear_friction`).
REAR_FRICTION_MODELS = ("coulomb", "contact")
#: Actuation of the steer and rear_spin joints (:attr:`SimOptions.actuation`).
ACTUATION_MODES = ("servo", "motor")


@dataclass(frozen=True)
class SimOptions:
    """MuJoCo solver options and the rear-tyre friction model (the plant may override the timestep).

    Contact: elliptic cones and a large impratio keep the gripping front tyre's creep small;
    solref/solimp make the contacts stiff (about 4 um of sink under the robot's weight) yet
    stable at the timestep.

    Rear tyre (``rear_friction``):

    * ``"coulomb"`` (default): the rear tyre's floor contact is normal-only (condim 1,
      frictionless); every physics step the plant applies the Coulomb force
      f = -mu(x, y) N s / sqrt(|s|^2 + eps^2) at the rear contact point (s: slip velocity
      of the tyre material in the floor plane, N: the rear normal force of the previous
      physics step, eps = ``coulomb_slip_eps_m_s``). This is the paper's |f| = mu N
      opposing the slip; it leaves N to the non-penetration constraint alone.
    * ``"contact"``: the previous design, kept for comparison: MuJoCo's own condim-3
      friction on the rear contact with a soft friction reference
      (``rear_friction_damping_1_s``), mu set from the floor map every physics step.
      MuJoCo's convex soft contact turns a sliding contact's wish to stop the slip
      (reference acceleration -D v_slip) into extra normal force (at drifting equilibria
      N_f + N_r is ~16 % above m g); see docs/virtual_bike.md for the measurements.

    Actuation (``actuation``):

    * ``"servo"`` (default): MuJoCo's own servos (see :class:`~sttw_stack.core.actuators.ActuatorLimits`):
      ctrl is the commanded steering rate and rear wheel speed
      (:meth:`~sim_bridge.plant.mujoco_plant.Plant.apply_command`).
    * ``"motor"``: plain ``motor`` actuators on steer and rear_spin: ctrl is the joint
      torque (N m, paper signs), clamped by MuJoCo to +-``steer_torque_max_nm`` /
      +-``rear_torque_max_nm`` (:meth:`~sim_bridge.plant.mujoco_plant.Plant.apply_joint_torques`). The
      servo loops then live outside MuJoCo (the virtual bike's emulated ODrives). The
      front wheel is unactuated either way.
    """

    timestep_s: float = 0.001
    impratio: float = 50.0
    contact_solref: tuple[float, float] = (0.005, 1.0)
    contact_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
    tire_half_width_m: float = 0.01
    rear_friction: str = "coulomb"
    #: Regularisation speed of the Coulomb rear tyre (m/s): below it the force fades
    #: linearly to zero (|f| = mu N at |s| >> eps, 0.45 mu N at |s| = eps/2). It keeps the
    #: explicit force from chattering when the tyre rolls (slip ~0); 5 mm/s is ~1e-3 of a
    #: drift's slip speed (1-3 m/s), where it changes |f| by ~1e-5 relative.
    coulomb_slip_eps_m_s: float = 5e-3
    #: ``"contact"`` model only: damping (1/s, MuJoCo's direct solref "-0 -D") of the rear
    #: tyre's friction rows; a low D stops the hop the stiff default reference produces.
    rear_friction_damping_1_s: float = 12.0
    actuation: str = "servo"

    def __post_init__(self) -> None:
        if self.actuation not in ACTUATION_MODES:
            raise SimConfigError(
                f"actuation: expected one of {', '.join(ACTUATION_MODES)}, got {self.actuation!r}"
            )
        if self.rear_friction not in REAR_FRICTION_MODELS:
            raise SimConfigError(
                f"rear_friction: expected one of {', '.join(REAR_FRICTION_MODELS)}, got "
                f"{self.rear_friction!r}"
            )
        for name in (
            "timestep_s",
            "impratio",
            "tire_half_width_m",
            "coulomb_slip_eps_m_s",
            "rear_friction_damping_1_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise SimConfigError(f"{name}: expected a positive finite value, got {value!r}")


@dataclass(frozen=True)
class BodyMass:
    """Mass, COM (in the body's frame) and inertia tensor about that COM (body axes)."""

    mass_kg: float
    com_m: np.ndarray
    inertia_kg_m2: np.ndarray  # 3x3


@dataclass(frozen=True)
class MassLayout:
    """Where the robot's mass is, at qpos0, in MuJoCo world coordinates.

    Body frames at qpos0 are all aligned with the world; their origins are
    ``frame_origin`` (rear axle), ``fork_origin`` (on the steering axis, closest to the
    front axle) and the two axles. Each ``BodyMass.com_m`` is relative to its body origin.
    """

    frame_origin: np.ndarray
    fork_origin: np.ndarray
    front_axle: np.ndarray
    rear_axle: np.ndarray
    steer_axis_up: np.ndarray  # unit vector along the steering axis, pointing up
    frame: BodyMass
    fork: BodyMass
    front_wheel: BodyMass
    rear_wheel: BodyMass
    iyy_total_kg_m2: float


#: Mass fractions of the non-frame bodies (design choices, see the module docstring).
WHEEL_MASS_FRACTION = 0.065
FORK_MASS_FRACTION = 0.045
#: Diametral over spin inertia of a wheel: 0.5 is a flat disc; a bit above stays valid.
WHEEL_DIAMETRAL_RATIO = 0.505


def _parallel_axis(mass: float, offset: np.ndarray) -> np.ndarray:
    """Inertia of a point mass at ``offset`` about the origin."""
    return mass * (float(offset @ offset) * np.eye(3) - np.outer(offset, offset))


def steer_axis_ground_point(params: VehicleParams) -> np.ndarray:
    """Where the steering axis meets the ground at qpos0 (MuJoCo world)."""
    return np.array([params.wheelbase_m + params.trail_m, 0.0, 0.0])


def mass_layout(params: VehicleParams) -> MassLayout:
    """Distribute Table I's mass and inertia over the four bodies.

    The wheels and fork get :data:`WHEEL_MASS_FRACTION` / :data:`FORK_MASS_FRACTION` of
    the mass; if that leaves the frame no valid inertia (their parallel-axis terms about
    the COM eat the Ixx budget), the fractions are scaled down until it does.

    Raises:
        ValueError: if the parameters admit no physically valid frame inertia (the
            whole-robot Ixx or Izz is smaller than what the wheels and fork already add).
    """
    error: ValueError | None = None
    for scale in (1.0, 0.5, 0.25, 0.1, 0.02):
        try:
            return _mass_layout(params, scale)
        except ValueError as exc:
            error = exc
    assert error is not None
    raise error


def _mass_layout(params: VehicleParams, scale: float) -> MassLayout:
    """:func:`mass_layout` with the wheel and fork mass fractions times ``scale``."""
    r, b, lam = params.wheel_radius_m, params.wheelbase_m, params.caster_rad
    m_total = params.mass_kg
    rear_axle = np.array([0.0, 0.0, r])
    front_axle = np.array([b, 0.0, r])
    up = np.array([-math.sin(lam), 0.0, math.cos(lam)])
    ground = steer_axis_ground_point(params)
    fork_origin = ground + up * float((front_axle - ground) @ up)

    def wheel(spin: float, mass: float) -> BodyMass:
        dia = WHEEL_DIAMETRAL_RATIO * spin
        return BodyMass(mass, np.zeros(3), np.diag([dia, spin, dia]))

    m_wheel = scale * WHEEL_MASS_FRACTION * m_total
    rear = wheel(params.rear_wheel_inertia_kg_m2, m_wheel)
    front = wheel(params.front_wheel_inertia_kg_m2, m_wheel)
    # Fork: a rod of length 2r along the steering axis, centred r above the fork origin.
    m_fork = scale * FORK_MASS_FRACTION * m_total
    fork_len = 2.0 * r
    fork_perp = m_fork * fork_len**2 / 12.0
    fork_along = 0.5 * m_fork * (0.1 * r) ** 2
    fork = BodyMass(
        m_fork, up * r, fork_perp * (np.eye(3) - np.outer(up, up)) + fork_along * np.outer(up, up)
    )

    m_frame = m_total - 2.0 * m_wheel - m_fork
    com_total = np.array([params.com_to_rear_contact_m, 0.0, params.com_height_m])
    others = [(rear, rear_axle), (front, front_axle), (fork, fork_origin)]
    moment = sum(body.mass_kg * (origin + body.com_m) for body, origin in others)
    frame_com_world = (m_total * com_total - moment) / m_frame

    # Everything but the frame's own inertia, about the whole robot's COM.
    known = _parallel_axis(m_frame, frame_com_world - com_total)
    for body, origin in others:
        known = known + body.inertia_kg_m2 + _parallel_axis(body.mass_kg, origin + body.com_m - com_total)
    own = np.zeros((3, 3))
    own[0, 0] = params.ixx_kg_m2 - known[0, 0]
    own[2, 2] = params.izz_kg_m2 - known[2, 2]
    own[0, 2] = own[2, 0] = -known[0, 2]  # cancel the xz product: the paper has none
    own[1, 1] = own[2, 2]
    # xy and yz of the others vanish by the robot's left-right symmetry.
    principal = np.linalg.eigvalsh(own)
    if principal[0] <= 0.0 or principal.sum() < 2.0 * principal.max():
        raise ValueError(
            "ixx_kg_m2/izz_kg_m2: the wheels and fork alone already exceed the whole-robot "
            f"inertia (frame would need principal inertias {principal.tolist()})"
        )
    frame = BodyMass(m_frame, frame_com_world - rear_axle, own)
    iyy_total = float(own[1, 1] + known[1, 1])
    return MassLayout(rear_axle, fork_origin, front_axle, rear_axle, up, frame, fork, front, rear, iyy_total)


def imu_mount_m(params: VehicleParams | None = None) -> tuple[float, float]:
    """The ``imu`` site (the frame body's COM) with the robot upright: (ahead of the rear
    contact, above the ground), m, in the frame's plane (its lateral offset is 0 by symmetry)."""
    lay = mass_layout(params or VehicleParams())
    com = lay.frame_origin + lay.frame.com_m
    return float(com[0]), float(com[2])


def _vec(v: np.ndarray) -> str:
    return " ".join(f"{float(x):.12g}" for x in v)


def _inertial(body: BodyMass) -> str:
    i = body.inertia_kg_m2
    full = [i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]
    return (
        f'<inertial pos="{_vec(body.com_m)}" mass="{body.mass_kg:.12g}" '
        f'fullinertia="{_vec(np.array(full))}"/>'
    )


def robot_xml(
    params: VehicleParams | None = None,
    limits: ActuatorLimits | None = None,
    options: SimOptions | None = None,
) -> str:
    """The robot's MJCF (no floor, no light): the ``robot.xml`` of the scene.

    Names (the plant and the tests rely on them): bodies frame, fork, front_wheel,
    rear_wheel; joints root (free), steer, front_spin, rear_spin; tyre geoms front_tire,
    rear_tire; site imu; actuators steer, rear_drive.

    ``limits`` None: the actuators derived from ``params``
    (:func:`sttw_stack.core.actuators.derive_actuator_limits`; Table I's servos for Table I).

    Joint axes are chosen so that joint coordinates carry the paper's signs: ``steer``
    turns about the steering axis pointing down (positive steers right) and both spin
    joints turn about -y of MuJoCo (the paper's +y, to the right), so forward rolling is
    a negative spin.
    """
    p = params or VehicleParams()
    lim = limits or derive_actuator_limits(p)
    opt = options or SimOptions()
    lay = mass_layout(p)
    r, w = p.wheel_radius_m, opt.tire_half_width_m
    down_axis = -lay.steer_axis_up
    fork_in_frame = lay.fork_origin - lay.frame_origin
    front_in_fork = lay.front_axle - lay.fork_origin
    head_top = lay.steer_axis_up * (2.4 * r)  # steering head, in fork coordinates
    frame_com = lay.frame.com_m
    solref = _vec(np.array(opt.contact_solref))
    solimp = _vec(np.array(opt.contact_solimp))
    joint_range = lim.steer_max_rad + math.radians(5.0)
    bar_half = np.array([0.0, 1.5 * r, 0.0])  # the handlebar's half length, sideways
    return f"""<mujoco model="sttw_robot">
  <!-- Generated by sim_bridge.plant.mjcf from VehicleParams: {p.as_dict()} -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{opt.timestep_s:.9g}" integrator="implicitfast" cone="elliptic"
          impratio="{opt.impratio:.9g}" solver="Newton" iterations="50" tolerance="1e-10"
          gravity="0 0 {-p.gravity_m_s2:.9g}"/>
  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" density="0"/>
    </default>
    <default class="tire">
      <geom type="ellipsoid" size="{r:.9g} {w:.9g} {r:.9g}" condim="3" contype="1" conaffinity="0"
            solref="{solref}" solimp="{solimp}" rgba="0.12 0.12 0.12 1" group="0"/>
    </default>
  </default>
  <asset>
    <material name="frame_paint" rgba="0.85 0.35 0.1 1"/>
    <material name="metal" rgba="0.7 0.7 0.72 1"/>
  </asset>
  <worldbody>
    <body name="frame" pos="{_vec(lay.frame_origin)}">
      <freejoint name="root"/>
      {_inertial(lay.frame)}
      <geom name="frame_tube" class="visual" type="capsule" size="{0.12 * r:.6g}"
            fromto="0 0 0 {_vec(fork_in_frame + head_top)}" material="frame_paint"/>
      <geom name="frame_body" class="visual" type="box" size="{0.6 * r:.6g} {0.4 * r:.6g} {0.3 * r:.6g}"
            pos="{_vec(frame_com)}" material="frame_paint"/>
      <site name="imu" pos="{_vec(frame_com)}" size="0.01" rgba="0 1 0 1"/>
      <body name="fork" pos="{_vec(fork_in_frame)}">
        <joint name="steer" type="hinge" axis="{_vec(down_axis)}"
               range="{-joint_range:.9g} {joint_range:.9g}"/>
        {_inertial(lay.fork)}
        <geom name="fork_tube" class="visual" type="capsule" size="{0.1 * r:.6g}"
              fromto="{_vec(front_in_fork)} {_vec(head_top)}" material="metal"/>
        <geom name="handlebar" class="visual" type="capsule" size="{0.08 * r:.6g}"
              fromto="{_vec(head_top + bar_half)} {_vec(head_top - bar_half)}" material="metal"/>
        <body name="front_wheel" pos="{_vec(front_in_fork)}">
          <joint name="front_spin" type="hinge" axis="0 -1 0"/>
          {_inertial(lay.front_wheel)}
          <geom name="front_tire" class="tire" priority="{FRONT_TIRE_PRIORITY}"
                friction="{FRONT_TIRE_MU:.9g} 0 0"/>
          <geom name="front_hub" class="visual" type="cylinder" size="{0.3 * r:.6g} {1.5 * w:.6g}"
                euler="1.5708 0 0" material="metal"/>
        </body>
      </body>
      <body name="rear_wheel" pos="0 0 0">
        <joint name="rear_spin" type="hinge" axis="0 -1 0"/>
        {_inertial(lay.rear_wheel)}
        <geom name="rear_tire" class="tire" priority="{REAR_TIRE_PRIORITY}" friction="0.001 0 0"/>
        <!-- rear_touch: a sphere around the whole tyre; its touch sensor is the rear normal force. -->
        <site name="rear_touch" type="sphere" size="{1.5 * r:.9g}" rgba="0 0 0 0" group="5"/>
        <geom name="rear_hub" class="visual" type="cylinder" size="{0.3 * r:.6g} {1.5 * w:.6g}"
              euler="1.5708 0 0" material="metal"/>
      </body>
    </body>
  </worldbody>
  <actuator>
{_actuators_xml(lim, opt)}
  </actuator>
  <sensor>
    <!-- N_r, the rear contact's normal force (computed by MuJoCo at the end of each step). -->
    <touch name="rear_touch" site="rear_touch"/>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_accel" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
  </sensor>
</mujoco>
"""


def _actuators_xml(lim: ActuatorLimits, opt: SimOptions) -> str:
    """The ``steer`` and ``rear_drive`` actuators of :attr:`SimOptions.actuation`."""
    if opt.actuation == "motor":
        # ctrl = joint torque; ctrlrange is the torque limit (MuJoCo clamps ctrl to it).
        return f"""    <!-- motor: ctrl is the joint torque (N m), clamped to the torque limits; the servo
         loops run outside MuJoCo (the emulated ODrives of sim_bridge.bike.virtual_bike). -->
    <motor name="steer" joint="steer"
           ctrlrange="{-lim.steer_torque_max_nm:.9g} {lim.steer_torque_max_nm:.9g}"/>
    <motor name="rear_drive" joint="rear_spin"
           ctrlrange="{-lim.rear_torque_max_nm:.9g} {lim.rear_torque_max_nm:.9g}"/>"""
    return f"""    <!-- intvelocity: ctrl is the steering rate; MuJoCo integrates it into the activation
         (the servo setpoint, clamped to actrange) every physics step, then a PD servo
         drives the steer joint to that setpoint. -->
    <intvelocity name="steer" joint="steer" kp="{lim.steer_kp_nm_rad:.9g}" kv="{lim.steer_kv_nms_rad:.9g}"
              ctrlrange="{-lim.steer_rate_max_rad_s:.9g} {lim.steer_rate_max_rad_s:.9g}"
              actrange="{-lim.steer_max_rad:.9g} {lim.steer_max_rad:.9g}"
              forcerange="{-lim.steer_torque_max_nm:.9g} {lim.steer_torque_max_nm:.9g}"/>
    <velocity name="rear_drive" joint="rear_spin" kv="{lim.rear_kv_nms_rad:.9g}"
              ctrlrange="{-lim.rear_wheel_max_rad_s:.9g} {lim.rear_wheel_max_rad_s:.9g}"
              forcerange="{-lim.rear_torque_max_nm:.9g} {lim.rear_torque_max_nm:.9g}"/>"""


def scene_xml(
    floor: Floor | None = None,
    options: SimOptions | None = None,
    robot_file: str = "robot.xml",
    visuals: bool = True,
) -> str:
    """The scene: includes ``robot_file``, adds the floor, the rear tyre's contact pair, a light and a skybox.

    The floor is one collision geom (class ``floor``: floor priority, condim 3, the
    tyres' stiff solref/solimp) plus the floor's visual-only geoms (class ``floor_visual``).
    The rear tyre touches the floor only through one explicit pair (the automatic contact
    is excluded): normal-only (condim 1) for the Coulomb rear tyre, whose friction the
    plant applies; condim 3 with the soft friction reference for ``rear_friction="contact"``
    (its mu, here the floor's at the origin, is reset from the floor map every step).

    ``visuals=False`` leaves out the floor's visual geoms: they never collide, but MuJoCo
    still poses every world geom each step, and 1024 tiles cost ~35 us per physics step
    (the plant's physics model is built without them; rendering uses a full model).
    """
    fl = floor if floor is not None else UniformFloor()
    opt = options or SimOptions()
    solref, solimp = _vec(np.array(opt.contact_solref)), _vec(np.array(opt.contact_solimp))
    if opt.rear_friction == "coulomb":
        pair = (
            f'<pair name="rear_floor" geom1="rear_tire" geom2="floor" condim="1" solref="{solref}" '
            f'solimp="{solimp}"/>'
        )
    else:
        mu = fl.mu_at(0.0, 0.0)
        pair = (
            '<pair name="rear_floor" geom1="rear_tire" geom2="floor" condim="3" '
            f'friction="{mu:.9g} {mu:.9g} 0 0 0" solref="{solref}" solimp="{solimp}" '
            f'solreffriction="-0 {-opt.rear_friction_damping_1_s:.9g}"/>'
        )
    return f"""<mujoco model="sttw_scene">
  <include file="{robot_file}"/>
  <default>
    <default class="floor">
      <geom priority="{FLOOR_PRIORITY}" condim="3" contype="0" conaffinity="1" friction="1 0 0"
            solref="{solref}" solimp="{solimp}"/>
    </default>
    <default class="floor_visual">
      <geom contype="0" conaffinity="0" group="0"/>
    </default>
  </default>
  <statistic center="0.2 0 0.2" extent="1.0"/>
  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="120" elevation="-20" offwidth="1280" offheight="960"/>
  </visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="floor_grid" builtin="checker" mark="edge" rgb1="0.55 0.55 0.58"
             rgb2="0.45 0.45 0.48" markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="floor_grid" texture="floor_grid" texuniform="true" texrepeat="2 2" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0 0 3.5" dir="0 0 -1" directional="true"/>
    {fl.collision_xml()}
    {fl.visual_xml() if visuals else ""}
  </worldbody>
  <contact>
    <!-- The rear tyre touches the floor only through this explicit pair (SimOptions.rear_friction). -->
    <exclude body1="world" body2="rear_wheel"/>
    {pair}
  </contact>
</mujoco>
"""


def build_model(
    params: VehicleParams | None = None,
    floor: Floor | None = None,
    limits: ActuatorLimits | None = None,
    options: SimOptions | None = None,
    visuals: bool = True,
) -> mujoco.MjModel:
    """Compile the scene (floor + robot) from memory; defaults: Table I, mu = 0.3 plane.

    ``visuals``: include the floor's visual-only geoms (see :func:`scene_xml`). Models
    with and without them have identical bodies, joints, qpos and qvel layouts.
    """
    p = params or VehicleParams()
    fl = floor if floor is not None else UniformFloor(p.friction_coefficient)
    robot = robot_xml(p, limits, options).encode()
    return mujoco.MjModel.from_xml_string(
        scene_xml(fl, options, visuals=visuals), assets={"robot.xml": robot}
    )
