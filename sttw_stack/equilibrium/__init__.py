"""Drifting equilibria (paper Sec. III): NDESA (numerical) and ADESA (analytical), and their stability."""

from sttw_stack.equilibrium.analytical import adesa
from sttw_stack.equilibrium.numerical import ndesa
from sttw_stack.equilibrium.stability import equilibrium_eigenvalues, with_stability
from sttw_stack.equilibrium.types import Equilibrium, EquilibriumInputError

#: The solvers by the names the CLI and configs use.
SOLVERS = {"ndesa": ndesa, "adesa": adesa}

__all__ = [
    "SOLVERS",
    "Equilibrium",
    "EquilibriumInputError",
    "adesa",
    "equilibrium_eigenvalues",
    "ndesa",
    "with_stability",
]
