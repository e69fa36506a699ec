"""The drifting dynamics model (paper Section II) in CasADi; see :mod:`sttw_stack.model.drift`."""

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
    "drift_functions",
    "param_vector",
]
