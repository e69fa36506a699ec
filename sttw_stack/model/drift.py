"""The paper's Newton-Euler drifting model (Section II), written once in CasADi.

State and input exactly as the paper: x = [delta, phi, phidot, psidot, omega_f],
u = [deltadot, omega_r]. The model is

    [I 0; 0 M(x, u)] xdot = [deltadot; phidot; F(x, u)]

with the accelerations a = [phiddot, psiddot, omegadot_f]. All vehicle parameters, the
friction coefficient mu among them, enter as a runtime parameter vector ``p`` (order:
:data:`PARAM_NAMES`), so one compiled function serves every robot and every friction
estimate. The derivation, in this file's notation, is in ``docs/drift_model.md``.

How M and F are obtained: the COM acceleration is built from the stated kinematics with
a chain-rule time derivative in which the accelerations are symbols. Every equation of
motion is then affine in those symbols; writing the three equations as a residual
``E(x, u, a) = 0`` gives ``M = dE/da`` and ``F = -E(x, u, 0)`` exactly, with no term of
the acceleration dropped by hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from sttw_stack.core.params import DEFAULT_PARAMS, VehicleParams

#: Order of the runtime parameter vector p (SI; the caster angle in radians).
PARAM_NAMES: tuple[str, ...] = (
    "mass_kg",
    "ixx_kg_m2",
    "izz_kg_m2",
    "front_wheel_inertia_kg_m2",
    "rear_wheel_inertia_kg_m2",
    "friction_coefficient",
    "com_to_rear_contact_m",
    "wheelbase_m",
    "trail_m",
    "com_height_m",
    "wheel_radius_m",
    "caster_rad",
    "gravity_m_s2",
    "front_gyro_factor",
    "trail_geometry_factor",
)
MU_INDEX = PARAM_NAMES.index("friction_coefficient")

#: Names of the state and input components, in order.
STATE_NAMES: tuple[str, ...] = (
    "steer_rad",
    "roll_rad",
    "roll_rate_rad_s",
    "yaw_rate_rad_s",
    "front_wheel_rad_s",
)
INPUT_NAMES: tuple[str, ...] = ("steer_rate_rad_s", "rear_wheel_rad_s")
#: Names of the contact forces returned by the ``forces`` function, in order (N).
FORCE_NAMES: tuple[str, ...] = ("N_f", "N_r", "f_rx", "f_ry", "f_fx", "f_fy")

# The rear slip speed is regularised by this much (m/s) inside the square root, so the
# Coulomb direction stays finite at exactly zero slip; at any drifting state (slip of
# 0.1 m/s or more) the relative change of the force is below 1e-16.
SLIP_EPS_M_S = 1e-9


def param_vector(params: VehicleParams | None = None, mu: float | None = None) -> np.ndarray:
    """The runtime parameter vector p for ``params`` (defaults: Table I), optionally with mu replaced."""
    params = params or DEFAULT_PARAMS
    p = np.array([getattr(params, name) for name in PARAM_NAMES], dtype=float)
    if mu is not None:
        p[MU_INDEX] = float(mu)
    return p


#: Newton steps of the frame's pitch in :func:`fork_geometry`, from 0: the pitch is ~5 mrad
#: at 15 deg of steer and 21 deg of roll; one step leaves ~1e-6 rad (a micrometre at the
#: front contact), two reach ~1e-11.
PITCH_NEWTON_STEPS = 2


def fork_geometry(
    delta: ca.SX, phi: ca.SX, a: ca.SX, b: ca.SX, c: ca.SX, h: ca.SX, r: ca.SX, lam: ca.SX
) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """Exact contact geometry of a knife-edge bike with a caster fork (body frame, z down, m, rad).

    The rear frame pitches by theta about the rear axle and rolls by ``phi`` about the
    ground line x (the rear contact stays at the origin); the fork turns by ``delta`` about
    the steering axis, which meets the ground at (b + c, 0, 0) upright and leans back by
    ``lam``; the front axle is at (b, 0, -r) upright. theta is the pitch that puts the front
    wheel's lowest point on the ground (Newton, :data:`PITCH_NEWTON_STEPS` steps from 0).

    Returns ``(x_f, y_f, delta_f, r_rg, theta)``: the front contact point, the heading of
    the front wheel's rolling direction on the ground, the COM position ``r_rg`` (3,) of a
    COM fixed in the rear frame at (a, 0, -h) upright, and the pitch theta (rad, positive
    nose up). Unsteered it is the paper's geometry: (b, 0), delta_f = 0, r_rg = (a, h sin
    phi, -h cos phi), theta = 0. At 15 deg of counter-steer and 21 deg of roll the front
    contact sits 7.5 mm behind and 1.9 mm beside where the paper's trail formula puts it and
    the frame pitches 5.4 mrad; MuJoCo's placed bike agrees to 10 um (thin tyres,
    tests/sim_bridge/test_model_against_mujoco.py).

    Written out by hand (not by symbolic substitution) because the MPC differentiates it
    twice through the whole horizon: the pitch only turns the fork's spin axis as if the
    caster were lam + theta, so n = (-sin(delta) cos(lam + theta), cos(delta),
    sin(delta) sin(lam + theta)) before the roll.
    """
    cd, sd = ca.cos(delta), ca.sin(delta)
    cp, sp = ca.cos(phi), ca.sin(phi)
    cl, sl = ca.cos(lam), ca.sin(lam)
    # Front axle relative to the rear axle after the steer, before pitch and roll (Rodrigues
    # about the steering axis through (b + c, 0, 0), pointing down (sin lam, 0, cos lam)).
    along = -c * sl - r * cl
    ax = b + c - c * cd + sl * along * (1 - cd)
    ay = (r * sl - c * cl) * sd
    az = r - r * cd + cl * along * (1 - cd)  # + r: relative to the rear axle at height r

    def gap(theta: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Height of the front wheel's lowest point above the ground (z down: <0 is above) and d/dtheta."""
        ct, st = ca.cos(theta), ca.sin(theta)
        axle_z = sp * ay + cp * (-r - st * ax + ct * az)
        n_z = sp * cd + cp * sd * ca.sin(lam + theta)
        depth = ca.sqrt(1 - n_z**2)
        return axle_z + r * depth, cp * (-ct * ax - st * az) - r * n_z * cp * sd * ca.cos(lam + theta) / depth

    theta = ca.SX(0)
    for _ in range(PITCH_NEWTON_STEPS):
        value, slope = gap(theta)
        theta = theta - value / slope
    ct, st = ca.cos(theta), ca.sin(theta)

    def rolled(vx: ca.SX, vy: ca.SX, vz: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        return vx, cp * vy - sp * vz, sp * vy + cp * vz

    def placed(vx: ca.SX, vz: ca.SX, vy: ca.SX = 0) -> tuple[ca.SX, ca.SX, ca.SX]:
        """A rear-frame point (relative to the rear axle, upright) pitched, then rolled; origin: rear
        contact."""
        return rolled(ct * vx + st * vz, vy, -r - st * vx + ct * vz)

    n_x, n_y, n_z = rolled(-sd * ca.cos(lam + theta), cd, sd * ca.sin(lam + theta))
    f_x, f_y, f_z = placed(ax, az, ay)
    depth = ca.sqrt(1 - n_z**2)
    # lowest point: axle + r (z - n_z n) / |z - n_z n|
    x_f = f_x - r * n_z * n_x / depth
    y_f = f_y - r * n_z * n_y / depth
    delta_f = ca.atan2(-n_x, n_y)  # rolling direction n x z = (n_y, -n_x, 0)
    return x_f, y_f, delta_f, ca.vertcat(*placed(a, r - h)), theta


@dataclass(frozen=True)
class DriftSymbols:
    """The symbolic model: inputs, intermediate expressions and outputs (CasADi SX)."""

    x: ca.SX
    u: ca.SX
    p: ca.SX
    acc: ca.SX  # [phiddot, psiddot, omegadot_f], free symbols in the residual
    residual: ca.SX  # E(x, u, p, acc), affine in acc
    mass_matrix: ca.SX  # M = dE/dacc
    forcing: ca.SX  # F = -E(acc = 0)
    xdot: ca.SX
    forces: ca.SX  # FORCE_NAMES at the true accelerations
    com_acceleration: ca.SX  # a_g in the body frame at the true accelerations
    projected_steer: ca.SX  # delta_f
    rear_contact_velocity: ca.SX  # [v_rx, v_ry]
    com_velocity: ca.SX  # v_g in the body frame
    front_contact: ca.SX  # [x_f, y_f] in the body frame
    com_position: ca.SX  # r_rg in the body frame
    pitch: ca.SX  # the frame's pitch of fork_geometry (rad, nose up), times trail_geometry_factor


def build_symbols() -> DriftSymbols:
    """Derive the drift model symbolically (see the module docstring and docs/drift_model.md)."""
    x = ca.SX.sym("x", 5)
    u = ca.SX.sym("u", 2)
    p = ca.SX.sym("p", len(PARAM_NAMES))
    acc = ca.SX.sym("acc", 3)
    delta, phi, phidot, psidot, omega_f = (x[i] for i in range(5))
    deltadot, omega_r = u[0], u[1]
    P = {name: p[i] for i, name in enumerate(PARAM_NAMES)}
    m, Ixx, Izz = P["mass_kg"], P["ixx_kg_m2"], P["izz_kg_m2"]
    I_f, I_r, mu = P["front_wheel_inertia_kg_m2"], P["rear_wheel_inertia_kg_m2"], P["friction_coefficient"]
    a, b, h, r = P["com_to_rear_contact_m"], P["wheelbase_m"], P["com_height_m"], P["wheel_radius_m"]
    lam, g = P["caster_rad"], P["gravity_m_s2"]
    k_gyro_f = P["front_gyro_factor"]
    k_trail = P["trail_geometry_factor"]
    c = P["trail_m"]

    # Time derivative by the chain rule over the generalised coordinates and speeds that
    # the kinematics depend on; their rates are [deltadot, phidot, phiddot, psiddot, omegadot_f].
    coords = ca.vertcat(delta, phi, phidot, psidot, omega_f)
    rates = ca.vertcat(deltadot, phidot, acc[0], acc[1], acc[2])

    def d_dt(expr: ca.SX) -> ca.SX:
        return ca.mtimes(ca.jacobian(expr, coords), rates)

    # (1) projected steering angle on the ground: tan(delta_f) cos(phi) = tan(delta) cos(lambda)
    delta_f_paper = ca.atan(ca.tan(delta) * ca.cos(lam) / ca.cos(phi))
    # Front contact, front wheel heading and COM. The paper fixes the contact at (b, 0), the
    # heading at (1) and the COM at (a, h sin(phi), -h cos(phi)). trail_geometry_factor = k
    # (an extension, default off) moves the contact by the trail along the heading,
    # (b + k c (1 - cos(delta_f)), -k c sin(delta_f)), and adds k times what the fork's
    # exact geometry (fork_geometry: trail, caster, roll, the frame's pitch) has beyond
    # that. Those remainders (millimetres) enter as values only: they are built on the
    # stand-in symbols geo (substituted by (delta, phi) at the end), so d_dt does not
    # differentiate them. Their rates (mm/rad times the steer and roll rates) vanish in a
    # steady drift; differentiating them twice through the pitch's Newton steps made the
    # MPC's generated code 6x larger.
    geo = ca.SX.sym("geo", 2)  # stand-ins for (delta, phi) in the quasi-static remainders

    def frozen(expr: ca.SX) -> ca.SX:
        return ca.substitute(expr, ca.vertcat(delta, phi), geo)

    exact_x_f, exact_y_f, exact_delta_f, exact_r_rg, pitch = fork_geometry(geo[0], geo[1], a, b, c, h, r, lam)
    delta_f = delta_f_paper + k_trail * (exact_delta_f - frozen(delta_f_paper))
    trail_x_f = b + k_trail * c * (1.0 - ca.cos(delta_f))
    trail_y_f = -k_trail * c * ca.sin(delta_f)
    x_f = trail_x_f + k_trail * (exact_x_f - frozen(trail_x_f))
    y_f = trail_y_f + k_trail * (exact_y_f - frozen(trail_y_f))
    # (2)-(3) front wheel pure rolling gives the rear contact velocity in the body frame:
    # v_r + [0, 0, psidot] x [x_f, y_f, 0] = -omega_f r [cos(delta_f), sin(delta_f)]
    v_rx = -omega_f * r * ca.cos(delta_f) + psidot * y_f
    v_ry = -psidot * x_f - omega_f * r * ca.sin(delta_f)
    v_r = ca.vertcat(v_rx, v_ry, 0)
    # (4)-(6) COM position, velocity and acceleration; the body frame yaws at [0, 0, psidot]
    yaw = ca.vertcat(0, 0, psidot)
    r_rg_paper = ca.vertcat(a, h * ca.sin(phi), -h * ca.cos(phi))
    r_rg = r_rg_paper + k_trail * (exact_r_rg - frozen(r_rg_paper))
    # The COM's moment arms from the rear contact: ahead, beside (paper: h sin(phi)), above.
    arm_x, arm_y, arm_z = r_rg[0], r_rg[1], -r_rg[2]
    v_g = v_r + d_dt(r_rg) + ca.cross(yaw, r_rg)
    a_g = d_dt(v_g) + ca.cross(yaw, v_g)
    a_gx, a_gy, a_gz = a_g[0], a_g[1], a_g[2]
    # (11)-(12) normal forces from the z force balance and the pitch moment balance
    # about the rear contact (the paper's: x_f = b and arms a, h cos(phi))
    N_f = m * (arm_x * (g - a_gz) - arm_z * a_gx) / x_f
    N_r = m * ((x_f - arm_x) * (g - a_gz) + arm_z * a_gx) / x_f
    # (13)-(18) Coulomb friction at the sliding rear tyre (friction circle (mu N_r)^2),
    # opposing the contact's slip velocity [v_rx + omega_r r, v_ry]; the front force is
    # whatever the x/y force balance requires (the front rolls without slipping)
    slip_x, slip_y = v_rx + omega_r * r, v_ry
    slip = ca.sqrt(slip_x**2 + slip_y**2 + SLIP_EPS_M_S**2)
    f_rx = -mu * slip_x * N_r / slip
    f_ry = -mu * slip_y * N_r / slip
    f_fx = m * a_gx - f_rx
    f_fy = m * a_gy - f_ry
    # (19)-(21) roll, yaw and front-wheel equations, as residuals E = lhs - rhs. The paper's
    # roll equation has the rear wheel's gyroscopic moment only; front_gyro_factor = 1 adds
    # the front wheel's, whose spin axis is turned by delta_f (an extension, default off).
    gyro = I_r * omega_r * psidot * ca.cos(phi) + k_gyro_f * I_f * omega_f * psidot * ca.cos(
        delta_f
    ) * ca.cos(phi)
    # The front contact's lateral offset y_f (0 in the paper's model) adds the moments of
    # N_f about x and of f_fx about z; its x_f sets f_fy's yaw arm.
    residual = ca.vertcat(
        Ixx * acc[0] - ((N_f + N_r) * arm_y - N_f * y_f - (f_ry + f_fy) * arm_z + gyro),
        Izz * acc[1] - ((f_fx + f_rx) * arm_y - f_fx * y_f + f_fy * (x_f - arm_x) - f_ry * arm_x),
        I_f * acc[2] - (f_fx * r * ca.cos(delta_f) + f_fy * r * ca.sin(delta_f)),
    )

    def thawed(expr: ca.SX) -> ca.SX:  # the stand-ins back to (delta, phi): every output is in x, u, p
        return ca.substitute(expr, geo, ca.vertcat(delta, phi))

    residual = thawed(residual)
    a_g, delta_f, v_rx, v_ry, v_g = thawed(a_g), thawed(delta_f), thawed(v_rx), thawed(v_ry), thawed(v_g)
    x_f, y_f, r_rg, pitch = thawed(x_f), thawed(y_f), thawed(r_rg), thawed(pitch)
    N_f, N_r, f_rx, f_ry, f_fx, f_fy = (thawed(e) for e in (N_f, N_r, f_rx, f_ry, f_fx, f_fy))
    zero_acc = ca.DM.zeros(3)
    mass_matrix = ca.substitute(ca.jacobian(residual, acc), acc, zero_acc)
    forcing = -ca.substitute(residual, acc, zero_acc)
    acc_solved = ca.solve(mass_matrix, forcing)
    xdot = ca.vertcat(deltadot, phidot, acc_solved)

    def at_solution(expr: ca.SX) -> ca.SX:
        return ca.substitute(expr, acc, acc_solved)

    return DriftSymbols(
        x=x,
        u=u,
        p=p,
        acc=acc,
        residual=residual,
        mass_matrix=mass_matrix,
        forcing=forcing,
        xdot=xdot,
        forces=at_solution(ca.vertcat(N_f, N_r, f_rx, f_ry, f_fx, f_fy)),
        com_acceleration=at_solution(a_g),
        projected_steer=delta_f,
        rear_contact_velocity=ca.vertcat(v_rx, v_ry),
        com_velocity=v_g,
        front_contact=ca.vertcat(x_f, y_f),
        com_position=r_rg,
        pitch=k_trail * pitch,
    )


class DriftFunctions:
    """The model's CasADi Functions, all with signature ``(x, u, p)``; built once per process."""

    def __init__(self) -> None:
        s = build_symbols()
        self.symbols = s
        args, names = [s.x, s.u, s.p], ["x", "u", "p"]
        self.xdot = ca.Function("drift_xdot", args, [s.xdot], names, ["xdot"])
        self.mass_matrix = ca.Function("drift_M", args, [s.mass_matrix], names, ["M"])
        self.forcing = ca.Function("drift_F", args, [s.forcing], names, ["F"])
        self.forces = ca.Function("drift_forces", args, [s.forces], names, ["forces"])
        self.com_acceleration = ca.Function("drift_com_acc", args, [s.com_acceleration], names, ["a_g"])
        self.kinematics = ca.Function(
            "drift_kinematics",
            args,
            [s.projected_steer, s.rear_contact_velocity, s.com_velocity],
            names,
            ["delta_f", "v_r", "v_g"],
        )
        self.geometry = ca.Function(
            "drift_geometry",
            args,
            [s.front_contact, s.com_position, s.pitch],
            names,
            ["r_f", "r_g", "pitch"],
        )
        self.jacobians = ca.Function(
            "drift_jacobians",
            args,
            [ca.jacobian(s.xdot, s.x), ca.jacobian(s.xdot, s.u)],
            names,
            ["A", "B"],
        )


_FUNCTIONS: DriftFunctions | None = None


def drift_functions() -> DriftFunctions:
    """The process-wide :class:`DriftFunctions` (the symbolic build takes ~0.1 s, so once)."""
    global _FUNCTIONS
    if _FUNCTIONS is None:
        _FUNCTIONS = DriftFunctions()
    return _FUNCTIONS


def rear_slip_velocity(x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
    """The rear contact's slip velocity [v_rx + omega_r r, v_ry] (2,; body frame, m/s) at (x, u; p),
    from the model's own kinematics: the velocity its Coulomb rear force opposes (symbolic: SX or MX)."""
    _, v_r, _ = drift_functions().kinematics(x, u, p)
    return ca.vertcat(v_r[0] + u[1] * p[PARAM_NAMES.index("wheel_radius_m")], v_r[1])


class DriftModel:
    """The drift model bound to one set of vehicle parameters, with fast numeric calls.

    Arguments ``x`` (5,) and ``u`` (2,) are numpy-compatible sequences in the paper's
    convention; ``mu`` overrides the friction coefficient for one call (the friction
    estimator's hook). Results are numpy arrays.
    """

    def __init__(self, params: VehicleParams | None = None) -> None:
        self.params = params or DEFAULT_PARAMS
        self.functions = drift_functions()
        self.p = param_vector(self.params)

    def _p(self, mu: float | None) -> np.ndarray:
        return self.p if mu is None else param_vector(self.params, mu)

    def xdot(self, x, u, mu: float | None = None) -> np.ndarray:
        """State derivative xdot (5,): [deltadot, phidot, phiddot, psiddot, omegadot_f]."""
        return np.asarray(self.functions.xdot(x, u, self._p(mu))).ravel()

    def accelerations(self, x, u, mu: float | None = None) -> np.ndarray:
        """[phiddot (rad/s^2), psiddot (rad/s^2), omegadot_f (rad/s^2)]."""
        return self.xdot(x, u, mu)[2:]

    def mass_matrix(self, x, u, mu: float | None = None) -> np.ndarray:
        """M(x, u) (3, 3) of M [phiddot, psiddot, omegadot_f] = F."""
        return np.asarray(self.functions.mass_matrix(x, u, self._p(mu)))

    def forcing(self, x, u, mu: float | None = None) -> np.ndarray:
        """F(x, u) (3,) of M [phiddot, psiddot, omegadot_f] = F."""
        return np.asarray(self.functions.forcing(x, u, self._p(mu))).ravel()

    def contact_forces(self, x, u, mu: float | None = None) -> dict[str, float]:
        """Tyre forces (N) in the body frame: normal N_f, N_r; friction f_rx, f_ry, f_fx, f_fy."""
        values = np.asarray(self.functions.forces(x, u, self._p(mu))).ravel()
        return dict(zip(FORCE_NAMES, (float(v) for v in values)))

    def jacobians(self, x, u, mu: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A = d xdot / dx (5, 5) and B = d xdot / du (5, 2), exact (algorithmic differentiation)."""
        A, B = self.functions.jacobians(x, u, self._p(mu))
        return np.asarray(A), np.asarray(B)

    def com_acceleration(self, x, u, mu: float | None = None) -> np.ndarray:
        """a_g (3,) of the COM in m/s^2, components along the body axes (z down)."""
        return np.asarray(self.functions.com_acceleration(x, u, self._p(mu))).ravel()

    def geometry(self, x, u=(0.0, 0.0)) -> dict[str, np.ndarray | float]:
        """Front contact r_f = [x_f, y_f] (2,), COM position r_g (3,) (body frame, m) and the
        frame's pitch (rad, nose up) the model uses at x (see :func:`fork_geometry`)."""
        r_f, r_g, pitch = self.functions.geometry(x, u, self.p)
        return {"r_f": np.asarray(r_f).ravel(), "r_g": np.asarray(r_g).ravel(), "pitch": float(pitch)}

    def kinematics(self, x, u=(0.0, 0.0)) -> dict[str, np.ndarray | float]:
        """delta_f (rad), rear contact velocity v_r (2,) and COM velocity v_g (3,) in the body frame (m/s)."""
        delta_f, v_r, v_g = self.functions.kinematics(x, u, self.p)
        return {"delta_f": float(delta_f), "v_r": np.asarray(v_r).ravel(), "v_g": np.asarray(v_g).ravel()}
