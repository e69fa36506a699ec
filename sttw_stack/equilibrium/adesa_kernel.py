"""ADESA compiled for large batches: the numpy passes, generated as vectorised C.

Nothing here restates the closed forms. The functions of
:mod:`sttw_stack.equilibrium.analytical` (target checks, constants, one pass and its
stopping test, the Newton update, the results and their mirroring) are evaluated once on
CasADi symbols; :func:`sttw_stack.codegen.c_block` writes the four resulting scalar
functions (``init``, ``evaluate``, ``update``, ``finish``) as C blocks, and the driver
below only loops: over chunks of :data:`CHUNK` points, over passes until every point of
the chunk has stopped, and over the points of a chunk in ``#pragma omp simd`` loops, so
gcc turns each pass into AVX-512 (or AVX2) code, with glibc's vector tan/atan (libmvec).

Semantics are the numpy path's: each point stops on its own at the first pass that meets
the stopping test (or has no geometry, or reaches ``max_iter``), later passes leave it
untouched, and its pass count is its own; so a point's result never depends on its
batch-mates or on how the batch is shared between threads. The numpy path is the
reference, and the kernel is held equal to it by ``tests/sttw_stack/test_adesa_kernel.py``
(to rounding: gcc fuses multiply-adds, and CasADi's cos and sin are series, see
:class:`~sttw_stack.equilibrium.ops.CasadiOps`).

Threads: the batch is shared out in blocks of :data:`BLOCK` points through an atomic
counter, by the calling thread (inside one ctypes call, which releases the GIL) and up to
``THREADS - 1`` helper threads of the kernel's own (:data:`THREAD_POOL_SOURCE`); the call
returns when every block is done. No OpenMP runtime is linked (``-fopenmp-simd`` only),
and a forked child resets the helpers, so ``fork`` stays safe.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
from functools import lru_cache

import casadi as ca
import numpy as np

from sttw_stack.codegen import SIMD_FLAGS, VECTOR_MATH_DECLARATIONS, c_block
from sttw_stack.compiled import CompileError, compile_source
from sttw_stack.equilibrium.analytical import (
    VEHICLE_FIELDS,
    assemble,
    closed_form_pass,
    next_t,
    results,
    signed_constants,
    stops,
    vehicle_values,
)  # fmt: skip
from sttw_stack.equilibrium.ops import CASADI_OPS
from sttw_stack.equilibrium.types import target_checks
from sttw_stack.params import VehicleParams

log = logging.getLogger(__name__)

#: Batches smaller than this use numpy (the kernel's fixed cost, ~5 us, is then the larger).
MIN_POINTS = 64
#: Points per chunk: the chunk's per-point state (~22 doubles a point) stays in L1/L2.
CHUNK = 256
#: Points a thread takes from the batch at a time (a multiple of CHUNK): small enough to
#: balance two threads on a machine whose cores run at different speeds, large enough that
#: taking a block (one atomic add) costs nothing.
BLOCK = 16 * CHUNK
#: Threads a batch is split over: $STTW_ADESA_THREADS, else every core (at most 8).
#: Results do not depend on it.
THREADS = int(os.environ.get("STTW_ADESA_THREADS", "0")) or min(os.cpu_count() or 1, 8)
#: A batch gets one thread per this many points, up to THREADS (a hand-off costs ~20 us).
POINTS_PER_THREAD = 20_000

#: gcc flags: vectorisable C (:data:`~sttw_stack.codegen.SIMD_FLAGS`) with POSIX threads.
KERNEL_FLAGS = (*SIMD_FLAGS, "-pthread")
#: Kernel inputs besides the targets, in the order of the ``p`` array.
PARAMS = VEHICLE_FIELDS + ("tol", "tan_tol")
#: Per-point constants the passes carry (the vehicle-level ones are recomputed from ``p``
#: inside each function, and gcc hoists them out of the loops).
POINT_CONSTANTS = ("V", "k", "A", "B", "target", "T_target")
#: Pass quantities the Newton update and :func:`~sttw_stack.equilibrium.analytical.results` read.
PASS_KEPT = ("u", "R", "s", "inv_usR", "phi", "cos_phi", "T", "gap", "scale")
#: Outputs, in row order of the kernel's float block; then iterations (int32) and converged (uint8).
FLOAT_OUTPUTS = ("steer_rad", "roll_rad", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s",
                 "rear_slip_angle_rad", "residual")  # fmt: skip


def _symbolic_functions() -> tuple[ca.Function, ...]:
    """(init, evaluate, update, finish_fast, finish_exact): scalar SX functions of the
    analytical module's closed forms.

    init: target checks and per-point constants; evaluate: one pass and its stopping test;
    update: the Newton step from a pass; finish_*: results, mirrored and masked, with the
    steer's arctangent as its series near the target (fast, and whether that point needs
    the exact one) or exact (:func:`~sttw_stack.equilibrium.analytical.results`).
    """
    sx = {name: ca.SX.sym(name) for name in ("steer", "yaw", "t", *PARAMS, *POINT_CONSTANTS, *PASS_KEPT)}
    p = [sx[name] for name in PARAMS]
    vehicle = {name: sx[name] for name in VEHICLE_FIELDS}
    ops = CASADI_OPS

    c = signed_constants(sx["steer"], sx["yaw"], vehicle, ops)
    checks = target_checks(sx["steer"], sx["yaw"], ops)
    valid = ops.logical_and(ops.logical_and(checks[0], checks[1]), ops.logical_and(checks[2], checks[3]))
    init = ca.Function(
        "init", [sx["steer"], sx["yaw"], *p], [ops.logical_not(valid), *(getattr(c, n) for n in POINT_CONSTANTS)],
        ["steer", "yaw", *PARAMS], ["invalid", *POINT_CONSTANTS],
    )

    # Later functions take the per-point constants as inputs; the vehicle-level ones
    # (1 / cos(lambda), r) are rebuilt from the same expressions.
    carried = {n: sx[n] for n in POINT_CONSTANTS}
    c_in = type(c)(**{f: carried.get(f, getattr(c, f)) for f in c.__dataclass_fields__})
    s = closed_form_pass(sx["t"], c_in, ops)
    evaluate = ca.Function(
        "evaluate", [sx["t"], *carried.values(), *p], [stops(s, sx["tan_tol"], ops), *(s[n] for n in PASS_KEPT)],
        ["t", *POINT_CONSTANTS, *PARAMS], ["stop", *PASS_KEPT],
    )
    kept = {n: sx[n] for n in PASS_KEPT}
    update = ca.Function(
        "update", [sx["t"], *kept.values(), *carried.values(), *p], [next_t(sx["t"], kept, c_in, "newton", 1.0, ops)],
        ["t", *PASS_KEPT, *POINT_CONSTANTS, *PARAMS], ["t_next"],
    )
    finish_in = [sx["t"], *kept.values(), *carried.values(), sx["yaw"], *p]
    finish_names = ["t", *PASS_KEPT, *POINT_CONSTANTS, "yaw", *PARAMS]
    exact = assemble(results(sx["t"], kept, c_in, ops), sx["yaw"], sx["tol"], ops)
    finish_exact = ca.Function("finish_exact", finish_in, [*(exact[n] for n in FLOAT_OUTPUTS), exact["converged"]],
                               finish_names, [*FLOAT_OUTPUTS, "converged"])
    near = results(sx["t"], kept, c_in, ops, near_target=True)
    fast = assemble(near, sx["yaw"], sx["tol"], ops)
    finish_fast = ca.Function(
        "finish_fast", finish_in, [*(fast[n] for n in FLOAT_OUTPUTS), fast["converged"], near["exact_needed"]],
        finish_names, [*FLOAT_OUTPUTS, "converged", "exact_needed"],
    )
    return init, evaluate, update, finish_fast, finish_exact


def kernel_source() -> str:
    """The C source of the kernel: the generated blocks inside the driver loops."""
    init, evaluate, update, finish_fast, finish_exact = _symbolic_functions()
    ind = " " * 12
    # Chunk arrays are prefixed (c_ constants, q_ pass quantities, o_ outputs, e_ exact
    # outputs) so that no name meets a C local.
    c_arr = [f"c_{n}[i]" for n in POINT_CONSTANTS]
    q_arr = [f"q_{n}[i]" for n in PASS_KEPT]
    o_arr = [f"o_{n}[i]" for n in FLOAT_OUTPUTS]
    e_arr = [f"e_{n}[i]" for n in FLOAT_OUTPUTS]
    init_block = c_block(init, ["in_steer[i]", "in_yaw[i]", *PARAMS], ["bad", *c_arr], ind)
    ind = " " * 16
    evaluate_block = c_block(evaluate, ["c_t[i]", *c_arr, *PARAMS], ["stop", *q_arr], ind)
    update_block = c_block(update, ["c_t[i]", *q_arr, *c_arr, *PARAMS], ["t_next"], ind)
    finish_args = ["c_t[i]", *q_arr, *c_arr, "in_yaw[i]", *PARAMS]
    finish_direct = c_block(finish_fast, finish_args, [*(f"out_float[{r} * n + lo + i]" for r in range(len(o_arr))),
                                                       "o_converged[i]", "o_exact[i]"], ind)
    finish_local = c_block(finish_fast, finish_args, [*o_arr, "o_converged[i]", "o_exact[i]"], ind)
    finish_exact_block = c_block(finish_exact, finish_args, [*e_arr, "e_converged[i]"], ind)
    arrays = ("in_steer[i]", "in_yaw[i]", "c_t[i]", *c_arr, *q_arr, *o_arr, "o_converged[i]", "o_exact[i]", *e_arr,
              "e_converged[i]", "active[i]", "passes[i]")
    chunk_arrays = "\n    ".join(f"double {a.removesuffix('[i]')}[CHUNK] __attribute__((aligned(64)));" for a in arrays)
    copy_out = "\n                ".join(f"out_float[{r} * n + lo + i] = {o};" for r, o in enumerate(o_arr))
    copy_exact = "\n                    ".join(f"out_float[{r} * n + lo + i] = {e};" for r, e in enumerate(e_arr))
    return f"""/* ADESA batch kernel, generated by sttw_stack/equilibrium/adesa_kernel.py: do not edit. */
#include <math.h>
#include <stdint.h>

{VECTOR_MATH_DECLARATIONS}

#define CHUNK {CHUNK}
#define BLOCK {BLOCK}

/* ADESA of n signed targets. p: the {len(PARAMS)} inputs {", ".join(PARAMS)}.
   out_float: {len(FLOAT_OUTPUTS)} rows ({", ".join(FLOAT_OUTPUTS)}), n doubles apart.
   ctl: three counters shared by every thread working on the batch, zero at the start:
   [0] the next point to take, in blocks of BLOCK points (so any number of threads may
   call this at once on the same batch and share it out), [1] the points done, [2] the
   invalid targets seen (their outputs are meaningless). With `wait` the call returns only
   when all n points are done: the caller's thread then needs no wake-up from the others
   (a wake-up across cores costs ~100 us in a VM, a tenth of a 100 000-point batch); the
   helpers' calls (wait = 0) return when no block is left to take.

   The math loops run over whole, aligned chunk arrays (the last chunk padded with a copy
   of its first target): with a constant trip count that the vector width divides, gcc
   emits neither a peeled nor a scalar remainder loop, so every point goes through the
   same vector code and its result does not depend on where it sits in the batch. */
void adesa_solve(const int64_t n, const double *restrict steer, const double *restrict yaw,
                 const double *restrict p, const int64_t max_iter, double *restrict out_float,
                 int32_t *restrict iterations, uint8_t *restrict converged, int64_t *ctl, const int64_t wait)
{{
{chr(10).join(f"    const double {name} = p[{i}];" for i, name in enumerate(PARAMS))}
    {chunk_arrays}
    for (int64_t block = __atomic_fetch_add(&ctl[0], BLOCK, __ATOMIC_RELAXED); block < n;
         block = __atomic_fetch_add(&ctl[0], BLOCK, __ATOMIC_RELAXED)) {{
    int64_t invalid = 0;
    for (int64_t lo = block; lo < n && lo < block + BLOCK; lo += CHUNK) {{
        const int64_t m = n - lo < CHUNK ? n - lo : CHUNK;
        for (int64_t i = 0; i < m; i++) {{  /* plain copies */
            in_steer[i] = steer[lo + i];
            in_yaw[i] = yaw[lo + i];
        }}
        for (int64_t i = m; i < CHUNK; i++) {{
            in_steer[i] = steer[lo];
            in_yaw[i] = yaw[lo];
        }}
        #pragma omp simd reduction(+:invalid)
        for (int64_t i = 0; i < CHUNK; i++) {{
            double bad;
            {init_block}
            invalid += (bad != 0.0) & (i < m);
            c_t[i] = c_T_target[i];  /* Algorithm 1 starts from delta_f = delta_target */
            active[i] = 1.0;
            passes[i] = 0.0;
        }}
        for (int64_t k = 1; k <= max_iter; k++) {{
            double still = 0.0;
            const int last = k == max_iter;
            /* A stopped point keeps its t, so a later pass recomputes its last pass bit for
               bit: the pass quantities are stored unconditionally (conditional stores next
               to vector math calls keep gcc from vectorising), and tests are bitwise. */
            #pragma omp simd reduction(+:still)
            for (int64_t i = 0; i < CHUNK; i++) {{
                double stop;
                {evaluate_block}
                const double goes_on = ((active[i] != 0.0) & (stop == 0.0) & !last) ? 1.0 : 0.0;
                passes[i] += active[i];
                active[i] = goes_on;
                still += goes_on;
            }}
            if (still == 0.0) break;  /* the usual last pass: no Newton step to take */
            #pragma omp simd
            for (int64_t i = 0; i < CHUNK; i++) {{
                double t_next;
                {update_block}
                c_t[i] = active[i] != 0.0 ? t_next : c_t[i];
            }}
        }}
        double exact_needed = 0.0;
        if (m == CHUNK) {{  /* a whole chunk: results straight into the outputs */
            #pragma omp simd reduction(+:exact_needed)
            for (int64_t i = 0; i < CHUNK; i++) {{
                {finish_direct}
                exact_needed += o_exact[i];
            }}
        }} else {{  /* the batch's last, partial chunk: the same loop into local rows, then copies */
            #pragma omp simd reduction(+:exact_needed)
            for (int64_t i = 0; i < CHUNK; i++) {{
                {finish_local}
                exact_needed += o_exact[i];
            }}
            for (int64_t i = 0; i < m; i++) {{
                {copy_out}
            }}
        }}
        if (exact_needed != 0.0) {{  /* rare: points far from their target take the exact results */
            #pragma omp simd
            for (int64_t i = 0; i < CHUNK; i++) {{
                {finish_exact_block}
            }}
            for (int64_t i = 0; i < m; i++) {{
                if (o_exact[i] != 0.0) {{
                    {copy_exact}
                    o_converged[i] = e_converged[i];
                }}
            }}
        }}
        for (int64_t i = 0; i < m; i++) {{
            iterations[lo + i] = (int32_t)passes[i];
            converged[lo + i] = o_converged[i] != 0.0;
        }}
    }}
    __atomic_fetch_add(&ctl[2], invalid, __ATOMIC_RELAXED);
    /* release: whoever sees this block counted done also sees its results and invalid count */
    __atomic_fetch_add(&ctl[1], (n - block < BLOCK ? n - block : BLOCK), __ATOMIC_RELEASE);
    }}
    if (wait)  /* the caller's thread: return once every block is done, whoever took it */
        while (__atomic_load_n(&ctl[1], __ATOMIC_ACQUIRE) < n) {{
#if defined(__x86_64__) || defined(__i386__)
            __builtin_ia32_pause();
#endif
        }}
}}
""" + THREAD_POOL_SOURCE


#: The helper threads of multi-threaded batches, in C: kept spinning for a while after a
#: batch, so that back-to-back batches start on every core at once (waking a sleeping thread
#: on another core costs ~100 us in a VM, a tenth of a 100 000-point batch). Plain pthreads,
#: no OpenMP runtime: GNU libgomp is not fork-safe, and a forked child here resets the pool
#: (pthread_atfork) and starts its own helpers when it needs them.
THREAD_POOL_SOURCE = r"""
#include <pthread.h>
#include <time.h>

#define MAX_HELPERS 63
#define SPIN_NS 2000000  /* how long an idle helper polls for the next batch before sleeping */

typedef struct {
    int64_t n, max_iter;
    const double *steer, *yaw, *p;
    double *out_float;
    int32_t *iterations;
    uint8_t *converged;
    int64_t *ctl;
} adesa_job;

static pthread_mutex_t batch_lock = PTHREAD_MUTEX_INITIALIZER;  /* one threaded batch at a time */
static pthread_mutex_t job_lock = PTHREAD_MUTEX_INITIALIZER;    /* job, generation, inside */
static pthread_cond_t job_posted = PTHREAD_COND_INITIALIZER;
static adesa_job job;          /* job.n == 0: no batch to join */
static int64_t generation;     /* bumped for every batch posted */
static int helpers;            /* helper threads started in this process */
static int inside;             /* helpers inside the current job */

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static void *adesa_helper(void *unused)
{
    (void)unused;
    int64_t seen = __atomic_load_n(&generation, __ATOMIC_ACQUIRE);
    for (;;) {
        const int64_t spin_until = now_ns() + SPIN_NS;
        for (int k = 0; __atomic_load_n(&generation, __ATOMIC_ACQUIRE) == seen; k++) {
            if ((k & 63) == 0 && now_ns() > spin_until) {  /* idle: sleep until a batch is posted */
                pthread_mutex_lock(&job_lock);
                while (generation == seen) pthread_cond_wait(&job_posted, &job_lock);
                pthread_mutex_unlock(&job_lock);
                break;
            }
#if defined(__x86_64__) || defined(__i386__)
            __builtin_ia32_pause();
#endif
        }
        pthread_mutex_lock(&job_lock);
        seen = generation;
        adesa_job mine = job;
        if (mine.n > 0) inside++;
        pthread_mutex_unlock(&job_lock);
        if (mine.n == 0) continue;  /* that batch is already over */
        adesa_solve(mine.n, mine.steer, mine.yaw, mine.p, mine.max_iter, mine.out_float, mine.iterations,
                    mine.converged, mine.ctl, 0);
        pthread_mutex_lock(&job_lock);
        inside--;
        pthread_mutex_unlock(&job_lock);
    }
    return 0;
}

static void adesa_pool_reset_in_child(void)
{
    /* the parent's helpers do not exist here: start from nothing */
    pthread_mutex_init(&batch_lock, 0);
    pthread_mutex_init(&job_lock, 0);
    pthread_cond_init(&job_posted, 0);
    job.n = 0;
    generation = 0;
    helpers = 0;
    inside = 0;
}

__attribute__((constructor)) static void adesa_pool_register_fork_handler(void)
{
    pthread_atfork(0, 0, adesa_pool_reset_in_child);
}

/* adesa_solve over `threads` threads: this one and threads - 1 helpers (started on first
   need, then kept). Returns 0, or -1 when no helper could be started (the batch is then
   solved on this thread alone, with the same results). Concurrent calls take turns. */
int adesa_solve_threads(const int64_t n, const double *steer, const double *yaw, const double *p,
                        const int64_t max_iter, double *out_float, int32_t *iterations, uint8_t *converged,
                        int64_t *ctl, const int64_t threads)
{
    int status = 0;
    pthread_mutex_lock(&batch_lock);
    while (helpers < threads - 1 && helpers < MAX_HELPERS) {
        pthread_t thread;
        pthread_attr_t attr;
        pthread_attr_init(&attr);
        pthread_attr_setdetachstate(&attr, PTHREAD_CREATE_DETACHED);
        const int failed = pthread_create(&thread, &attr, adesa_helper, 0);
        pthread_attr_destroy(&attr);
        if (failed) { status = -1; break; }
        helpers++;
    }
    pthread_mutex_lock(&job_lock);
    job = (adesa_job){n, max_iter, steer, yaw, p, out_float, iterations, converged, ctl};
    __atomic_add_fetch(&generation, 1, __ATOMIC_RELEASE);
    pthread_cond_broadcast(&job_posted);
    pthread_mutex_unlock(&job_lock);
    adesa_solve(n, steer, yaw, p, max_iter, out_float, iterations, converged, ctl, 1);
    /* retire the job: no helper joins it from now on, and wait for those inside to leave
       (they only have to find that no block is left) before the arrays go back to Python */
    pthread_mutex_lock(&job_lock);
    job.n = 0;
    while (inside > 0) {
        pthread_mutex_unlock(&job_lock);
#if defined(__x86_64__) || defined(__i386__)
        __builtin_ia32_pause();
#endif
        pthread_mutex_lock(&job_lock);
    }
    pthread_mutex_unlock(&job_lock);
    pthread_mutex_unlock(&batch_lock);
    return status;
}
"""


_ARGTYPES = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64,
             ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64]  # fmt: skip


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The compiled kernel (built on first use, then loaded from the disk cache), or None.

    None when no C compiler is installed or the build or load fails (logged once); ADESA
    then runs in numpy, with the same results.
    """
    try:
        path = compile_source("adesa_kernel", kernel_source(), KERNEL_FLAGS)
        if path is None:
            return None
        lib = ctypes.CDLL(str(path))
    except (CompileError, OSError) as exc:
        log.warning("ADESA kernel unavailable, batches run in numpy: %s", exc)
        return None
    lib.adesa_solve.argtypes = _ARGTYPES
    lib.adesa_solve.restype = None
    lib.adesa_solve_threads.argtypes = _ARGTYPES
    lib.adesa_solve_threads.restype = ctypes.c_int
    return lib


def solve(
    lib: ctypes.CDLL,
    steer: np.ndarray,
    yaw: np.ndarray,
    params: VehicleParams,
    mu: float,
    tol: float,
    max_iter: int,
    threads: int | None = None,
) -> tuple[dict[str, np.ndarray], int]:
    """ADESA (Newton scheme) of flat float64 targets: signed steer (rad), yaw rate (rad/s).

    Returns (fields, invalid): flat arrays keyed like :class:`Equilibrium` fields (mirrored
    back, NaN where no equilibrium exists: the numpy path's values), and the number of
    targets that fail :func:`~sttw_stack.equilibrium.types.target_checks` (the caller
    refuses the batch when it is non-zero). ``threads`` defaults to :data:`THREADS`.
    """
    n = steer.size
    vehicle = vehicle_values(params, mu)
    p = np.array([*(vehicle[name] for name in VEHICLE_FIELDS), tol, math.tan(tol)])
    floats = np.empty((len(FLOAT_OUTPUTS), n))
    iterations = np.empty(n, dtype=np.int32)
    converged = np.empty(n, dtype=np.bool_)
    workers = max(1, min(threads or THREADS, n // POINTS_PER_THREAD))
    ctl = np.zeros(3, dtype=np.int64)  # next point, points done, invalid targets
    args = (n, steer.ctypes.data, yaw.ctypes.data, p.ctypes.data, max_iter, floats.ctypes.data,
            iterations.ctypes.data, converged.ctypes.data, ctl.ctypes.data, workers)
    # ctypes releases the GIL for the call; the helper threads are C threads of the kernel
    if workers == 1:
        lib.adesa_solve(*args[:-1], 1)
    elif lib.adesa_solve_threads(*args) != 0:
        log.warning("ADESA kernel: could not start its helper threads; this batch ran on one thread")
    return {name: floats[r] for r, name in enumerate(FLOAT_OUTPUTS)} | {
        "iterations": iterations, "converged": converged}, int(ctl[2])  # fmt: skip
