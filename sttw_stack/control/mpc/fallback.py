"""The safe command when an MPC solve fails or is late.

Order of fallbacks (the mode is reported with every command):

1. ``"shifted_plan"``: the last good MPC plan, advanced by the number of steps since it was
   computed, with LQR feedback about the plan's predicted state: u = u_plan[k] - K (x -
   x_plan[k]) (K: the LQR gain at the reference equilibrium). For up to ``max_shift_steps`` steps (and never
   past the plan's end). The feedback matters: the drift is open-loop unstable (capsize mode ~ +6 1/s, so an
   open-loop plan is useless after ~0.2 s).
2. ``"lqr"``: u = u_ss - K (x - x_ss) about the current reference equilibrium, the discrete
   LQR of the model linearised there (held until the MPC succeeds again).

Commands are clipped to the input bounds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: Modes of the sent command.
MODE_MPC = "mpc"
MODE_SHIFTED_PLAN = "shifted_plan"
MODE_LQR = "lqr"
#: SolverStats.status of a command the failsafe ladder's hold asked for (no solve was tried).
HOLD_STATUS = "failsafe_hold"


@dataclass
class Plan:
    """A good MPC solution: inputs u (N, 2) and predicted states x (N + 1, 5) from its stage 0."""

    x: np.ndarray
    u: np.ndarray
    steps_used: int = 0  # control steps since the plan was computed (0 = its own step)


class Fallback:
    """Chooses the safe command; keeps the last good plan.

    Args:
        gain: ``gain(x_ss, u_ss, mu) -> K`` (2, 5), the LQR gain at an equilibrium
            (the MPC passes its cached DARE solution).
        u_min, u_max: input bounds (2,) for clipping.
        max_shift_steps: how many control steps the last good plan may be reused.
    """

    def __init__(
        self,
        gain: Callable[[np.ndarray, np.ndarray, float], np.ndarray],
        u_min: np.ndarray,
        u_max: np.ndarray,
        max_shift_steps: int = 5,
    ) -> None:
        self.gain = gain
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.max_shift_steps = int(max_shift_steps)
        self.plan: Plan | None = None
        self.consecutive_failures = 0

    def reset(self) -> None:
        """Forget the last plan (e.g. after a reset of the vehicle)."""
        self.plan = None
        self.consecutive_failures = 0

    def remember(self, x: np.ndarray, u: np.ndarray) -> None:
        """Store a good plan (called by the MPC after every successful, timely solve)."""
        self.plan = Plan(np.array(x, dtype=float), np.array(u, dtype=float))
        self.consecutive_failures = 0

    def command(
        self, x0: np.ndarray, x_ss: np.ndarray, u_ss: np.ndarray, mu: float
    ) -> tuple[np.ndarray, str]:
        """(u (2,), mode) for a step whose solve is not usable, at measured state ``x0``.

        ``x_ss``, ``u_ss`` are the current reference equilibrium (stage 0 of the reference).
        Advances the plan by one step per call.
        """
        self.consecutive_failures += 1
        # One gain for both modes: the LQR at the reference equilibrium (cached by the MPC);
        # the plan stays near that equilibrium, and a per-state DARE would cost milliseconds.
        K = self.gain(x_ss, u_ss, mu)
        x0 = np.asarray(x0, dtype=float)
        if not np.all(np.isfinite(x0)):
            K = np.zeros_like(K)  # a broken estimate: feed forward only
            x0 = np.asarray(x_ss, dtype=float)
        plan = self.plan
        if plan is not None:
            plan.steps_used += 1
            k = plan.steps_used
            if k <= self.max_shift_steps and k < plan.u.shape[0]:
                u = plan.u[k] - K @ (x0 - plan.x[k])
                if np.all(np.isfinite(u)):
                    return self._clip(u), MODE_SHIFTED_PLAN
        u = np.asarray(u_ss) - K @ (x0 - np.asarray(x_ss))
        return self._clip(u), MODE_LQR

    def _clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.u_min, self.u_max)
