"""Compiled, vectorised ADESA (projection scheme) for large batches.

The numpy ADESA (:mod:`sttw_stack.equilibrium.analytical`) is the reference and stays the
single definition of the math; this module is a C transcription of the same steps, held
equal to it to 1e-12 (relative) by ``tests/sttw_stack/test_adesa_kernel.py``:

- :func:`~sttw_stack.equilibrium.analytical.right_turn_constants` (V, k, A with the
  ``front_gyro_factor`` term, B, tan(delta_target)) for the target mirrored to a right turn,
- :func:`~sttw_stack.equilibrium.analytical.closed_form_pass`: eqs. 28-33 evaluated
  algebraically (cos(delta_f) = 1/sqrt(1 + t^2), q = sin(gamma) = k cos(delta_f),
  sin(delta_r) = cos(delta_f) sqrt(1 - q^2) + t cos(delta_f) q, roll from eq. 32, delta from
  eq. 33), with the stopping test |tan(delta - delta_target)| < tan(tol),
- the projection update with the secant acceleration of ``_solve_right_turn``,
- :func:`~sttw_stack.equilibrium.analytical.wheel_speeds` (eqs. 30-31), delta_r (eq. 29),
  and the mirroring back and NaN masking of :func:`~sttw_stack.equilibrium.analytical.adesa`.

Why the constants and the finishing step are in C too: at 100 000 points the numpy
constants (one np.tan and ~20 array ops) cost ~70 ns per point and the finishing masks
~20 ns, several times the kernel's own iteration, so a kernel fed from numpy could not
approach ~10 ns per point.

Iteration semantics are those of the numpy path exactly: points are processed in chunks of
``chunk`` (the numpy path's CHUNK) and every point of a chunk runs the same number of
passes, until no point of the chunk fails the stopping test (NaN, i.e. no geometry, never
holds the loop) or ``max_iter`` passes; ``iterations`` is that per-chunk count.

Compiler flags: no ``-ffast-math``. It implies ``-ffinite-math-only``, under which gcc may
fold the ``isfinite`` tests (that route no-geometry points to NaN and guard the secant
step) to constants. Instead ``-fno-math-errno`` (lets sqrt become one instruction),
``-fno-trapping-math`` (lets gcc if-convert and mask) and ``-fopenmp-simd`` (honours the
``omp simd`` loops and the ``declare simd`` declarations of cos, tan, atan and asin, which
glibc's libmvec implements; ``-lm`` pulls libmvec in as needed). Divisions stay IEEE.
libmvec's functions are within a few ulp of libm's, which is far inside 1e-12.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import math
import os
from functools import lru_cache
from pathlib import Path

import numpy as np

from sttw_stack.compiled import CompileError, compile_source
from sttw_stack.params import VehicleParams

log = logging.getLogger(__name__)

#: Below this many points the numpy path is used (measured crossover; see module docstring
#: of benchmarks/bench_equilibrium.py for numbers).
MIN_POINTS = 64
#: Threads the kernel spreads its chunks over (chunks are independent: results do not
#: depend on it). One by default: on the shared 2-core machine a second thread lost to
#: contention (measured 63 ns/point with 1, 230 with 2 under load). $STTW_ADESA_THREADS overrides.
THREADS = int(os.environ.get("STTW_ADESA_THREADS", "1"))

FLAGS: tuple[str, ...] = (
    "-O3",
    "-march=native",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-fopenmp",
    "-mprefer-vector-width=512",
    "-fPIC",
    "-shared",
)

SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

/* Vector variants from glibc's libmvec (math.h only declares them under -ffast-math). */
#pragma omp declare simd notinbranch
extern double cos(double);
#pragma omp declare simd notinbranch
extern double tan(double);
#pragma omp declare simd notinbranch
extern double atan(double);
#pragma omp declare simd notinbranch
extern double asin(double);

/* One chunk of n <= chunk points; returns the passes. Scratch: 7 arrays of n doubles. */
static int64_t solve_chunk(
    int64_t n, const double *restrict steer, const double *restrict yaw,
    double m, double h, double r, double b, double g, double I_r, double I_f, double gyro,
    double cos_lam, double mu, double tol, double tan_tol, int64_t max_iter,
    double *restrict delta, double *restrict phi, double *restrict omega_f,
    double *restrict omega_r, double *restrict delta_r, double *restrict error,
    int64_t *restrict iters, uint8_t *restrict converged, double *restrict scratch)
{
    double *restrict Tt = scratch, *restrict K = scratch + n, *restrict A = scratch + 2 * n;
    double *restrict B = scratch + 3 * n, *restrict t = scratch + 4 * n;
    double *restrict t_prev = scratch + 5 * n, *restrict r_prev = scratch + 6 * n;
    const double inv_cos_lam = 1.0 / cos_lam;
    #pragma omp simd
    for (int64_t i = 0; i < n; i++) {           /* right_turn_constants, same operation order */
        double turn = yaw[i] > 0.0 ? 1.0 : -1.0;
        double w = fabs(yaw[i]);
        double V = mu * g / w;
        double D = m * h * (h * w * w + g);
        K[i] = b * w * w / (mu * g);
        A[i] = (m * V * h * w + gyro * I_f * V * w / r) / D;
        B[i] = I_r * V * w / (r * D);
        Tt[i] = tan(turn * steer[i]);
        t[i] = Tt[i];                           /* Algorithm 1 starts at delta_f = delta_target */
    }
    int64_t passes;
    const double *t_used = t_prev;               /* the t the last pass was evaluated at */
    for (passes = 1; passes <= max_iter; passes++) {
        int bad = 0;
        const int secant = passes > 1;
        /* closed_form_pass rearranged to one sqrt and three divisions (divisions dominate):
           with u = 1 + t^2, sin_dr = cos_df (sqrt(1 - q^2) + t q) = (sqrt(u - k^2) + t k) / u
           (NaN exactly when q > 1), so phi = A sin_dr + B / sin_dr = (A s^2 + B u^2) / (u s)
           with s = sqrt(u - k^2) + t k. The stopping test |tan_err| >= tan(tol) is taken
           multiplied out; cos_df, q, sin_dr and tan_err themselves are formed once, after
           the last pass, in the reference's own form. */
        #pragma omp simd reduction(|:bad)
        for (int64_t i = 0; i < n; i++) {
            double ti = t[i];
            double u = 1.0 + ti * ti;
            double s = sqrt(u - K[i] * K[i]) + ti * K[i];
            double ph = (A[i] * s * s + B[i] * u * u) / (u * s);
            double cos_phi = cos(ph);
            double T = ti * cos_phi * inv_cos_lam;
            double t_proj = Tt[i] * cos_lam / cos_phi;
            bad |= fabs(T - Tt[i]) >= tan_tol * fabs(1.0 + T * Tt[i]);  /* NaN: false */
            phi[i] = ph; delta[i] = T;
            /* projection with the secant acceleration: t - resid / slope with slope =
               dr / dt, taken as t - resid dt / dr; |slope| > 1e-300 as |dr| > 1e-300 |dt|. */
            double resid = ti - t_proj;
            double t_next = t_proj;
            if (secant) {
                double dr = resid - r_prev[i], dt = ti - t_prev[i];
                double step = ti - resid * dt / dr;
                t_next = fabs(dr) > 1e-300 * fabs(dt) ? step : t_proj;
                t_next = isfinite(t_next) ? t_next : t_proj;
            }
            t_prev[i] = ti; r_prev[i] = resid; t[i] = t_next;
        }
        if (!bad) break;
    }
    if (passes > max_iter) { passes = max_iter; t_used = t; }  /* numpy keeps the updated t */
    #pragma omp simd
    for (int64_t i = 0; i < n; i++) {           /* wheel_speeds, eq. 29, mirroring and masking */
        double turn = yaw[i] > 0.0 ? 1.0 : -1.0;
        double V = mu * g / fabs(yaw[i]);
        double tf = t_used[i], T = delta[i], ph = phi[i];
        double cos_df = 1.0 / sqrt(1.0 + tf * tf);
        double q = K[i] * cos_df;
        double sin_dr = cos_df * sqrt(1.0 - q * q) + tf * cos_df * q;
        double tan_err = (T - Tt[i]) / (1.0 + T * Tt[i]);
        double d = atan(T);
        double wf = -V * sin_dr / (r * cos_df);
        double wr = -V / (r * sin_dr);
        double dr = 0.5 * M_PI + atan(tf) - asin(q);
        double err = fabs(atan(tan_err));
        int physical = (dr > 0.0) & (dr < M_PI) & (isfinite(ph) != 0);
        delta[i] = physical ? turn * d : NAN;
        phi[i] = physical ? turn * ph : NAN;
        omega_f[i] = physical ? wf : NAN;
        omega_r[i] = physical ? wr : NAN;
        delta_r[i] = physical ? turn * dr : NAN;
        error[i] = err;
        converged[i] = physical & (err < tol);
        iters[i] = passes;
    }
    return passes;
}

/* ADESA over n signed targets, chunks spread over `threads` threads (chunks are
   independent, so the result does not depend on the thread count). 0 on success, -1 when
   scratch memory is unavailable. */
int adesa_solve(
    int64_t n, const double *steer, const double *yaw,
    double m, double h, double r, double b, double g, double I_r, double I_f, double gyro,
    double cos_lam, double mu, double tol, double tan_tol, int64_t max_iter, int64_t chunk,
    int64_t threads, double *delta, double *phi, double *omega_f, double *omega_r,
    double *delta_r, double *error, int64_t *iters, uint8_t *converged)
{
    int failed = 0;
    int64_t n_chunks = (n + chunk - 1) / chunk;
    if (threads > n_chunks) threads = n_chunks;
    if (threads < 1) threads = 1;
    #pragma omp parallel num_threads(threads) reduction(|:failed)
    {
        double *scratch = malloc(sizeof(double) * 7 * (size_t)chunk);
        if (!scratch) failed = 1;
        #pragma omp for schedule(dynamic, 1)
        for (int64_t c = 0; c < n_chunks; c++) {
            if (!scratch) continue;
            int64_t lo = c * chunk, k = n - lo < chunk ? n - lo : chunk;
            solve_chunk(k, steer + lo, yaw + lo, m, h, r, b, g, I_r, I_f, gyro, cos_lam, mu, tol,
                        tan_tol, max_iter, delta + lo, phi + lo, omega_f + lo, omega_r + lo,
                        delta_r + lo, error + lo, iters + lo, converged + lo, scratch);
        }
        free(scratch);
    }
    return failed ? -1 : 0;
}
"""


def _cpu_tag() -> str:
    """A short hash of this CPU's feature flags, so a cache shared between machines never
    hands a ``-march=native`` library to a CPU without those instructions."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return hashlib.sha256(line.encode()).hexdigest()[:16]
    except OSError:
        pass
    return "unknown"


_D = ctypes.c_double
_P = ctypes.c_void_p
_ARGTYPES = [ctypes.c_int64, _P, _P] + [_D] * 12 + [ctypes.c_int64] * 3 + [_P] * 8


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The compiled kernel (compiled on first use, then from the disk cache), or None.

    None when no C compiler is installed or compiling fails (logged once); callers then
    use the numpy path, which gives the same results.
    """
    source = f"/* cpu {_cpu_tag()} */\n{SOURCE}"
    try:
        path = compile_source("adesa_kernel", source, FLAGS)
    except CompileError as exc:
        log.warning("ADESA kernel did not compile, using numpy: %s", exc)
        return None
    if path is None:
        return None
    lib = ctypes.CDLL(str(path))
    lib.adesa_solve.argtypes = _ARGTYPES
    lib.adesa_solve.restype = ctypes.c_int
    return lib


def solve(
    lib: ctypes.CDLL,
    steer: np.ndarray,
    yaw: np.ndarray,
    params: VehicleParams,
    mu: float,
    tol: float,
    max_iter: int,
    chunk: int,
    threads: int | None = None,
) -> dict[str, np.ndarray]:
    """ADESA (projection scheme) on flat validated targets, signed steer (rad), yaw (rad/s).

    Returns flat arrays keyed like :class:`~sttw_stack.equilibrium.types.Equilibrium`
    fields (steer_rad, roll_rad, front_wheel_rad_s, rear_wheel_rad_s, rear_slip_angle_rad,
    converged, residual, iterations), already mirrored back and NaN where no equilibrium
    exists: the same values the numpy path gives. ``yaw`` must be non-zero.
    """
    steer = np.ascontiguousarray(steer, dtype=np.float64)
    yaw = np.ascontiguousarray(yaw, dtype=np.float64)
    n = steer.size
    names = ("steer_rad", "roll_rad", "front_wheel_rad_s", "rear_wheel_rad_s", "rear_slip_angle_rad", "residual")
    out = {name: np.empty(n) for name in names}
    out["iterations"] = np.empty(n, dtype=np.int64)
    out["converged"] = np.empty(n, dtype=np.bool_)  # one byte, written 0/1 by the kernel
    p = params
    threads = THREADS if threads is None else threads
    status = lib.adesa_solve(
        n, steer.ctypes.data, yaw.ctypes.data,
        p.mass_kg, p.com_height_m, p.wheel_radius_m, p.wheelbase_m, p.gravity_m_s2,
        p.rear_wheel_inertia_kg_m2, p.front_wheel_inertia_kg_m2, p.front_gyro_factor,
        math.cos(p.caster_rad), mu, tol, math.tan(tol), max_iter, chunk, threads,
        *(out[name].ctypes.data for name in names), out["iterations"].ctypes.data, out["converged"].ctypes.data,
    )  # fmt: skip
    if status != 0:
        raise MemoryError("ADESA kernel: no memory for its scratch arrays")
    return out
