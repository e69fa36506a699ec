"""NDESA: the numerical drifting equilibrium of the full model (paper Sec. III-A).

For a target steer delta and yaw rate psidot, an equilibrium has deltadot = phidot = 0 and
xdot = 0, i.e. F(x, u) = 0 with x = [delta, phi, 0, psidot, omega_f] and u = [0, omega_r]:
three equations in z = [phi, omega_f, omega_r]. They are solved by damped Newton on
CasADi-generated residuals and exact Jacobians, vectorised over targets (CasADi evaluates
column-stacked arguments point by point), warm-started from ADESA.

The equations also have roots that are not a drifting robot (|phi| > 90 deg, wheel speeds
of thousands of rad/s, wheels spinning backwards). Newton's steps are limited so that it
stays on the branch it starts from, and a root is only reported as converged when it is
physical (:func:`is_physical`).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from sttw_stack.core.params import DEFAULT_PARAMS, VehicleParams
from sttw_stack.equilibrium.analytical import (
    closed_form_pass,
    next_t,
    results,
    signed_constants,
    vehicle_values_of_vector,
)
from sttw_stack.equilibrium.ops import CASADI_OPS
from sttw_stack.equilibrium.types import (
    ArrayOrFloat,
    Equilibrium,
    finish,
    validate_targets,
)
from sttw_stack.model.compiled import BoundFunction, compiled_function
from sttw_stack.model.drift import (
    FORCE_NAMES,
    PARAM_NAMES,
    drift_functions,
    param_vector,
)

#: Largest |roll| (rad) of a physical equilibrium; beyond it the robot lies on the floor.
MAX_ROLL_RAD = math.radians(80.0)
#: Largest |wheel speed| (rad/s) of a physical equilibrium (100 m/s on a 0.1 m wheel).
MAX_WHEEL_RAD_S = 1000.0
#: Newton step limits that keep the iteration on its branch.
MAX_ROLL_STEP_RAD = 0.15
MAX_WHEEL_STEP_FRACTION = 0.5
#: Convergence: largest |model acceleration| at the root (rad/s^2).
ACC_TOL = 1e-9


#: Damped Newton steps per solver call (the CS grid needs 4-5 from ADESA; positive
#: steer near the end of its branch needs more, and failures are refined once more).
NEWTON_STEPS = 12
#: Newton passes of the symbolic ADESA warm start (ADESA meets 1e-12 on its third pass).
ADESA_PASSES = 3


def equilibrium_state(target: ca.SX, z: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The model's (x, u) at a candidate equilibrium: target = [delta, psidot], z = [phi,
    omega_f, omega_r]; x = [delta, phi, 0, psidot, omega_f], u = [0, omega_r]. NDESA's
    residual is the model's accelerations xdot[2:] there."""
    return ca.vertcat(target[0], z[0], 0, target[1], z[1]), ca.vertcat(0, z[2])


@lru_cache(maxsize=1)
def _newton_step() -> ca.Function:
    """ndesa_step(z, target, p) -> (z_next, moved): one damped Newton step on F(z) = 0 (the roll
    step and the relative wheel-speed steps limited, the direction kept); ``moved`` is 1 when
    the step's largest |dz_i| / (1 + |z_i|) exceeds 1e-13."""
    fns = drift_functions()
    p = fns.symbols.p
    target = ca.SX.sym("target", 2)
    z = ca.SX.sym("z", 3)
    x, u = equilibrium_state(target, z)
    G = fns.forcing(x, u, p)
    step = -ca.solve(ca.jacobian(G, z), G)
    ratio = ca.fmax(1.0, ca.fabs(step[0]) / MAX_ROLL_STEP_RAD)
    for i in (1, 2):
        ratio = ca.fmax(ratio, ca.fabs(step[i]) / (MAX_WHEEL_STEP_FRACTION * ca.fmax(ca.fabs(z[i]), 1.0)))
    z_next = z + step / ratio
    moved = ca.mmax(ca.fabs(step) / (1.0 + ca.fabs(z))) > 1e-13
    return ca.Function("ndesa_step", [z, target, p], [z_next, moved])


def prepare_ndesa() -> None:
    """Build NDESA's CasADi functions now (once per process; 40 ms), not at the first solve: a
    control loop's first reference must not pay for it (it made the first period 50 ms long)."""
    _solver_functions()


@lru_cache(maxsize=1)
def _solver_functions() -> tuple[ca.Function, ca.Function]:
    """(solve(target, p), refine(z0, target, p)) -> (z, acc, forces, steps), target = [delta, psidot].

    ``solve`` starts from ADESA computed symbolically (the same closed forms as
    :func:`~sttw_stack.equilibrium.analytical.adesa`); ``refine`` from a given z0. Both run
    :data:`NEWTON_STEPS` damped Newton steps on F(z) = 0; a step at a root is ~0, so a
    fixed count is harmless, and ``steps`` counts the steps that moved z. One CasADi call
    solves one target, and column-stacked arguments solve many.
    """
    fns = drift_functions()
    sym = fns.symbols
    p = sym.p
    target = ca.SX.sym("target", 2)

    def state(zz: ca.SX) -> tuple[ca.SX, ca.SX]:
        return equilibrium_state(target, zz)

    newton_step = _newton_step()

    def run(z0: ca.SX) -> list[ca.SX]:
        zk, steps = z0, 0
        for _ in range(NEWTON_STEPS):
            zk, moved_k = newton_step(zk, target, p)
            steps = steps + moved_k
        xk, uk = state(zk)
        return [zk, fns.xdot(xk, uk, p)[2:], fns.forces(xk, uk, p), steps]

    # The warm start: ADESA's Newton passes on the same closed forms, without its stop test
    # or its masking of non-drifts (Newton may still find a root from a point ADESA rejects).
    turn = ca.sign(target[1])
    consts = signed_constants(
        target[0], target[1], vehicle_values_of_vector(p, PARAM_NAMES, CASADI_OPS), CASADI_OPS
    )
    t = consts.T_target
    for _ in range(ADESA_PASSES):
        t = next_t(t, closed_form_pass(t, consts, CASADI_OPS), consts, "newton", 1.0, CASADI_OPS)
    warm = results(t, closed_form_pass(t, consts, CASADI_OPS), consts, CASADI_OPS)
    z_adesa = ca.vertcat(turn * warm["phi"], warm["omega_f"], warm["omega_r"])
    # One packed output (z, acc, forces, steps: OUT_ROWS rows) costs one conversion per call.
    solve = ca.Function("ndesa_solve", [target, p], [ca.vertcat(*run(z_adesa))], ["target", "p"], ["out"])
    z0 = ca.SX.sym("z0", 3)
    refine = ca.Function(
        "ndesa_refine", [z0, target, p], [ca.vertcat(*run(z0))], ["z0", "target", "p"], ["out"]
    )
    return solve, refine


#: Row slices of the solver functions' packed output.
Z_ROWS, ACC_ROWS, FORCE_ROWS, STEP_ROW = (
    slice(0, 3),
    slice(3, 6),
    slice(6, 6 + len(FORCE_NAMES)),
    6 + len(FORCE_NAMES),
)


def _unpack(out: ca.DM, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(z (3, n), acc (3, n), forces (6, n), steps (n,)) from a packed solver output."""
    values = np.asarray(out).reshape(-1, n)
    return values[Z_ROWS].copy(), values[ACC_ROWS].copy(), values[FORCE_ROWS].copy(), values[STEP_ROW].copy()


@lru_cache(maxsize=64)
def _param_dm(params: VehicleParams, mu: float | None) -> ca.DM:
    """The parameter vector as a CasADi DM, cached per (params, mu): it is rebuilt on every call otherwise."""
    return ca.DM(param_vector(params, mu))


def is_physical(roll: np.ndarray, omega_f: np.ndarray, omega_r: np.ndarray) -> np.ndarray:
    """Whether roots are a drifting robot: upright enough, plausible speeds, both wheels rolling forward."""
    with np.errstate(invalid="ignore"):
        return (
            (np.abs(roll) < MAX_ROLL_RAD)
            & (omega_f < 0.0)
            & (omega_r < 0.0)
            & (np.abs(omega_f) < MAX_WHEEL_RAD_S)
            & (np.abs(omega_r) < MAX_WHEEL_RAD_S)
        )


def ndesa(
    steer_rad: ArrayOrFloat,
    yaw_rate_rad_s: ArrayOrFloat,
    params: VehicleParams | None = None,
    *,
    mu: float | None = None,
    initial_guess: Equilibrium | None = None,
) -> Equilibrium:
    """Equilibrium of the full drift model for target steer (rad) and yaw rate (rad/s).

    Scalars in, scalars out; arrays in, arrays out. The warm start is ADESA's solution,
    or ``initial_guess`` if given (an :class:`Equilibrium` broadcastable to the targets,
    e.g. the neighbour on a curve, so that continuation stays on its branch), with ADESA
    as the second try. Points that do not converge get more Newton steps first. Points that do not converge to
    a physical root come back as NaN with ``converged`` False. ``residual`` is the largest |model
    acceleration| at the returned point (rad/s^2). Raises
    :class:`~sttw_stack.equilibrium.types.EquilibriumInputError` for invalid targets.
    """
    steer, yaw, scalar = validate_targets(steer_rad, yaw_rate_rad_s)
    params = params or DEFAULT_PARAMS
    n = steer.size
    shape = steer.shape
    steer_flat, yaw_flat = steer.reshape(-1), yaw.reshape(-1)

    targets = ca.DM([steer_flat[0], yaw_flat[0]]) if n == 1 else ca.DM(np.vstack([steer_flat, yaw_flat]))
    p_dm = _param_dm(params, mu)
    if n > 1:
        p_dm = ca.repmat(p_dm, 1, n)
    solve, refine = _solver_functions()
    guess = _guess_vector(initial_guess, steer_flat.shape) if initial_guess is not None else None
    if guess is None:
        z, acc, forces, steps = _unpack(solve(targets, p_dm), n)
    else:  # the caller's guess first: continuation along a curve must stay on its branch
        z, acc, forces, steps = _unpack(refine(ca.DM(np.nan_to_num(guess)), targets, p_dm), n)
    iterations = steps.astype(int)
    residual, converged = _assess(z, acc)
    # Where that failed: more steps from where it stopped (slow convergence near the end of a
    # branch), then a fresh start from ADESA if the first start was the caller's guess.
    for restart in ("more", "adesa") if guess is not None else ("more",):
        retry = np.flatnonzero(~converged)
        if retry.size == 0:
            break
        cols = retry.tolist()
        p_cols = p_dm[:, cols] if n > 1 else p_dm
        if restart == "more":
            out = refine(ca.DM(np.nan_to_num(z[:, retry])), targets[:, cols], p_cols)
        else:
            out = solve(targets[:, cols], p_cols)
        z_r, acc_r, forces_r, steps_r = _unpack(out, retry.size)
        res_r, conv_r = _assess(z_r, acc_r)
        idx = retry[conv_r]
        z[:, idx], acc[:, idx], forces[:, idx] = z_r[:, conv_r], acc_r[:, conv_r], forces_r[:, conv_r]
        iterations[retry] += steps_r.astype(int)
        residual[idx], converged[idx] = res_r[conv_r], conv_r[conv_r]
    nan = np.where(converged, 1.0, np.nan)

    def shaped(values: np.ndarray) -> np.ndarray:
        return values.reshape(shape)

    f_rx, f_ry = forces[FORCE_NAMES.index("f_rx")], forces[FORCE_NAMES.index("f_ry")]
    return finish(
        scalar,
        steer_rad=shaped(steer_flat * nan),
        roll_rad=shaped(z[0] * nan),
        yaw_rate_rad_s=shaped(yaw_flat.copy()),
        front_wheel_rad_s=shaped(z[1] * nan),
        rear_wheel_rad_s=shaped(z[2] * nan),
        rear_slip_angle_rad=shaped(np.arctan2(f_ry, f_rx) * nan),
        converged=shaped(converged),
        residual=shaped(residual),
        iterations=shaped(iterations),
        method="ndesa",
    )


def _assess(z: np.ndarray, acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(residual, converged) of candidate roots z (3, n) with model accelerations acc (3, n)."""
    with np.errstate(invalid="ignore"):
        residual = np.max(np.abs(acc), axis=0)
        residual[~np.all(np.isfinite(z), axis=0)] = np.nan
        converged = (residual < ACC_TOL) & is_physical(z[0], z[1], z[2])
    return residual, converged


def _guess_vector(initial_guess: Equilibrium, shape: tuple[int, ...]) -> np.ndarray:
    """[phi, omega_f, omega_r] (3, n) of a guess broadcast to the targets."""
    return np.vstack(
        [
            np.broadcast_to(np.asarray(getattr(initial_guess, name), dtype=float), shape).reshape(-1)
            for name in ("roll_rad", "front_wheel_rad_s", "rear_wheel_rad_s")
        ]
    )


#: Newton steps of one :class:`NdesaContinuation` call (from the previous period's root, 1e-4
#: away when mu moved 2.5e-4, Newton's quadratic convergence reaches round-off in two or three).
CONTINUATION_STEPS = 3
#: A continuation is taken only if its last step moved z by at most this (relative, as ``moved``):
#: the root is then round-off away. Otherwise the caller solves by :func:`ndesa`.
CONTINUATION_TOL = 1e-8


@lru_cache(maxsize=1)
def _continuation_function() -> ca.Function:
    """in = [z0 (3), target (2), p] -> out = [z (3), last step's max |dz_i| / (1 + |z_i|), the model's
    accelerations at z (3)]: :data:`CONTINUATION_STEPS` of NDESA's damped Newton steps from z0."""
    n_p = drift_functions().symbols.p.numel()
    flat = ca.SX.sym("in", 5 + n_p)
    z, target, p = flat[:3], flat[3:5], flat[5:]
    newton_step = _newton_step()
    z_prev = z
    for _ in range(CONTINUATION_STEPS):
        z_prev, z = z, newton_step(z, target, p)[0]
    x, u = equilibrium_state(target, z)
    moved = ca.mmax(ca.fabs(z - z_prev) / (1.0 + ca.fabs(z_prev)))
    out = ca.vertcat(z, moved, drift_functions().xdot(x, u, p)[2:])
    return ca.Function("sttw_ndesa_continuation", [flat], [out], {"cse": True})


class NdesaContinuation:
    """NDESA's root for a target from a nearby root (the previous period's), in one compiled call.

    :data:`CONTINUATION_STEPS` of NDESA's own Newton steps through a :class:`casadi.FunctionBuffer`
    (no conversions; the function compiled and cached, :func:`sttw_stack.model.compiled.compiled_function`).
    The result is NDESA's root to round-off (measured within 1e-14 of :func:`ndesa`) when the
    last step was below :data:`CONTINUATION_TOL`, the accelerations below :data:`ACC_TOL` and
    the root physical; otherwise the call returns None and the caller solves by :func:`ndesa`.
    """

    def __init__(self) -> None:
        self._fn = BoundFunction(compiled_function(_continuation_function()))
        self._in, self._out = self._fn.arg, self._fn.res

    def __call__(
        self, z0: np.ndarray, steer_rad: float, yaw_rate_rad_s: float, p: np.ndarray
    ) -> np.ndarray | None:
        """[roll, omega_f, omega_r] of the root near ``z0`` for the target, model parameters ``p``; or
        None."""
        buf_in, out = self._in, self._out
        buf_in[:3], buf_in[3], buf_in[4], buf_in[5:] = z0, steer_rad, yaw_rate_rad_s, p
        self._fn.eval()
        roll, omega_f, omega_r, moved, *acc = out.tolist()
        converged = moved <= CONTINUATION_TOL and max(abs(a) for a in acc) < ACC_TOL
        # is_physical, on floats (a tenth of the call's time on arrays)
        if not (
            converged
            and abs(roll) < MAX_ROLL_RAD
            and -MAX_WHEEL_RAD_S < omega_f < 0.0
            and -MAX_WHEEL_RAD_S < omega_r < 0.0
        ):
            return None
        return np.array([roll, omega_f, omega_r])
