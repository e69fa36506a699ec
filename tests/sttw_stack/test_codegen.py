"""sttw_stack.codegen: CasADi SX functions written as C blocks compute what CasADi computes."""

import ctypes

import casadi as ca
import numpy as np
import pytest

from sttw_stack.codegen import (
    SIMD_FLAGS,
    VECTOR_MATH_DECLARATIONS,
    CodegenError,
    c_block,
)
from sttw_stack.compiled import compile_source, compiler

pytestmark = pytest.mark.skipif(compiler() is None, reason="no C compiler")


def _toy() -> ca.Function:
    """Every operation family the ADESA kernel uses, NaN-sensitive ones included."""
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    finite = ca.fabs(x) < ca.inf
    both = ca.logic_and(finite, y != 0.0)
    return ca.Function(
        "toy", [x, y],
        [ca.sqrt(x) + ca.cos(x) * ca.sin(y) - ca.tan(y), ca.atan2(x, y) + ca.atan(x / y),
         ca.if_else(x > y, x * x, 2.0 * (0.5 / y)), ca.logic_not(both), ca.sign(x) * ca.fmin(x, y),
         ca.logic_or(x <= 0.0, y == 1.0)],
        ["x", "y"], ["a", "b", "c", "d", "e", "f"],
    )  # fmt: skip


@pytest.fixture(scope="module")
def toy_lib():
    fn = _toy()
    block = c_block(fn, ["x[i]", "y[i]"], [f"out[{k} * n + i]" for k in range(fn.n_out())], "        ")
    source = f"""#include <math.h>
#include <stdint.h>
{VECTOR_MATH_DECLARATIONS}
void toy(const int64_t n, const double *restrict x, const double *restrict y, double *restrict out)
{{
    #pragma omp simd
    for (int64_t i = 0; i < n; i++) {{
        {block}
    }}
}}
"""
    lib = ctypes.CDLL(str(compile_source("test_codegen_toy", source, SIMD_FLAGS)))
    lib.toy.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    return fn, lib


def test_c_block_matches_casadi_including_nan_and_inf(toy_lib):
    fn, lib = toy_lib
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-2.0, 2.0, 200), [np.nan, np.inf, -np.inf, 0.0, 1.0, -1.0]])
    y = np.concatenate([rng.uniform(-2.0, 2.0, 200), [1.0, 1.0, 0.5, 0.0, np.nan, 1.0]])
    out = np.empty((fn.n_out(), x.size))
    lib.toy(x.size, x.ctypes.data, y.ctypes.data, out.ctypes.data)
    expected = np.array(fn.map(x.size)(x[None, :], y[None, :])).reshape(fn.n_out(), x.size)
    np.testing.assert_array_equal(np.isnan(out), np.isnan(expected))
    np.testing.assert_allclose(out, expected, rtol=1e-13, atol=1e-15, equal_nan=True)


def test_non_scalar_inputs_and_wrong_arity_are_refused():
    v = ca.SX.sym("v", 2)
    with pytest.raises(CodegenError, match="input 'v' must be a dense scalar"):
        c_block(ca.Function("f", [v], [v[0] + v[1]], ["v"], ["y"]), ["a"], ["b"])
    x = ca.SX.sym("x")
    with pytest.raises(CodegenError, match="1 inputs"):
        c_block(ca.Function("g", [x], [x], ["x"], ["y"]), ["a", "b"], ["c"])
    with pytest.raises(CodegenError, match="expected an SX function"):
        mx = ca.MX.sym("m")
        c_block(ca.Function("h", [mx], [mx * 2]), ["a"], ["b"])


def test_unsupported_operations_are_named():
    x = ca.SX.sym("x")
    with pytest.raises(CodegenError, match="operation"):
        c_block(ca.Function("e", [x], [ca.erf(x)], ["x"], ["y"]), ["a"], ["b"])
