"""State and friction estimators: ``reset()`` and ``update(frame) -> StateEstimate | None``.

:class:`GroundTruthEstimator` passes the simulator's truth through (the sim's stand-in
for the EKF, which arrives in a later issue with the same interface).
"""

from estimators.ground_truth import GroundTruthEstimator

__all__ = ["GroundTruthEstimator"]
