"""The discrete-time drift model the MPC uses, its linearisation, and the discrete LQR.

The dynamics are the model's own ``xdot(x, u, p)`` CasADi Function
(:func:`sttw_stack.model.drift.drift_functions`), integrated by explicit RK4 with the
input held over the step; nothing here re-derives them.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from sttw_stack.model.compiled import BoundFunction, compiled_function
from sttw_stack.model.drift import drift_functions


@lru_cache(maxsize=16)
def rk4_function(dt_s: float, substeps: int = 1) -> ca.Function:
    """F(x, u, p) -> x_next: ``substeps`` RK4 steps covering ``dt_s`` seconds, input held.

    SX, so it inlines into the MPC's expression graph (sparsity and structure detection
    see through it).
    """
    sym = drift_functions().symbols
    x, u, p = ca.SX.sym("x", 5), ca.SX.sym("u", 2), ca.SX.sym("p", sym.p.numel())
    xk = rk4_steps(drift_functions().xdot, x, u, p, dt_s, substeps)
    return ca.Function("drift_rk4", [x, u, p], [xk], ["x", "u", "p"], ["x_next"])


def rk4_steps(f, x, u, p, dt_s: float, substeps: int = 1):
    """x after ``substeps`` explicit RK4 steps of ``f(x, u, p)`` covering ``dt_s`` seconds, u and p held.

    Symbolic (SX) or numeric alike; the one RK4 of the project (:func:`rk4_function`, and the
    EKF's predict, whose ``f`` wraps the model's ``xdot`` with its rolling-tyre law).
    """
    h = dt_s / substeps
    xk = x
    for _ in range(substeps):
        k1 = f(xk, u, p)
        k2 = f(xk + 0.5 * h * k1, u, p)
        k3 = f(xk + 0.5 * h * k2, u, p)
        k4 = f(xk + h * k3, u, p)
        xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return xk


@lru_cache(maxsize=16)
def rk4_jacobians(dt_s: float, substeps: int = 1) -> ca.Function:
    """(x, u, p) -> (A_d, B_d): exact Jacobians of :func:`rk4_function` (algorithmic differentiation)."""
    F = rk4_function(dt_s, substeps)
    x, u, p = (F.sx_in(i) for i in range(3))
    xn = F(x, u, p)
    return ca.Function(
        "drift_rk4_jac", [x, u, p], [ca.jacobian(xn, x), ca.jacobian(xn, u)], ["x", "u", "p"], ["A", "B"]
    )


def dare(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, tol: float = 1e-10, max_iter: int = 200
) -> np.ndarray:
    """Stabilising solution P of the discrete algebraic Riccati equation (numpy only).

    P = Q + A'PA - A'PB (R + B'PB)^-1 B'PA, by the structured doubling algorithm
    (quadratic convergence: ~10 iterations where the plain Riccati recursion needs
    hundreds for the drift model's unstable capsize mode). Requires (A, B) stabilisable,
    Q >= 0, R > 0. Raises RuntimeError when it does not converge.
    """
    n = A.shape[0]
    Ak = A.copy()
    Gk = B @ np.linalg.solve(R, B.T)
    Hk = Q.copy()
    eye = np.eye(n)
    for _ in range(max_iter):
        W = eye + Gk @ Hk
        V1 = np.linalg.solve(W, Ak)  # (I + G H)^-1 A
        V2 = np.linalg.solve(W, Gk)  # (I + G H)^-1 G
        A_next = Ak @ V1
        G_next = Gk + Ak @ V2 @ Ak.T
        H_next = Hk + Ak.T @ Hk @ V1
        H_next = 0.5 * (H_next + H_next.T)
        G_next = 0.5 * (G_next + G_next.T)
        converged = np.linalg.norm(H_next - Hk, ord=1) <= tol * max(1.0, np.linalg.norm(H_next, ord=1))
        Ak, Gk, Hk = A_next, G_next, H_next
        if converged:
            if not np.all(np.isfinite(Hk)):
                break
            return Hk
    raise RuntimeError("dare: the Riccati doubling iteration did not converge (is (A, B) stabilisable?)")


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, P): the discrete LQR gain (u = -K x) and the Riccati solution P."""
    P = dare(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return K, P


#: Newton-Kleinman (Hewer) steps of one :class:`WarmDare` call. Each squares the relative error
#: times ~5 (measured on the drift at mu 0.3): from the previous period's P, 6e-4 away when mu
#: moved 2.5e-4, the steps leave 2e-6, 2e-11, then round-off (4e-15); from 2.4e-2 away (mu moved
#: 1e-2) 2.7e-3, 3.2e-5, 3.8e-9, then round-off.
WARM_DARE_STEPS = 4
#: A warm solve is taken only if its last step changed P by at most this (relative to max |P|):
#: the step before was then within ~this of the solution, so the last is ~5 x its square away,
#: round-off. Otherwise the full :func:`dare` runs.
WARM_DARE_TOL = 1e-8


@lru_cache(maxsize=16)
def _warm_dare_function(dt_s: float, substeps: int) -> ca.Function:
    """in = [x (5), u (2), p, P0 (25, column-major), q (5), r (2)] -> out = [A (25), B (10), P (25),
    K (10), last step's max |change| / max |P|, smallest LDL pivot of P / max |P|], dense.

    A, B: :func:`rk4_jacobians` at (x, u, p). P: :data:`WARM_DARE_STEPS` Newton-Kleinman steps on
    the DARE of Q = diag(q), R = diag(r) from P0 (each: K from P, then the discrete Lyapunov
    equation P = Acl' P Acl + Q + K'RK solved as a 25 x 25 linear system); K the gain at P.
    The pivots tell whether P is positive definite, i.e. (Q > 0) the stabilising solution.
    """
    n_p = drift_functions().symbols.p.numel()
    nx, nu = 5, 2
    flat = ca.MX.sym("in", nx + nu + n_p + nx * nx + nx + nu)
    o = np.cumsum([0, nx, nu, n_p, nx * nx, nx, nu])
    x, u, p, P0, q, r = (flat[o[i] : o[i + 1]] for i in range(6))
    A, B = (ca.densify(m) for m in rk4_jacobians(dt_s, substeps)(x, u, p))
    Q, R = ca.diag(q), ca.diag(r)

    def gain(P):
        return ca.solve(R + B.T @ P @ B, B.T @ P @ A, "qr")

    P = ca.reshape(P0, nx, nx)
    for _ in range(WARM_DARE_STEPS):
        K = gain(P)
        Acl = A - B @ K
        vec_p = ca.solve(ca.DM.eye(nx * nx) - ca.kron(Acl.T, Acl.T), ca.vec(Q + K.T @ R @ K), "qr")
        P_prev, P = P, ca.reshape(vec_p, nx, nx)
        P = 0.5 * (P + P.T)
    scale = ca.mmax(ca.fabs(P))
    # LDL' without pivoting: all pivots > 0 iff P is positive definite
    pivots, S = [], P
    for i in range(nx):
        pivots.append(S[i, i])
        if i < nx - 1:
            S = S - S[:, i] @ S[i, :] / S[i, i]
    out = ca.vertcat(
        ca.vec(A),
        ca.vec(B),
        ca.vec(P),
        ca.vec(gain(P)),
        ca.mmax(ca.fabs(P - P_prev)) / scale,
        ca.mmin(ca.vertcat(*pivots)) / scale,
    )
    return ca.Function(f"sttw_warm_dare_{substeps}", [flat], [ca.densify(out)])


class WarmDare:
    """(K, P) of the discrete LQR at a linearisation point, warm-started from the previous call's P.

    Per call one compiled function (through a :class:`casadi.FunctionBuffer`, no conversions)
    evaluates the RK4 Jacobians and :data:`WARM_DARE_STEPS` Newton-Kleinman steps from the last
    solution. Taken when the last step moved P by at most :data:`WARM_DARE_TOL` and P is positive
    definite (the stabilising solution); otherwise (the first call, a point that jumped, a start
    whose gain does not stabilise the new point) the full doubling :func:`dare` solves it from
    the same A, B. Either way P is the stabilising solution to round-off (measured within 1e-14
    relative of :func:`dare`; it depends on the previous call's P only at that level).
    ``warm`` and ``full`` count the two outcomes.
    """

    def __init__(self, dt_s: float, substeps: int, Q: np.ndarray, R: np.ndarray) -> None:
        self._Q, self._R = np.asarray(Q, dtype=float), np.asarray(R, dtype=float)
        if not (
            np.allclose(self._Q, np.diag(np.diag(self._Q)))
            and np.allclose(self._R, np.diag(np.diag(self._R)))
        ):
            raise ValueError("WarmDare: Q and R must be diagonal")
        self._fn = BoundFunction(compiled_function(_warm_dare_function(float(dt_s), int(substeps))))
        self._in, self._out = self._fn.arg, self._fn.res
        self._in[-7:] = np.concatenate([np.diag(self._Q), np.diag(self._R)])
        self._P: np.ndarray | None = None
        self.warm = 0
        self.full = 0

    def reset(self) -> None:
        """Forget the last solution (the next call solves in full)."""
        self._P = None

    def __call__(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K (2, 5), P (5, 5)) at (x, u, p); new arrays."""
        buf_in, out = self._in, self._out
        n_p = p.size
        buf_in[:5], buf_in[5:7], buf_in[7 : 7 + n_p] = x, u, p
        start = self._P is not None
        buf_in[7 + n_p : 32 + n_p] = self._P.ravel(order="F") if start else np.eye(5).ravel()
        self._fn.eval()
        step, pivot = out[-2], out[-1]
        if start and step <= WARM_DARE_TOL and pivot > 0.0:
            P = out[35:60].reshape((5, 5), order="F").copy()
            K = out[60:70].reshape((2, 5), order="F").copy()
            self.warm += 1
        else:
            A, B = out[:25].reshape((5, 5), order="F"), out[25:35].reshape((5, 2), order="F")
            K, P = lqr_gain(A.copy(), B.copy(), self._Q, self._R)
            self.full += 1
        self._P = P
        return K, P
