"""The EKF's measurement sources, one module each (as PX4's EKF2 keeps its aid sources).

Each module holds a source's options (its ``[estimator]`` keys: noise, range, initial
uncertainty), the message type it reads, its measurement function and Jacobian
(:mod:`estimators.ekf.process_model`) and what its lasting disagreement inflates; the filter core
(:mod:`estimators.ekf.filter`) dispatches each message by type, gates and fuses, and keeps each
source's health record. The contract: :class:`~estimators.ekf.aid_sources.base.AidSource`.

- :mod:`~estimators.ekf.aid_sources.gyro`: the IMU's rates (3, FRD, rad/s);
- :mod:`~estimators.ekf.aid_sources.accel`: the IMU's specific force (3, FRD, m/s^2);
- :mod:`~estimators.ekf.aid_sources.attitude`: the flight controller's ATTITUDE (roll, rad; body
  x and z rates, rad/s);
- :mod:`~estimators.ekf.aid_sources.imu_pair`: a gyro and an ATTITUDE sample of the same grid
  step, fused together (7);
- :mod:`~estimators.ekf.aid_sources.encoders`: the steer's position (rad) and the wheels'
  velocities (rad/s).
"""
