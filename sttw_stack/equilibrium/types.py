"""The :class:`Equilibrium` result shared by NDESA and ADESA, and input validation."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from sttw_stack.core.errors import UserError
from sttw_stack.equilibrium.ops import ARRAY_OPS, FLOAT_OPS

ArrayOrFloat = Any  # float for scalar calls, numpy array for array calls

#: The quantities an equilibrium's accuracy is judged on, the paper's RAE, FVE and RVE:
#: name -> Equilibrium attribute (roll, front and rear wheel speed).
ERROR_QUANTITIES: dict[str, str] = {
    "roll": "roll_rad",
    "front_wheel": "front_wheel_rad_s",
    "rear_wheel": "rear_wheel_rad_s",
}


class EquilibriumInputError(UserError):
    """A target (steer, yaw rate) that no drift equilibrium can have; the message names it."""


#: Largest steering angle accepted (exclusive): tan(delta) is unbounded at 90 deg.
MAX_STEER_RAD = math.pi / 2


def target_checks(steer: Any, yaw: Any, ops: Any) -> tuple[Any, Any, Any, Any]:
    """The four checks a target must pass, elementwise: (steer finite, yaw rate finite,
    |steer| < 90 deg, yaw rate non-zero). ``ops`` is one of :mod:`sttw_stack.equilibrium.ops`'
    namespaces, so the generated ADESA C (:mod:`sttw_stack.equilibrium.export`) tests exactly these rules
    too."""
    return ops.isfinite(steer), ops.isfinite(yaw), abs(steer) < MAX_STEER_RAD, yaw != 0.0


def _refuse_bad_targets(
    steer_finite: bool,
    yaw_finite: bool,
    steer_in_range: bool,
    yaw_nonzero: bool,
    steer_rad: Any,
    yaw_rate_rad_s: Any,
) -> None:
    """Raise the one-line error for the first failed check (the same words for scalars and arrays)."""
    if not steer_finite:
        raise EquilibriumInputError(f"steer_rad: expected finite numbers, got {steer_rad!r}")
    if not yaw_finite:
        raise EquilibriumInputError(f"yaw_rate_rad_s: expected finite numbers, got {yaw_rate_rad_s!r}")
    if not steer_in_range:
        raise EquilibriumInputError("steer_rad: expected |steer| < 90 deg (pi/2 rad)")
    if not yaw_nonzero:
        raise EquilibriumInputError("yaw_rate_rad_s: a drift needs a non-zero yaw rate, got 0")


def _not_numbers(steer_rad: Any, yaw_rate_rad_s: Any) -> EquilibriumInputError:
    return EquilibriumInputError(
        f"steer_rad/yaw_rate_rad_s: expected numbers, got {steer_rad!r} and {yaw_rate_rad_s!r}"
    )


def validate_scalar_targets(steer_rad: Any, yaw_rate_rad_s: Any) -> tuple[float, float]:
    """``(steer, yaw_rate)`` as floats, refusing what :func:`validate_targets` refuses (fast path)."""
    if isinstance(steer_rad, (str, bytes)) or isinstance(yaw_rate_rad_s, (str, bytes)):
        raise _not_numbers(steer_rad, yaw_rate_rad_s)
    try:
        steer, yaw = float(steer_rad), float(yaw_rate_rad_s)
    except (TypeError, ValueError):
        raise _not_numbers(steer_rad, yaw_rate_rad_s) from None
    _refuse_bad_targets(*target_checks(steer, yaw, FLOAT_OPS), steer_rad, yaw_rate_rad_s)
    return steer, yaw


def broadcast_targets(steer_rad: ArrayOrFloat, yaw_rate_rad_s: ArrayOrFloat) -> tuple[np.ndarray, np.ndarray]:
    """The targets as float arrays broadcast together (views where possible, not checked)."""
    try:
        steer = np.asarray(steer_rad, dtype=float)
        yaw = np.asarray(yaw_rate_rad_s, dtype=float)
    except (TypeError, ValueError):
        raise _not_numbers(steer_rad, yaw_rate_rad_s) from None
    try:
        return tuple(np.broadcast_arrays(steer, yaw))  # type: ignore[return-value]
    except ValueError:
        raise EquilibriumInputError(
            f"steer_rad/yaw_rate_rad_s: shapes {np.shape(steer)} and {np.shape(yaw)} do not broadcast"
        ) from None


def validate_targets(
    steer_rad: ArrayOrFloat, yaw_rate_rad_s: ArrayOrFloat
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Broadcast the targets to float arrays, refusing NaN, |steer| >= 90 deg and zero yaw rate.

    Returns ``(steer, yaw_rate, scalar)`` (copies) where ``scalar`` tells whether both inputs were scalars.
    """
    scalar = np.ndim(steer_rad) == 0 and np.ndim(yaw_rate_rad_s) == 0
    steer, yaw = broadcast_targets(steer_rad, yaw_rate_rad_s)
    _refuse_bad_targets(
        *(bool(np.all(check)) for check in target_checks(steer, yaw, ARRAY_OPS)), steer_rad, yaw_rate_rad_s
    )
    return steer.astype(float, copy=True), yaw.astype(float, copy=True), scalar


@dataclass(frozen=True)
class Equilibrium:
    """A steady-state drifting equilibrium xi = [delta, phi, psidot, omega_f, omega_r] (paper Sec. III).

    All fields are floats for a scalar call and numpy arrays (one entry per target) for an
    array call. Signs follow the project convention (docs/architecture.md); in an equilibrium
    deltadot = phidot = 0.

    Attributes:
        steer_rad: steering angle delta.
        roll_rad: roll angle phi (positive leans right).
        yaw_rate_rad_s: yaw rate psidot (positive turns right).
        front_wheel_rad_s: front wheel spin omega_f (forward rolling is negative).
        rear_wheel_rad_s: rear wheel spin omega_r, the input that holds the drift.
        rear_slip_angle_rad: the paper's delta_r: the angle about body z from body +x to the
            rear friction force (which points to the turn centre). +-pi/2 is pure rolling;
            the further it is from +-pi/2, the deeper the drift.
        converged: the solver met its tolerance on the physical branch.
        residual: how far the point is from the method's own equations: for NDESA the largest
            |acceleration| of the full model there (rad/s^2), for ADESA the fixed-point error
            |delta - delta_target| (rad).
        iterations: iterations used.
        method: "ndesa" or "adesa".
        eigenvalues: eigenvalues (1/s) of the full model linearised at the point with steer and
            rear wheel speed held, over [phi, phidot, psidot, omega_f]; None unless requested.
    """

    steer_rad: ArrayOrFloat
    roll_rad: ArrayOrFloat
    yaw_rate_rad_s: ArrayOrFloat
    front_wheel_rad_s: ArrayOrFloat
    rear_wheel_rad_s: ArrayOrFloat
    rear_slip_angle_rad: ArrayOrFloat
    converged: ArrayOrFloat
    residual: ArrayOrFloat
    iterations: ArrayOrFloat
    method: str
    eigenvalues: np.ndarray | None = field(default=None, compare=False)

    @property
    def state(self) -> np.ndarray:
        """The equilibrium state x_ss = [delta, phi, 0, psidot, omega_f] (shape (5,) or (5, n))."""
        zero = np.zeros_like(np.asarray(self.roll_rad, dtype=float))
        return np.array([self.steer_rad, self.roll_rad, zero, self.yaw_rate_rad_s, self.front_wheel_rad_s])

    @property
    def input(self) -> np.ndarray:
        """The equilibrium input u_ss = [0, omega_r] (shape (2,) or (2, n))."""
        zero = np.zeros_like(np.asarray(self.rear_wheel_rad_s, dtype=float))
        return np.array([zero, self.rear_wheel_rad_s])

    @property
    def xi(self) -> np.ndarray:
        """The paper's equilibrium vector xi = [delta, phi, psidot, omega_f, omega_r]."""
        return np.array(
            [
                self.steer_rad,
                self.roll_rad,
                self.yaw_rate_rad_s,
                self.front_wheel_rad_s,
                self.rear_wheel_rad_s,
            ]
        )

    @property
    def stable(self) -> ArrayOrFloat:
        """Whether every eigenvalue has a negative real part (None if eigenvalues were not computed)."""
        if self.eigenvalues is None:
            return None
        result = np.all(np.real(self.eigenvalues) < 0.0, axis=-1)
        return bool(result) if result.ndim == 0 else result

    def __len__(self) -> int:
        return int(np.size(self.roll_rad)) if np.ndim(self.roll_rad) else 1

    def at(self, index: int) -> Equilibrium:
        """The scalar equilibrium at flat ``index`` of an array result (any shape, C order)."""
        values: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "method":
                values[f.name] = value
            elif f.name == "eigenvalues":
                values[f.name] = (
                    None if value is None else np.asarray(value).reshape(-1, value.shape[-1])[index]
                )
            else:
                values[f.name] = np.asarray(value).reshape(-1)[index].item()
        return Equilibrium(**values)

    def with_eigenvalues(self, eigenvalues: np.ndarray) -> Equilibrium:
        """A copy carrying ``eigenvalues``."""
        return replace(self, eigenvalues=eigenvalues)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of a scalar equilibrium (eigenvalues as [real, imag] pairs)."""
        if np.ndim(self.roll_rad):
            raise ValueError("to_dict() needs a scalar equilibrium; use .at(i) on array results")
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "eigenvalues":
                out[f.name] = None if value is None else [[float(z.real), float(z.imag)] for z in value]
            elif f.name in ("method",):
                out[f.name] = value
            elif f.name == "converged":
                out[f.name] = bool(value)
            elif f.name == "iterations":
                out[f.name] = int(value)
            else:
                out[f.name] = float(value)
        out["stable"] = self.stable
        return out


def finish(scalar: bool, **arrays: Any) -> Equilibrium:
    """Build an :class:`Equilibrium`, turning 0-d arrays into Python scalars for scalar calls."""
    method = arrays.pop("method")
    if scalar:
        arrays = {k: np.asarray(v).reshape(()).item() for k, v in arrays.items()}
    return Equilibrium(method=method, **arrays)
