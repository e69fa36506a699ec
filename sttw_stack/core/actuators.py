"""Actuator gains and limits of an STTW robot, derived from its vehicle parameters.

One place for the numbers every actuator model uses: the MuJoCo servos of the virtual bike
(:func:`sim_bridge.plant.mjcf.robot_xml`), the emulated ODrives' gains that reproduce those servos
(:func:`sim_bridge.bike.virtual_bike.odrive_gains`) and the defaults of the robot's ODrive axes
(:func:`drivers.odrive.axis.axes_from_tables`).

The paper's robot (Table I) has the servos the MPC was tuned on: a steering PD servo of
kp = 60 N m/rad, kv = 1 N m s/rad, 10 N m, 6 rad/s, 45 deg; a rear velocity servo of
kv = 10 N m s/rad, 8 N m, 200 rad/s. :func:`derive_actuator_limits` scales them to another
robot so that the servos behave alike relative to what they move (ratios to Table I, so that
Table I gets exactly those numbers):

* steering servo: sized for the fork's inertia about the steering axis, which a front wheel
  dominates (a thin disc about its diameter: J ~ I_f / 2). kp, kv and the torque limit all
  scale with J / J_ref = I_f / I_f,ref, which keeps the servo's natural frequency
  sqrt(kp / J) (~77 rad/s, 12 Hz), its damping ratio kv / (2 sqrt(kp J)) (~0.64) and its
  peak angular acceleration. With Table I's kp on a heavier fork the servo is softer and
  less damped (a 12 kg motorcycle: 5.6 Hz, damping 0.31), and the MPC, tuned against the
  stiff servo, drives it into a ~10 Hz steering oscillation.
* rear drive: the torque limit scales with the tyre's friction torque mu m g r (the drive
  must spin the wheel against the floor: Table I's 8 N m is 5 x 1.6 N m); the velocity gain
  kv with the rear wheel's inertia I_r (its time constant I_r / kv, 2.2 ms, is kept).
* rates (steer rate, rear wheel speed): scale with 1 / tau, tau = sqrt(h / g) the time scale
  of the capsize mode (:attr:`~sttw_stack.core.params.VehicleParams.time_scale_s`): a robot k
  times larger in every length drifts through the same motion k^(1/2) times slower, its
  wheel spins included (v / r ~ sqrt(g L) / L).
* the steer angle limit (45 deg) is geometry and does not scale.

Every value can be overridden (a run configuration's ``[actuators]`` table, see
:func:`actuator_limits_from_mapping`); the result is validated with one-line errors.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from sttw_stack.core.errors import UserError
from sttw_stack.core.params import DEFAULT_PARAMS, VehicleParams


class ActuatorError(UserError):
    """Refused actuator gains or limits; the message names the key."""


@dataclass(frozen=True)
class ActuatorLimits:
    """Actuator gains and limits (SI units, radians); the defaults are the paper's robot's.

    The steering servo follows a setpoint that integrates the commanded steering rate
    (clamped to +-``steer_max_rad``) with a PD law tau = kp (q_in - q) + kv (qdot_in - qdot),
    |tau| <= ``steer_torque_max_nm``; the rear drive is a velocity servo (P on the rear wheel
    spin, gain ``rear_kv_nms_rad``) with a torque limit. Commands are clipped to
    +-``steer_rate_max_rad_s`` and +-``rear_wheel_max_rad_s``.
    """

    steer_max_rad: float = math.radians(45.0)
    steer_rate_max_rad_s: float = 6.0
    steer_kp_nm_rad: float = 60.0
    steer_kv_nms_rad: float = 1.0
    steer_torque_max_nm: float = 10.0
    rear_wheel_max_rad_s: float = 200.0
    rear_kv_nms_rad: float = 10.0
    rear_torque_max_nm: float = 8.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (math.isfinite(value) and value > 0.0)
            ):
                raise ActuatorError(f"{f.name}: expected a positive finite value, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.steer_max_rad >= math.radians(80.0):
            raise ActuatorError(
                f"steer_max_rad: expected below 80 deg (1.396 rad), got {self.steer_max_rad!r}"
            )

    def as_dict(self) -> dict[str, float]:
        """The values as ``{key: value}``, keys as in an ``[actuators]`` table."""
        return dataclasses.asdict(self)


#: The paper's robot's actuators (the servos the MPC was tuned on).
TABLE_ONE_ACTUATORS = ActuatorLimits()


def steer_inertia_scale(params: VehicleParams) -> float:
    """J / J_ref: the fork's inertia about the steering axis relative to Table I's (dimensionless).

    The front wheel dominates it (a disc about its diameter, I_f / 2), so the ratio is
    I_f / I_f,ref; exactly 1 for Table I.
    """
    return params.front_wheel_inertia_kg_m2 / DEFAULT_PARAMS.front_wheel_inertia_kg_m2


def time_scale_ratio(params: VehicleParams) -> float:
    """tau / tau_ref with tau = sqrt(h / g) (dimensionless; exactly 1 for Table I)."""
    return params.time_scale_s / DEFAULT_PARAMS.time_scale_s


def derive_actuator_limits(params: VehicleParams) -> ActuatorLimits:
    """The actuators of a robot with ``params``: Table I's scaled as the module docstring says.

    Returns exactly :data:`TABLE_ONE_ACTUATORS` for Table I. Monotone: a heavier front
    wheel gets a stiffer steering servo, a heavier robot on a grippier floor more rear
    torque, a taller robot lower rate limits.
    """
    ref = TABLE_ONE_ACTUATORS
    steer = steer_inertia_scale(params)
    rate = 1.0 / time_scale_ratio(params)
    load = (params.friction_coefficient * params.mass_kg * params.gravity_m_s2 * params.wheel_radius_m) / (
        DEFAULT_PARAMS.friction_coefficient
        * DEFAULT_PARAMS.mass_kg
        * DEFAULT_PARAMS.gravity_m_s2
        * DEFAULT_PARAMS.wheel_radius_m
    )
    rear = params.rear_wheel_inertia_kg_m2 / DEFAULT_PARAMS.rear_wheel_inertia_kg_m2
    return ActuatorLimits(
        steer_max_rad=ref.steer_max_rad,
        steer_rate_max_rad_s=ref.steer_rate_max_rad_s * rate,
        steer_kp_nm_rad=ref.steer_kp_nm_rad * steer,
        steer_kv_nms_rad=ref.steer_kv_nms_rad * steer,
        steer_torque_max_nm=ref.steer_torque_max_nm * steer,
        rear_wheel_max_rad_s=ref.rear_wheel_max_rad_s * rate,
        rear_kv_nms_rad=ref.rear_kv_nms_rad * rear,
        rear_torque_max_nm=ref.rear_torque_max_nm * load,
    )


def check_actuator_keys(table: Mapping[str, Any]) -> dict[str, float]:
    """The keys of an ``[actuators]`` table, checked by name and type (values: positive numbers).

    Raises :class:`ActuatorError` naming the first unknown key or bad value.
    """
    known = {f.name for f in fields(ActuatorLimits)}
    out: dict[str, float] = {}
    for key, value in table.items():
        if key not in known:
            raise ActuatorError(f"{key}: unknown actuator key (expected one of {', '.join(sorted(known))})")
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not (math.isfinite(value) and value > 0)
        ):
            raise ActuatorError(f"{key}: expected a positive finite number, got {value!r}")
        out[key] = float(value)
    return out


def actuator_limits_from_mapping(
    params: VehicleParams, overrides: Mapping[str, Any] | None = None
) -> ActuatorLimits:
    """:func:`derive_actuator_limits` of ``params`` with ``overrides`` (an ``[actuators]`` table) laid over
    it."""
    derived = derive_actuator_limits(params)
    return dataclasses.replace(derived, **check_actuator_keys(overrides or {}))
