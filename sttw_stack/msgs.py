"""Messages: frozen dataclasses, one per message, ``t_ns`` (integer nanoseconds from the
I/O source's injected clock) first, SI units in the field names, the paper's signs.

Messages are kept apart from the modules that produce them (the PX4 ``msg/`` idea), so
drivers, estimators, the loop and the telemetry sinks agree on one vocabulary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


@dataclass(frozen=True)
class StateEstimate:
    """The robot's state x = [delta, phi, phidot, psidot, omega_f] (paper's order and signs).

    Attributes:
        t_ns: time the state refers to, integer nanoseconds.
        steer_rad: steering angle delta (positive turns the front wheel right).
        roll_rad: roll angle phi (positive leans right).
        roll_rate_rad_s: roll rate phidot.
        yaw_rate_rad_s: yaw rate psidot (positive turns right).
        front_wheel_rad_s: front wheel spin omega_f about body +y (forward rolling is negative).
    """

    t_ns: int
    steer_rad: float
    roll_rad: float
    roll_rate_rad_s: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float

    @property
    def x(self) -> np.ndarray:
        """The paper's state vector (5,)."""
        return np.array(
            [self.steer_rad, self.roll_rad, self.roll_rate_rad_s, self.yaw_rate_rad_s, self.front_wheel_rad_s]
        )

    @classmethod
    def from_x(cls, t_ns: int, x) -> "StateEstimate":
        """Build from a state vector in the paper's order."""
        v = [float(value) for value in np.asarray(x, dtype=float).reshape(5)]
        return cls(int(t_ns), *v)


@dataclass(frozen=True)
class ControlReference:
    """The equilibrium the controller tracks now (stage 0 of its reference trajectory).

    Attributes:
        t_ns: time of the reference, integer nanoseconds.
        steer_rad, roll_rad, yaw_rate_rad_s, front_wheel_rad_s: the reference state
            (roll rate is zero in an equilibrium).
        rear_wheel_rad_s: the rear wheel speed that holds the equilibrium.
        friction_coefficient: the mu the equilibrium was computed for.
    """

    t_ns: int
    steer_rad: float
    roll_rad: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float
    friction_coefficient: float


@dataclass(frozen=True)
class SolverStats:
    """What one controller step did (one per step, successful or not).

    Attributes:
        t_ns: time of the state the step solved for, integer nanoseconds.
        solve_time_s: wall time of the solver call (s; measured, not simulated).
        iterations: solver iterations (SQP or interior-point).
        status: the solver's return status string.
        success: the solver produced a usable plan.
        late: the solve took longer than the controller's deadline.
        mode: where the sent command came from: "mpc", "shifted_plan" (last good plan,
            shifted, with feedback) or "lqr" (LQR holding the reference equilibrium).
        solver: "rti", "fatrop" or "ipopt".
    """

    t_ns: int
    solve_time_s: float
    iterations: int
    status: str
    success: bool
    late: bool
    mode: str
    solver: str


@dataclass(frozen=True)
class GroundTruth:
    """The simulator's true state (sim only): the paper's state plus position and contact data.

    Attributes:
        t_ns: simulation time, integer nanoseconds.
        steer_rad, roll_rad, roll_rate_rad_s, yaw_rate_rad_s, front_wheel_rad_s: the paper's x.
        rear_wheel_rad_s: rear wheel spin omega_r (forward rolling is negative).
        x_m, y_m: rear contact point in the paper's world frame (X forward at start, Y right).
        heading_rad: yaw angle psi (positive turned right).
        rear_slip_angle_rad: the paper's delta_r (direction of the rear friction force from body +x).
        rear_normal_n, front_normal_n: tyre normal forces.
        mu_rear: friction coefficient of the floor under the rear tyre.
    """

    t_ns: int
    steer_rad: float
    roll_rad: float
    roll_rate_rad_s: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float
    x_m: float
    y_m: float
    heading_rad: float
    rear_slip_angle_rad: float
    rear_normal_n: float
    front_normal_n: float
    mu_rear: float

    def estimate(self) -> StateEstimate:
        """The state part as a :class:`StateEstimate` (what a perfect estimator would report)."""
        return StateEstimate(
            self.t_ns, self.steer_rad, self.roll_rad, self.roll_rate_rad_s, self.yaw_rate_rad_s, self.front_wheel_rad_s
        )


@dataclass(frozen=True)
class SensorFrame:
    """Everything a VehicleIO received since its previous read, in arrival order.

    Attributes:
        t_ns: time of the read, integer nanoseconds (the I/O source's clock).
        messages: the messages (each with its own ``t_ns``), oldest first.
    """

    t_ns: int
    messages: tuple = ()


@dataclass(frozen=True)
class LoopEvent:
    """Something the control loop did that a person should know about.

    Attributes:
        t_ns: when, integer nanoseconds.
        kind: "fallback", "late", "no-estimate", "stop", ...
        detail: one line of explanation.
    """

    t_ns: int
    kind: str
    detail: str
