"""The few math operations ADESA's closed forms use, for numpy arrays, Python floats and CasADi symbols.

The closed forms (:mod:`sttw_stack.equilibrium.analytical`) are written once against this
small interface and evaluated three ways: numpy for batches, Python floats for one target
(about 20x cheaper than numpy on one element), and CasADi symbols, from which NDESA's warm
start and the generated C of :mod:`sttw_stack.equilibrium.export` are built. Where the math has no value (sqrt
or asin out of range, a division by zero) all three give NaN.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np


class ArrayOps:
    """numpy operations for the array path (NaN where the math has no value)."""

    # staticmethod: numpy's dispatching wrappers are plain functions and would bind as methods
    sqrt, cos, sin, tan = (
        staticmethod(np.sqrt),
        staticmethod(np.cos),
        staticmethod(np.sin),
        staticmethod(np.tan),
    )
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

    cos, sin, tan, arctan = (
        staticmethod(math.cos),
        staticmethod(math.sin),
        staticmethod(math.tan),
        staticmethod(math.atan),
    )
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


class CasadiOps:
    """The same operations on CasADi SX/MX symbols (``where`` is :func:`casadi.if_else`).

    Compiled by CasADi's code generator these become plain C with libm calls, so the
    generated ADESA (:mod:`sttw_stack.equilibrium.export`) agrees with numpy to rounding.
    """

    sqrt, cos, sin, tan = (
        staticmethod(ca.sqrt),
        staticmethod(ca.cos),
        staticmethod(ca.sin),
        staticmethod(ca.tan),
    )
    arctan, arctan2, sign = staticmethod(ca.atan), staticmethod(ca.atan2), staticmethod(ca.sign)
    logical_and, logical_or, logical_not = (
        staticmethod(ca.logic_and),
        staticmethod(ca.logic_or),
        staticmethod(ca.logic_not),
    )

    @staticmethod
    def where(cond, a, b):
        # SX if_else is if_else_zero(c, a) + if_else_zero(!c, b), and if_else_zero(0, NaN) is 0:
        # the branch not taken never leaks a NaN into the result.
        return ca.if_else(cond, a, b)

    @staticmethod
    def isfinite(x):
        return ca.fabs(x) < ca.inf  # false for NaN and +-inf

    @staticmethod
    def div(a, b):
        return a / b

    @staticmethod
    def reciprocal(x):
        return 1.0 / x


ARRAY_OPS, FLOAT_OPS, CASADI_OPS = ArrayOps(), FloatOps(), CasadiOps()
