"""The flight controller over MAVLink: the IMU streams decoded into SI-unit messages."""
