"""ADESA: the paper's analytical drifting equilibrium solving algorithm (Sec. III-B, Alg. 1).

The paper's closed forms are written for one turn direction and give magnitudes. Here
they are evaluated for a right turn (psidot > 0) in the project's signed convention and
mirrored for left turns: (delta, psidot) -> (-delta, -psidot) maps an equilibrium
(phi, omega_f, omega_r, delta_r) to (-phi, omega_f, omega_r, -delta_r).

Right turn, rear contact at the origin, front contact at (b, 0), turn centre C = R_r
(cos delta_r, sin delta_r) in body coordinates (x forward, y right):

    R_r = mu g / psidot^2                                   (eq. 28)
    delta_r = pi/2 + delta_f - asin(b cos(delta_f) / R_r)   (eq. 29, signed: the triangle
                                                             rear-front-C has angle pi/2 - delta_f at the
                                                             front)
    V = psidot R_r   (rear contact speed, perpendicular to the line to C)
    omega_r = -V / (r sin delta_r),  omega_f = -V sin(delta_r) / (r cos delta_f)   (eqs. 30-31)
    phi = (m V sin(delta_r) h psidot - I_r omega_r psidot) / (m h^2 psidot^2 + m g h)  (eq. 32)
    delta = atan(tan(delta_f) cos(phi) / cos(lambda))       (eq. 33)

Algorithm 1 finds the projected steer delta_f whose delta equals the target:

    delta_f <- delta_target                     (start)
    repeat:  one pass of eqs. 28-33 at delta_f  (:func:`closed_form_pass`)
             stop if |delta - delta_target| < tol or max_iter passes  (:func:`stops`)
             delta_f <- next delta_f            (:func:`next_t`)

Two update rules are offered; both stop at the same test, so both return the same fixed
point:

- ``"published"``: the paper's delta_f <- delta_f - alpha (delta - delta_target).
- ``"newton"`` (default): Newton's method on tan(delta(delta_f)) = tan(delta_target) with
  the closed forms' exact derivative. From Algorithm 1's start it meets tol = 1e-12 on the
  third pass over the paper's range (the published rule needs about 12).

Everything below is written once against an ops namespace (:mod:`sttw_stack.equilibrium.ops`)
and evaluated three ways: numpy arrays for batches (:func:`adesa` with arrays), Python floats
for one target (:func:`adesa` with scalars), and CasADi symbols for NDESA's warm start
(:mod:`~sttw_stack.equilibrium.numerical`) and for the generated C of
:mod:`sttw_stack.equilibrium.export`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

import numpy as np

from sttw_stack.core.params import DEFAULT_PARAMS, VehicleParams
from sttw_stack.equilibrium.ops import ARRAY_OPS, FLOAT_OPS
from sttw_stack.equilibrium.types import (
    ArrayOrFloat,
    Equilibrium,
    finish,
    validate_scalar_targets,
    validate_targets,
)  # fmt: skip

SCHEMES = ("newton", "published")
#: Points per chunk of a batch: every temporary of a chunk (a few dozen arrays of CHUNK
#: doubles) stays in the CPU's L2 cache, which keeps numpy's passes memory-cheap.
CHUNK = 8192
#: The per-target results of a solve, before mirroring.
RESULTS = ("delta", "phi", "omega_f", "omega_r", "delta_r", "error")
#: The VehicleParams fields the closed forms use (``cos_caster`` = cos(caster angle)).
# fmt: off
VEHICLE_FIELDS = ("mass_kg", "com_height_m", "wheel_radius_m", "wheelbase_m", "gravity_m_s2",
                  "rear_wheel_inertia_kg_m2", "cos_caster", "friction_coefficient",
                  "front_wheel_inertia_kg_m2", "front_gyro_factor")
# fmt: on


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
) -> Equilibrium:
    """Approximate drifting equilibrium for target steer (rad) and yaw rate (rad/s).

    Scalars in, scalars out (Python floats); arrays (broadcast together) in, arrays out
    (numpy, in chunks of :data:`CHUNK` points). ``mu`` overrides
    ``params.friction_coefficient``; ``tol`` bounds |delta - delta_target| (rad) at the
    returned point; ``alpha`` is the published rule's gain. Targets with no ADESA
    equilibrium (the turn-centre triangle has no solution, e.g. small yaw rates with
    positive steer) come back as NaN with ``converged`` False. Raises
    :class:`EquilibriumInputError` for NaN, |steer| >= 90 deg or zero yaw rate, and
    ValueError for a bad ``scheme``, ``mu``, ``tol`` or ``max_iter``.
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
    values = _vehicle_values_cached(params, mu_value)
    # type() first: np.ndim costs about 1 us per call, a tenth of a scalar solve
    if (type(steer_rad) in _SCALARS or np.ndim(steer_rad) == 0) and (
        type(yaw_rate_rad_s) in _SCALARS or np.ndim(yaw_rate_rad_s) == 0
    ):
        steer_f, yaw_f = validate_scalar_targets(steer_rad, yaw_rate_rad_s)
        return _adesa_scalar(steer_f, yaw_f, values, tol, max_iter, alpha, scheme)
    steer, yaw, scalar = validate_targets(steer_rad, yaw_rate_rad_s)
    shape = steer.shape
    steer, yaw = steer.reshape(-1), yaw.reshape(-1)
    out = {name: np.empty(steer.size, dtype=bool if name == "converged" else float) for name in _FIELDS}
    iterations = np.empty(steer.size, dtype=np.int32)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for lo in range(0, steer.size, CHUNK):
            part = slice(lo, lo + CHUNK)
            res, iterations[part] = _solve_chunk(steer[part], yaw[part], values, tol, max_iter, alpha, scheme)
            for name, value in assemble(res, yaw[part], tol, ARRAY_OPS).items():
                out[name][part] = value
    return finish(
        scalar,
        **{k: v.reshape(shape) for k, v in out.items()},
        iterations=iterations.reshape(shape),
        method="adesa",
    )


#: The :class:`Equilibrium` fields :func:`assemble` fills.
_FIELDS = ("steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s",
           "rear_slip_angle_rad", "converged", "residual")  # fmt: skip


#: Python number types, recognised as scalars without numpy.
_SCALARS = (float, int)
#: The last (params, mu, values) of :func:`_vehicle_values_cached`.
_last_values: tuple[VehicleParams, float, dict[str, float]] | None = None


def _vehicle_values_cached(params: VehicleParams, mu: float) -> dict[str, float]:
    """:func:`vehicle_values`, remembering the last parameters by identity: a controller
    calls with the same object every cycle, and hashing a VehicleParams (for the lru_cache)
    costs about 1 us."""
    global _last_values
    last = _last_values
    if last is not None and last[0] is params and last[1] == mu:
        return last[2]
    values = vehicle_values(params, mu)
    _last_values = (params, mu, values)
    return values


@lru_cache(maxsize=64)
def vehicle_values(params: VehicleParams, mu: float) -> dict[str, float]:
    """:data:`VEHICLE_FIELDS` of ``params``, with ``mu`` as the friction coefficient.

    Cached per (params, mu): building it costs about as much as a scalar solve's pass.
    The returned dict is shared; do not modify it.
    """
    special = {"cos_caster": math.cos(params.caster_rad), "friction_coefficient": mu}
    return {name: special[name] if name in special else getattr(params, name) for name in VEHICLE_FIELDS}


def vehicle_values_of_vector(p: Any, param_names: tuple[str, ...], ops) -> dict[str, Any]:
    """:data:`VEHICLE_FIELDS` read from a parameter vector ``p`` laid out as ``param_names``
    (the drift model's :data:`~sttw_stack.model.drift.PARAM_NAMES`, caster in radians).
    For CasADi symbols this is how a generated function takes the vehicle at run time."""
    named = {name: p[i] for i, name in enumerate(param_names)}
    return {
        name: ops.cos(named["caster_rad"]) if name == "cos_caster" else named[name] for name in VEHICLE_FIELDS
    }


# --- the closed forms (eqs. 28-33), once, for numpy, floats and CasADi -------------------


@dataclass(frozen=True)
class RightTurnConstants:
    """Per-target constants of the closed forms, for the target mirrored to a right turn.

    Built from numbers (numpy) or CasADi symbols alike: only arithmetic is used.
    """

    V: Any  # rear contact speed psidot R_r = mu g / psidot (m/s)
    k: Any  # b / R_r
    k_sq: Any  # k^2
    A: Any  # phi = A sin(delta_r) + B / sin(delta_r)  (eq. 32 with eq. 30 inserted)
    B: Any
    target: Any  # the mirrored target steer delta_target (rad)
    T_target: Any  # tan(delta_target)
    inv_cos_lam: Any  # 1 / cos(lambda), lambda the caster angle
    cos_lam: Any
    v_over_r: Any  # V / r (1/s): omega_r = -(V / r) u / s, omega_f = -(V / r) s / sqrt(u)


def signed_constants(steer, yaw, v: Mapping[str, Any], ops) -> RightTurnConstants:
    """:class:`RightTurnConstants` of signed targets steer (rad) and yaw rate (rad/s), mirrored
    to a right turn. ``v`` maps :data:`VEHICLE_FIELDS` to numbers or CasADi symbols.

    With ``front_gyro_factor`` k_f > 0 the roll balance (eq. 32) also carries the front
    wheel's gyroscopic moment k_f I_f omega_f psidot cos(delta_f); with eq. 31 inserted,
    omega_f cos(delta_f) = -V sin(delta_r) / r, so it only adds k_f I_f V w / (r D) to A.
    Since V w = mu g, with D = m h (h w^2 + g): V = mu g / w, A = mu g (m h + k_f I_f / r) / D
    and B = mu g I_r / (r D).
    """
    # Scalars are grouped first so that for arrays they fold into one number before they meet
    # the per-target arrays (every array operation costs a pass over the chunk).
    w = abs(yaw)
    w2 = w * w
    m, h, r, g = v["mass_kg"], v["com_height_m"], v["wheel_radius_m"], v["gravity_m_s2"]
    mu_g = v["friction_coefficient"] * g
    inv_D = ops.reciprocal((m * h * h) * w2 + m * h * g)
    inv_w = ops.reciprocal(w)
    k = (v["wheelbase_m"] / mu_g) * w2
    target = ops.sign(yaw) * steer
    return RightTurnConstants(
        V=mu_g * inv_w,
        k=k,
        k_sq=k * k,
        A=(mu_g * (m * h + v["front_gyro_factor"] * v["front_wheel_inertia_kg_m2"] / r)) * inv_D,
        B=(mu_g * v["rear_wheel_inertia_kg_m2"] / r) * inv_D,
        target=target,
        T_target=ops.tan(target),
        inv_cos_lam=1.0 / v["cos_caster"],
        cos_lam=v["cos_caster"],
        v_over_r=(mu_g / r) * inv_w,
    )


def closed_form_pass(t, c: RightTurnConstants, ops) -> dict[str, Any]:
    """One pass of eqs. 28-33 at t = tan(delta_f), evaluated algebraically.

    With u = 1 + t^2 = 1 / cos^2(delta_f) and gamma = asin(b cos(delta_f) / R_r),
    sin(delta_r) = cos(delta_f - gamma) = s / u with R = sqrt(u - k^2) and s = R + t k
    (NaN exactly when there is no turn-centre triangle, k cos(delta_f) > 1), so eq. 32 is
    phi = A s / u + B u / s: one square root, one division and one cosine.
    ``gap / scale`` is tan(delta - delta_target). A roll of 90 deg or more is no
    equilibrium (the robot would lie on the floor): NaN.
    """
    u = 1.0 + t * t
    R = ops.sqrt(u - c.k_sq)
    s = R + t * c.k
    inv_us = ops.reciprocal(u * s)  # the pass's one division: 1/u = s inv_us, 1/s = u inv_us
    phi = (c.A * s * s + c.B * u * u) * inv_us
    phi = ops.where(abs(phi) < 0.5 * math.pi, phi, math.nan)
    cos_phi = ops.cos(phi)
    T = t * cos_phi * c.inv_cos_lam  # tan(delta) of this pass (eq. 33)
    return {"u": u, "R": R, "s": s, "inv_us": inv_us, "phi": phi, "cos_phi": cos_phi, "T": T,
            "gap": T - c.T_target, "scale": 1.0 + T * c.T_target}  # fmt: skip


def stops(s: dict[str, Any], tan_tol: Any, ops) -> Any:
    """Whether a pass ends the iteration: |delta - delta_target| < tol, tested as
    |tan(delta - delta_target)| < tan(tol) multiplied out (no division); true for NaN."""
    return ops.logical_not(abs(s["gap"]) >= tan_tol * abs(s["scale"]))


def next_t(t, s: dict, c: RightTurnConstants, scheme: str, alpha: float, ops):
    """The next t = tan(delta_f) after pass ``s`` at ``t``.

    "published": Algorithm 1's delta_f <- delta_f - alpha (delta - delta_target).
    "newton": Newton's step on tan(delta(t)) = tan(delta_target), with the exact derivative
    dT/dt = (cos(phi) - t sin(phi) dphi/dt) / cos(lambda). Holding the roll (dphi/dt = 0)
    turns the same step into the projection t <- tan(delta_target) cos(lambda) / cos(phi)
    (eq. 33 inverted), which is taken instead wherever the exact derivative is below half of
    that one (near a fold of delta(delta_f), or NaN), so Newton never jumps branches.
    """
    if scheme == "published":
        return ops.tan(ops.arctan(t) - alpha * ops.arctan(ops.div(s["gap"], s["scale"])))
    u, sv, inv_us = s["u"], s["s"], s["inv_us"]
    u_inv, s_inv = sv * inv_us, u * inv_us
    ds = t * ops.reciprocal(s["R"]) + c.k  # ds/dt (du/dt = 2 t)
    dphi = (ds * u - 2.0 * t * sv) * (c.A * u_inv * u_inv - c.B * s_inv * s_inv)  # d(A s/u + B u/s)/dt
    # dT/dt cos(lambda) = cos(phi) - g with g = t sin(phi) dphi/dt; g = 0 is the projection,
    # taken where g >= cos(phi) / 2 (the exact slope below half the projection's) or g is NaN.
    g = t * ops.sin(s["phi"]) * dphi
    cos_phi = s["cos_phi"]
    slope = cos_phi - ops.where(g < 0.5 * cos_phi, g, 0.0)  # dT/dt cos(lambda)
    return t - c.cos_lam * s["gap"] * ops.reciprocal(slope)


def results(t, s: dict, c: RightTurnConstants, ops) -> dict:
    """:data:`RESULTS` of points whose last pass ``s`` was at t = tan(delta_f) (right turn).

    omega_f = -(V / r) s / sqrt(u) and omega_r = -(V / r) u / s (eqs. 30-31). delta_r
    (eq. 29) = pi/2 + (delta_f - gamma), and with tan(gamma) = k / R,
    tan(delta_f - gamma) = (t R - k) / s. The arctangent gives it wherever delta_f - gamma
    lies in (-pi/2, pi/2), i.e. sin(delta_r) = s / u > 0: exactly the drifts, whose turn
    centre is on the turn's side. Elsewhere delta_r is NaN (not a drift).
    """
    u, sv, inv_us = s["u"], s["s"], s["inv_us"]
    s_inv = u * inv_us
    delta = ops.arctan(s["T"])
    return {
        "delta": delta,
        "phi": s["phi"],
        "omega_f": -c.v_over_r * sv * ops.sqrt(sv * inv_us),
        "omega_r": -c.v_over_r * u * s_inv,
        "delta_r": ops.where(sv > 0.0, 0.5 * math.pi + ops.arctan((t * s["R"] - c.k) * s_inv), math.nan),
        "error": abs(delta - c.target),
    }


def assemble(res: dict, yaw, tol: float, ops) -> dict:
    """Mirror right-turn results back to the target's turn and mask points with no drift.

    A drift needs the turn centre on the turn's side of the robot: 0 < delta_r < pi.
    Returns the :class:`Equilibrium` fields but ``iterations`` and ``method``.
    """
    turn = ops.sign(yaw)
    physical = ops.logical_and(
        ops.logical_and(res["delta_r"] > 0.0, res["delta_r"] < math.pi), ops.isfinite(res["phi"])
    )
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


# --- Algorithm 1, three ways ------------------------------------------------------------


def _adesa_scalar(
    steer: float, yaw: float, v: Mapping[str, float], tol: float, max_iter: int, alpha: float, scheme: str
) -> Equilibrium:
    """One target with Python floats: the same passes, update and stopping test as the array path."""
    ops = FLOAT_OPS
    c = signed_constants(steer, yaw, v, ops)
    tan_tol = math.tan(tol)
    t = c.T_target  # Algorithm 1 starts from delta_f = delta_target
    for k in range(1, max_iter + 1):
        s = closed_form_pass(t, c, ops)
        if k == max_iter or stops(s, tan_tol, ops):
            break
        t = next_t(t, s, c, scheme, alpha, ops)
    return Equilibrium(iterations=k, method="adesa", **assemble(results(t, s, c, ops), yaw, tol, ops))


def _subset(c: RightTurnConstants, keep: np.ndarray) -> RightTurnConstants:
    """The constants of the points selected by ``keep`` (per-point arrays are indexed, scalars kept)."""
    return RightTurnConstants(
        **{f.name: (v[keep] if np.ndim(v := getattr(c, f.name)) else v) for f in fields(c)}
    )


def _solve_chunk(
    steer: np.ndarray,
    yaw: np.ndarray,
    v: Mapping[str, float],
    tol: float,
    max_iter: int,
    alpha: float,
    scheme: str,
) -> tuple[dict[str, np.ndarray], np.ndarray | int]:
    """Algorithm 1 on one chunk of numpy targets: (:data:`RESULTS`, passes of each point).

    Each point stops on its own as soon as |delta - delta_target| < tol (:func:`stops`), has
    no geometry (NaN), or reaches ``max_iter``; later passes only carry the points still
    iterating, so a point's result and pass count never depend on the other targets of the
    batch (near the edge of the drift region the fixed point can wander for all
    ``max_iter`` passes).
    """
    ops = ARRAY_OPS
    c = signed_constants(steer, yaw, v, ops)
    tan_tol = math.tan(tol)
    t = c.T_target  # Algorithm 1 starts from delta_f = delta_target
    active: np.ndarray | None = None  # indices of the points still iterating; None: all of them
    out: dict[str, np.ndarray] = {}
    passes = np.empty(steer.size, dtype=np.int32)
    for k in range(1, max_iter + 1):
        s = closed_form_pass(t, c, ops)
        done = np.ones(t.size, dtype=bool) if k == max_iter else stops(s, tan_tol, ops)
        if done.all():
            finished = results(t, s, c, ops)
            if active is None:  # the usual case: the whole chunk stops on the same pass, no copies
                return finished, k
            passes[active] = k
            for name, values in finished.items():
                out[name][active] = values
            return out, passes
        if done.any():
            if active is None:
                active = np.arange(steer.size)
                out = {name: np.empty(steer.size) for name in RESULTS}
            finished_at = active[done]
            passes[finished_at] = k
            for name, values in results(
                t[done], {key: x[done] for key, x in s.items()}, _subset(c, done), ops
            ).items():
                out[name][finished_at] = values
            keep = ~done
            active, t, c = active[keep], t[keep], _subset(c, keep)
            s = {key: x[keep] for key, x in s.items()}
        t = next_t(t, s, c, scheme, alpha, ops)
    raise AssertionError("unreachable: the last pass stops every point")
