"""Nonlinear drift MPC (paper Sec. IV) on the CasADi drift model, multiple shooting.

One solve minimises (the paper's eq. 35; the steady-drift eq. 34 is the special case of a
constant reference)

    ||x_N - x_target||^2_Qf + sum_{k=0}^{N-1} ||x_k - x_k^ss||^2_Q + ||u_k - u_k^ss||^2_R
                            + ||u_0 - u_prev||^2_S

(u_prev: the command sent the period before; the S term is ours, not the paper's: see
:attr:`MPCConfig.s_diag`) subject to x_{k+1} = F(x_k, u_k; p) (RK4 of the model's xdot over dt_s, input held),
x_0 = the measured state, and box bounds on x_1..x_N and u_0..u_{N-1}. Qf defaults to the
discrete Riccati solution at the terminal target (the infinite-horizon LQR cost-to-go), so
a short horizon still stabilises the open-loop-unstable drift.

Everything that changes between solves is a parameter of the one compiled problem: the
measured state (as the bounds of x_0, which fatrop's structure detection wants), the
stage references, the terminal target and Qf, the stage weights Q, R and S, the previous
command u_prev (with a 0/1 factor on its term: 0 when there is none), and the model's
full parameter vector p, friction mu among them. Changing mu or the weights never rebuilds
or recompiles; the horizon, the interval and the solver do (one compile per formulation).

Scaling to the robot (:func:`scaled_mpc_config`): the defaults of :class:`MPCConfig` are the
tuning for the paper's robot (Table I). Another robot's interval, weights and bounds are
those scaled by its capsize time scale tau = sqrt(h / g) (docs/mpc.md), so that a robot that
is a scaled copy of the paper's is controlled like it.

Solvers (``MPCConfig.solver``), measured in docs/mpc.md:

- ``"rti"``: real-time iteration, i.e. one SQP iteration per control step from the
  shifted warm start (with ``max_iter`` > 1, more while the step is unconverged by ``tol_pr`` /
  ``tol_du``: a transient, such as the step after a friction drop)
  (CasADi sqpmethod, qrqp QP, exact Hessian convexified by eigenvalue
  clipping, Armijo line search on the l1 merit function as globalisation), with the
  problem functions compiled by gcc and cached (:mod:`sttw_stack.model.compiled`); the whole NLP in
  one generated file, several minutes of gcc per formulation. The reference for "rti-riccati".
- ``"rti-riccati"`` (default): the same RTI step (same problem, Hessian convexification and line
  search), structure-exploiting: small stage functions mapped over the horizon, a Riccati
  recursion for the QP (qrqp when a bound is active), compiled in seconds
  (:mod:`sttw_stack.control.mpc.structured_rti`). 8-12x faster per step than "rti"; the same slow
  suite holds with either (docs/mpc.md, "A structure-exploiting RTI").
- ``"ipopt"``: interior point to convergence, compiled the same way; the reference.
- ``"fatrop"``: structure-exploiting interior point; its structure detection needs the
  symbolic problem, so it uses CasADi's in-process jit (compiled in every process).

Warm start: the previous solution and multipliers shifted by one stage; on the first
call, after a failure, or when the reference's revision changes (a new schedule), the
reference trajectory itself (the ADESA equilibrium trajectory: the paper's Fig. 3).
A failed or late solve returns the fallback command (:mod:`sttw_stack.control.mpc.fallback`)
and says so in :class:`MPCResult`. An RTI step whose eigenvalue clipping fails (sqpmethod
stops before its first QP) is first solved again with the Hessian regularised
(:data:`RETRY_CONVEXIFY`); only if that fails too is it a failure.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, fields, replace
from typing import Literal

import casadi as ca
import numpy as np

from sttw_stack.control.mpc.fallback import MODE_MPC, Fallback
from sttw_stack.control.mpc.reference import Reference
from sttw_stack.control.mpc.structured_rti import StructuredRTI, parameter_count
from sttw_stack.core.actuators import steer_inertia_scale
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import MotorCommand, SolverStats, StateEstimate
from sttw_stack.core.params import DEFAULT_PARAMS, VehicleParams
from sttw_stack.model.compiled import compiled_nlpsol, keep_casadi_scratch_in_cache
from sttw_stack.model.discrete import WarmDare, lqr_gain, rk4_function, rk4_jacobians
from sttw_stack.model.drift import param_vector

log = logging.getLogger(__name__)

NX, NU = 5, 2
#: S of the input-change penalty (steer rate, rear wheel speed; per (rad/s)^2 of change per
#: period) for Table I; :func:`scaled_mpc_config` scales it like R. Measured in docs/mpc.md
#: ("The Nyquist alternation").
S_DIAG_DEFAULT: tuple[float, float] = (0.5, 0.2)
#: The paper robot's stage weights and bounds (:class:`MPCConfig`'s defaults; the entry and exit
#: plans' too, sttw_stack.control.full_run.entry_plan): Q on (steer, roll, roll rate, yaw rate, omega_f),
#: R on (steer rate, omega_r), the states' and inputs' box bounds (rad, rad/s).
Q_DIAG_DEFAULT: tuple[float, ...] = (10.0, 200.0, 1.0, 50.0, 0.1)
R_DIAG_DEFAULT: tuple[float, ...] = (0.1, 0.05)
X_MIN_DEFAULT: tuple[float, ...] = (-0.7, -1.2, -10.0, -6.0, -300.0)
X_MAX_DEFAULT: tuple[float, ...] = (0.7, 1.2, 10.0, 6.0, 300.0)
# The rear bound is the drives' and the virtual bike's rear speed limit (200 rad/s): the MPC
# must not plan speeds the drive clips (the pre-arm "limits" check holds a configuration to it).
U_MIN_DEFAULT: tuple[float, ...] = (-6.0, -200.0)
U_MAX_DEFAULT: tuple[float, ...] = (6.0, 200.0)
SolverName = Literal["rti", "rti-riccati", "fatrop", "ipopt"]
MPC_SOLVERS: tuple[str, ...] = ("rti", "rti-riccati", "fatrop", "ipopt")
#: The real-time-iteration solvers (one iteration per step unless ``max_iter`` says otherwise).
RTI_SOLVERS = frozenset({"rti", "rti-riccati"})
#: The RTI's iterations per step when :attr:`MPCConfig.max_iter` is None: one, the classic RTI.
#: ``max_iter = 3`` lets a step that one iteration leaves unconverged (``tol_pr`` / ``tol_du``)
#: iterate again: the friction step 0.30 -> 0.20 then holds with the new mu up to 0.12 s late
#: instead of 0.02 s (the shipped friction-step sets it), but on tiles and in the full run it
#: iterates most steps and changes their outcomes, not all for the better, so it is not the
#: default (docs/mpc.md, "Iterations in a transient").
RTI_MAX_ITER = 1

#: The terminal weight's DARE warm-started (:class:`~sttw_stack.model.discrete.WarmDare`: within
#: 2e-14 of the full solve, ~10x cheaper). False: the full doubling solve on the Jacobians of
#: CasADi's virtual machine, bit for bit as before the warm start (closed loops on wide tiles
#: turn on perturbations of 1e-14: docs/mpc.md, "Per-period work").
WARM_DARE = True

#: Statuses of a usable plan. RTI stops after its few iterations by design, so "maximum
#: iterations" is a normal outcome, not a failure.
_GOOD_STATUS = {
    "rti": {"solve_succeeded", "maximum_iterations_exceeded"},
    "rti-riccati": {"solve_succeeded", "maximum_iterations_exceeded"},
    "ipopt": {"solve_succeeded", "solved_to_acceptable_level"},
    "fatrop": {"solve_succeeded", "acceptable"},
}


#: What a first build of each solver's formulation costs on a 2-core machine (for the progress line).
BUILD_TIME_NOTE = {
    "rti": "several minutes of gcc",
    "rti-riccati": "10-20 s",
    "ipopt": "several minutes of gcc",
    "fatrop": "a few seconds, in every process",
}


class MPCConfigError(UserError):
    """An MPC configuration that cannot work; the message names the field."""


@dataclass(frozen=True)
class MPCConfig:
    """Configuration of :class:`DriftMPC` (SI units, radians; the paper's state order).

    Attributes:
        horizon: N, shooting intervals.
        dt_s: interval length (s); also the intended control period.
        integrator_steps: RK4 steps per interval.
        q_diag: diagonal of Q on x - x^ss (5,).
        r_diag: diagonal of R on u - u^ss (2,).
        s_diag: diagonal of S on the applied input's change u_0 - u_prev (2,; u_prev the
            command sent the period before). Not in the paper's eq. 35: without it
            the MPC's gain at the loop's Nyquist frequency is held in check only by the steer
            servo's lag (kv / kp ~ 17 ms for Table I); a servo that follows the rate more
            closely (the ODrive with the driver's velocity feed-forward, through frames; a
            stiffer servo directly) alternates at half the control rate and loses the drift
            at low mu (docs/mpc.md, "The Nyquist alternation"). 0 disables a term.
        terminal: Qf: "riccati" (DARE solution at the terminal target), "stage" (Q) or "none".
        x_min, x_max: state bounds (5,) on x_1..x_N: steer, roll, roll rate, yaw rate, omega_f.
        u_min, u_max: input bounds (2,): steer rate (rad/s), rear wheel speed (rad/s).
        solver: "rti-riccati" (default: the RTI, structure-exploiting,
            :mod:`sttw_stack.control.mpc.structured_rti`), "rti" (the same RTI on the whole NLP, its
            reference), "fatrop" or "ipopt".
        jit: compile the problem (gcc; cached on disk for rti/ipopt). False runs CasADi's
            virtual machine: same numbers, 10-40x slower.
        max_iter: solver iterations per step (None: :data:`RTI_MAX_ITER` for rti, 50 for the others).
        tol_pr, tol_du: rti with ``max_iter`` > 1 only: the step stops iterating once the primal
            infeasibility (the shooting gaps and bound violations, in the states' units: rad,
            rad/s) and the dual infeasibility (the Lagrangian's gradient, in the cost's units) are
            below these, so a converged step costs one iteration and only an unconverged one uses
            up to ``max_iter``. With one iteration the step is always taken (no test).
        deadline_s: a solve slower than this is "late" and its command is replaced by the
            fallback (None: dt_s).
        max_shift_steps: how many steps the last good plan may be reused before the LQR.
        cflags: gcc optimisation flags of the compiled problem (rti, ipopt). The default
            halves the solve time of -O1 but compiles for ~100 s once per machine (then
            cached); ("-O1",) compiles in ~10 s (tests use it).
    """

    horizon: int = 30
    dt_s: float = 0.02
    integrator_steps: int = 1
    q_diag: tuple[float, ...] = Q_DIAG_DEFAULT
    r_diag: tuple[float, ...] = R_DIAG_DEFAULT
    s_diag: tuple[float, ...] = S_DIAG_DEFAULT
    terminal: Literal["riccati", "stage", "none"] = "riccati"
    x_min: tuple[float, ...] = X_MIN_DEFAULT
    x_max: tuple[float, ...] = X_MAX_DEFAULT
    u_min: tuple[float, ...] = U_MIN_DEFAULT
    u_max: tuple[float, ...] = U_MAX_DEFAULT
    solver: SolverName = "rti-riccati"
    jit: bool = True
    max_iter: int | None = None
    tol_pr: float = 1e-3
    tol_du: float = 1e-1
    deadline_s: float | None = None
    max_shift_steps: int = 5
    cflags: tuple[str, ...] = ("-O3", "-march=native")

    def __post_init__(self) -> None:
        for name, n in (
            ("q_diag", NX),
            ("r_diag", NU),
            ("s_diag", NU),
            ("x_min", NX),
            ("x_max", NX),
            ("u_min", NU),
            ("u_max", NU),
        ):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != n or not all(math.isfinite(v) for v in value):
                raise MPCConfigError(f"{name}: expected {n} finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if any(q < 0 for q in self.q_diag) or any(r <= 0 for r in self.r_diag):
            raise MPCConfigError("q_diag/r_diag: expected Q >= 0 and R > 0")
        if any(v < 0 for v in self.s_diag):
            raise MPCConfigError(f"s_diag: expected S >= 0 (0 disables a term), got {self.s_diag!r}")
        if any(lo >= hi for lo, hi in zip(self.x_min + self.u_min, self.x_max + self.u_max)):
            raise MPCConfigError("x_min/x_max/u_min/u_max: every lower bound must be below its upper bound")
        if self.horizon < 1 or self.integrator_steps < 1:
            raise MPCConfigError("horizon/integrator_steps: expected positive integers")
        if not (self.dt_s > 0 and math.isfinite(self.dt_s)):
            raise MPCConfigError(f"dt_s: expected a positive interval in seconds, got {self.dt_s!r}")
        if self.max_iter is not None and (
            isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1
        ):
            raise MPCConfigError(
                "max_iter: expected a positive integer (omit it for the solver's default: 1 for rti, 50 for "
                f"the others), got {self.max_iter!r}"
            )
        for name in ("tol_pr", "tol_du"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise MPCConfigError(f"{name}: expected a positive tolerance, got {value!r}")
        if self.solver not in MPC_SOLVERS:
            raise MPCConfigError(f"solver: expected one of {', '.join(MPC_SOLVERS)}, got {self.solver!r}")
        if self.terminal not in ("riccati", "stage", "none"):
            raise MPCConfigError(f"terminal: expected riccati, stage or none, got {self.terminal!r}")

    @property
    def iterations(self) -> int:
        """Iterations allowed per solve."""
        if self.max_iter is not None:
            return int(self.max_iter)
        return RTI_MAX_ITER if self.solver in RTI_SOLVERS else 50

    @property
    def deadline(self) -> float:
        """The lateness threshold (s)."""
        return self.dt_s if self.deadline_s is None else float(self.deadline_s)


@dataclass(frozen=True)
class MPCResult:
    """The outcome of one :meth:`DriftMPC.step`.

    Attributes:
        u: (2,) the command to send now, [deltadot (rad/s), omega_r (rad/s)]; from the MPC,
            or from the fallback when ``mode`` is not "mpc".
        mode: "mpc", "shifted_plan" or "lqr" (see :mod:`sttw_stack.control.mpc.fallback`).
        success: the solver produced a usable plan (even if it was late).
        late: solve_time_s exceeded the deadline (the command is then the fallback's).
        status: the solver's return status.
        iterations: solver iterations.
        solve_time_s: wall time of the solver call (s).
        x_pred: (N + 1, 5) the solver's predicted states (from x_0 = the measured state).
        u_pred: (N, 2) the solver's inputs.
        cost: the objective value at the solution.
        t_ns: time stamp of the state the step solved for.
        solver: the solver name.
    """

    u: np.ndarray
    mode: str
    success: bool
    late: bool
    status: str
    iterations: int
    solve_time_s: float
    x_pred: np.ndarray
    u_pred: np.ndarray
    cost: float
    t_ns: int
    solver: str

    @property
    def fallback(self) -> bool:
        """The command did not come from this step's solution."""
        return self.mode != MODE_MPC

    @property
    def motor_command(self) -> MotorCommand:
        """The command as a :class:`~sttw_stack.core.msgs.MotorCommand` stamped with ``t_ns``."""
        return MotorCommand(self.t_ns, float(self.u[0]), float(self.u[1]))

    @property
    def stats(self) -> SolverStats:
        """The step's :class:`~sttw_stack.core.msgs.SolverStats` message."""
        return SolverStats(
            t_ns=self.t_ns,
            solve_time_s=self.solve_time_s,
            iterations=self.iterations,
            status=self.status,
            success=self.success,
            late=self.late,
            mode=self.mode,
            solver=self.solver,
        )


@dataclass
class _Layout:
    """Index bookkeeping of the interleaved decision vector w = [x_0, u_0, ..., x_{N-1}, u_{N-1}, x_N]."""

    N: int
    nw: int = field(init=False)
    ix: np.ndarray = field(init=False)  # (N + 1, 5) indices of x_k in w
    iu: np.ndarray = field(init=False)  # (N, 2) indices of u_k in w

    def __post_init__(self) -> None:
        nz = NX + NU
        self.nw = self.N * nz + NX
        self.ix = np.array([[k * nz + i for i in range(NX)] for k in range(self.N + 1)])
        self.iu = np.array([[k * nz + NX + i for i in range(NU)] for k in range(self.N)])

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return w[self.ix], w[self.iu]

    def join(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        w = np.empty(self.nw)
        w[self.ix] = x
        w[self.iu] = u
        return w


def _build_nlp(config: MPCConfig, n_p: int) -> tuple[dict, _Layout, int]:
    """The symbolic multiple-shooting NLP. Returns (nlp dict, layout, number of parameters).

    NLP parameter vector: [x_ref (N*5, stage-major), u_ref (N*2), x_target (5), Qf (25,
    column-major), q_diag (5), r_diag (2), p (model parameters, n_p), s_diag (2), u_prev (2),
    prev_on (1: 1 weighs u_0 - u_prev, 0 drops that term)]. The weights are parameters, so
    ``config.q_diag`` / ``r_diag`` / ``s_diag`` do not shape the compiled problem.
    """
    N = config.horizon
    lay = _Layout(N)
    F = rk4_function(config.dt_s, config.integrator_steps)
    # MX with the SX stage function F called per interval: the generated C holds F and
    # its derivatives once (small, compiles in seconds). An all-SX graph inlines 30 RK4
    # copies of the model and their second derivatives: a C file gcc needs >10 min for.
    w = ca.MX.sym("w", lay.nw)
    n_par = N * NX + N * NU + NX + NX * NX + NX + NU + n_p + NU + NU + 1
    P = ca.MX.sym("P", n_par)
    o = 0
    x_ref = ca.reshape(P[o : o + N * NX], NX, N)
    o += N * NX
    u_ref = ca.reshape(P[o : o + N * NU], NU, N)
    o += N * NU
    x_target = P[o : o + NX]
    o += NX
    Qf = ca.reshape(P[o : o + NX * NX], NX, NX)
    o += NX * NX
    q = P[o : o + NX]
    o += NX
    r = P[o : o + NU]
    o += NU
    p = P[o : o + n_p]
    o += n_p
    sw = P[o : o + NU]
    o += NU
    u_prev = P[o : o + NU]
    o += NU
    prev_on = P[o]
    nz = NX + NU
    xs = [w[k * nz : k * nz + NX] for k in range(N + 1)]
    us = [w[k * nz + NX : (k + 1) * nz] for k in range(N)]
    cost = 0
    gaps = []
    for k in range(N):
        dx = xs[k] - x_ref[:, k]
        du = us[k] - u_ref[:, k]
        cost += ca.dot(q, dx * dx) + ca.dot(r, du * du)
        gaps.append(xs[k + 1] - F(xs[k], us[k], p))
    # The change of the applied input only (u_0 against the command sent the period before, a
    # parameter): a term u_k - u_{k-1} between stages would couple the stages' Hessian blocks,
    # and the RTI's blockwise eigenvalue clipping then no longer converges on the drift
    # (measured: the nominal closed loop falls with S = 0 in that form).
    d0 = us[0] - u_prev
    cost += prev_on * ca.dot(sw, d0 * d0)
    dxN = xs[N] - x_target
    cost += ca.bilin(Qf, dxN, dxN)
    return {"x": w, "p": P, "f": cost, "g": ca.vertcat(*gaps)}, lay, n_par


#: The RTI's convexification of the exact Hessian, and the one of its retry (see :data:`RETRY_CONVEXIFY`).
RTI_CONVEXIFY = "eigen-clip"
#: When eigenvalue clipping fails, CasADi's sqpmethod stops before its first QP ("Maximum_
#: Iterations_Exceeded" after 0 iterations): no step, no plan. That happened at 0.5-1 % of the
#: steps on the variable-friction tiles, on both robots, and every such failure restarted the next
#: step from the reference and moved the steer by 3-5 deg (docs/mpc.md "Variable friction").
#: The same step is then solved again with the Hessian regularised instead (a multiple of the
#: identity added until it is positive definite): every captured failure took its step that way.
RETRY_CONVEXIFY = "regularize"


def _solver_options(config: MPCConfig, ng: int, convexify: str = RTI_CONVEXIFY) -> tuple[str, dict]:
    it = config.iterations
    if config.solver == "rti":
        return "sqpmethod", {
            "max_iter": it,
            "qpsol": "qrqp",
            "qpsol_options": {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "error_on_fail": False,
            },
            "hessian_approximation": "exact",
            # The exact Hessian of the drift Lagrangian is indefinite away from the solution;
            # a Gauss-Newton Hessian diverged (probe), so clip its negative eigenvalues blockwise.
            "convexify_strategy": convexify,
            "convexify_margin": 1e-6,
            "max_iter_ls": 4,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
            # More than one iteration: stop once converged (a steady drift converges in its first;
            # docs/mpc.md, "Iterations in a transient"). One: CasADi's 1e-6 defaults, never met by
            # a warm start, so the step is always taken, as the RTI always did.
            **({"tol_pr": config.tol_pr, "tol_du": config.tol_du} if it > 1 else {}),
        }
    if config.solver == "ipopt":
        return "ipopt", {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": it,
            "ipopt.tol": 1e-6,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-3,
            "print_time": False,
            "error_on_fail": False,
        }
    opts: dict = {
        "structure_detection": "auto",
        "equality": [True] * ng,
        "fatrop": {"print_level": 0, "max_iter": it, "tol": 1e-6, "mu_init": 1e-3},
        "print_time": False,
        "error_on_fail": False,
    }
    if config.jit:
        opts.update(
            {
                "jit": True,
                "compiler": "shell",
                "jit_options": {"flags": list(config.cflags), "verbose": False},
            }
        )
    return "fatrop", opts


#: Solvers built in this process, by the configuration fields that shape them: the same
#: problem needs no second build (regenerating the C source to find the disk cache's key
#: costs ~0.4 s), e.g. when a sweep runs many closed loops.
_BUILT_SOLVERS: dict[tuple, tuple] = {}


#: MPCConfig fields that do not shape the compiled problem: Python-side settings and the
#: weights and bounds (runtime parameters / solver arguments).
#: Fields that are options of the solver object, not of its compiled problem functions: a new
#: value builds a new solver from the same compiled library (no gcc run; milliseconds).
SOLVER_OPTION_FIELDS = frozenset({"max_iter", "tol_pr", "tol_du"})
RUNTIME_FIELDS = frozenset(
    {
        "deadline_s",
        "max_shift_steps",
        "q_diag",
        "r_diag",
        "s_diag",
        "terminal",
        "x_min",
        "x_max",
        "u_min",
        "u_max",
    }
)


def solver_stats(solver: ca.Function) -> dict:
    """``solver.stats()`` of the last call, or a failure's (no status, 0 iterations) when CasADi has none.

    sqpmethod that stopped before its first QP leaves no return status; on a solver's first
    call ``stats()`` then raises ("construction from null"), on later calls it repeats the
    previous call's status with 0 iterations.
    """
    try:
        return dict(solver.stats())
    except RuntimeError:
        return {"return_status": "no_status", "iter_count": 0, "success": False}


def _built_solver(cfg: MPCConfig, n_p: int) -> tuple:
    """(solver, compiled, layout, n_par, ng, retry) for ``cfg``; the fields in :data:`RUNTIME_FIELDS`
    are parameters or solver arguments, so configurations differing only there share one solver.

    ``retry``: for "rti", the same problem with :data:`RETRY_CONVEXIFY` (the same compiled
    functions: only a runtime option differs, so the disk cache's library is reused); None
    for the other solvers."""
    key = (tuple((f.name, getattr(cfg, f.name)) for f in fields(cfg) if f.name not in RUNTIME_FIELDS), n_p)
    hit = _BUILT_SOLVERS.get(key)
    if hit is None and cfg.solver == "rti-riccati":
        it = cfg.iterations
        solver = StructuredRTI(
            cfg.horizon,
            cfg.dt_s,
            cfg.integrator_steps,
            max_iter=it,
            jit=cfg.jit,
            flags=tuple(cfg.cflags),
            **({"tol_pr": cfg.tol_pr, "tol_du": cfg.tol_du} if it > 1 else {}),
        )
        hit = _BUILT_SOLVERS[key] = (
            solver,
            solver.compiled,
            _Layout(cfg.horizon),
            parameter_count(cfg.horizon, n_p),
            cfg.horizon * NX,
            None,
        )
    if hit is None:
        nlp, layout, n_par = _build_nlp(cfg, n_p)
        ng = int(nlp["g"].numel())
        plugin, opts = _solver_options(cfg, ng)
        if cfg.jit:
            keep_casadi_scratch_in_cache()  # CasADi's in-process jit (fatrop) writes scratch files
        name = f"sttw_mpc_{cfg.solver}"

        def build(options: dict) -> tuple[ca.Function, bool]:
            if cfg.solver in ("rti", "ipopt") and cfg.jit:
                return compiled_nlpsol(name, plugin, nlp, options, flags=tuple(cfg.cflags))
            return ca.nlpsol(name, plugin, nlp, options), bool(cfg.jit)

        solver, compiled = build(opts)
        retry = build(_solver_options(cfg, ng, RETRY_CONVEXIFY)[1])[0] if cfg.solver == "rti" else None
        hit = _BUILT_SOLVERS[key] = (solver, compiled, layout, n_par, ng, retry)
    return hit


class DriftMPC:
    """The drift MPC for one robot and one configuration; build once, step every control period.

    Construction builds (and, with ``config.jit``, compiles or loads from the disk cache)
    the solver; :meth:`step` never rebuilds it, whatever mu or reference it is given.
    """

    def __init__(self, params: VehicleParams | None = None, config: MPCConfig | None = None) -> None:
        self.params = params or VehicleParams()
        self.config = config or MPCConfig()
        cfg = self.config
        self._p_nominal = param_vector(self.params)
        self.solver, self.compiled, self.layout, self.n_par, self.ng, self._retry = _built_solver(
            cfg, self._p_nominal.size
        )
        self._Q = np.diag(cfg.q_diag)
        self._R = np.diag(cfg.r_diag)
        self._weights = np.concatenate([cfg.q_diag, cfg.r_diag])
        self._s_diag = np.asarray(cfg.s_diag, dtype=float)
        self._riccati: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._dare = WarmDare(cfg.dt_s, cfg.integrator_steps, self._Q, self._R)
        self._jac = rk4_jacobians(cfg.dt_s, cfg.integrator_steps)  # the full solve's (WARM_DARE False)
        self.dare_solves = 0  # points the terminal weight's cache missed (warm or full)
        lay = self.layout
        self._lbx = np.empty(lay.nw)
        self._ubx = np.empty(lay.nw)
        self._lbx[lay.ix] = cfg.x_min
        self._ubx[lay.ix] = cfg.x_max
        self._lbx[lay.iu] = cfg.u_min
        self._ubx[lay.iu] = cfg.u_max
        self._zeros_g = np.zeros(self.ng)
        self.fallback = Fallback(self.lqr_gain, np.array(cfg.u_min), np.array(cfg.u_max), cfg.max_shift_steps)
        self.reset()

    # -- public helpers -------------------------------------------------------------------

    def reset(self) -> None:
        """Forget warm starts and the last plan (call when the vehicle is reset)."""
        self._w: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._revision: int | None = None
        self._pinned = False
        self._u_prev: np.ndarray | None = None  # the last step's command (sent the period before)
        self._u_prev_t_ns: int | None = None  # its t_ns (None: the step had no time stamp)
        self.retried = False  # the last step was solved again with RETRY_CONVEXIFY
        self.retries = 0  # how many steps were, since the reset
        self.fallback.reset()

    def set_warm_start(self, x: np.ndarray, u: np.ndarray) -> None:
        """Initialise the next solve from a trajectory x (N + 1, 5), u (N, 2) (multipliers zeroed)."""
        self._w = self.layout.join(np.asarray(x, dtype=float), np.asarray(u, dtype=float))
        self._lam_x = np.zeros(self.layout.nw)
        self._lam_g = np.zeros(self.ng)
        self._pinned = True  # the next step uses this guess even if the reference is new

    def riccati(self, x_ss: np.ndarray, u_ss: np.ndarray, mu: float) -> tuple[np.ndarray, np.ndarray]:
        """(K, P): discrete LQR gain and Riccati solution of Q, R at equilibrium (x_ss, u_ss), cached.

        A point not in the cache (every period when the friction estimate is handed over: the
        target's equilibrium moves with mu) is solved by :class:`~sttw_stack.model.discrete.WarmDare`:
        Newton-Kleinman from the previous solution, the full DARE when that does not converge
        (docs/mpc.md, "Per-period work")."""
        x_ss, u_ss = np.asarray(x_ss, dtype=float), np.asarray(u_ss, dtype=float)
        key = (tuple(np.round(x_ss, 9)), tuple(np.round(u_ss, 9)), round(float(mu), 12))
        hit = self._riccati.get(key)
        if hit is None:
            self.dare_solves += 1
            if WARM_DARE:
                hit = self._dare(x_ss, u_ss, param_vector(self.params, mu))
            else:
                A, B = self._jac(x_ss, u_ss, param_vector(self.params, mu))
                hit = lqr_gain(np.asarray(A), np.asarray(B), self._Q, self._R)
            if len(self._riccati) > 256:
                self._riccati.clear()
            self._riccati[key] = hit
        return hit

    def lqr_gain(self, x_ss: np.ndarray, u_ss: np.ndarray, mu: float) -> np.ndarray:
        """The LQR gain K (2, 5) at an equilibrium (u = u_ss - K (x - x_ss))."""
        return self.riccati(x_ss, u_ss, mu)[0]

    def terminal_weight(self, reference: Reference, mu: float) -> np.ndarray:
        """Qf (5, 5) for a reference, per ``config.terminal``."""
        if self.config.terminal == "riccati":
            return self.riccati(reference.x_target, reference.u_target, mu)[1]
        if self.config.terminal == "stage":
            return self._Q
        return np.zeros((NX, NX))

    # -- the control step -----------------------------------------------------------------

    def step(
        self,
        x0: np.ndarray | StateEstimate,
        reference: Reference,
        mu: float | None = None,
        *,
        t_ns: int | None = None,
    ) -> MPCResult:
        """One MPC step from the measured state ``x0`` (5,) (or a StateEstimate).

        ``mu`` defaults to ``reference.mu`` (the friction the references were computed
        for); pass the estimator's value when it differs, and regenerate the references
        with it. ``t_ns`` stamps the result (default: the estimate's t_ns, else 0).
        Always returns a finite command within the input bounds: the solution's first
        input, or the fallback's when the solve failed or was late (``result.mode`` says
        which). Raises :class:`MPCConfigError` for a reference of the wrong horizon.
        """
        if isinstance(x0, StateEstimate):
            t_ns = x0.t_ns if t_ns is None else t_ns
            x0 = x0.x
        x0 = np.asarray(x0, dtype=float).reshape(NX)
        stamped = t_ns is not None
        t_ns = 0 if t_ns is None else int(t_ns)
        cfg, lay = self.config, self.layout
        N = cfg.horizon
        mu_value = float(reference.mu if mu is None else mu)
        if reference.x_ref.shape != (N, NX) or reference.u_ref.shape != (N, NU):
            raise MPCConfigError(
                f"reference: expected x_ref ({N}, 5) and u_ref ({N}, 2) for horizon {N}, "
                f"got {reference.x_ref.shape} and {reference.u_ref.shape}"
            )
        if not np.all(np.isfinite(x0)):
            # No solve can use a broken estimate; the fallback runs without feedback.
            u, mode = self.fallback.command(x0, reference.x_ref[0], reference.u_ref[0], mu_value)
            self._remember_command(u, t_ns, stamped)
            log.warning("MPC step got a non-finite state %s: %s command", x0, mode)
            nan_x, nan_u = np.full((N + 1, NX), np.nan), np.full((N, NU), np.nan)
            return MPCResult(
                u, mode, False, False, "invalid_state", 0, 0.0, nan_x, nan_u, math.nan, t_ns, cfg.solver
            )
        p = param_vector(self.params, mu_value)
        Qf = self.terminal_weight(reference, mu_value)
        u_prev, prev_on = self._previous_command(t_ns, stamped)
        par = np.concatenate(
            [
                reference.x_ref.ravel(),
                reference.u_ref.ravel(),
                reference.x_target,
                Qf.ravel(order="F"),
                self._weights,
                p,
                self._s_diag,
                u_prev,
                [prev_on],
            ]
        )
        if self._w is None or (reference.revision != self._revision and not self._pinned):
            self._init_from_reference(reference)
        self._revision, self._pinned = reference.revision, False
        w0 = self._w.copy()
        w0[lay.ix[0]] = x0
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[lay.ix[0]] = x0
        ubx[lay.ix[0]] = x0
        args = dict(
            x0=w0,
            p=par,
            lbx=lbx,
            ubx=ubx,
            lbg=self._zeros_g,
            ubg=self._zeros_g,
            lam_x0=self._lam_x,
            lam_g0=self._lam_g,
        )
        t0 = time.perf_counter()
        sol = self.solver(**args)
        stats = solver_stats(self.solver)
        self.retried = False
        if (
            self._retry is not None
            and int(stats.get("iter_count", 0)) == 0
            and not stats.get("success", False)
        ):
            # the convexification failed before the first QP: the same step, regularised
            # (RETRY_CONVEXIFY); its time counts against the deadline like the first try's
            sol = self._retry(**args)
            stats = solver_stats(self._retry)
            self.retried = True
            self.retries += 1
        solve_time = time.perf_counter() - t0
        status = stats.get("return_status", "unknown")
        if not isinstance(status, str):  # fatrop reports an integer code
            status = f"{stats.get('unified_return_status', 'unknown')} ({status})"
        iterations = int(stats.get("iter_count", 0))
        w = np.asarray(sol["x"]).ravel()
        cost = float(sol["f"])
        x_pred, u_pred = lay.split(w)
        # Converged (possibly at iteration 0: the warm start was already optimal), or an
        # RTI step that was actually taken; max_iter 0 / an aborted first iteration is not a plan.
        converged = bool(stats.get("success", False)) or status.lower() == "solve_succeeded"
        success = (
            (converged or (status.lower() in _GOOD_STATUS[cfg.solver] and iterations >= 1))
            and bool(np.all(np.isfinite(w)))
            and math.isfinite(cost)
        )
        late = solve_time > cfg.deadline
        x_ss, u_ss = reference.x_ref[0], reference.u_ref[0]
        if success and not late:
            u, mode = np.clip(u_pred[0], cfg.u_min, cfg.u_max), MODE_MPC
        else:
            # At the deadline the loop only had the older plan; use it (or the LQR) ...
            u, mode = self.fallback.command(x0, x_ss, u_ss, mu_value)
        self._remember_command(u, t_ns, stamped)
        if success:
            # ... but a late solution is still the best plan for the next steps.
            self.fallback.remember(x_pred, u_pred)
            self._shift(w, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel(), reference)
        else:
            log.warning(
                "MPC %s solve failed (%s after %d iterations): %s command",
                cfg.solver,
                status,
                iterations,
                mode,
            )
            self._w = None  # restart from the reference trajectory next time
        return MPCResult(
            u=np.asarray(u, dtype=float),
            mode=mode,
            success=success,
            late=late,
            status=status,
            iterations=iterations,
            solve_time_s=solve_time,
            x_pred=x_pred,
            u_pred=u_pred,
            cost=cost,
            t_ns=t_ns,
            solver=cfg.solver,
        )

    # -- the previous command (the S term) -----------------------------------------------

    def _previous_command(self, t_ns: int, stamped: bool) -> tuple[np.ndarray, float]:
        """(u_prev, prev_on) for a step at ``t_ns``: the last step's command, weighed (1.0) only
        if it was sent the period before, i.e. its stamp is 0.5-1.5 intervals earlier (unstamped
        steps follow each other by definition). Otherwise (the first step, after a reset, after a
        hold or another controller's periods) there is no previous command: (zeros, 0.0)."""
        if self._u_prev is None or (stamped != (self._u_prev_t_ns is not None)):
            return np.zeros(NU), 0.0
        if stamped:
            gap_s = (t_ns - self._u_prev_t_ns) / 1e9
            if not 0.5 * self.config.dt_s < gap_s <= 1.5 * self.config.dt_s:
                return np.zeros(NU), 0.0
        return self._u_prev, 1.0

    def _remember_command(self, u: np.ndarray, t_ns: int, stamped: bool) -> None:
        self._u_prev = np.array(u, dtype=float).reshape(NU)
        self._u_prev_t_ns = t_ns if stamped else None

    # -- warm starts ----------------------------------------------------------------------

    def _init_from_reference(self, reference: Reference) -> None:
        """Warm start from the reference (equilibrium) trajectory, multipliers zero."""
        x = np.vstack([reference.x_ref, reference.x_target[None, :]])
        self.set_warm_start(x, reference.u_ref)
        self._pinned = False

    def _shift(self, w: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray, reference: Reference) -> None:
        """Shift the solution one stage forward for the next step's warm start.

        The new last stage repeats the old last input and target-side state; its
        multipliers repeat the old last stage's.
        """
        nz = NX + NU
        self._w = np.concatenate([w[nz:], w[-nz:]])
        self._lam_x = np.concatenate([lam_x[nz:], lam_x[-nz:]])
        self._lam_x[self.layout.ix[0]] = 0.0  # x_0's bound multipliers belong to the old x_0
        self._lam_g = np.concatenate([lam_g[NX:], lam_g[-NX:]])


#: The fields :func:`scaled_mpc_config` scales (the rest do not depend on the robot).
SCALED_FIELDS = ("dt_s", "q_diag", "r_diag", "s_diag", "x_min", "x_max", "u_min", "u_max")
#: Which of the 5 states / 2 inputs are rates (rad/s), in the paper's order: x = [delta,
#: phi, phidot, psidot, omega_f], u = [deltadot, omega_r]. Angles do not scale.
_STATE_IS_RATE = (False, False, True, True, True)
_INPUT_IS_RATE = (True, True)
#: The controller's interval is a whole number of these (the simulator's physics step).
DT_RESOLUTION_S = 1e-3


def scaled_mpc_config(params: VehicleParams, base: MPCConfig | None = None) -> MPCConfig:
    """``base`` (default: :class:`MPCConfig`, the paper robot's tuning) scaled to the robot ``params``.

    With s = tau / tau_ref (tau = sqrt(h / g), :attr:`~sttw_stack.core.params.VehicleParams.time_scale_s`;
    the reference is Table I), a robot that is a geometric copy of the paper's drifts through
    the same motion s times slower, every rate (roll rate, yaw rate, wheel spins, steer rate)
    s times smaller. So:

    * ``dt_s`` = base dt_s x s, rounded to :data:`DT_RESOLUTION_S` (the horizon N is kept: the
      horizon's duration N dt scales with tau, i.e. with the unstable capsize mode's time constant);
    * weights on rates x s^2 (on angles unchanged): the cost of a scaled trajectory is the
      cost of the original one, so the optimal plans correspond;
    * ``s_diag`` (on the inputs' change) as ``r_diag``;
    * the steer-rate weight also x J / J_ref, the fork's inertia about the steering axis
      relative to Table I's (:func:`sttw_stack.core.actuators.steer_inertia_scale`): it weighs the
      fork's kinetic energy J deltadot^2 / 2, so a heavier fork is swung less eagerly
      (measured necessary through frames, where the ODrive's position setpoint leads
      MuJoCo's servo by up to a period: docs/mpc.md);
    * bounds on rates / s (on angles unchanged).

    For Table I, s = 1 and J = J_ref and the result equals ``base`` exactly. Only
    :data:`SCALED_FIELDS` change.
    """
    base = base or MPCConfig()
    s = params.time_scale_s / DEFAULT_PARAMS.time_scale_s
    fork = steer_inertia_scale(params)
    if s == 1.0 and fork == 1.0:
        return base
    dt = round(base.dt_s * s / DT_RESOLUTION_S) * DT_RESOLUTION_S
    dt = max(dt, DT_RESOLUTION_S)

    def weights(values: tuple[float, ...], is_rate: tuple[bool, ...]) -> tuple[float, ...]:
        return tuple(v * s * s if rate else v for v, rate in zip(values, is_rate))

    def bounds(values: tuple[float, ...], is_rate: tuple[bool, ...]) -> tuple[float, ...]:
        return tuple(v / s if rate else v for v, rate in zip(values, is_rate))

    return replace(
        base,
        dt_s=float(f"{dt:.6g}"),  # 0.024, not 0.024000000000000004
        q_diag=weights(base.q_diag, _STATE_IS_RATE),
        r_diag=(weights(base.r_diag, _INPUT_IS_RATE)[0] * fork, weights(base.r_diag, _INPUT_IS_RATE)[1]),
        s_diag=(weights(base.s_diag, _INPUT_IS_RATE)[0] * fork, weights(base.s_diag, _INPUT_IS_RATE)[1]),
        x_min=bounds(base.x_min, _STATE_IS_RATE),
        x_max=bounds(base.x_max, _STATE_IS_RATE),
        u_min=bounds(base.u_min, _INPUT_IS_RATE),
        u_max=bounds(base.u_max, _INPUT_IS_RATE),
    )


def config_fields() -> tuple[str, ...]:
    """Names of the :class:`MPCConfig` fields (for config files and the CLI)."""
    return tuple(f.name for f in fields(MPCConfig))
