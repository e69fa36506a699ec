"""The ground-truth "estimator": the simulator's state, passed through unchanged."""

from __future__ import annotations

from sttw_stack.msgs import GroundTruth, SensorFrame, StateEstimate


class GroundTruthEstimator:
    """Uses the newest :class:`~sttw_stack.msgs.GroundTruth` in each frame (sim only).

    ``update`` returns None until a frame has carried ground truth, and keeps the last
    estimate when a frame carries none (a frame with only other sensors' messages).
    """

    def __init__(self) -> None:
        self._last: StateEstimate | None = None

    def reset(self) -> None:
        self._last = None

    def update(self, frame: SensorFrame) -> StateEstimate | None:
        truths = [m for m in frame.messages if isinstance(m, GroundTruth)]
        if truths:
            self._last = truths[-1].estimate()
        return self._last
