"""Messages: frozen dataclasses, one per message, ``t_ns`` (integer nanoseconds from the
I/O source's injected clock) first, SI units in the field names, the paper's signs.

Messages are kept apart from the modules that produce them (the PX4 ``msg/`` idea), so
drivers, estimators, the loop and the telemetry sinks agree on one vocabulary.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MotorCommand:
    """What the controller asks of the actuators: the paper's input u = [deltadot, omega_r].

    Attributes:
        t_ns: time the command was issued, integer nanoseconds.
        steer_rate_rad_s: steering rate deltadot (positive turns the front wheel right).
        rear_wheel_rad_s: rear wheel spin omega_r about body +y (forward rolling is negative).
    """

    t_ns: int
    steer_rate_rad_s: float
    rear_wheel_rad_s: float
