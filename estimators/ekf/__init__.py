"""The extended Kalman filter on the drift model (``[estimator] name = "ekf"``).

- :mod:`estimators.ekf.filter`: the estimator (:class:`~estimators.ekf.filter.EkfEstimator`), its
  options (:class:`~estimators.ekf.filter.EkfOptions`, the ``[estimator]`` keys) and the gated update;
- :mod:`estimators.ekf.core`: the EKF on the drift model and the sources' health record;
- :mod:`estimators.ekf.process_model`: the state, the process model and the measurement models;
- :mod:`estimators.ekf.aid_sources`: one module per measurement source (gyro, accelerometer,
  ATTITUDE, the gyro + ATTITUDE pair, the encoders);
- :mod:`estimators.ekf.friction_change`: the friction change detection.
"""
