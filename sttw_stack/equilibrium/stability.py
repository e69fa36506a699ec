"""Local stability of drifting equilibria: eigenvalues of the linearised full model.

The paper does not analyse stability. Here an equilibrium is linearised with the two
actuated quantities held (steer delta by its servo, rear wheel speed omega_r by its
velocity loop), which leaves the 4 x 4 block of A = d xdot / dx over
[phi, phidot, psidot, omega_f]. A positive real part is a mode the controller must
stabilise (the capsize mode of an STTW robot is one).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium.types import Equilibrium
from sttw_stack.model.drift import drift_functions, param_vector

#: State indices kept free in the linearisation: phi, phidot, psidot, omega_f.
FREE_STATES = [1, 2, 3, 4]


def equilibrium_eigenvalues(
    eq: Equilibrium, params: VehicleParams | None = None, mu: float | None = None
) -> np.ndarray:
    """Eigenvalues (1/s), shape (4,) for a scalar equilibrium or (n, 4) for an array one.

    Non-converged points give NaN eigenvalues.
    """
    x = np.atleast_2d(eq.state.reshape(5, -1))
    u = np.atleast_2d(eq.input.reshape(2, -1))
    n = x.shape[1]
    p = param_vector(params, mu)
    A, _ = drift_functions().jacobians(
        ca.DM(np.nan_to_num(x)), ca.DM(np.nan_to_num(u)), ca.DM(np.tile(p[:, None], (1, n)))
    )
    A = np.asarray(A).reshape(5, n, 5).transpose(1, 0, 2)[:, FREE_STATES][:, :, FREE_STATES]
    eig = np.full((n, len(FREE_STATES)), np.nan, dtype=complex)
    ok = np.all(np.isfinite(x), axis=0) & np.all(np.isfinite(u), axis=0)
    if ok.any():
        values = np.linalg.eigvals(A[ok])
        order = np.argsort(-values.real, axis=1)  # least stable first
        eig[ok] = np.take_along_axis(values, order, axis=1)
    return eig[0] if np.ndim(eq.roll_rad) == 0 else eig.reshape(*np.shape(eq.roll_rad), len(FREE_STATES))


def with_stability(
    eq: Equilibrium, params: VehicleParams | None = None, mu: float | None = None
) -> Equilibrium:
    """``eq`` carrying its eigenvalues (see :func:`equilibrium_eigenvalues`)."""
    return eq.with_eigenvalues(equilibrium_eigenvalues(eq, params, mu))
