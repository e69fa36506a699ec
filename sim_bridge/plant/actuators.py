"""The actuators' command limits: what of a MotorCommand the simulated servos are given.

The servos themselves are MuJoCo actuators (:func:`sim_bridge.plant.mjcf.robot_xml`): ``steer``
is an ``intvelocity`` actuator (ctrl = steering rate, integrated by MuJoCo every physics
step into the servo setpoint, clamped to +-``steer_max_rad``; a PD servo with a torque
limit tracks it), ``rear_drive`` a velocity servo with a torque limit. Here only the
command is clipped, to the rates the real drives accept.
"""

from __future__ import annotations

import mujoco

from sim_bridge.plant.indices import RobotIndex
from sim_bridge.plant.mjcf import ActuatorLimits
from sttw_stack.core.msgs import AppliedCommand, MotorCommand


def clip_command(command: MotorCommand, limits: ActuatorLimits) -> AppliedCommand:
    """``command`` clipped to +-``steer_rate_max_rad_s`` and +-``rear_wheel_max_rad_s`` (same t_ns, paper
    signs)."""
    rate = min(
        max(float(command.steer_rate_rad_s), -limits.steer_rate_max_rad_s), limits.steer_rate_max_rad_s
    )
    omega = min(
        max(float(command.rear_wheel_rad_s), -limits.rear_wheel_max_rad_s), limits.rear_wheel_max_rad_s
    )
    return AppliedCommand(command.t_ns, rate, omega)


def write_controls(data: mujoco.MjData, index: RobotIndex, applied: AppliedCommand) -> None:
    """Set the actuators' ctrl to ``applied`` (held by MuJoCo until the next write).

    The joints carry the paper's signs (see the MJCF), so the values go in unchanged.
    """
    data.ctrl[index.act_steer] = applied.steer_rate_rad_s
    data.ctrl[index.act_rear] = applied.rear_wheel_rad_s
