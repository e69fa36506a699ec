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

from sttw_stack.equilibrium.types import ArrayOrFloat, Equilibrium, finish, validate_targets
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
    steer, yaw, scalar = validate_targets(steer_rad, yaw_rate_rad_s)
    params = params or DEFAULT_PARAMS
    mu_value = params.friction_coefficient if mu is None else float(mu)
    if not (math.isfinite(mu_value) and mu_value > 0.0):
        raise ValueError(f"mu: expected a positive friction coefficient, got {mu!r}")
    shape = steer.shape
    steer, yaw = steer.reshape(-1), yaw.reshape(-1)
    out = {name: np.empty(steer.size) for name in ("delta", "phi", "omega_f", "omega_r", "delta_r", "error")}
    iterations = np.empty(steer.size, dtype=int)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for lo in range(0, steer.size, CHUNK):
            part = slice(lo, lo + CHUNK)
            iterations[part] = _solve_right_turn(
                steer[part], yaw[part], params, mu_value, tol, max_iter, alpha, scheme, {k: v[part] for k, v in out.items()}
            )
        turn = np.sign(yaw)
        physical = (out["delta_r"] > 0.0) & (out["delta_r"] < np.pi) & np.isfinite(out["phi"])
        converged = physical & (out["error"] < tol)
        nan = np.where(physical, 1.0, np.nan)
    return finish(
        scalar,
        steer_rad=(turn * out["delta"] * nan).reshape(shape),
        roll_rad=(turn * out["phi"] * nan).reshape(shape),
        yaw_rate_rad_s=yaw.reshape(shape),
        front_wheel_rad_s=(out["omega_f"] * nan).reshape(shape),
        rear_wheel_rad_s=(out["omega_r"] * nan).reshape(shape),
        rear_slip_angle_rad=(turn * out["delta_r"] * nan).reshape(shape),
        converged=converged.reshape(shape),
        residual=out["error"].reshape(shape),
        iterations=iterations.reshape(shape),
        method="adesa",
    )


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
    return RightTurnConstants(**{f.name: (v[keep] if np.ndim(v) else v) for f in fields(c) for v in [getattr(c, f.name)]})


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
    t_prev = resid_prev = None
    for k in range(1, max_iter + 1):
        s = closed_form_pass(t, c, np.sqrt, np.cos)
        passes[active] = k
        done = ~(np.abs(s["tan_err"]) >= tan_tol)  # converged, or NaN (no geometry)
        if k == max_iter:
            done[:] = True
        if done.any():
            _write_results(out, active[done], t[done], {key: v[done] for key, v in s.items()}, _subset(c, done))
            keep = ~done
            if not keep.any():
                break
            active, t, c = active[keep], t[keep], _subset(c, keep)
            s = {key: v[keep] for key, v in s.items()}
            if t_prev is not None:
                t_prev, resid_prev = t_prev[keep], resid_prev[keep]
        if scheme == "published":
            t = np.tan(np.arctan(t) - alpha * np.arctan(s["tan_err"]))
            continue
        # Projection, accelerated by a secant step on t - P(t) = 0 once two passes exist
        # (same fixed point, fewer passes).
        resid = t - s["t_proj"]
        if t_prev is None:
            t_next = s["t_proj"]
        else:
            slope = (resid - resid_prev) / (t - t_prev)
            t_next = np.where(np.abs(slope) > 1e-300, t - resid / slope, s["t_proj"])
            t_next = np.where(np.isfinite(t_next), t_next, s["t_proj"])
        t_prev, resid_prev, t = t, resid, t_next
    return passes


def _write_results(out: dict[str, np.ndarray], idx: np.ndarray, t: np.ndarray, s: dict, c: RightTurnConstants) -> None:
    """The outputs of finished points ``idx`` from their last pass ``s`` at t = tan(delta_f)."""
    out["delta"][idx] = np.arctan(s["T"])
    out["phi"][idx] = s["phi"]
    out["omega_f"][idx], out["omega_r"][idx] = wheel_speeds(s, c)
    out["delta_r"][idx] = 0.5 * np.pi + np.arctan(t) - np.arcsin(s["q"])
    out["error"][idx] = np.abs(np.arctan(s["tan_err"]))
