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
- ``"newton"`` (default): Newton's method on tan(delta(delta_f)) = tan(delta_target) with
  the closed forms' exact derivative (:func:`next_t`). From Algorithm 1's start it meets
  tol = 1e-12 on the third pass over the paper's range (the published rule needs about 12).

Batches of :data:`~sttw_stack.equilibrium.adesa_kernel.MIN_POINTS` or more targets run the
same passes compiled (:mod:`sttw_stack.equilibrium.adesa_kernel`), generated from the
functions below, not rewritten.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from sttw_stack.equilibrium.ops import ARRAY_OPS, FLOAT_OPS
from sttw_stack.equilibrium.ops import even_series as _even_series
from sttw_stack.equilibrium.types import (
    ArrayOrFloat,
    Equilibrium,
    broadcast_targets,
    finish,
    validate_scalar_targets,
    validate_targets,
)  # fmt: skip
from sttw_stack.params import DEFAULT_PARAMS, VehicleParams

SCHEMES = ("newton", "published")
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
    scheme: str = "newton",
    backend: str = "auto",
    threads: int | None = None,
) -> Equilibrium:
    """Approximate drifting equilibrium for target steer (rad) and yaw rate (rad/s).

    Scalars in, scalars out; arrays (broadcast together) in, arrays out. ``mu`` overrides
    ``params.friction_coefficient``; ``tol`` bounds |delta - delta_target| (rad) at the
    returned point. Targets with no ADESA equilibrium (the turn-centre triangle has no
    solution, e.g. small yaw rates with positive steer) come back as NaN with
    ``converged`` False. Raises :class:`EquilibriumInputError` for NaN, |steer| >= 90 deg
    or zero yaw rate, and ValueError for a bad ``scheme``, ``backend`` or ``mu``.

    ``backend``: "auto" runs batches of :data:`~sttw_stack.equilibrium.adesa_kernel.MIN_POINTS`
    or more targets (Newton scheme) in the compiled kernel when a C compiler is available,
    the rest in numpy / Python floats; "numpy" never compiles; "compiled" always uses the
    kernel (RuntimeError when it cannot be built). All give the same results to rounding.
    ``threads``: how many threads the compiled kernel may use (default: every core, or
    $STTW_ADESA_THREADS); results do not depend on it.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"scheme: expected one of {', '.join(SCHEMES)}, got {scheme!r}")
    params = params or DEFAULT_PARAMS
    mu_value = params.friction_coefficient if mu is None else float(mu)
    if not (math.isfinite(mu_value) and mu_value > 0.0):
        raise ValueError(f"mu: expected a positive friction coefficient, got {mu!r}")
    if not (isinstance(max_iter, (int, np.integer)) and 1 <= max_iter <= 1_000_000):
        raise ValueError(f"max_iter: expected an integer in 1..1000000, got {max_iter!r}")
    if not (math.isfinite(tol) and tol > 0.0):
        raise ValueError(f"tol: expected a positive tolerance (rad), got {tol!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if threads is not None and not (isinstance(threads, (int, np.integer)) and threads >= 1):
        raise ValueError(f"threads: expected a positive integer, got {threads!r}")
    if np.ndim(steer_rad) == 0 and np.ndim(yaw_rate_rad_s) == 0 and backend != "compiled":
        steer_f, yaw_f = validate_scalar_targets(steer_rad, yaw_rate_rad_s)
        return _adesa_scalar(steer_f, yaw_f, params, mu_value, tol, max_iter, alpha, scheme)
    if backend != "numpy" and scheme == "newton":
        compiled = _adesa_compiled(steer_rad, yaw_rate_rad_s, params, mu_value, tol, max_iter,
                                   backend == "compiled", threads)
        if compiled is not None:
            return compiled
    steer, yaw, scalar = validate_targets(steer_rad, yaw_rate_rad_s)
    shape = steer.shape
    steer, yaw = steer.reshape(-1), yaw.reshape(-1)
    out = {name: np.empty(steer.size) for name in RESULTS}
    iterations = np.empty(steer.size, dtype=np.int32)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for lo in range(0, steer.size, CHUNK):
            part = slice(lo, lo + CHUNK)
            iterations[part] = _solve_right_turn(
                steer[part], yaw[part], params, mu_value, tol, max_iter, alpha, scheme, {k: v[part] for k, v in out.items()}
            )
        fields_out = assemble(out, yaw, tol, ARRAY_OPS)
    return finish(scalar, **{k: np.reshape(v, shape) for k, v in fields_out.items()},
                  iterations=iterations.reshape(shape), method="adesa")


def _adesa_compiled(steer_rad: ArrayOrFloat, yaw_rate_rad_s: ArrayOrFloat, params: VehicleParams, mu: float,
                    tol: float, max_iter: int, required: bool, threads: int | None) -> Equilibrium | None:
    """ADESA through the compiled kernel, or None when the batch is small or the kernel is
    unavailable (and not ``required``). Refuses bad targets as :func:`validate_targets` does."""
    from sttw_stack.equilibrium import adesa_kernel  # imports this module

    scalar = np.ndim(steer_rad) == 0 and np.ndim(yaw_rate_rad_s) == 0
    steer, yaw = broadcast_targets(steer_rad, yaw_rate_rad_s)
    if steer.size < adesa_kernel.MIN_POINTS and not required:
        return None
    lib = adesa_kernel.load()
    if lib is None:
        if required:
            raise RuntimeError("backend='compiled': the ADESA kernel cannot be built here (see the log)")
        return None
    shape = steer.shape
    out, invalid = adesa_kernel.solve(lib, np.ascontiguousarray(steer.reshape(-1)),
                                      np.ascontiguousarray(yaw.reshape(-1)), params, mu, tol, max_iter, threads)
    if invalid:
        validate_targets(steer_rad, yaw_rate_rad_s)  # raises the error that names the input
        raise AssertionError("the ADESA kernel and validate_targets disagree on the targets")
    return finish(scalar, **{k: v.reshape(shape) for k, v in out.items()}, method="adesa")


#: Where :func:`adesa` may run ("auto": compiled for large batches when possible).
BACKENDS = ("auto", "numpy", "compiled")
#: The per-target results of a solve, before mirroring.
RESULTS = ("delta", "phi", "omega_f", "omega_r", "delta_r", "error")


#: The VehicleParams fields the closed forms use (also the names of the compiled kernel's inputs).
VEHICLE_FIELDS = ("mass_kg", "com_height_m", "wheel_radius_m", "wheelbase_m", "gravity_m_s2", "rear_wheel_inertia_kg_m2",
                  "cos_caster", "friction_coefficient", "front_wheel_inertia_kg_m2", "front_gyro_factor")  # fmt: skip


def vehicle_values(params: VehicleParams, mu: float) -> dict[str, float]:
    """:data:`VEHICLE_FIELDS` of ``params`` (``cos_caster`` = cos(caster)), with ``mu`` as the friction coefficient."""
    special = {"cos_caster": math.cos(params.caster_rad), "friction_coefficient": mu}
    return {name: special[name] if name in special else getattr(params, name) for name in VEHICLE_FIELDS}


def signed_constants(steer, yaw, v: Mapping[str, Any], ops) -> RightTurnConstants:
    """:func:`right_turn_constants` of signed targets (rad, rad/s), mirrored to a right turn.

    ``v`` maps :data:`VEHICLE_FIELDS` to numbers or CasADi symbols.
    """
    return right_turn_constants(
        ops.sign(yaw) * steer, abs(yaw), v["mass_kg"], v["com_height_m"], v["wheel_radius_m"], v["wheelbase_m"],
        v["gravity_m_s2"], v["rear_wheel_inertia_kg_m2"], v["cos_caster"], v["friction_coefficient"], ops,
        v["front_wheel_inertia_kg_m2"], v["front_gyro_factor"],
    )  # fmt: skip


def _adesa_scalar(steer: float, yaw: float, params: VehicleParams, mu: float, tol: float, max_iter: int,
                  alpha: float, scheme: str) -> Equilibrium:
    """One target with Python floats: the same passes, update and stopping test as the array path."""
    ops = FLOAT_OPS
    c = signed_constants(steer, yaw, vehicle_values(params, mu), ops)
    tan_tol = math.tan(tol)
    t = c.T_target
    for k in range(1, max_iter + 1):
        s = closed_form_pass(t, c, ops)
        if stops(s, tan_tol, ops) or k == max_iter:
            break
        t = next_t(t, s, c, scheme, alpha, ops)
    out = assemble(results(t, s, c, ops), yaw, tol, ops)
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
    target: Any  # the mirrored target steer delta_target (rad)
    T_target: Any  # tan(delta_target)
    inv_cos_lam: Any  # 1 / cos(lambda), lambda the caster angle
    r: Any


def right_turn_constants(
    target_steer, w, m, h, r, b, g, I_r, cos_lam, mu, ops, I_f=0.0, front_gyro_factor=0.0
) -> RightTurnConstants:
    """Constants for mirrored target steer ``target_steer`` (rad) and yaw rate ``w`` > 0 (rad/s).

    With ``front_gyro_factor`` k > 0 the roll balance (eq. 32) also carries the front
    wheel's gyroscopic moment k I_f omega_f psidot cos(delta_f); with eq. 31 inserted,
    omega_f cos(delta_f) = -V sin(delta_r) / r, so it only adds k I_f V w / (r D) to A.
    Since V w = mu g, A = mu g (m h + k I_f / r) / D and B = mu g I_r / (r D): V, A and B
    share one division by w D (divisions are the dearest operation in a compiled batch).
    """
    mu_g = mu * g
    D = m * h * (h * w * w + g)
    inv_wD = ops.reciprocal(w * D)
    return RightTurnConstants(
        V=mu_g * D * inv_wD,
        k=b * w * w * ops.reciprocal(mu_g),
        A=mu_g * (m * h + front_gyro_factor * I_f / r) * w * inv_wD,
        B=mu_g * I_r / r * w * inv_wD,
        target=target_steer,
        T_target=ops.tan(target_steer),
        inv_cos_lam=ops.reciprocal(cos_lam),
        r=r,
    )


def closed_form_pass(t, c: RightTurnConstants, ops) -> dict[str, Any]:
    """One pass of eqs. 28-33 at t = tan(delta_f), evaluated algebraically.

    With u = 1 + t^2 = 1 / cos^2(delta_f) and gamma = asin(b cos(delta_f) / R_r),
    sin(delta_r) = cos(delta_f - gamma) = s / u with s = sqrt(u - k^2) + t k (NaN exactly
    when there is no turn-centre triangle, k cos(delta_f) > 1), so eq. 32 is
    phi = (A s^2 + B u^2) / (u s): one square root, one division (1 / (u s R), shared
    with the Newton derivative) and one cosine. ``gap / scale`` is tan(delta - delta_target).
    A roll of 90 deg or more is no equilibrium (the robot would lie on the floor): NaN.
    """
    u = 1.0 + t * t
    R = ops.sqrt(u - c.k * c.k)
    s = R + t * c.k
    inv_usR = ops.reciprocal(u * s * R)
    phi = (c.A * s * s + c.B * u * u) * R * inv_usR
    phi = ops.where(abs(phi) < 0.5 * math.pi, phi, math.nan)  # a robot leaning 90 deg lies on the floor
    cos_phi = ops.cos(phi)
    T = t * cos_phi * c.inv_cos_lam  # tan(delta) of this pass (eq. 33)
    return {"u": u, "R": R, "s": s, "inv_usR": inv_usR, "phi": phi, "cos_phi": cos_phi, "T": T,
            "gap": T - c.T_target, "scale": 1.0 + T * c.T_target}  # fmt: skip


def stops(s: dict[str, Any], tan_tol: Any, ops) -> Any:
    """Whether a pass ends the iteration: |delta - delta_target| < tol, tested as
    |tan(delta - delta_target)| < tan(tol) multiplied out; true for NaN (no geometry)."""
    return ops.logical_not(abs(s["gap"]) >= tan_tol * abs(s["scale"]))


def wheel_speeds(s: dict[str, Any], c: RightTurnConstants, ops) -> tuple[Any, Any]:
    """(omega_f, omega_r) (rad/s) of a pass ``s`` (eqs. 30-31)."""
    terms = _wheel_terms(s, c, ops)
    return terms["omega_f"], terms["omega_r"]


def _reciprocals(s: dict[str, Any]) -> tuple[Any, Any, Any]:
    """(1 / u, 1 / s, 1 / R) of a pass, from its one division 1 / (u s R)."""
    inv = s["inv_usR"]
    return s["s"] * s["R"] * inv, s["u"] * s["R"] * inv, s["u"] * s["s"] * inv


def _wheel_terms(s: dict[str, Any], c: RightTurnConstants, ops) -> dict[str, Any]:
    """omega_f = -V sin(delta_r) / (r cos(delta_f)) = -V s / (r sqrt(u)) and
    omega_r = -V / (r sin(delta_r)) = -V u / (r s), and 1 / s: a square root and no division."""
    inv_u, inv_s, _ = _reciprocals(s)
    v_over_r = c.V * ops.reciprocal(c.r)  # (1 / r: once per batch in the compiled kernel)
    return {"omega_f": -v_over_r * s["s"] * ops.sqrt(inv_u), "omega_r": -v_over_r * s["u"] * inv_s, "inv_s": inv_s}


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

    Each point stops on its own as soon as |delta - delta_target| < tol (:func:`stops`), has
    no geometry (NaN), or reaches ``max_iter``; later passes only carry the points still
    iterating, so a point's result and pass count never depend on the other targets of the
    batch (near the edge of the drift region the fixed point can wander for all
    ``max_iter`` passes). Returns the passes of each point.
    """
    c = signed_constants(steer, yaw, vehicle_values(params, mu), ARRAY_OPS)
    tan_tol = math.tan(tol)
    passes = np.zeros(steer.size, dtype=np.int32)
    active = np.arange(steer.size)
    t = c.T_target.copy()  # Algorithm 1 starts from delta_f = delta_target
    for k in range(1, max_iter + 1):
        s = closed_form_pass(t, c, ARRAY_OPS)
        passes[active] = k
        done = stops(s, tan_tol, ARRAY_OPS)
        if k == max_iter:
            done[:] = True
        if done.all():  # the usual case: the whole chunk converges on the same pass, no copies
            for name, values in results(t, s, c, ARRAY_OPS).items():
                out[name][active] = values
            break
        if done.any():
            finished = results(t[done], {key: v[done] for key, v in s.items()}, _subset(c, done), ARRAY_OPS)
            for name, values in finished.items():
                out[name][active[done]] = values
            keep = ~done
            active, t, c = active[keep], t[keep], _subset(c, keep)
            s = {key: v[keep] for key, v in s.items()}
        t = next_t(t, s, c, scheme, alpha, ARRAY_OPS)
    return passes


def next_t(t, s: dict, c: RightTurnConstants, scheme: str, alpha: float, ops):
    """The next t = tan(delta_f) after pass ``s`` at ``t``, for arrays, floats and CasADi symbols.

    "published": Algorithm 1's delta_f <- delta_f - alpha (delta - delta_target).
    "newton": Newton's step on tan(delta(t)) = tan(delta_target), with the exact derivative
    dT/dt = (cos(phi) - t sin(phi) dphi/dt) / cos(lambda). Holding the roll (dphi/dt = 0)
    turns the same step into the projection t <- tan(delta_target) cos(lambda) / cos(phi)
    (eq. 33 inverted), which is taken instead wherever the exact derivative is below half of
    that one (near a fold of delta(delta_f), or NaN), so Newton never jumps branches.
    Both rules stop on the same test, so they return the same fixed point.
    """
    if scheme == "published":
        return ops.tan(ops.arctan(t) - alpha * ops.arctan(ops.div(s["gap"], s["scale"])))
    u, sv = s["u"], s["s"]
    u_inv, s_inv, R_inv = _reciprocals(s)
    ds = t * R_inv + c.k  # ds/dt
    dphi = (ds * u - 2.0 * t * sv) * (c.A * u_inv * u_inv - c.B * s_inv * s_inv)  # phi = A s/u + B u/s
    dT_roll_held = s["cos_phi"] * c.inv_cos_lam
    dT = dT_roll_held - t * ops.sin(s["phi"]) * dphi * c.inv_cos_lam
    return t - ops.div(s["gap"], ops.where(dT > 0.5 * dT_roll_held, dT, dT_roll_held))


#: |tan(delta - delta_target)| up to which :func:`results` with ``near_target`` takes the
#: arctangent as its series (the terms to x^15 leave a relative error below x^16 / 17 < 1e-17).
NEAR_TARGET_TAN = 0.1
#: 1, -1/3, 1/5, ...: the arctangent's Taylor coefficients to x^15.
_ATAN_SERIES = tuple((-1) ** k / (2 * k + 1) for k in range(8))


def results(t, s: dict, c: RightTurnConstants, ops, near_target: bool = False) -> dict:
    """:data:`RESULTS` of points whose last pass ``s`` was at t = tan(delta_f) (right turn).

    delta_r (eq. 29) = pi/2 + (delta_f - gamma), and with tan(gamma) = k / sqrt(u - k^2),
    tan(delta_f - gamma) = (t R - k) / s. The arctangent gives it wherever delta_f - gamma
    lies in (-pi/2, pi/2), i.e. sin(delta_r) = s / u > 0: exactly the drifts, whose turn
    centre is on the turn's side. Elsewhere delta_r is NaN (not a drift).

    ``near_target`` (the compiled kernel's fast path): delta = delta_target + atan(x) with
    x = tan(delta - delta_target) = gap / scale, the arctangent as its series, which is
    exact to rounding where |x| <= :data:`NEAR_TARGET_TAN` and scale > 0 (every point that
    converged, and most that did not). The result then has an ``exact_needed`` entry, true
    where that does not hold: those points must take the plain results instead.
    """
    wheels = _wheel_terms(s, c, ops)
    out = {
        "phi": s["phi"],
        "omega_f": wheels["omega_f"],
        "omega_r": wheels["omega_r"],
        "delta_r": ops.where(s["s"] > 0.0, 0.5 * math.pi + ops.arctan((t * s["R"] - c.k) * wheels["inv_s"]), math.nan),
    }
    if not near_target:
        delta = ops.arctan(s["T"])
        return out | {"delta": delta, "error": abs(delta - c.target)}
    x = s["gap"] * ops.reciprocal(s["scale"])
    offset = x * _even_series(x * x, _ATAN_SERIES)
    exact_needed = ops.logical_or(abs(x) > NEAR_TARGET_TAN, s["scale"] <= 0.0)  # false for NaN
    return out | {"delta": c.target + offset, "error": abs(offset), "exact_needed": exact_needed}


def assemble(res: dict, yaw, tol: float, ops) -> dict:
    """Mirror right-turn results back to the target's turn and mask points with no drift.

    A drift needs the turn centre on the turn's side of the robot: 0 < delta_r < pi.
    """
    turn = ops.sign(yaw)
    physical = ops.logical_and(ops.logical_and(res["delta_r"] > 0.0, res["delta_r"] < math.pi), ops.isfinite(res["phi"]))
    nan = ops.where(physical, 1.0, math.nan)
    return {
        "steer_rad": turn * res["delta"] * nan,
        "roll_rad": turn * res["phi"] * nan,
        "yaw_rate_rad_s": yaw,
        "front_wheel_rad_s": res["omega_f"] * nan,
        "rear_wheel_rad_s": res["omega_r"] * nan,
        "rear_slip_angle_rad": turn * res["delta_r"] * nan,
        "converged": ops.logical_and(physical, res["error"] < tol),
        "residual": res["error"],
    }
