"""The ground-truth "estimator": the simulator's state, passed through unchanged (sim only)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AppliedCommand, GroundTruth, SensorFrame, StateEstimate
from sttw_stack.loop.interfaces import Estimator, VehicleIO


class TruthSource(Protocol):
    """Where ground truth comes from: a simulator's :class:`~sttw_stack.loop.interfaces.VehicleIO`."""

    def latest_truth(self) -> GroundTruth | None: ...


class GroundTruthEstimator(Estimator):
    """Reports the simulator's newest :class:`~sttw_stack.core.msgs.GroundTruth` as the estimate.

    Ground truth never travels in the sensor frame, so this estimator is handed the I/O
    itself (an explicit choice, for the simulator only). ``update`` returns None until the
    source has truth; construction raises :class:`~sttw_stack.core.errors.UserError` for an I/O
    that has none (real hardware).

    Args:
        source: the simulator I/O (anything with ``latest_truth()``).
    """

    name = "truth"

    def __init__(self, source: TruthSource) -> None:
        if isinstance(source, VehicleIO) and type(source).latest_truth is VehicleIO.latest_truth:
            raise UserError(
                f'[estimator] name = "truth": the I/O {type(source).__name__} has no ground truth '
                '(it is for the simulator; choose "sensors" or "ekf")'
            )
        self.source = source

    @classmethod
    def from_config(cls, options: Mapping[str, Any], io: TruthSource) -> GroundTruthEstimator:
        """``[estimator] name = "truth"`` on ``io``; ``options`` (the table's own keys) must be empty."""
        if options:
            raise UserError(f"[estimator] {sorted(options)[0]}: unknown key for the truth estimator")
        return cls(io)

    def reset(self) -> None:
        return None

    def update(self, frame: SensorFrame, applied: AppliedCommand | None = None) -> StateEstimate | None:
        truth = self.source.latest_truth()
        if truth is None:
            return None
        return truth.estimate()
