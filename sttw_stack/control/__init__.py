"""Drift control (paper Sec. IV): the NMPC, its references and its fallbacks.

Typical use (one control step every ``config.dt_s``)::

    mpc = DriftMPC(params, MPCConfig())                      # builds/loads the compiled solver
    refs = ReferenceGenerator(paper_transition_schedule(), mpc.config.horizon, mpc.config.dt_s, params)
    result = mpc.step(estimate, refs.reference(t_s, mu=mu_hat))
    io.write(result.motor_command); sink.write("mpc/stats", result.stats)
"""

from sttw_stack.control.mpc.controller import (
    MPC_SOLVERS,
    DriftMPC,
    MPCConfig,
    MPCConfigError,
    MPCResult,
    scaled_mpc_config,
)
from sttw_stack.control.mpc.fallback import MODE_LQR, MODE_MPC, MODE_SHIFTED_PLAN, Fallback
from sttw_stack.control.mpc.reference import (
    Reference,
    ReferenceGenerator,
    Schedule,
    ScheduleError,
    paper_transition_schedule,
    steady,
)
from sttw_stack.model.discrete import dare, lqr_gain, rk4_function, rk4_jacobians

__all__ = [
    "MODE_LQR",
    "MODE_MPC",
    "MODE_SHIFTED_PLAN",
    "MPC_SOLVERS",
    "DriftMPC",
    "Fallback",
    "MPCConfig",
    "MPCConfigError",
    "MPCResult",
    "Reference",
    "ScheduleError",
    "ReferenceGenerator",
    "Schedule",
    "dare",
    "lqr_gain",
    "paper_transition_schedule",
    "rk4_function",
    "scaled_mpc_config",
    "rk4_jacobians",
    "steady",
]
