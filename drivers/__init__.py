"""drivers: the robot's wire protocols and its VehicleIO: ODrive CAN Simple (:mod:`drivers.odrive`), the
MAVLink IMU (:mod:`drivers.mavlink`), :class:`drivers.hardware_io.HardwareIO` and the bring-up checks
(:mod:`drivers.bringup`); docs/architecture.md places them in the loop."""
