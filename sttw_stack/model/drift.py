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

from sttw_stack.params import DEFAULT_PARAMS, VehicleParams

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
STATE_NAMES: tuple[str, ...] = ("steer_rad", "roll_rad", "roll_rate_rad_s", "yaw_rate_rad_s", "front_wheel_rad_s")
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
    delta_f = ca.atan(ca.tan(delta) * ca.cos(lam) / ca.cos(phi))
    # Front contact point in the body frame. The paper fixes it at (b, 0); with
    # trail_geometry_factor = 1 it trails the steering axis' ground point (b + c, 0) by c
    # along the wheel heading, so steering moves it (an extension, default off).
    x_f = b + k_trail * c * (1.0 - ca.cos(delta_f))
    y_f = -k_trail * c * ca.sin(delta_f)
    # (2)-(3) front wheel pure rolling gives the rear contact velocity in the body frame:
    # v_r + [0, 0, psidot] x [x_f, y_f, 0] = -omega_f r [cos(delta_f), sin(delta_f)]
    v_rx = -omega_f * r * ca.cos(delta_f) + psidot * y_f
    v_ry = -psidot * x_f - omega_f * r * ca.sin(delta_f)
    v_r = ca.vertcat(v_rx, v_ry, 0)
    # (4)-(6) COM position, velocity and acceleration; the body frame yaws at [0, 0, psidot]
    yaw = ca.vertcat(0, 0, psidot)
    r_rg = ca.vertcat(a, h * ca.sin(phi), -h * ca.cos(phi))
    v_g = v_r + d_dt(r_rg) + ca.cross(yaw, r_rg)
    a_g = d_dt(v_g) + ca.cross(yaw, v_g)
    a_gx, a_gy, a_gz = a_g[0], a_g[1], a_g[2]
    # (11)-(12) normal forces from the z force balance and the pitch moment balance
    # (x_f = b in the paper's model)
    N_f = m * (a * (g - a_gz) - h * a_gx * ca.cos(phi)) / x_f
    N_r = m * ((x_f - a) * (g - a_gz) + h * a_gx * ca.cos(phi)) / x_f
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
    gyro = I_r * omega_r * psidot * ca.cos(phi) + k_gyro_f * I_f * omega_f * psidot * ca.cos(delta_f) * ca.cos(phi)
    # The front contact's lateral offset y_f (0 in the paper's model) adds the moments of
    # N_f about x and of f_fx about z; its x_f sets f_fy's yaw arm.
    residual = ca.vertcat(
        Ixx * acc[0] - ((N_f + N_r) * h * ca.sin(phi) - N_f * y_f - (f_ry + f_fy) * h * ca.cos(phi) + gyro),
        Izz * acc[1] - ((f_fx + f_rx) * h * ca.sin(phi) - f_fx * y_f + f_fy * (x_f - a) - f_ry * a),
        I_f * acc[2] - (f_fx * r * ca.cos(delta_f) + f_fy * r * ca.sin(delta_f)),
    )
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

    def kinematics(self, x, u=(0.0, 0.0)) -> dict[str, np.ndarray | float]:
        """delta_f (rad), rear contact velocity v_r (2,) and COM velocity v_g (3,) in the body frame (m/s)."""
        delta_f, v_r, v_g = self.functions.kinematics(x, u, self.p)
        return {"delta_f": float(delta_f), "v_r": np.asarray(v_r).ravel(), "v_g": np.asarray(v_g).ravel()}
