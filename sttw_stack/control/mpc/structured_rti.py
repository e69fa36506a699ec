"""A structure-exploiting real-time iteration of the drift MPC (``MPCConfig.solver = "rti-riccati"``).

The same optimal control problem as the ``"rti"`` solver (:mod:`sttw_stack.control.mpc.controller`: the
paper's cost with the input-change S term, RK4 multiple shooting, box bounds on x_1..x_N and
u, x_0 fixed by its bounds, the same parameter vector and the same interleaved decision
vector w = [x_0, u_0, ..., x_N]), solved the way acados does rather than by CasADi's
sqpmethod on one generated NLP:

* the stage is ONE small SX function of (x_k, u_k, lambda_k) -> the RK4 step F, its Jacobian
  [A_k B_k] (chain rule through the model's xdot Jacobian), the Hessian of the stage
  Lagrangian (cost + S term - lambda_k' F) and the stage cost's gradient, evaluated for all N
  stages in one call (``Function.map``: a C loop over one copy of the stage code);
* each stage's 7 x 7 Hessian block (and the terminal 2 Qf block) is convexified by eigenvalue
  clipping (sqpmethod's blockwise ``eigen-clip``, by a fixed-sweep Jacobi eigen-decomposition
  that cannot fail; a block already above the margin, found by an LDL' test, is left as it is,
  which is what clipping does to it);
* the QP in the step d (min 1/2 d'Hd + grad'd s.t. A_k dx_k + B_k du_k - dx_{k+1} = gap_k,
  dx_0 = 0, bounds) is solved by a Riccati recursion (backward for the cost-to-go, forward for
  the step and the multipliers: O(N), ~10 us); when its step violates a bound, the same QP is
  solved with its bounds by :data:`QP_SOLVER` (qrqp: active set, exact; HPIPM measured slower
  through CasADi's interface, docs/mpc.md);
* the step is taken with sqpmethod's globalisation: Armijo backtracking on the l1 merit
  function (the same sigma, c1 = 1e-4, beta = 0.8, at most four trials, the last accepted
  anyway), which needs only F along the horizon;
* shift, warm start, deadline, fallback and statistics stay :class:`DriftMPC`'s: this class is
  called exactly like the nlpsol it replaces (``solver(x0=, p=, lbx=, ...)``, ``solver.stats()``).

Four small libraries are compiled (gcc, :mod:`sttw_stack.model.compiled`'s cache): the linearisation,
the clipping, the Riccati recursion and the merit sweep; nothing expands the whole NLP into
one C file, so a cold build takes seconds. One iteration is one evaluation of an MX function
composing them, on preallocated numpy buffers (``Function.buffer``: the ordinary Python call
converts every argument and costs ~0.3 ms alone).

Hessian (:data:`HESSIANS`): ``"exact"`` is the exact Hessian of the RK4 stage (the rti solver's,
to rounding; its stage code is 3x larger and takes ~2 min to compile); ``"node"`` (default)
approximates lambda' d2F/dz2 by dt lambda' d2f/dz2 at the node (f = the model's xdot: first
order in dt, RK4's F = x + dt f + O(dt^2)). Constraints and gradient stay exact, so both iterate
towards the same KKT point; with lambda = 0 (the first step from a reference warm start) both
are the cost's Hessian and the step equals rti's. Measured in docs/mpc.md ("A structure-
exploiting RTI").
"""

from __future__ import annotations

import logging
import math

import casadi as ca
import numpy as np

from sttw_stack.model.compiled import compiled_function, compiler
from sttw_stack.model.drift import drift_functions

log = logging.getLogger(__name__)

NX, NU = 5, 2
NZ = NX + NU
#: The stage Hessians this solver can use (module docstring).
HESSIANS = ("exact", "node")
#: The Hessian :class:`StructuredRTI` uses unless told otherwise (docs/mpc.md: measured).
DEFAULT_HESSIAN = "node"
#: sqpmethod's line search as the rti solver sets it (mpc._solver_options) and its defaults.
LS_MAX_ITER, LS_C1, LS_BETA = 4, 1e-4, 0.8
#: Eigenvalue clipping margin, the rti solver's ``convexify_margin``.
CONVEXIFY_MARGIN = 1e-6
#: Cyclic Jacobi sweeps of the eigenvalue clipping: 6 reach machine precision on 7 x 7 blocks
#: (measured on 200 random symmetric ones: max error 6e-15 relative to numpy's eigh; 5 sweeps 7e-10).
JACOBI_SWEEPS = 6
#: The QP solver of the steps whose Riccati solution violates a bound (docs/mpc.md: measured), and
#: the options per plugin: HPIPM with its stage structure and residual tolerances well below the
#: NLP's (its step then within 1e-8 of qrqp's exact active-set solution).
QP_SOLVER = "qrqp"
QP_OPTIONS = {
    "qrqp": lambda N: {"print_iter": False, "print_header": False, "print_info": False},
    "hpipm": lambda N: {
        "N": N,
        "nx": [NX] * (N + 1),
        "nu": [NU] * N + [0],
        "ng": [0] * (N + 1),
        "hpipm": {"iter_max": 50, "res_g_max": 1e-8, "res_b_max": 1e-8, "res_d_max": 1e-8, "res_m_max": 1e-8},
    },
}


def rk4_with_jacobian(x: ca.SX, u: ca.SX, p: ca.SX, dt_s: float, substeps: int = 1) -> tuple[ca.SX, ca.SX]:
    """(F, dF/d[x; u]): the RK4 step of :func:`~sttw_stack.model.discrete.rk4_steps` (the same
    formula, so the same numbers) and its Jacobian by the chain rule through the model's own
    xdot Jacobian at the four stage points (about 28 % fewer operations than differentiating the
    expanded step: 17.5k against 24.4k with the node Hessian, after common subexpressions)."""
    xdot = drift_functions().xdot
    xs, us, ps = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", p.numel())
    f_jac = ca.Function(
        "f_jac", [xs, us, ps], [xdot(xs, us, ps), ca.jacobian(xdot(xs, us, ps), ca.vertcat(xs, us))]
    )
    du_dz = ca.horzcat(ca.DM.zeros(NU, NX), ca.DM.eye(NU))
    h = dt_s / substeps
    xk, dxk = x, ca.horzcat(ca.DM.eye(NX), ca.DM.zeros(NX, NU))

    def stage(y, dy):
        k, Jf = f_jac(y, u, p)
        return k, Jf @ ca.vertcat(dy, du_dz)

    for _ in range(substeps):
        k1, d1 = stage(xk, dxk)
        k2, d2 = stage(xk + 0.5 * h * k1, dxk + 0.5 * h * d1)
        k3, d3 = stage(xk + 0.5 * h * k2, dxk + 0.5 * h * d2)
        k4, d4 = stage(xk + h * k3, dxk + h * d3)
        xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        dxk = dxk + (h / 6.0) * (d1 + 2 * d2 + 2 * d3 + d4)
    return xk, dxk


def stage_functions(dt_s: float, substeps: int, hessian: str) -> tuple[ca.Function, ca.Function]:
    """One stage, SX: (z = [x; u], lam, p, ref = [x_ref; u_ref], qr = [q; r], s, u_prev) ->
    (F, J = dF/dz (5 x 7), H (7 x 7, unconvexified), grad (7), cost); and the same inputs ->
    (F, cost) only (the line search's).

    The stage cost is q.(x - x_ref)^2 + r.(u - u_ref)^2 + s.(u - u_prev)^2 (s is zero except at
    stage 0 when the previous command is weighed); H is the Hessian in z of the cost minus
    lam' F (the NLP's constraint is x_{k+1} - F = 0, multiplier lam), per ``hessian``.
    """
    if hessian not in HESSIANS:
        raise ValueError(f"hessian: expected one of {HESSIANS}, got {hessian!r}")
    n_p = drift_functions().symbols.p.numel()
    z, lam, p = ca.SX.sym("z", NZ), ca.SX.sym("lam", NX), ca.SX.sym("p", n_p)
    ref, qr, s, u_prev = (
        ca.SX.sym("ref", NZ),
        ca.SX.sym("qr", NZ),
        ca.SX.sym("s", NU),
        ca.SX.sym("u_prev", NU),
    )
    x, u = z[:NX], z[NX:]
    xn, J = rk4_with_jacobian(x, u, p, dt_s, substeps)
    dz, du = z - ref, u - u_prev
    cost = ca.dot(qr, dz * dz) + ca.dot(s, du * du)
    if hessian == "exact":
        curvature = -ca.dot(lam, xn)
    else:
        curvature = -dt_s * ca.dot(lam, drift_functions().xdot(x, u, p))
    H = ca.hessian(cost + curvature, z)[0]
    args, names = [z, lam, p, ref, qr, s, u_prev], ["z", "lam", "p", "ref", "qr", "s", "u_prev"]
    # common subexpressions of F, its Jacobian and the Hessian shared: ~20 % fewer operations
    outs = ca.cse([xn, ca.densify(J), ca.densify(H), ca.gradient(cost, z), cost])
    full = ca.Function("srti_stage", args, outs, names, ["F", "J", "H", "grad", "cost"])
    return full, ca.Function("srti_stage_fg", args, [xn, cost], names, ["F", "cost"])


def _unpack(P: ca.MX, N: int, n_p: int) -> dict[str, ca.MX]:
    """The MPC's parameter vector (mpc._build_nlp's layout) split into its named parts."""
    sizes = (
        ("x_ref", N * NX),
        ("u_ref", N * NU),
        ("x_target", NX),
        ("Qf", NX * NX),
        ("q", NX),
        ("r", NU),
        ("p", n_p),
        ("s", NU),
        ("u_prev", NU),
        ("prev_on", 1),
    )
    parts, o = {}, 0
    for name, n in sizes:
        parts[name] = P[o : o + n]
        o += n
    parts["x_ref"] = ca.reshape(parts["x_ref"], NX, N)
    parts["u_ref"] = ca.reshape(parts["u_ref"], NU, N)
    parts["Qf"] = ca.reshape(parts["Qf"], NX, NX)
    return parts


def parameter_count(N: int, n_p: int) -> int:
    """Length of the MPC's parameter vector (mpc._build_nlp's)."""
    return N * (NX + NU) + NX + NX * NX + NX + NU + n_p + NU + NU + 1


def problem_functions(
    N: int, dt_s: float, substeps: int, hessian: str
) -> tuple[ca.Function, ca.Function, ca.Function]:
    """The three functions one iteration evaluates (compiled by :class:`StructuredRTI`):

    * ``srti_lin(w, lam_g, P) -> (gap (5N), J (5 x 7N), H (7 x (7N + 5)), grad (nw), grad_lag (nw),
      cost)``: the linearisation; H holds the stage blocks and then the terminal block
      (unconvexified), grad_lag is the Lagrangian's gradient without the bounds' multipliers;
    * ``srti_clip(H) -> H``: each block eigenvalue-clipped (:func:`_clipped`);
    * ``srti_fg(w, P) -> (cost, gap)``: the merit function's parts for the line search.

    ``gap`` is the NLP's constraint x_{k+1} - F(x_k, u_k), stage-major.
    """
    stage, stage_fg = stage_functions(dt_s, substeps, hessian)
    n_p = stage.size1_in(2)
    nw = N * NZ + NX
    w, lam, P = ca.MX.sym("w", nw), ca.MX.sym("lam_g", NX * N), ca.MX.sym("P", parameter_count(N, n_p))
    par = _unpack(P, N, n_p)
    Z = ca.reshape(w[: N * NZ], NZ, N)
    X_next = ca.horzcat(Z[:NX, 1:], w[N * NZ :])
    refs = ca.vertcat(par["x_ref"], par["u_ref"])
    qr = ca.repmat(ca.vertcat(par["q"], par["r"]), 1, N)
    # the S term on u_0 only (prev_on is 0 when there is no previous command)
    s = ca.horzcat(par["prev_on"] * par["s"], ca.MX.zeros(NU, N - 1))
    u_prev = ca.repmat(par["u_prev"], 1, N)
    lam_k = ca.reshape(lam, NX, N)

    def stage_terms(mapped: ca.Function, multipliers: ca.MX):
        return mapped(Z, multipliers, par["p"], refs, qr, s, u_prev)

    Fk, J, H, grad, cost = stage_terms(stage.map(N), lam_k)
    dxN = w[N * NZ :] - par["x_target"]
    Qf2 = par["Qf"] + par["Qf"].T
    total = ca.sum2(cost) + ca.bilin(par["Qf"], dxN, dxN)
    gap = ca.vec(X_next - Fk)
    grad_w = ca.vertcat(ca.vec(grad), Qf2 @ dxN)
    # the Lagrangian's gradient grad f + (d gap / dw)' lam_g: stage k's rows are x_{k+1} - J_k z_k
    jt_lam = ca.vertcat(
        ca.vec(-ca.horzcat(*[J[:, k * NZ : (k + 1) * NZ].T @ lam_k[:, k] for k in range(N)])), ca.MX.zeros(NX)
    )
    jt_lam = jt_lam + ca.vertcat(
        ca.MX.zeros(NZ), ca.vec(ca.vertcat(lam_k[:, : N - 1], ca.MX.zeros(NU, N - 1))), lam_k[:, N - 1]
    )
    lin = ca.Function(
        "srti_lin",
        [w, lam, P],
        [gap, J, ca.horzcat(H, ca.vertcat(Qf2, ca.MX.zeros(NU, NX))), grad_w, grad_w + jt_lam, total],
        ["w", "lam_g", "P"],
        ["gap", "J", "H", "grad", "grad_lag", "cost"],
    )
    Fk2, cost2 = stage_terms(stage_fg.map(N), ca.MX.zeros(NX, N))  # (F and the cost do not use lam)
    fg = ca.Function(
        "srti_fg",
        [w, P],
        [ca.sum2(cost2) + ca.bilin(par["Qf"], dxN, dxN), ca.vec(X_next - Fk2)],
        ["w", "P"],
        ["cost", "gap"],
    )
    h7 = ca.MX.sym("h", NZ, NZ)
    clip7 = ca.Function("srti_clip7", [h7], [_clipped(h7)]).map(N)
    Hin = ca.MX.sym("H", NZ, N * NZ + NX)
    clip = ca.Function(
        "srti_clip",
        [Hin],
        [ca.horzcat(clip7(Hin[:, : N * NZ]), ca.vertcat(_clipped(Hin[:NX, N * NZ :]), ca.MX.zeros(NU, NX)))],
        ["H"],
        ["H_convex"],
    )
    return lin, clip, fg


def _eigen_clip(n: int) -> ca.Function:
    """H -> V max(Lambda, margin) V' for a symmetric n x n H (SX): sqpmethod's eigen-clip.

    The eigen-decomposition is cyclic Jacobi with a fixed number of sweeps (:data:`JACOBI_SWEEPS`),
    so it cannot fail: CasADi 3.8.2's own ``convexify`` fails on ordinary blocks of this problem
    (its eigenvalue iteration stops) and its generated C then returns zeros without an error,
    which the QP took for the Hessian (docs/mpc.md).
    """
    H = ca.SX.sym("H", n, n)
    A, V = ca.SX(H), ca.SX.eye(n)
    for _ in range(JACOBI_SWEEPS):
        for p in range(n - 1):
            for q in range(p + 1, n):
                # the rotation by the smaller angle that zeroes A[p, q] (t = tan of it, |t| <= 1)
                apq, d = A[p, q], A[q, q] - A[p, p]
                t = (
                    2
                    * apq
                    * ca.if_else(d >= 0, 1, -1)
                    / (ca.fabs(d) + ca.sqrt(d * d + 4 * apq * apq) + 1e-300)
                )
                c = 1 / ca.sqrt(1 + t * t)
                G = ca.SX.eye(n)
                G[p, p], G[q, q], G[p, q], G[q, p] = c, c, t * c, -t * c
                A, V = G.T @ A @ G, V @ G
    return ca.Function(f"srti_eigen_clip{n}", [H], [V @ ca.diag(ca.fmax(ca.diag(A), CONVEXIFY_MARGIN)) @ V.T])


def _clipped(H: ca.MX) -> ca.MX:
    """H eigenvalue-clipped (:func:`_eigen_clip`), skipped (short-circuit) when every eigenvalue is
    already above the margin (H - margin I positive definite): clipping leaves such a block as it is."""
    n = H.size1()
    return ca.if_else(_positive_definite(H - CONVEXIFY_MARGIN * ca.MX.eye(n)), H, _eigen_clip(n)(H), True)


def _positive_definite(H: ca.MX) -> ca.MX:
    """1 if the symmetric H is positive definite (every pivot of its LDL' factorisation without
    pivoting is positive), else 0; an SX function of H's entries, called on the MX H."""
    n = H.size1()
    Hs = ca.SX.sym("H", n, n)
    A = [[Hs[i, j] for j in range(n)] for i in range(n)]
    ok = ca.SX(1)
    for k in range(n):
        ok = ok * (A[k][k] > 0)
        for i in range(k + 1, n):
            factor = A[i][k] / A[k][k]
            for j in range(k + 1, i + 1):
                A[i][j] = A[i][j] - factor * A[j][k]
    return ca.Function("srti_pd", [Hs], [ok])(H)


def _riccati_steps() -> tuple[ca.Function, ca.Function]:
    """The Riccati recursion's stage steps (SX), for the QP of one iteration without active bounds.

    Backward: (P', p' of stage k+1; H_k (7 x 7), g_k (7), J_k = [A_k B_k], c_k) -> (P, p of stage k,
    K_k, k_k, P' c_k + p'), the stage cost-to-go V_k(dx) = dx' P dx / 2 + p' dx of the QP with
    dx_{k+1} = A_k dx_k + B_k du_k + c_k and the optimal du = K_k dx + k_k.
    Forward: (dx_k; K_k, k_k, J_k, c_k, P', p') -> (dx_{k+1}, du_k, P' dx_{k+1} + p' = the
    multiplier of the row A_k dx_k + B_k du_k - dx_{k+1} = -c_k).
    """
    Pn, pn = ca.SX.sym("Pn", NX, NX), ca.SX.sym("pn", NX)
    H, g, J, c = ca.SX.sym("H", NZ, NZ), ca.SX.sym("g", NZ), ca.SX.sym("J", NX, NZ), ca.SX.sym("c", NX)
    A, B = J[:, :NX], J[:, NX:]
    b = Pn @ c + pn
    PA, PB = Pn @ A, Pn @ B
    Qt = H[:NX, :NX] + A.T @ PA
    St = H[NX:, :NX] + B.T @ PA
    Rt = H[NX:, NX:] + B.T @ PB
    qt, rt = g[:NX] + A.T @ b, g[NX:] + B.T @ b
    Rinv = ca.inv(Rt)  # 2 x 2, positive definite (convexified blocks)
    K, kff = -Rinv @ St, -Rinv @ rt
    P = Qt + St.T @ K
    backward = ca.Function(
        "srti_riccati_back", [Pn, pn, H, g, J, c], [0.5 * (P + P.T), qt + St.T @ kff, K, kff]
    )
    dx, Kk, kk = ca.SX.sym("dx", NX), ca.SX.sym("K", NU, NX), ca.SX.sym("k", NU)
    du = Kk @ dx + kk
    dxn = A @ dx + B @ du + c
    forward = ca.Function("srti_riccati_fwd", [dx, Kk, kk, J, c, Pn, pn], [dxn, du, Pn @ dxn + pn])
    return backward, forward


def riccati_function(N: int) -> ca.Function:
    """``srti_lqr(H, J, grad, gap) -> (d, lam_g, lam_x)``: the step's QP solved by a Riccati
    recursion with its bounds ignored (exact when none is active: :class:`StructuredRTI` checks),
    x_0 fixed (dx_0 = 0). ``H`` as :func:`problem_functions`' convexified output; ``lam_g`` in the
    NLP's convention (multipliers of x_{k+1} - F = 0), ``lam_x`` zero but for x_0's fixing bounds.
    """
    backward, forward = _riccati_steps()
    nw = N * NZ + NX
    H, J = ca.MX.sym("H", NZ, N * NZ + NX), ca.MX.sym("J", NX, N * NZ)
    grad, gap = ca.MX.sym("grad", nw), ca.MX.sym("gap", N * NX)
    Hk = [H[:, k * NZ : (k + 1) * NZ] for k in range(N)]
    Jk = [J[:, k * NZ : (k + 1) * NZ] for k in range(N)]
    gk = [grad[k * NZ : (k + 1) * NZ] for k in range(N)]
    ck = [-gap[k * NX : (k + 1) * NX] for k in range(N)]
    P, p = [None] * (N + 1), [None] * (N + 1)
    P[N], p[N] = H[:NX, N * NZ :], grad[N * NZ :]
    K, kff = [None] * N, [None] * N
    for k in reversed(range(N)):
        P[k], p[k], K[k], kff[k] = backward(P[k + 1], p[k + 1], Hk[k], gk[k], Jk[k], ck[k])
    dx, parts, lam_a = ca.MX.zeros(NX), [], []
    for k in range(N):
        dxn, du, lam = forward(dx, K[k], kff[k], Jk[k], ck[k], P[k + 1], p[k + 1])
        parts += [dx, du]
        lam_a.append(lam)
        dx = dxn
    parts.append(dx)
    d = ca.vertcat(*parts)
    # x_0's bound multipliers: the rest of the stationarity in x_0 (dx_0 = 0)
    lam_x0 = -(Hk[0][:NX, NX:] @ parts[1] + gk[0][:NX] + Jk[0][:, :NX].T @ lam_a[0])
    lam_x = ca.vertcat(lam_x0, ca.MX.zeros(nw - NX))
    return ca.Function(
        "srti_lqr",
        [H, J, grad, gap],
        [d, -ca.vertcat(*lam_a), lam_x],
        ["H", "J", "grad", "gap"],
        ["d", "lam_g", "lam_x"],
    )


def _qp_structure(N: int) -> tuple[ca.Sparsity, ca.Sparsity, np.ndarray, np.ndarray]:
    """(H sparsity, A sparsity, H source indices, A source indices) of the step's QP.

    H is block diagonal (N dense 7 x 7 blocks, then the 5 x 5 terminal one); A has HPIPM's
    layout, the rows of gap k = [A_k B_k -I] over (x_k, u_k, x_{k+1}). The index arrays map
    the nonzeros (column-major) to positions in the compiled outputs: ``H[:, ...]`` flattened
    column-major, and ``[J flattened column-major, -1]``.
    """
    nw = N * NZ + NX
    hr, hc, hs = [], [], []
    for k in range(N + 1):
        n = NZ if k < N else NX
        for j in range(n):
            for i in range(n):
                hr.append(k * NZ + i)
                hc.append(k * NZ + j)
                hs.append((k * NZ + j) * NZ + i)  # in the 7 x (7N + 5) output, column-major
    ar, ac, asrc = [], [], []
    minus_one = N * NX * NZ
    for k in range(N):
        for j in range(NZ):
            for i in range(NX):
                ar.append(k * NX + i)
                ac.append(k * NZ + j)
                asrc.append((k * NZ + j) * NX + i)
        for i in range(NX):
            ar.append(k * NX + i)
            ac.append((k + 1) * NZ + i)
            asrc.append(minus_one)

    def pattern(rows, cols, src, shape):
        # the source index rides along as the value (+1: structural zeros are not stored)
        m = ca.DM.triplet(rows, cols, ca.DM(np.asarray(src, dtype=float) + 1.0), *shape)
        return m.sparsity(), np.asarray(m.nonzeros(), dtype=float).astype(int) - 1

    Hsp, hidx = pattern(hr, hc, hs, (nw, nw))
    Asp, aidx = pattern(ar, ac, asrc, (N * NX, nw))
    return Hsp, Asp, hidx, aidx


class _Buffered:
    """A Function evaluated on preallocated numpy arrays (``Function.buffer``): a call costs a
    few microseconds, where the ordinary Python call converts every argument (~0.3 ms for the
    step's vectors)."""

    def __init__(self, fn: ca.Function) -> None:
        self.inputs = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outputs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buffer, self._eval = fn.buffer()
        for i, a in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        """The outputs (the buffers themselves: copy what must outlive the next call)."""
        for buf, a in zip(self.inputs, args):
            buf[:] = a
        if self._eval():  # nonzero: the evaluation failed
            raise RuntimeError("evaluation failed")
        return self.outputs


class StructuredRTI:
    """The structure-exploiting RTI, called like the nlpsol it replaces in :class:`DriftMPC`.

    ``solver(x0=w, p=par, lbx=, ubx=, lbg=, ubg=, lam_x0=, lam_g0=)`` returns
    ``{"x", "f", "lam_x", "lam_g"}``; ``stats()`` the last call's ``return_status``,
    ``iter_count``, ``success`` and line-search ``step`` (the last accepted step length).
    Iterations: ``max_iter``; with more than one, it stops once the primal infeasibility is
    below ``tol_pr`` and the Lagrangian's gradient below ``tol_du`` (with one: 1e-6 both, the
    sqpmethod defaults the rti solver leaves, so a step is always taken).

    One iteration is one evaluation of a single MX function (linearise, clip, the Riccati step,
    the full step's merit) on preallocated buffers; a step that violates a bound adds one
    bounded QP (:data:`QP_SOLVER`) and a backtracking line search one compiled RK4 sweep per
    trial. The clipping cannot fail (:func:`_eigen_clip`), so there is no retry; a failed
    evaluation (a non-finite model value, a failed QP) fails the step ("Iteration_Failed").
    """

    def __init__(
        self,
        N: int,
        dt_s: float,
        substeps: int,
        *,
        hessian: str = DEFAULT_HESSIAN,
        max_iter: int = 1,
        tol_pr: float = 1e-6,
        tol_du: float = 1e-6,
        jit: bool = True,
        flags: tuple[str, ...] = ("-O3", "-march=native"),
    ) -> None:
        self.N, self.hessian = N, hessian
        self.max_iter, self.tol_pr, self.tol_du = int(max_iter), float(tol_pr), float(tol_du)
        lin, clip, fg = problem_functions(N, dt_s, substeps, hessian)
        lqr = riccati_function(N)
        if jit:
            lin, clip, fg, lqr = (compiled_function(f, tuple(flags)) for f in (lin, clip, fg, lqr))
        self.compiled = bool(jit) and compiler() is not None
        self._Hsp, self._Asp, self._hidx, self._aidx = _qp_structure(N)
        self._qp = ca.conic(
            "srti_qp",
            QP_SOLVER,
            {"h": self._Hsp, "a": self._Asp},
            dict(QP_OPTIONS[QP_SOLVER](N), error_on_fail=False),
        )
        self._fg = _Buffered(fg)
        self._iteration = _Buffered(self._fused_iteration(lin, clip, lqr, fg))
        self._stats: dict = {
            "return_status": "no_status",
            "iter_count": 0,
            "success": False,
            "step": 0.0,
            "qp": False,
        }

    def _qp_matrices(self, Hc, J):
        """The nonzeros of H and A of the QP from the convexified blocks and the stage Jacobians
        (the fused function's outputs, flat column-major)."""
        return np.asarray(Hc).ravel(order="F")[self._hidx], np.append(np.asarray(J).ravel(order="F"), -1.0)[
            self._aidx
        ]

    def _fused_iteration(
        self, lin: ca.Function, clip: ca.Function, lqr: ca.Function, fg: ca.Function
    ) -> ca.Function:
        """(w, lam_g, P) -> :data:`_ITERATION_OUTPUTS`: the linearisation, its convexification, the
        Riccati step and the full step's merit in one evaluation (for the buffers)."""
        nw = self.N * NZ + NX
        w, lam, P = ca.MX.sym("w", nw), ca.MX.sym("lam_g", self.N * NX), ca.MX.sym("P", lin.nnz_in(2))
        gap, J, H, grad, grad_lag, cost = lin(w, lam, P)
        Hc = clip(H)
        d, qp_lam_g, qp_lam_x = lqr(Hc, J, grad, gap)
        f1, gap1 = fg(w + d, P)
        return ca.Function(
            "srti_iteration", [w, lam, P], [gap, J, Hc, grad, grad_lag, cost, d, qp_lam_g, qp_lam_x, f1, gap1]
        )

    def _bounded_step(self, Hc, J, grad, gap, lbd, ubd, w, par):
        """(d, lam_g, lam_x, f, gap at w + d) from the step's QP with its bounds (:data:`QP_SOLVER`).

        An ordinary (converting) call, ~0.3 ms more than a buffered one, on the rare steps with an
        active bound: it gives the solver's status, where a failure inside a buffered function
        has none and CasADi prints the whole QP to stderr. Raises RuntimeError when the QP fails
        (an infeasible QP: rti's sqpmethod would try its elastic mode; here the step fails and
        DriftMPC's fallback takes over)."""
        nzH, nzA = self._qp_matrices(Hc, J)
        sol = self._qp(
            h=ca.DM(self._Hsp, nzH), g=grad, a=ca.DM(self._Asp, nzA), lba=gap, uba=gap, lbx=lbd, ubx=ubd
        )
        stats = self._qp.stats()
        if not stats.get("success", False):
            raise RuntimeError(f"bounded QP: {stats.get('return_status')}")
        d = np.asarray(sol["x"], dtype=float).ravel()
        f1, gap1 = (o.copy() for o in self._fg(w + d, par))
        # the QP's rows are minus the NLP's constraint Jacobian
        return (
            d,
            -np.asarray(sol["lam_a"], dtype=float).ravel(),
            np.asarray(sol["lam_x"], dtype=float).ravel(),
            f1,
            gap1,
        )

    def stats(self) -> dict:
        """The last call's statistics (the nlpsol keys DriftMPC reads, and ``step``, ``qp``)."""
        return dict(self._stats)

    def __call__(self, *, x0, p, lbx, ubx, lbg=None, ubg=None, lam_x0=None, lam_g0=None) -> dict:
        w = np.array(x0, dtype=float).ravel()
        par = np.asarray(p, dtype=float).ravel()
        lbx, ubx = np.asarray(lbx, dtype=float).ravel(), np.asarray(ubx, dtype=float).ravel()
        lam_x = np.zeros(w.size) if lam_x0 is None else np.array(lam_x0, dtype=float).ravel()
        lam_g = np.zeros(self.N * NX) if lam_g0 is None else np.array(lam_g0, dtype=float).ravel()
        iterations, t, status, success, bounded = 0, 0.0, "Maximum_Iterations_Exceeded", False, False
        while True:
            try:
                out = self._iteration(w, lam_g, par)
                gap, J, Hc, grad, grad_lag, cost, d, qp_lam_g, qp_lam_x, f1, gap1 = out
                cost = float(cost[0])
                # sqpmethod's convergence test at the current iterate, before its step
                viol = np.maximum(lbx - w, 0.0) + np.maximum(w - ubx, 0.0)
                pr_inf = max(float(np.max(viol)), float(np.max(np.abs(gap))))
                if pr_inf < self.tol_pr and float(np.max(np.abs(grad_lag + lam_x))) < self.tol_du:
                    status, success = "Solve_Succeeded", True
                    break
                if iterations >= self.max_iter:
                    break
                lbd, ubd = lbx - w, ubx - w
                if np.any(d < lbd) or np.any(d > ubd):
                    # a bound is active: the Riccati step is not the QP's solution; solve the QP
                    d, qp_lam_g, qp_lam_x, f1, gap1 = self._bounded_step(Hc, J, grad, gap, lbd, ubd, w, par)
                    bounded = True
            except RuntimeError as exc:
                log.debug("rti-riccati iteration failed: %s", str(exc).splitlines()[0] if str(exc) else exc)
                return self._failed(w, lam_x, lam_g, "Iteration_Failed", iterations)
            iterations += 1
            lam_max = max(float(np.max(np.abs(qp_lam_x))), float(np.max(np.abs(qp_lam_g))))
            t, w_new, f_new = self._line_search(
                w, d, par, lbx, ubx, float(np.sum(viol)), gap, grad, cost, lam_max, float(f1[0]), gap1
            )
            if t == 0.0:
                return self._failed(w, lam_x, lam_g, "Line_Search_Failed", iterations)
            w, cost = w_new, f_new
            lam_x = (1.0 - t) * lam_x + t * qp_lam_x
            lam_g = (1.0 - t) * lam_g + t * qp_lam_g
            if iterations >= self.max_iter:
                break
        self._stats = {
            "return_status": status,
            "iter_count": iterations,
            "success": success,
            "step": t,
            "qp": bounded,
        }
        return {"x": w, "f": cost, "lam_x": lam_x, "lam_g": lam_g}

    def _line_search(self, w, d, par, lbx, ubx, bound_viol, gap, grad, cost, lam_max, f1, gap1):
        """sqpmethod's backtracking on the l1 merit f + sigma (bound and gap violations), sigma =
        1.01 max |QP multiplier|. Returns (t, w + t d, f there); the last trial is accepted
        even without sufficient decrease (as sqpmethod does); t = 0 when no trial evaluated."""
        sigma = 1.01 * lam_max
        l1 = cost + sigma * (bound_viol + float(np.sum(np.abs(gap))))
        slope = float(d @ grad) - sigma * (bound_viol + float(np.sum(np.abs(gap))))
        t = 1.0
        for trial in range(1, LS_MAX_ITER + 1):
            cand = w + t * d
            if trial > 1:
                try:
                    f_out, gap_out = self._fg(cand, par)
                except RuntimeError:
                    f_out, gap_out = np.array([math.nan]), gap1
                f1, gap1 = float(f_out[0]), gap_out
            if math.isfinite(f1) and bool(np.all(np.isfinite(gap1))):
                viol = float(
                    np.sum(np.maximum(lbx - cand, 0.0) + np.maximum(cand - ubx, 0.0)) + np.sum(np.abs(gap1))
                )
                if f1 + sigma * viol <= l1 + t * LS_C1 * slope or trial == LS_MAX_ITER:
                    return t, cand, f1
            elif trial == LS_MAX_ITER:
                return 0.0, w, cost
            t *= LS_BETA
        return 0.0, w, cost

    def _failed(self, w, lam_x, lam_g, status: str, iterations: int = 0) -> dict:
        self._stats = {"return_status": status, "iter_count": iterations, "success": False, "step": 0.0}
        return {"x": np.full(w.size, np.nan), "f": math.nan, "lam_x": lam_x, "lam_g": lam_g}
