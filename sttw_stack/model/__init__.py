"""The drifting dynamics model (paper Section II) in CasADi (:mod:`sttw_stack.model.drift`), its
discretisation and linearisation (:mod:`sttw_stack.model.discrete`), shared by the MPC and the estimators."""

from sttw_stack.model.discrete import dare, lqr_gain, rk4_function, rk4_jacobians
from sttw_stack.model.drift import (
    FORCE_NAMES,
    INPUT_NAMES,
    MU_INDEX,
    PARAM_NAMES,
    STATE_NAMES,
    DriftFunctions,
    DriftModel,
    build_symbols,
    drift_functions,
    param_vector,
)

__all__ = [
    "FORCE_NAMES",
    "INPUT_NAMES",
    "MU_INDEX",
    "PARAM_NAMES",
    "STATE_NAMES",
    "DriftFunctions",
    "DriftModel",
    "build_symbols",
    "dare",
    "lqr_gain",
    "rk4_function",
    "rk4_jacobians",
    "drift_functions",
    "param_vector",
]
