"""ADESA (and NDESA's residual) as CasADi Functions, and as dependency-free C for a robot.

The functions are built from the same closed forms as :func:`~sttw_stack.equilibrium.adesa`
(its functions evaluated on CasADi symbols, :func:`adesa_function`), and
:func:`write_c` writes them with CasADi's own code generator: no C is written by hand. The
vehicle parameters and the friction coefficient are inputs at run time, so one C file
serves every robot and every friction estimate.

``sttw_adesa(target[2], p[15], tol) -> eq[9]``
    target = [steer delta (rad), yaw rate psidot (rad/s)] (positive yaw rate turns right;
    a drift counter-steers, sign(delta) = -sign(psidot)); p = the drift model's parameter
    vector in :data:`~sttw_stack.model.drift.PARAM_NAMES` order (SI, caster in rad, mu
    among them); tol = the stop tolerance on |delta - delta_target| (rad, e.g. 1e-12).
    eq = :data:`ADESA_OUTPUTS`: [steer (rad), roll (rad), yaw rate (rad/s), front wheel
    (rad/s), rear wheel (rad/s), rear slip angle delta_r (rad), converged (1/0), residual
    |delta - delta_target| (rad), passes used]; wheel speeds are negative rolling forward.
    It runs Algorithm 1 with Newton's update and its stop test for at most
    :data:`ADESA_PASSES` passes (unrolled; a point that has stopped skips the rest), so it
    equals ``adesa(..., max_iter=ADESA_PASSES)`` to rounding (``adesa()`` itself wherever
    that meets tol within those passes, as over the paper's whole range). Targets with no drift, or invalid
    ones (NaN, |delta| >= 90 deg, zero yaw rate), give NaN and converged = 0.

``sttw_ndesa_residual(target[2], z[3], p[15]) -> (acc[3], jac[3x3])`` (optional)
    The full model's accelerations [phiddot, psiddot, omegadot_f] (rad/s^2) at x = [delta,
    phi, 0, psidot, omega_f], u = [0, omega_r] with z = [phi, omega_f, omega_r], and their
    Jacobian d acc / d z (column-major): what NDESA drives to zero with Newton's method,
    warm-started from sttw_adesa.
"""

from __future__ import annotations

import ctypes
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import casadi as ca
import numpy as np

from sttw_stack.equilibrium.analytical import (
    RightTurnConstants,
    assemble,
    closed_form_pass,
    next_t,
    results,
    signed_constants,
    stops,
    vehicle_values_of_vector,
)
from sttw_stack.equilibrium.ops import CASADI_OPS
from sttw_stack.equilibrium.types import target_checks
from sttw_stack.model.drift import PARAM_NAMES, drift_functions

#: Passes of the generated ADESA (its max_iter). Over the paper's range (counter-steer 5-15
#: deg, yaw rate 0.6-1.5 rad/s) Newton stops at tol = 1e-12 on pass 3, and within 6 passes
#: over the drift region the tests sample; a pass after a point has stopped only copies its
#: delta_f (about 5 ns), so 12 leaves margin at ~50 ns per point.
ADESA_PASSES = 12
#: The rows of sttw_adesa's output, named as the :class:`~sttw_stack.equilibrium.Equilibrium` fields.
ADESA_OUTPUTS = ("steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s",
                 "rear_slip_angle_rad", "converged", "residual", "iterations")  # fmt: skip
#: The C file's base name: DIR/sttw_adesa.c and DIR/sttw_adesa.h.
C_NAME = "sttw_adesa"
#: What CasADi's code generator is asked for: plain C with doubles and a header, no main
#: (a library), no MATLAB mex gateway.
CODEGEN_OPTIONS = {"with_header": True, "casadi_real": "double", "main": False, "mex": False}


def adesa_function(passes: int = ADESA_PASSES) -> ca.Function:
    """``sttw_adesa(target, p, tol) -> eq`` (see the module docstring), as a CasADi MX Function.

    Algorithm 1's loop is unrolled into ``passes`` passes: the first ``passes - 1`` are
    calls of one SX step (a pass of the closed forms, the stop test and Newton's update),
    each behind a short-circuiting if_else on "still running", so in C a point that has
    stopped skips the remaining passes instead of computing them; the last pass, at the
    final delta_f, gives the results (:func:`~sttw_stack.equilibrium.analytical.results`,
    :func:`~sttw_stack.equilibrium.analytical.assemble`). Hence it is
    ``adesa(..., max_iter=passes)`` to rounding, for any target.
    """
    ops = CASADI_OPS
    names = [f.name for f in fields(RightTurnConstants)]
    target, p, tol = ca.SX.sym("target", 2), ca.SX.sym("p", len(PARAM_NAMES)), ca.SX.sym("tol")
    c = signed_constants(target[0], target[1], vehicle_values_of_vector(p, PARAM_NAMES, ops), ops)
    constants = ca.Function(
        "sttw_adesa_constants", [target, p], [ca.vertcat(*(getattr(c, n) for n in names))]
    )

    packed, t, tan_tol = ca.SX.sym("c", len(names)), ca.SX.sym("t"), ca.SX.sym("tan_tol")
    c = RightTurnConstants(**{n: packed[i] for i, n in enumerate(names)})
    s = closed_form_pass(t, c, ops)
    stop = stops(s, tan_tol, ops)
    step = ca.Function(
        "sttw_adesa_step",
        [t, packed, tan_tol],
        [ca.vertcat(ops.where(stop, t, next_t(t, s, c, "newton", 1.0, ops)), stop)],
    )
    hold = ca.Function("sttw_adesa_hold", [t, packed, tan_tol], [ca.vertcat(t, 1.0)])
    # One Switch called on every pass (an if_else per pass would be a copy of the step each):
    # the step where the point still runs, else its delta_f held with "stopped".
    guarded_step = ca.Function.if_else("sttw_adesa_guarded_step", step, hold)
    valid = target_checks(target[0], target[1], ops)
    valid = ops.logical_and(ops.logical_and(valid[0], valid[1]), ops.logical_and(valid[2], valid[3]))
    out = assemble(results(t, s, c, ops), target[1], tol, ops)
    out["converged"] = ops.logical_and(valid, out["converged"])  # invalid targets: NaN, not converged
    finish = ca.Function(
        "sttw_adesa_finish",
        [t, packed, target, tol],
        [
            ca.vertcat(
                *(
                    out[n] if n == "converged" else out[n] * ops.where(valid, 1.0, math.nan)
                    for n in ADESA_OUTPUTS[:-1]
                )
            )
        ],
    )

    target, p, tol = ca.MX.sym("target", 2), ca.MX.sym("p", len(PARAM_NAMES)), ca.MX.sym("tol")
    cm = constants(target, p)
    tan_tol = ca.tan(tol)
    t, running, iterations = (
        cm[names.index("T_target")],
        ca.MX(1.0),
        ca.MX(1.0),
    )  # start: delta_f = delta_target
    for _ in range(passes - 1):
        stepped = guarded_step(running, t, cm, tan_tol)
        t, running = stepped[0], ca.logic_and(running, ca.logic_not(stepped[1]))
        iterations = iterations + running
    return ca.Function(
        "sttw_adesa",
        [target, p, tol],
        [ca.vertcat(finish(t, cm, target, tol), iterations)],
        ["target", "p", "tol"],
        ["eq"],
    )


def ndesa_residual_function() -> ca.Function:
    """``sttw_ndesa_residual(target, z, p) -> (acc, jac)`` (see the module docstring)."""
    from sttw_stack.equilibrium.numerical import (
        equilibrium_state,  # numerical imports casadi solvers; only here
    )

    target, z, p = ca.SX.sym("target", 2), ca.SX.sym("z", 3), ca.SX.sym("p", len(PARAM_NAMES))
    x, u = equilibrium_state(target, z)
    acc = drift_functions().xdot(x, u, p)[2:]
    return ca.Function(
        "sttw_ndesa_residual",
        [target, z, p],
        [ca.densify(acc), ca.densify(ca.jacobian(acc, z))],
        ["target", "z", "p"],
        ["acc", "jac"],
    )


def functions(with_ndesa_residual: bool = False) -> list[ca.Function]:
    """The functions :func:`write_c` writes, in order."""
    return [adesa_function()] + ([ndesa_residual_function()] if with_ndesa_residual else [])


def readme(with_ndesa_residual: bool = False) -> str:
    """The README.txt written beside the C: what the functions take and return, and how to call them."""
    params = "\n".join(f"    p[{i:2d}] {name}" for i, name in enumerate(PARAM_NAMES))
    outputs = "\n".join(f"    eq[{i}] {name}" for i, name in enumerate(ADESA_OUTPUTS))
    # the backslash continues the first line (the README's text is unchanged)
    text = f"""sttw_adesa.c / sttw_adesa.h: generated by `sttw equilibrium codegen` (CasADi \
{ca.__version__}'s code
generator) from sttw_stack/equilibrium/analytical.py. Do not edit; regenerate.

Plain C99 with doubles; it needs only libm:  cc -O2 -c sttw_adesa.c  (link with -lm).
Every function has CasADi's calling convention:

    int NAME(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

arg[i] points to input i, res[i] to output i (dense, column-major); NAME_work(&n_arg, &n_res,
&n_iw, &n_w) gives the sizes of arg, res, iw and w to allocate (NAME_work is 0 where no work
memory is needed). It returns 0 on success. Units are SI, angles in radians. Signs: positive
yaw rate turns right, a drift counter-steers (sign(steer) = -sign(yaw rate)), wheel speeds are
negative when rolling forward.

sttw_adesa(target[2], p[15], tol[1]) -> eq[9]
  The paper's Algorithm 1 (ADESA) with Newton's update and its stop test |delta - delta_target| < tol,
  at most {ADESA_PASSES} passes (unrolled; a point that has stopped skips the rest): the same as
  sttw_stack.equilibrium.adesa(..., max_iter={ADESA_PASSES}) to rounding.
  target[0] steer delta (rad), target[1] yaw rate psidot (rad/s)
  p, the vehicle (sttw_stack.model.drift.PARAM_NAMES; the friction coefficient mu is p[5]):
{params}
  tol: stop tolerance on |delta - delta_target| (rad), e.g. 1e-12
  eq (NaN and converged 0 where there is no drift or the target is invalid):
{outputs}
"""
    if with_ndesa_residual:
        text += """
sttw_ndesa_residual(target[2], z[3], p[15]) -> acc[3], jac[3x3]
  NDESA's residual: the full drift model's accelerations [phiddot, psiddot, omegadot_f] (rad/s^2)
  at x = [delta, phi, 0, psidot, omega_f], u = [0, omega_r], z = [phi (rad), omega_f (rad/s),
  omega_r (rad/s)], and jac = d acc / d z (column-major). An equilibrium has acc = 0: Newton
  steps z <- z - jac^-1 acc from sttw_adesa's [roll, front wheel, rear wheel] refine ADESA
  to the full model's equilibrium (sttw_stack.equilibrium.ndesa).
"""
    return text


def generate_c_source(with_ndesa_residual: bool = False) -> dict[str, str]:
    """The generated files by name: ``sttw_adesa.c``, ``sttw_adesa.h`` and ``README.txt``.

    Each C file starts with a comment pointing to the README (the input and output order).
    """
    generator = ca.CodeGenerator(f"{C_NAME}.c", CODEGEN_OPTIONS)
    for fn in functions(with_ndesa_residual):
        generator.add(fn)
    with tempfile.TemporaryDirectory() as tmp:
        generator.generate(f"{tmp}{os.sep}")
        files = {name: (Path(tmp) / name).read_text() for name in (f"{C_NAME}.c", f"{C_NAME}.h")}
    names = ", ".join(fn.name() for fn in functions(with_ndesa_residual))
    banner = (
        f"/* {names}: ADESA of the STTW drift stack, generated by CasADi {ca.__version__} "
        f"(sttw equilibrium codegen).\n   Inputs, outputs and units: README.txt beside this file. */\n"
    )
    return {name: banner + text for name, text in files.items()} | {"README.txt": readme(with_ndesa_residual)}


def write_c(directory: str | Path, with_ndesa_residual: bool = False) -> list[Path]:
    """Write :func:`generate_c_source`'s files into ``directory`` (created if missing).

    Each file is written whole or not at all (a temporary file moved into place). Returns
    the paths written. Raises ``NotADirectoryError`` when ``directory`` is an existing file.
    """
    from sttw_stack.core.fileio import atomic_write

    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(f"{directory}: exists and is not a folder")
    files = generate_c_source(with_ndesa_residual)  # generate before touching the folder
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in files.items():
        with atomic_write(directory / name) as handle:
            handle.write(text)
        written.append(directory / name)
    return written


#: Points per call of the batch function sttw_adesa_batch (a serial map of sttw_adesa).
BATCH_POINTS = 256


def compiled_adesa_batch() -> Callable[[np.ndarray, np.ndarray, np.ndarray, float], np.ndarray] | None:
    """A batch ADESA through the generated C, or None without a C compiler.

    The generated code plus ``sttw_adesa_batch`` (CasADi's serial map of ``sttw_adesa``
    over :data:`BATCH_POINTS` targets, p and tol shared) is compiled with gcc -O2 once and
    cached (:func:`sttw_stack.model.compiled.compile_source`). The returned
    ``solve(steer, yaw, p, tol)`` takes 1-D float arrays (rad, rad/s), the parameter vector
    (:func:`sttw_stack.model.drift.param_vector`) and tol (rad), and returns an (n, 9) array
    of :data:`ADESA_OUTPUTS`. For benchmarks and tests: the project itself uses :func:`adesa`.
    """
    from sttw_stack.model.compiled import compile_source

    single = adesa_function()
    generator = ca.CodeGenerator(f"{C_NAME}.c", CODEGEN_OPTIONS)
    generator.add(single)
    generator.add(single.map("sttw_adesa_batch", "serial", BATCH_POINTS, [1, 2], []))
    with tempfile.TemporaryDirectory() as tmp:
        generator.generate(f"{tmp}{os.sep}")
        source = (Path(tmp) / f"{C_NAME}.c").read_text()
    path = compile_source("sttw_adesa_batch", source, ("-O2",))
    if path is None:
        return None
    batch = GeneratedFunction(path, "sttw_adesa_batch")

    def solve(steer: np.ndarray, yaw: np.ndarray, p: np.ndarray, tol: float) -> np.ndarray:
        n = steer.size
        padded = -(-n // BATCH_POINTS) * BATCH_POINTS
        targets = np.empty((padded, 2))  # row i = target i: CasADi's column-major 2 x n
        targets[:n, 0], targets[:n, 1] = steer, yaw
        targets[n:] = (-0.2, 1.0)  # padding: any valid target
        out = np.empty((padded, len(ADESA_OUTPUTS)))
        p, tol_in = np.ascontiguousarray(p, dtype=float), np.array([tol])
        for lo in range(0, padded, BATCH_POINTS):
            batch([targets[lo : lo + BATCH_POINTS], p, tol_in], [out[lo : lo + BATCH_POINTS]])
        return out[:n]

    return solve


__all__ = [
    "ADESA_OUTPUTS",
    "ADESA_PASSES",
    "GeneratedFunction",
    "adesa_function",
    "compiled_adesa_batch",
    "generate_c_source",
    "ndesa_residual_function",
    "write_c",
]


class GeneratedFunction:
    """A function of a shared library built from :func:`generate_c_source`, called through
    ctypes with CasADi's generated signature

        int NAME(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)

    (the work sizes from ``NAME_work``). Inputs and outputs are dense float64 arrays,
    column-major as CasADi stores them. Not thread-safe: one work buffer per object.
    """

    def __init__(self, library: str | Path, name: str) -> None:
        lib = ctypes.CDLL(str(library))
        self.name = name
        self._fn = getattr(lib, name)
        self._fn.restype = ctypes.c_int
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work = getattr(lib, f"{name}_work")
        work.restype = ctypes.c_int
        if work(*(ctypes.byref(v) for v in sizes)) != 0:
            raise RuntimeError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (v.value for v in sizes)
        self.n_in, self.n_out = getattr(lib, f"{name}_n_in")(), getattr(lib, f"{name}_n_out")()
        self._arg = (ctypes.c_void_p * max(n_arg, 1))()
        self._res = (ctypes.c_void_p * max(n_res, 1))()
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))

    def __call__(self, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        """Evaluate into ``outputs`` (preallocated, C-contiguous float64, sized as the function's)."""
        for i, x in enumerate(inputs):
            self._arg[i] = x.ctypes.data
        for i, y in enumerate(outputs):
            self._res[i] = y.ctypes.data
        if (
            self._fn(
                self._arg,
                self._res,
                self._iw.ctypes.data_as(ctypes.c_void_p),
                self._w.ctypes.data_as(ctypes.c_void_p),
                0,
            )
            != 0
        ):
            raise RuntimeError(f"{self.name} returned an error")
