"""ADESA: the paper's analytical drifting equilibrium solving algorithm (Sec. III-B, Alg. 1).

The paper's closed forms are written for one turn direction and give magnitudes. Here
they are evaluated for a right turn (psidot > 0) in the project's signed convention and
mirrored for left turns: (delta, psidot) -> (-delta, -psidot) maps an equilibrium
(phi, omega_f, omega_r, delta_r) to (-phi, omega_f, omega_r, -delta_r).

Right turn, rear contact at the origin, front contact at (b, 0), turn centre C = R_r
(cos delta_r, sin delta_r) in body coordinates (x forward, y right):

    R_r = mu g / psidot^2                                   (eq. 28)
    delta_r = pi/2 + delta_f - asin(b cos(delta_f) / R_r)   (eq. 29, signed: the triangle
                                                             rear-front-C has angle pi/2 - delta_f at the front)
    V = psidot R_r   (rear contact speed, perpendicular to the line to C)
    omega_r = -V / (r sin delta_r),  omega_f = -V sin(delta_r) / (r cos delta_f)   (eqs. 30-31)
    phi = (m V sin(delta_r) h psidot - I_r omega_r psidot) / (m h^2 psidot^2 + m g h)  (eq. 32)
    delta = atan(tan(delta_f) cos(phi) / cos(lambda))       (eq. 33)

Algorithm 1 finds the projected steer delta_f whose delta equals the target. Two update
rules are offered; both stop when |delta - delta_target| < tol, so both return the same
fixed point:

- ``"published"``: the paper's delta_f <- delta_f - alpha (delta - delta_target).
- ``"projection"`` (default): delta_f <- atan(tan(delta_target) cos(lambda) / cos(phi)),
  i.e. eq. 33 inverted with the latest roll. Its contraction factor is of the order of
  phi * dphi/ddelta_f (about 1e-2) instead of about 0.1, so it needs 3-4 passes, not 12.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from sttw_stack.equilibrium.types import ArrayOrFloat, Equilibrium, finish, validate_scalar_targets, validate_targets
from sttw_stack.params import DEFAULT_PARAMS, VehicleParams

SCHEMES = ("projection", "published")
#: Points per chunk: small enough that every temporary stays in the CPU cache.
CHUNK = 4096


def adesa(
    steer_rad: ArrayOrFloat,
    yaw_rate_rad_s: ArrayOrFloat,
    params: VehicleParams | None = None,
    *,
    mu: float | None = None,
    tol: float = 1e-12,
    max_iter: int = 100,
    alpha: float = 1.0,
    scheme: str = "projection",
) -> Equilibrium:
    """Approximate drifting equilibrium for target steer (rad) and yaw rate (rad/s).

    Scalars in, scalars out; arrays (broadcast together) in, arrays out. ``mu`` overrides
    ``params.friction_coefficient``; ``tol`` bounds |delta - delta_target| (rad) at the
    returned point. Targets with no ADESA equilibrium (the turn-centre triangle has no
    solution, e.g. small yaw rates with positive steer) come back as NaN with
    ``converged`` False. Raises :class:`EquilibriumInputError` for NaN, |steer| >= 90 deg
    or zero yaw rate, and ValueError for a bad ``scheme`` or ``mu``.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"scheme: expected one of {', '.join(SCHEMES)}, got {scheme!r}")
    params = params or DEFAULT_PARAMS
    mu_value = params.friction_coefficient if mu is None else float(mu)
    if not (math.isfinite(mu_value) and mu_value > 0.0):
        raise ValueError(f"mu: expected a positive friction coefficient, got {mu!r}")
    if np.ndim(steer_rad) == 0 and np.ndim(yaw_rate_rad_s) == 0:
        steer_f, yaw_f = validate_scalar_targets(steer_rad, yaw_rate_rad_s)
        return _adesa_scalar(steer_f, yaw_f, params, mu_value, tol, max_iter, alpha, scheme)
    steer, yaw, scalar = validate_targets(steer_rad, yaw_rate_rad_s)
    shape = steer.shape
    steer, yaw = steer.reshape(-1), yaw.reshape(-1)
    out = {name: np.empty(steer.size) for name in RESULTS}
    iterations = np.empty(steer.size, dtype=int)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for lo in range(0, steer.size, CHUNK):
            part = slice(lo, lo + CHUNK)
            iterations[part] = _solve_right_turn(
                steer[part], yaw[part], params, mu_value, tol, max_iter, alpha, scheme, {k: v[part] for k, v in out.items()}
            )
        fields_out = _assemble(out, yaw, tol, _ARRAY_OPS)
    return finish(scalar, **{k: np.reshape(v, shape) for k, v in fields_out.items()},
                  iterations=iterations.reshape(shape), method="adesa")


class _ArrayOps:
    """numpy operations for the array path (NaN where the math has no value)."""

    # staticmethod: numpy's dispatching wrappers are plain functions and would bind as methods
    sqrt, cos, tan, arctan = staticmethod(np.sqrt), staticmethod(np.cos), staticmethod(np.tan), staticmethod(np.arctan)
    arcsin, where, isfinite = staticmethod(np.arcsin), staticmethod(np.where), staticmethod(np.isfinite)
    sign = staticmethod(np.sign)

    @staticmethod
    def div(a, b):
        return a / b


class _FloatOps:
    """The same operations on Python floats, ~20x cheaper than numpy on one element."""

    cos, tan, arctan = staticmethod(math.cos), staticmethod(math.tan), staticmethod(math.atan)
    isfinite = staticmethod(math.isfinite)

    @staticmethod
    def sqrt(x: float) -> float:
        return math.sqrt(x) if x >= 0.0 else math.nan

    @staticmethod
    def arcsin(x: float) -> float:
        return math.asin(x) if -1.0 <= x <= 1.0 else math.nan

    @staticmethod
    def where(cond: bool, a: float, b: float) -> float:
        return a if cond else b

    @staticmethod
    def sign(x: float) -> float:
        return math.copysign(1.0, x)

    @staticmethod
    def div(a: float, b: float) -> float:
        return a / b if b != 0.0 else math.nan


_ARRAY_OPS, _FLOAT_OPS = _ArrayOps(), _FloatOps()
#: The per-target results of a solve, before mirroring.
RESULTS = ("delta", "phi", "omega_f", "omega_r", "delta_r", "error")


def _adesa_scalar(steer: float, yaw: float, params: VehicleParams, mu: float, tol: float, max_iter: int,
                  alpha: float, scheme: str) -> Equilibrium:
    """One target with Python floats: the same passes, update and stopping test as the array path."""
    ops = _FLOAT_OPS
    turn = ops.sign(yaw)
    c = right_turn_constants(
        turn * steer, abs(yaw), params.mass_kg, params.com_height_m, params.wheel_radius_m,
        params.wheelbase_m, params.gravity_m_s2, params.rear_wheel_inertia_kg_m2,
        math.cos(params.caster_rad), mu, math.tan, params.front_wheel_inertia_kg_m2, params.front_gyro_factor,
    )
    tan_tol = math.tan(tol)
    t, history = c.T_target, (None, None)
    for k in range(1, max_iter + 1):
        s = closed_form_pass(t, c, ops.sqrt, ops.cos)
        if not abs(s["tan_err"]) >= tan_tol or k == max_iter:  # converged, or NaN (no geometry)
            break
        t, history = _next_t(t, s, history, scheme, alpha, ops)
    out = _assemble(_results(t, s, c, ops), yaw, tol, ops)
    return Equilibrium(iterations=k, method="adesa", **out)


@dataclass(frozen=True)
class RightTurnConstants:
    """Per-target constants of the closed forms, for the target mirrored to a right turn.

    Built from numbers (numpy) or CasADi symbols alike: only arithmetic is used.
    """

    V: Any  # rear contact speed psidot R_r = mu g / psidot (m/s)
    k: Any  # b / R_r
    A: Any  # phi = A sin(delta_r) + B / sin(delta_r)  (eq. 32 with eq. 30 inserted)
    B: Any
    T_target: Any  # tan(delta_target) of the mirrored target
    cos_lam: Any
    r: Any


def right_turn_constants(
    target_steer, w, m, h, r, b, g, I_r, cos_lam, mu, tan, I_f=0.0, front_gyro_factor=0.0
) -> RightTurnConstants:
    """Constants for mirrored target steer ``target_steer`` (rad) and yaw rate ``w`` > 0 (rad/s).

    With ``front_gyro_factor`` k > 0 the roll balance (eq. 32) also carries the front
    wheel's gyroscopic moment k I_f omega_f psidot cos(delta_f); with eq. 31 inserted,
    omega_f cos(delta_f) = -V sin(delta_r) / r, so it only adds k I_f V w / (r D) to A.
    """
    V = mu * g / w
    D = m * h * (h * w * w + g)
    return RightTurnConstants(
        V=V,
        k=b * w * w / (mu * g),
        A=(m * V * h * w + front_gyro_factor * I_f * V * w / r) / D,
        B=I_r * V * w / (r * D),
        T_target=tan(target_steer),
        cos_lam=cos_lam,
        r=r,
    )


def closed_form_pass(t, c: RightTurnConstants, sqrt, cos) -> dict[str, Any]:
    """One pass of eqs. 28-33 at t = tan(delta_f), evaluated algebraically.

    With gamma = asin(b cos(delta_f) / R_r), sin(delta_r) = cos(delta_f - gamma) =
    cos(delta_f) cos(gamma) + sin(delta_f) sin(gamma): two square roots and one cosine.
    ``tan_err`` is tan(delta - delta_target) (the stopping test without an arctangent) and
    ``t_proj`` the projection update tan(delta_target) cos(lambda) / cos(phi).
    Works on numpy arrays (``sqrt=np.sqrt``) and CasADi symbols (``sqrt=casadi.sqrt``).
    """
    cos_df = 1.0 / sqrt(1.0 + t * t)
    q = c.k * cos_df  # sin(gamma); > 1 means no turn-centre triangle
    sin_dr = cos_df * sqrt(1.0 - q * q) + t * cos_df * q
    phi = c.A * sin_dr + c.B / sin_dr
    cos_phi = cos(phi)
    T = t * cos_phi / c.cos_lam  # tan(delta) of this pass (eq. 33)
    return {
        "cos_df": cos_df,
        "q": q,
        "sin_dr": sin_dr,
        "phi": phi,
        "T": T,
        "tan_err": (T - c.T_target) / (1.0 + T * c.T_target),
        "t_proj": c.T_target * c.cos_lam / cos_phi,
    }


def wheel_speeds(s: dict[str, Any], c: RightTurnConstants) -> tuple[Any, Any]:
    """(omega_f, omega_r) (rad/s) of a pass ``s`` of :func:`closed_form_pass` (eqs. 30-31)."""
    return -c.V * s["sin_dr"] / (c.r * s["cos_df"]), -c.V / (c.r * s["sin_dr"])


def _subset(c: RightTurnConstants, keep: np.ndarray) -> RightTurnConstants:
    """The constants of the points selected by ``keep`` (per-point arrays are indexed, scalars kept)."""
    values = {f.name: getattr(c, f.name) for f in fields(c)}
    return RightTurnConstants(**{name: (v[keep] if np.ndim(v) else v) for name, v in values.items()})


def _solve_right_turn(
    steer: np.ndarray,
    yaw: np.ndarray,
    params: VehicleParams,
    mu: float,
    tol: float,
    max_iter: int,
    alpha: float,
    scheme: str,
    out: dict[str, np.ndarray],
) -> np.ndarray:
    """Algorithm 1 on one chunk, mirrored to a right turn; writes the results into ``out``.

    Each point stops on its own as soon as |delta - delta_target| < tol (tested as
    |tan(delta - delta_target)| < tan(tol)), has no geometry (NaN), or reaches ``max_iter``;
    later passes only carry the points still iterating, so a point's result and pass count
    never depend on the other targets of the batch (near the edge of the drift region the
    fixed point can wander for all ``max_iter`` passes). Returns the passes of each point.
    """
    turn = np.sign(yaw)
    c = right_turn_constants(
        turn * steer, np.abs(yaw), params.mass_kg, params.com_height_m, params.wheel_radius_m,
        params.wheelbase_m, params.gravity_m_s2, params.rear_wheel_inertia_kg_m2,
        math.cos(params.caster_rad), mu, np.tan, params.front_wheel_inertia_kg_m2, params.front_gyro_factor,
    )
    tan_tol = math.tan(tol)
    passes = np.zeros(steer.size, dtype=int)
    active = np.arange(steer.size)
    t = c.T_target.copy()  # Algorithm 1 starts from delta_f = delta_target
    history = (None, None)  # the previous t and residual, for the secant step
    for k in range(1, max_iter + 1):
        s = closed_form_pass(t, c, np.sqrt, np.cos)
        passes[active] = k
        done = ~(np.abs(s["tan_err"]) >= tan_tol)  # converged, or NaN (no geometry)
        if k == max_iter:
            done[:] = True
        if done.all():  # the usual case: the whole chunk converges on the same pass, no copies
            for name, values in _results(t, s, c, _ARRAY_OPS).items():
                out[name][active] = values
            break
        if done.any():
            finished = _results(t[done], {key: v[done] for key, v in s.items()}, _subset(c, done), _ARRAY_OPS)
            for name, values in finished.items():
                out[name][active[done]] = values
            keep = ~done
            if not keep.any():
                break
            active, t, c = active[keep], t[keep], _subset(c, keep)
            s = {key: v[keep] for key, v in s.items()}
            if history[0] is not None:
                history = (history[0][keep], history[1][keep])
        t, history = _next_t(t, s, history, scheme, alpha, _ARRAY_OPS)
    return passes


def _next_t(t, s: dict, history: tuple, scheme: str, alpha: float, ops) -> tuple:
    """The next t = tan(delta_f) and the secant history, for arrays and floats alike.

    "published": Algorithm 1's delta_f <- delta_f - alpha (delta - delta_target).
    "projection": t <- tan(delta_target) cos(lambda) / cos(phi), accelerated by a secant step
    on t - P(t) = 0 once two passes exist (same fixed point, fewer passes).
    """
    if scheme == "published":
        return ops.tan(ops.arctan(t) - alpha * ops.arctan(s["tan_err"])), history
    t_prev, resid_prev = history
    resid = t - s["t_proj"]
    if t_prev is None:
        t_next = s["t_proj"]
    else:
        slope = ops.div(resid - resid_prev, t - t_prev)
        secant = t - ops.div(resid, ops.where(ops.isfinite(slope), slope, 1.0))
        t_next = ops.where(ops.isfinite(slope) & ops.isfinite(secant), secant, s["t_proj"])
    return t_next, (t, resid)


def _results(t, s: dict, c: RightTurnConstants, ops) -> dict:
    """:data:`RESULTS` of points whose last pass ``s`` was at t = tan(delta_f) (right turn)."""
    omega_f, omega_r = wheel_speeds(s, c)
    return {
        "delta": ops.arctan(s["T"]),
        "phi": s["phi"],
        "omega_f": omega_f,
        "omega_r": omega_r,
        "delta_r": 0.5 * math.pi + ops.arctan(t) - ops.arcsin(s["q"]),
        "error": abs(ops.arctan(s["tan_err"])),
    }


def _assemble(res: dict, yaw, tol: float, ops) -> dict:
    """Mirror right-turn results back to the target's turn and mask points with no drift.

    A drift needs the turn centre on the turn's side of the robot: 0 < delta_r < pi.
    """
    turn = ops.sign(yaw)
    physical = (res["delta_r"] > 0.0) & (res["delta_r"] < math.pi) & ops.isfinite(res["phi"])
    nan = ops.where(physical, 1.0, math.nan)
    return {
        "steer_rad": turn * res["delta"] * nan,
        "roll_rad": turn * res["phi"] * nan,
        "yaw_rate_rad_s": yaw,
        "front_wheel_rad_s": res["omega_f"] * nan,
        "rear_wheel_rad_s": res["omega_r"] * nan,
        "rear_slip_angle_rad": turn * res["delta_r"] * nan,
        "converged": physical & (res["error"] < tol),
        "residual": res["error"],
    }
