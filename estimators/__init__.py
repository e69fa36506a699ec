"""State and friction estimators: ``reset()`` and ``update(frame, applied) -> StateEstimate | None``.

- :class:`GroundTruthEstimator` ("truth"): the simulator's truth, passed through (sim only).
- :class:`SensorDirectEstimator` ("sensors"): each state from the sensor that measures it,
  no filtering (the baseline for the EKF).
- :class:`EkfEstimator` ("ekf"): an extended Kalman filter on the drift model, the gyro
  and the accelerometer (with their biases), ATTITUDE (with its wandering roll error) and the
  encoders (docs/ekf.md).

Each is a :class:`sttw_stack.loop.interfaces.Estimator`; the plug-in table
(:mod:`sttw_stack.app.plugins`) picks one by ``[estimator] name``.
"""

from estimators.ground_truth import GroundTruthEstimator
from estimators.sensor_direct import SensorDirectEstimator

__all__ = ["EkfEstimator", "GroundTruthEstimator", "SensorDirectEstimator"]


def __getattr__(name: str):
    # The EKF needs filterpy (and scipy): imported only when it is asked for, so the other
    # estimators work without them.
    if name == "EkfEstimator":
        from estimators.ekf.filter import EkfEstimator

        return EkfEstimator
    raise AttributeError(f"module 'estimators' has no attribute {name!r}")
