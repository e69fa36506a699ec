"""C source for scalar CasADi SX functions, in a form gcc vectorises across points.

CasADi's own code generator passes arguments through arrays of pointers and a work
vector, which keeps gcc from vectorising a loop that calls the function once per point.
:func:`c_block` writes an SX function's instruction list instead as a block of scalar
statements, one local per work slot, to paste into a ``#pragma omp simd`` loop: it
becomes straight-line vector code, and with ``-fopenmp-simd`` the math calls go to glibc's
vector math library (libmvec, declared by :data:`VECTOR_MATH_DECLARATIONS`).
Compile with ``-fno-builtin-sin -fno-builtin-cos`` (:data:`SIMD_FLAGS`): otherwise gcc
fuses sin and cos of one argument into a scalar ``sincos`` call first.

The expression itself stays written once, in Python (CasADi symbols); this module only
translates CasADi's operation codes to C, operation for operation, so the C function
computes what CasADi's own evaluation computes, up to floating-point contraction.
Comparisons return 1.0 or 0.0 as in CasADi, and NaN behaves as in IEEE C (the caller must
not compile with ``-ffinite-math-only``, which would let gcc drop NaN tests).
"""

from __future__ import annotations

import math
import platform
from collections.abc import Sequence

import casadi as ca

#: C for CasADi's unary operations, ``{0}`` the argument.
_UNARY = {
    ca.OP_ASSIGN: "{0}",
    ca.OP_NEG: "(-{0})",
    ca.OP_SQ: "({0} * {0})",
    ca.OP_TWICE: "(2.0 * {0})",
    ca.OP_INV: "(1.0 / {0})",
    ca.OP_SQRT: "sqrt({0})",
    ca.OP_SIN: "sin({0})",
    ca.OP_COS: "cos({0})",
    ca.OP_TAN: "tan({0})",
    ca.OP_ASIN: "asin({0})",
    ca.OP_ACOS: "acos({0})",
    ca.OP_ATAN: "atan({0})",
    ca.OP_EXP: "exp({0})",
    ca.OP_LOG: "log({0})",
    ca.OP_FABS: "fabs({0})",
    # CasADi's sign: -1, 1, and the argument itself for 0 and NaN.
    ca.OP_SIGN: "({0} < 0.0 ? -1.0 : ({0} > 0.0 ? 1.0 : {0}))",
    ca.OP_NOT: "({0} == 0.0 ? 1.0 : 0.0)",
}
#: C for CasADi's binary operations, ``{0}`` and ``{1}`` the arguments.
_BINARY = {
    ca.OP_ADD: "({0} + {1})",
    ca.OP_SUB: "({0} - {1})",
    ca.OP_MUL: "({0} * {1})",
    ca.OP_DIV: "({0} / {1})",
    ca.OP_ATAN2: "atan2({0}, {1})",
    ca.OP_POW: "pow({0}, {1})",
    ca.OP_CONSTPOW: "pow({0}, {1})",
    ca.OP_FMIN: "fmin({0}, {1})",
    ca.OP_FMAX: "fmax({0}, {1})",
    ca.OP_COPYSIGN: "copysign({0}, {1})",
    # Truth values as selects between 1.0 and 0.0, and the logic on tests joined bitwise:
    # casts of comparisons chained into further tests, and && / || (branches), each stop
    # gcc 12 from vectorising the loop.
    ca.OP_LT: "(({0} < {1}) ? 1.0 : 0.0)",
    ca.OP_LE: "(({0} <= {1}) ? 1.0 : 0.0)",
    ca.OP_EQ: "(({0} == {1}) ? 1.0 : 0.0)",
    ca.OP_NE: "(({0} != {1}) ? 1.0 : 0.0)",
    ca.OP_AND: "((({0} != 0.0) & ({1} != 0.0)) ? 1.0 : 0.0)",
    ca.OP_OR: "((({0} != 0.0) | ({1} != 0.0)) ? 1.0 : 0.0)",
    ca.OP_IF_ELSE_ZERO: "({0} != 0.0 ? {1} : 0.0)",
}

#: libmvec's vector variants of the math functions above (glibc's math.h declares them only
#: under -ffast-math, which this code must not use). ``const``: with -fno-math-errno they
#: touch no memory, and gcc must be told so for sin and cos, whose builtins are off
#: (:data:`SIMD_FLAGS`); a call it thinks may write memory stops the loop's vectorisation.
VECTOR_MATH_DECLARATIONS = "\n".join(
    f"#pragma omp declare simd notinbranch\nextern double {fn}({', '.join(['double'] * arity)}) __attribute__((const));"
    for fn, arity in (("sin", 1), ("cos", 1), ("tan", 1), ("asin", 1), ("acos", 1), ("atan", 1),
                      ("exp", 1), ("log", 1), ("atan2", 2), ("pow", 2))
)  # fmt: skip


#: gcc flags for code from :func:`c_block`: no -ffast-math (it implies -ffinite-math-only,
#: under which gcc may drop NaN tests); -fno-math-errno makes sqrt one instruction,
#: -fno-trapping-math lets gcc if-convert selects, -fopenmp-simd honours the simd pragmas
#: without an OpenMP runtime, and no sin/cos builtins keeps them out of scalar sincos.
SIMD_FLAGS: tuple[str, ...] = (
    "-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-fopenmp-simd", "-fno-builtin-sin",
    "-fno-builtin-cos",
    # x86-64: use AVX-512's full width where the CPU has it (gcc 12 otherwise prefers 256 bits)
    *(("-mprefer-vector-width=512",) if platform.machine() in ("x86_64", "AMD64") else ()),
)  # fmt: skip


class CodegenError(ValueError):
    """The function cannot be written as scalar C (a non-scalar input or an unsupported operation)."""


def _literal(value: float) -> str:
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    return repr(float(value))


def c_block(fn: ca.Function, args: Sequence[str], results: Sequence[str], indent: str = "") -> str:
    """A C block ``{ ... }`` computing ``fn`` from the C expressions ``args`` into the lvalues ``results``.

    ``fn`` must be an SX function whose inputs and outputs are all scalars (1 x 1, dense),
    with one C expression per input and one assignable plain local per output. The block
    is pasted into the caller's loop body rather than called: a function returning several
    values would need pointers or a struct, and gcc does not vectorise a loop whose locals
    have their address taken or are aggregates. Raises :class:`CodegenError` otherwise.
    """
    if not fn.is_a("SXFunction"):
        raise CodegenError(f"{fn.name()}: expected an SX function, got {fn.class_name()}")
    for kind, count, sparsity, names, given in (
        ("input", fn.n_in(), fn.sparsity_in, fn.name_in(), args),
        ("output", fn.n_out(), fn.sparsity_out, fn.name_out(), results),
    ):
        if len(given) != count:
            raise CodegenError(f"{fn.name()}: {count} {kind}s ({', '.join(names)}), got {len(given)}")
        for i in range(count):
            if sparsity(i).shape != (1, 1) or sparsity(i).nnz() != 1:
                raise CodegenError(f"{fn.name()}: {kind} {names[i]!r} must be a dense scalar, got {sparsity(i).dim()}")
    body = []
    for k in range(fn.n_instructions()):
        op, ins, outs = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_INPUT:
            body.append(f"w{outs[0]} = ({args[ins[0]]});")
        elif op == ca.OP_OUTPUT:
            body.append(f"{results[outs[0]]} = w{ins[0]};")
        elif op == ca.OP_CONST:
            body.append(f"w{outs[0]} = {_literal(fn.instruction_constant(k))};")
        elif op in _UNARY:
            body.append(f"w{outs[0]} = {_UNARY[op].format(f'w{ins[0]}')};")
        elif op in _BINARY:
            body.append(f"w{outs[0]} = {_BINARY[op].format(f'w{ins[0]}', f'w{ins[1]}')};")
        else:
            raise CodegenError(f"{fn.name()}: CasADi operation {op} has no C translation here")
    work = ", ".join(f"w{i}" for i in range(fn.sz_w()))
    inner = f"\n{indent}    ".join([f"/* {fn.name()} */", f"double {work};", *body])
    return f"{{\n{indent}    {inner}\n{indent}}}"
