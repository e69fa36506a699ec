"""``MPCController``: the drift MPC and its reference generator behind the loop's Controller protocol."""

from __future__ import annotations

from sttw_stack.control.mpc import DriftMPC
from sttw_stack.control.reference import Reference, ReferenceGenerator
from sttw_stack.loop import ControllerOutput
from sttw_stack.msgs import MotorCommand, StateEstimate


class MPCController:
    """Each step: the reference for now (ADESA/NDESA over the horizon), then one MPC solve.

    Args:
        mpc: a built :class:`~sttw_stack.control.mpc.DriftMPC`.
        references: the schedule's :class:`~sttw_stack.control.reference.ReferenceGenerator`
            (same horizon and interval as the MPC).
        start_ns: the loop time at which the schedule's t = 0 falls.
        mu: friction coefficient assumed by references and MPC (None: the vehicle's);
            :meth:`set_mu` changes it between steps (the friction estimator's hook), which
            recomputes references but never rebuilds the solver.
    """

    def __init__(self, mpc: DriftMPC, references: ReferenceGenerator, start_ns: int = 0, mu: float | None = None):
        if references.horizon != mpc.config.horizon or abs(references.dt_s - mpc.config.dt_s) > 1e-12:
            raise ValueError("references: horizon and dt_s must match the MPC's configuration")
        self.mpc = mpc
        self.references = references
        self.start_ns = int(start_ns)
        self.mu = mu
        self._last_reference: Reference | None = None

    def set_mu(self, mu: float | None) -> None:
        """Assume friction ``mu`` from the next step on (None: the vehicle's nominal value)."""
        self.mu = mu

    def reset(self) -> None:
        self.mpc.reset()
        self._last_reference = None

    def reference_at(self, t_ns: int) -> Reference:
        """The reference whose stage 0 is at loop time ``t_ns``."""
        return self.references.reference((t_ns - self.start_ns) / 1e9, self.mu)

    def step(self, estimate: StateEstimate, t_ns: int) -> ControllerOutput:
        reference = self.reference_at(t_ns)
        self._last_reference = reference
        result = self.mpc.step(estimate, reference, self.mu, t_ns=t_ns)
        return ControllerOutput(result.motor_command, result.stats, reference.message(t_ns))

    def safe_command(self, t_ns: int) -> MotorCommand:
        """No estimate: hold the steer still and the rear wheel at the reference equilibrium's speed."""
        reference = self._last_reference or self.reference_at(t_ns)
        return MotorCommand(t_ns, 0.0, float(reference.u_ref[0, 1]))
