"""Messages: frozen dataclasses, one per message, and the registry that names and encodes them.

Every message has ``t_ns`` (integer nanoseconds on the I/O source's injected clock) first,
SI units in its field names and the paper's frames and signs. Messages are kept apart from
the modules that produce them (the PX4 ``msg/`` idea), so drivers, estimators, the loop,
the telemetry sinks and replay agree on one vocabulary.

The registry (:data:`REGISTRY`) gives each message type exactly one topic and a schema
derived from its fields. Sinks and replay use :func:`topic_of`, :func:`schema`,
:func:`to_dict` and :func:`from_dict` and never need per-type code. Field types are
limited to what every encoding carries: ``int``, ``float``, ``bool``, ``str``, ``bytes``
and ``tuple[float, ...]``.
"""

from __future__ import annotations

import base64
import math
import typing
from dataclasses import MISSING, dataclass, fields
from functools import cache
from typing import Any

import numpy as np

NAN = math.nan

#: Names of the paper's state vector x, in order (the one place it is spelled out).
STATE_FIELDS: tuple[str, ...] = (
    "steer_rad",
    "roll_rad",
    "roll_rate_rad_s",
    "yaw_rate_rad_s",
    "front_wheel_rad_s",
)
#: Names of the paper's input vector u, in order.
INPUT_FIELDS: tuple[str, ...] = ("steer_rate_rad_s", "rear_wheel_rad_s")


def state_vector(msg: Any) -> np.ndarray:
    """The paper's x = [delta, phi, phidot, psidot, omega_f] (5,) from any message with those fields."""
    return np.array([getattr(msg, name) for name in STATE_FIELDS], dtype=float)


# ----------------------------------------------------------------------------------------
# The registry


#: topic -> message type; filled by :func:`register`.
REGISTRY: dict[str, type] = {}
_TOPICS: dict[type, str] = {}


def register(topic: str):
    """Class decorator: give a message type its topic (one type per topic, one topic per type)."""

    def add(cls: type) -> type:
        if topic in REGISTRY or cls in _TOPICS:
            raise ValueError(f"register: topic {topic!r} or type {cls.__name__} registered twice")
        _check_fields(cls)
        REGISTRY[topic] = cls
        _TOPICS[cls] = topic
        return cls

    return add


def topic_of(msg_or_type: Any) -> str:
    """The topic of a registered message (instance or type); KeyError for anything else."""
    cls = msg_or_type if isinstance(msg_or_type, type) else type(msg_or_type)
    try:
        return _TOPICS[cls]
    except KeyError:
        raise KeyError(f"{cls.__name__} is not a registered message type") from None


def message_type(topic: str) -> type:
    """The message type published on ``topic``; KeyError for an unknown topic."""
    try:
        return REGISTRY[topic]
    except KeyError:
        raise KeyError(f"topic {topic!r} is not registered (known: {', '.join(sorted(REGISTRY))})") from None


#: Python field type -> JSON Schema fragment.
_JSON_TYPES: dict[Any, dict] = {
    int: {"type": "integer"},
    float: {"type": "number"},
    bool: {"type": "boolean"},
    str: {"type": "string"},
    bytes: {"type": "string", "contentEncoding": "base64"},
    tuple[float, ...]: {"type": "array", "items": {"type": "number"}},
}


@cache
def field_types(cls: type) -> tuple[tuple[str, Any], ...]:
    """(name, python type) of each field of message type ``cls``, in order."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in fields(cls))


def defaulted_fields(cls: type) -> frozenset[str]:
    """The fields of message type ``cls`` that have a default: fields added to a message after logs
    were written with it (those logs lack them and read as the default)."""
    return frozenset(
        f.name for f in fields(cls) if f.default is not MISSING or f.default_factory is not MISSING
    )


def _check_fields(cls: type) -> None:
    names = [name for name, _ in field_types(cls)]
    if not names or names[0] != "t_ns":
        raise TypeError(f"{cls.__name__}: a message's first field must be t_ns")
    for name, kind in field_types(cls):
        if kind not in _JSON_TYPES:
            raise TypeError(f"{cls.__name__}.{name}: type {kind!r} is not an encodable field type")


@cache
def schema(cls: type) -> dict:
    """JSON Schema (draft 2020-12) of message type ``cls``, derived from its fields.

    Floats may be NaN or infinite (JSON encodes them as the strings "NaN", "Infinity",
    "-Infinity", see :func:`to_dict`), so a number field also accepts those strings.
    """
    props = {}
    for name, kind in field_types(cls):
        frag = dict(_JSON_TYPES[kind])
        if kind is float:
            frag = {"anyOf": [frag, {"enum": ["NaN", "Infinity", "-Infinity"]}]}
        elif kind == tuple[float, ...]:
            frag = {
                "type": "array",
                "items": {"anyOf": [{"type": "number"}, {"enum": ["NaN", "Infinity", "-Infinity"]}]},
            }
        props[name] = frag
    names = [name for name, _ in field_types(cls)]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": cls.__name__,
        "description": (cls.__doc__ or "").strip().splitlines()[0],
        "type": "object",
        "properties": props,
        "required": names,
        "additionalProperties": False,
    }


def _float_out(value: float) -> float | str:
    if math.isfinite(value):
        return value
    return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")


def _float_in(value: float | str) -> float:
    return (
        float(value)
        if not isinstance(value, str)
        else float({"NaN": "nan", "Infinity": "inf", "-Infinity": "-inf"}[value])
    )


def to_dict(msg: Any) -> dict:
    """A JSON-ready dict of a registered message (bytes as base64, non-finite floats as strings)."""
    out: dict[str, Any] = {}
    for name, kind in field_types(type(msg)):
        value = getattr(msg, name)
        if kind is float:
            value = _float_out(float(value))
        elif kind is bytes:
            value = base64.b64encode(value).decode("ascii")
        elif kind == tuple[float, ...]:
            value = [_float_out(float(v)) for v in value]
        out[name] = value
    return out


def from_dict(cls: type, data: dict) -> Any:
    """The message of type ``cls`` that :func:`to_dict` turned into ``data``.

    A field with a default may be missing (a log written before the field was added: it reads
    as the default). Raises ValueError naming the field when ``data`` does not fit the schema.
    """
    types = dict(field_types(cls))
    defaults = defaulted_fields(cls)
    missing, extra = set(types) - set(data) - defaults, set(data) - set(types)
    if missing or extra:
        raise ValueError(
            f"{cls.__name__}: fields do not match (missing {sorted(missing)}, unknown {sorted(extra)})"
        )
    values = {}
    for name, kind in types.items():
        if name not in data:  # a defaulted field the log predates
            continue
        value = data[name]
        try:
            if kind is float:
                value = _float_in(value)
            elif kind is bytes:
                value = base64.b64decode(value)
            elif kind == tuple[float, ...]:
                value = tuple(_float_in(v) for v in value)
            elif kind is int:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise TypeError
            elif not isinstance(value, kind):
                raise TypeError
        except (TypeError, ValueError, KeyError):
            raise ValueError(f"{cls.__name__}.{name}: expected {kind!r}, got {value!r}") from None
        values[name] = value
    return cls(**values)


# ----------------------------------------------------------------------------------------
# Commands and control


@register("/command")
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


@register("/command/applied")
@dataclass(frozen=True)
class AppliedCommand(MotorCommand):
    """The command the I/O actually applied: after clipping to the actuator limits and to the
    precision the wire carries (same fields and meaning as :class:`MotorCommand`)."""


@register("/estimate")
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
        rear_wheel_rad_s: rear wheel spin omega_r where the estimator knows it (NaN if not).
        valid: the estimator trusts this state enough to control on it.
        covariance: row-major 5x5 covariance of x (25 values), or () when not known.
        friction_coefficient: estimated rear-tyre friction mu (NaN when not estimated).
        friction_std: its standard deviation (NaN when not estimated).
        x_m, y_m: the rear contact in the paper's world frame (X forward at the start, Y right; m),
            NaN where the estimator has no position.
        heading_rad: yaw psi (0 along world +X, positive turning right), NaN where not known.
    """

    t_ns: int
    steer_rad: float
    roll_rad: float
    roll_rate_rad_s: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float = NAN
    valid: bool = True
    covariance: tuple[float, ...] = ()
    friction_coefficient: float = NAN
    friction_std: float = NAN
    x_m: float = NAN
    y_m: float = NAN
    heading_rad: float = NAN

    @property
    def x(self) -> np.ndarray:
        """The paper's state vector (5,)."""
        return state_vector(self)

    @classmethod
    def from_x(cls, t_ns: int, x, **extra: Any) -> StateEstimate:
        """Build from a state vector in the paper's order (``extra``: the optional fields)."""
        v = [float(value) for value in np.asarray(x, dtype=float).reshape(len(STATE_FIELDS))]
        return cls(int(t_ns), *v, **extra)

    @property
    def covariance_matrix(self) -> np.ndarray | None:
        """The 5x5 covariance of x, or None."""
        if not self.covariance:
            return None
        n = len(STATE_FIELDS)
        return np.asarray(self.covariance, dtype=float).reshape(n, n)


@register("/reference")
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


@register("/controller/stats")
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


@register("/control/path")
@dataclass(frozen=True)
class PathState:
    """The drift circle's outer loop, one control step (sttw_stack.control.path.circle).

    Attributes:
        t_ns: time of the estimate the step used, integer nanoseconds.
        target_x_m, target_y_m, target_radius_m: the wanted circle (the paper's world frame, m).
        centre_x_m, centre_y_m: the loop's estimate of the drift's centre (m).
        centre_error_m: their distance (m).
        radius_offset_m: the commanded radius offset (m).
        yaw_rate_offset_rad_s: the yaw-rate offset on the schedule's target that realises it (rad/s).
    """

    t_ns: int
    target_x_m: float
    target_y_m: float
    target_radius_m: float
    centre_x_m: float
    centre_y_m: float
    centre_error_m: float
    radius_offset_m: float
    yaw_rate_offset_rad_s: float


@register("/control/horizon")
@dataclass(frozen=True)
class PredictedHorizon:
    """The MPC's plan of one successful step: the predicted states and the planned inputs.

    States are sampled at ``t_ns + k dt_s`` for k = 0..N (k = 0 is the state the step solved
    for), inputs at k = 0..N-1 (each held over its interval). Same units and signs as
    :class:`StateEstimate` and :class:`MotorCommand`.

    Attributes:
        t_ns: time of the state the step solved for, integer nanoseconds.
        dt_s: the plan's interval (s).
        steer_rad, roll_rad, roll_rate_rad_s, yaw_rate_rad_s, front_wheel_rad_s: the N + 1
            predicted states.
        steer_rate_rad_s, rear_wheel_rad_s: the N planned inputs.
    """

    t_ns: int
    dt_s: float
    steer_rad: tuple[float, ...] = ()
    roll_rad: tuple[float, ...] = ()
    roll_rate_rad_s: tuple[float, ...] = ()
    yaw_rate_rad_s: tuple[float, ...] = ()
    front_wheel_rad_s: tuple[float, ...] = ()
    steer_rate_rad_s: tuple[float, ...] = ()
    rear_wheel_rad_s: tuple[float, ...] = ()


@register("/loop/event")
@dataclass(frozen=True)
class LoopEvent:
    """Something the control loop did that a person should know about.

    Attributes:
        t_ns: when, integer nanoseconds.
        kind: "fallback", "recovered", "late", "no-estimate", "stale-estimate", "invalid-estimate",
            "failsafe" (a move of the failsafe ladder), "stop", ...
        detail: one line of explanation.
    """

    t_ns: int
    kind: str
    detail: str


@register("/control/phase")
@dataclass(frozen=True)
class PhaseState:
    """The full-run supervisor's phase, every control period (sttw_stack.control.full_run.supervisor).

    Attributes:
        t_ns: when, integer nanoseconds (the loop's clock).
        phase: "upright", "entry", "drift", "exit", "braking" or "stopped".
        phase_time_s: time since the phase began (s).
        speed_m_s: the forward speed the supervisor uses (front wheel speed x radius, m/s).
        rear_tyre_rolls: the phase is one in which the rear tyre rolls by design (upright riding,
            the exit, braking, at rest), not one in which it may slide (the entry, the drift): an
            estimator holds the friction coefficient there whatever slip it estimates (docs/ekf.md,
            "Rolling"). False in logs written before the field existed.
    """

    t_ns: int
    phase: str
    phase_time_s: float
    speed_m_s: float
    rear_tyre_rolls: bool = False


@register("/failsafe/state")
@dataclass(frozen=True)
class FailsafeState:
    """The failsafe ladder's step (sttw_stack.loop.failsafe), published every control period.

    Attributes:
        t_ns: time of the period, integer nanoseconds.
        step: 0 normal, 1 warn, 2 hold, 3 controlled stop, 4 Estop.
        step_name: "normal", "warn", "hold", "controlled stop", "Estop".
        cause: why the ladder is at this step ("" when normal).
    """

    t_ns: int
    step: int
    step_name: str
    cause: str = ""


# ----------------------------------------------------------------------------------------
# Sensors (what real devices send; decoded by the drivers, emitted by the virtual bike)


@register("/sensors/imu")
@dataclass(frozen=True)
class ImuSample:
    """One IMU sample (a flight controller's HIGHRES_IMU), in the IMU's FRD frame.

    The IMU is fixed to the robot's frame, so its axes roll with the robot: x forward, y to
    the right, z down; at zero roll they are the paper's body axes.

    Attributes:
        t_ns: receive time on the I/O source's clock, integer nanoseconds.
        sample_time_ns: the device's own sample time (its clock, e.g. since its boot).
        device_id: which device sent it (the flight controller's MAVLink system id).
        gyro_x_rad_s, gyro_y_rad_s, gyro_z_rad_s: body angular rates.
        accel_x_m_s2, accel_y_m_s2, accel_z_m_s2: specific force (at rest: 0, 0, -g).
        imu_index: which of the device's IMUs (0: the primary; HIGHRES_IMU's ``id``, MAVLink
            numbers IMU1 as 0). Samples of different IMUs are never merged.
    """

    t_ns: int
    sample_time_ns: int
    device_id: int
    gyro_x_rad_s: float
    gyro_y_rad_s: float
    gyro_z_rad_s: float
    accel_x_m_s2: float
    accel_y_m_s2: float
    accel_z_m_s2: float
    imu_index: int = 0


@register("/sensors/attitude")
@dataclass(frozen=True)
class AttitudeSample:
    """The flight controller's own attitude estimate (MAVLink ATTITUDE), FRD, paper signs.

    Attributes:
        t_ns: receive time on the I/O source's clock, integer nanoseconds.
        sample_time_ns: the device's own time of the estimate.
        device_id: which flight controller.
        roll_rad, pitch_rad, yaw_rad: Euler angles (roll positive leaning right).
        roll_rate_rad_s, pitch_rate_rad_s, yaw_rate_rad_s: body rates as the device reports them.
    """

    t_ns: int
    sample_time_ns: int
    device_id: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    roll_rate_rad_s: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float


@register("/sensors/position")
@dataclass(frozen=True)
class PositionFix:
    """A pose fix from motion capture or GNSS, in the world frame of the position source.

    The world frame is the source's own: x and y horizontal, z down (motion capture's NED-like
    frame; a GNSS fix is turned into metres north and east of an origin), the paper's world frame
    (X forward at the start, Y right) on the virtual bike. ``[targets] centre_m`` is in that frame.

    Attributes:
        t_ns: receive time on the I/O source's clock, integer nanoseconds.
        source: "mocap" or "gnss".
        sample_time_ns: the source's own time of the fix.
        x_m, y_m: the tracked point (the rear contact, as configured) in the world frame (m).
        heading_rad: yaw about z down (0 along x, positive turning toward y), NaN where the source
            measures none (GNSS).
        position_std_m: the fix's standard deviation per horizontal axis (m).
        heading_std_rad: the heading's standard deviation (rad; NaN without a heading).
        fix_type: GNSS fix type (MAVLink GPS_FIX_TYPE: 3 3D, 5 RTK float, 6 RTK fixed); 0 for
            motion capture.
    """

    t_ns: int
    source: str
    sample_time_ns: int
    x_m: float
    y_m: float
    heading_rad: float
    position_std_m: float
    heading_std_rad: float
    fix_type: int = 0


@register("/sensors/axis")
@dataclass(frozen=True)
class AxisFeedback:
    """One motor axis's encoder estimate with its latest reported state, in the paper's units.

    The driver applies the axis's gear ratio and direction, so ``position_rad`` is the steer
    angle (axis "steer") or the wheel's angle (axes "rear", "front"), and ``velocity_rad_s``
    the steer rate or the wheel spin about body +y (forward rolling negative).

    Attributes:
        t_ns: receive time on the I/O source's clock, integer nanoseconds.
        axis: the axis name ("steer", "rear", "front").
        position_rad: joint position after gearing and sign.
        velocity_rad_s: joint velocity after gearing and sign.
        axis_state: the controller's last reported axis state (ODrive AxisState; -1 unknown).
        axis_error: the controller's last reported error bits (0: none).
    """

    t_ns: int
    axis: str
    position_rad: float
    velocity_rad_s: float
    axis_state: int = -1
    axis_error: int = 0


@register("/health")
@dataclass(frozen=True)
class SourceHealth:
    """A heartbeat / health record of one source (a motor node, the IMU link, an estimator).

    Attributes:
        t_ns: time of the record on the I/O source's clock, integer nanoseconds.
        source: what it is about ("axis/steer", "imu", "estimator/ekf", ...).
        ok: the source works as expected.
        state: the source's own state code (ODrive AxisState, MAVLink system status; -1 none).
        error_flags: the source's error bits (0: none).
        detail: one line for a person.
    """

    t_ns: int
    source: str
    ok: bool
    state: int = -1
    error_flags: int = 0
    detail: str = ""

    @property
    def is_estimators(self) -> bool:
        """An estimator's own record (source :data:`ESTIMATOR_SOURCE_PREFIX` ...: its output, not a
        sensor's)."""
        return self.source.startswith(ESTIMATOR_SOURCE_PREFIX)

    @property
    def is_friction_change(self) -> bool:
        """An estimator's record of a friction change it detected (source "estimator/...", detail
        starting with :data:`FRICTION_CHANGE_DETAIL`: estimators.ekf.filter.FrictionChange.describe)."""
        return self.is_estimators and self.detail.startswith(FRICTION_CHANGE_DETAIL)

    @property
    def is_refused_value(self) -> bool:
        """A CAN driver's record of a decoded value refused as implausible (source
        :data:`IMPLAUSIBLE_SOURCE`, not ok, detail "implausible ...": drivers.odrive.axis.Plausibility)."""
        return self.source == IMPLAUSIBLE_SOURCE and not self.ok and self.detail.startswith("implausible")


#: The source of the SourceHealth records of refused CAN values (not "axis/...": those are heartbeats).
IMPLAUSIBLE_SOURCE = "can"
#: The ``source`` prefix of an estimator's own SourceHealth records (the EKF's "estimator/ekf"): its
#: output, which a replay reruns rather than replays (sttw_stack.app.replay).
ESTIMATOR_SOURCE_PREFIX = "estimator/"
#: How the detail of an estimator's SourceHealth record of a detected friction change starts
#: (figures and reports find the detections by it: :attr:`SourceHealth.is_friction_change`).
FRICTION_CHANGE_DETAIL = "friction change detected"


@register("/sensors/bus")
@dataclass(frozen=True)
class BusVoltage:
    """A motor drive's DC bus voltage and current (ODrive Get_Bus_Voltage_Current answer).

    Attributes:
        t_ns: receive time on the I/O source's clock, integer nanoseconds.
        source: which drive ("axis/steer", ...).
        voltage_v: bus voltage (V).
        current_a: bus current (A; positive drawn from the supply).
    """

    t_ns: int
    source: str
    voltage_v: float
    current_a: float


@register("/raw/can")
@dataclass(frozen=True)
class CanFrame:
    """A CAN frame as it crossed the bus (sent or received), for logs and replay.

    Attributes:
        t_ns: time on the I/O source's clock, integer nanoseconds.
        arbitration_id: the (11-bit or 29-bit) identifier.
        data: the payload (0-8 bytes for classic CAN).
        is_remote_frame: an RTR frame (a request, no payload).
        is_extended_id: a 29-bit identifier.
        direction: "rx" (received) or "tx" (sent).
    """

    t_ns: int
    arbitration_id: int
    data: bytes
    is_remote_frame: bool = False
    is_extended_id: bool = False
    direction: str = "rx"


@register("/raw/mavlink")
@dataclass(frozen=True)
class MavlinkBytes:
    """Raw bytes of a MAVLink link as they arrived (or were sent), for logs and replay.

    Attributes:
        t_ns: time on the I/O source's clock, integer nanoseconds.
        data: the bytes (one or more frames, possibly partial).
        direction: "rx" or "tx".
    """

    t_ns: int
    data: bytes
    direction: str = "rx"


# ----------------------------------------------------------------------------------------
# Simulation only


@register("/sim/truth")
@dataclass(frozen=True)
class GroundTruth:
    """The simulator's true state (sim only), in the paper's frames and signs, SI units.

    Never part of the :class:`SensorFrame` an estimator reads: the sim publishes it on its
    own topic, and the ground-truth estimator is an explicit choice.

    Attributes:
        t_ns: simulation time, integer nanoseconds since the last reset.
        steer_rad, roll_rad, roll_rate_rad_s, yaw_rate_rad_s, front_wheel_rad_s: the
            paper's state x = [delta, phi, phidot, psidot, omega_f].
        rear_wheel_rad_s: omega_r (the second input, as realised by the servo).
        steer_rate_rad_s: deltadot.
        steer_setpoint_rad: the steering servo's setpoint (integral of the commanded rate).
        pitch_rad: frame pitch about the rear axle (paper sign; the paper takes it rigid).
        x_m, y_m: rear contact point in the paper's world frame (X forward at start, Y right).
        heading_rad: paper yaw psi (0 along world +X, positive turning right).
        rear_contact_vx_m_s, rear_contact_vy_m_s: the paper's (v_rx, v_ry), velocity of the
            frame-fixed point at the rear contact, body axes.
        rear_slip_angle_rad: the paper's delta_r, the angle about body z from body +x to
            the direction opposing the rear tyre's slip velocity (the direction of Coulomb
            friction; +-pi/2 is pure rolling).
        rear_normal_n, rear_friction_x_n, rear_friction_y_n: N_r, f_rx, f_ry (on the tyre).
        front_normal_n, front_friction_x_n, front_friction_y_n: N_f, f_fx, f_fy.
            All forces are those of the last physics step (computed at its start state).
        front_slip_m_s: speed of the front tyre's material at its contact point (the paper
            assumes 0; MuJoCo's soft contact lets it creep).
        mu_rear, mu_front: the floor's friction coefficient under each tyre (NaN off the floor).
    """

    t_ns: int
    steer_rad: float
    roll_rad: float
    roll_rate_rad_s: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float
    steer_rate_rad_s: float = NAN
    steer_setpoint_rad: float = NAN
    pitch_rad: float = NAN
    x_m: float = NAN
    y_m: float = NAN
    heading_rad: float = NAN
    rear_contact_vx_m_s: float = NAN
    rear_contact_vy_m_s: float = NAN
    rear_slip_angle_rad: float = NAN
    rear_normal_n: float = NAN
    rear_friction_x_n: float = NAN
    rear_friction_y_n: float = NAN
    front_normal_n: float = NAN
    front_friction_x_n: float = NAN
    front_friction_y_n: float = NAN
    front_slip_m_s: float = NAN
    mu_rear: float = NAN
    mu_front: float = NAN

    @property
    def state(self) -> np.ndarray:
        """The paper's state vector x = [delta, phi, phidot, psidot, omega_f]."""
        return state_vector(self)

    def estimate(self) -> StateEstimate:
        """The state part as a :class:`StateEstimate` (what a perfect estimator would report)."""
        return StateEstimate.from_x(
            self.t_ns,
            self.state,
            rear_wheel_rad_s=self.rear_wheel_rad_s,
            x_m=self.x_m,
            y_m=self.y_m,
            heading_rad=self.heading_rad,
        )


# ----------------------------------------------------------------------------------------
# The container a VehicleIO returns (not a topic: each message in it has its own)


@dataclass(frozen=True)
class SensorFrame:
    """Everything a VehicleIO received since its previous read, in arrival order.

    Attributes:
        t_ns: time of the read, integer nanoseconds (the I/O source's clock).
        messages: the sensor messages (each with its own ``t_ns``), oldest first. Never
            ground truth (:class:`GroundTruth` travels on its own topic).
    """

    t_ns: int
    messages: tuple = ()

    def of_type(self, cls: type) -> list:
        """The messages of type ``cls``, oldest first."""
        return [m for m in self.messages if isinstance(m, cls)]
