"""The few math operations ADESA's closed forms use, for numpy arrays, Python floats and CasADi symbols.

The closed forms (:mod:`sttw_stack.equilibrium.analytical`) are written once against this
small interface and evaluated three ways: numpy for batches, Python floats for one target
(about 20x cheaper than numpy on one element), and CasADi symbols, from which NDESA's warm
start and the compiled batch kernel are built. Where the math has no value (sqrt or asin
out of range, a division by zero) all three give NaN.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np


class ArrayOps:
    """numpy operations for the array path (NaN where the math has no value)."""

    # staticmethod: numpy's dispatching wrappers are plain functions and would bind as methods
    sqrt, cos, sin, tan = staticmethod(np.sqrt), staticmethod(np.cos), staticmethod(np.sin), staticmethod(np.tan)
    arctan, arctan2, where = staticmethod(np.arctan), staticmethod(np.arctan2), staticmethod(np.where)
    isfinite, sign = staticmethod(np.isfinite), staticmethod(np.sign)
    logical_and, logical_or = staticmethod(np.logical_and), staticmethod(np.logical_or)
    logical_not = staticmethod(np.logical_not)

    @staticmethod
    def div(a, b):
        return a / b

    @staticmethod
    def reciprocal(x):
        return 1.0 / x


class FloatOps:
    """The same operations on Python floats."""

    cos, sin, tan, arctan = staticmethod(math.cos), staticmethod(math.sin), staticmethod(math.tan), staticmethod(math.atan)
    arctan2, isfinite = staticmethod(math.atan2), staticmethod(math.isfinite)

    @staticmethod
    def sqrt(x: float) -> float:
        return math.sqrt(x) if x >= 0.0 else math.nan

    @staticmethod
    def where(cond: bool, a: float, b: float) -> float:
        return a if cond else b

    @staticmethod
    def sign(x: float) -> float:
        return math.copysign(1.0, x)

    @staticmethod
    def div(a: float, b: float) -> float:
        return a / b if b != 0.0 else math.nan

    @staticmethod
    def reciprocal(x: float) -> float:
        return 1.0 / x if x != 0.0 else math.nan

    @staticmethod
    def logical_and(a: bool, b: bool) -> bool:
        return a and b

    @staticmethod
    def logical_or(a: bool, b: bool) -> bool:
        return a or b

    @staticmethod
    def logical_not(a: bool) -> bool:
        return not a


#: Taylor coefficients (-1)^k / (2k)! of cos and (-1)^k / (2k+1)! of sin, k = 0..11.
_COS_TAYLOR = tuple((-1) ** k / math.factorial(2 * k) for k in range(12))
_SIN_TAYLOR = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(12))


def even_series(z, coefficients: tuple[float, ...]):
    """sum_k c_k z^k by Horner's rule (z = x^2)."""
    acc = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        acc = acc * z + c
    return acc


class CasadiOps:
    """The same operations on CasADi SX/MX symbols.

    cos and sin are their Taylor series to x^22 and x^23, which the closed forms only call
    for |x| < pi/2 (a roll angle; :func:`~sttw_stack.equilibrium.analytical.closed_form_pass`
    makes larger rolls NaN). There the truncation error is below 1e-19, so they agree with
    libm to rounding, and compiled they are 12 fused multiply-adds: about half the cost of
    the vector library's calls, which dominate the compiled ADESA kernel with divisions.
    """

    sqrt, tan, arctan = staticmethod(ca.sqrt), staticmethod(ca.tan), staticmethod(ca.atan)
    arctan2, sign = staticmethod(ca.atan2), staticmethod(ca.sign)
    logical_and, logical_or, logical_not = staticmethod(ca.logic_and), staticmethod(ca.logic_or), staticmethod(ca.logic_not)

    @staticmethod
    def where(cond, a, b):
        return ca.if_else(cond, a, b)

    @staticmethod
    def cos(x):
        return even_series(x * x, _COS_TAYLOR)

    @staticmethod
    def sin(x):
        return x * even_series(x * x, _SIN_TAYLOR)

    @staticmethod
    def isfinite(x):
        return ca.fabs(x) < ca.inf  # false for NaN and +-inf

    @staticmethod
    def div(a, b):
        return a / b

    @staticmethod
    def reciprocal(x):
        # CasADi rewrites y * (1 / x) as y / x, which would turn one shared reciprocal back
        # into a division per use (divisions dominate the compiled kernel's cost). Halving
        # and doubling are exact, so 2 (0.5 / x) is 1 / x bit for bit and is left alone.
        return 2.0 * (0.5 / x)


ARRAY_OPS, FLOAT_OPS, CASADI_OPS = ArrayOps(), FloatOps(), CasadiOps()
