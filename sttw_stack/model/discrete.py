"""The discrete-time drift model the MPC uses, its linearisation, and the discrete LQR.

The dynamics are the model's own ``xdot(x, u, p)`` CasADi Function
(:func:`sttw_stack.model.drift.drift_functions`), integrated by explicit RK4 with the
input held over the step; nothing here re-derives them.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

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
    return ca.Function("drift_rk4_jac", [x, u, p], [ca.jacobian(xn, x), ca.jacobian(xn, u)], ["x", "u", "p"], ["A", "B"])


def dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, tol: float = 1e-10, max_iter: int = 200) -> np.ndarray:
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
