"""An emulated ODrive axis (firmware 0.5.6, CAN Simple) for the virtual bike.

One :class:`EmulatedOdrive` is one node (one axis). It speaks python-can ``can.Message``s
and nothing else, so the robot-side driver cannot tell it from the hardware; and it never
reads the wall clock: every call takes the caller's ``t_ns`` (the lock-step sim clock).

- ``receive(msg, t_ns)``: frames addressed to its node id (others are ignored, bad frames
  counted and otherwise without effect -- stricter than the firmware, which feeds its
  watchdog on any frame carrying its node id, garbled or not).
- ``poll(t_ns)``: what the node sends now: answers to RTR requests (Get_Encoder_Estimates,
  Get_Iq, Get_Bus_Voltage_Current), the heartbeat every ``heartbeat_rate_ms`` and the encoder
  estimates every ``encoder_rate_ms`` (0 disables a cyclic message, as in the firmware).
- ``torque_nm(position_turns, velocity_turns_s, t_ns)``: the physics hook, in **motor**
  units. The plant passes the rotor's position (turns) and velocity (turns/s); the node
  records them as its encoder estimate and returns the motor torque (Nm) of the
  firmware's cascade. A plant working in joint units converts with the gear ratio
  (motor turns = joint turns x gear ratio; joint torque = motor torque x gear ratio).

The cascade (firmware ``Controller::update``, ideal current loop):
``vel_des = pos_gain * (input_pos - pos) + vel_ff`` (position control) or ``input_vel``
(velocity control), clamped to +-vel_limit; ``torque = vel_gain * (vel_des - vel) +
integrator + torque_ff``, clamped to +-torque_constant * current_lim; the integrator grows
by ``vel_integrator_gain * dt * (vel_des - vel)`` and, while the torque is limited, decays
by 1 % per step instead (the firmware's anti-windup). Torque control passes torque_ff.

The axis state machine: IDLE at start; Set_Axis_State CLOSED_LOOP_CONTROL engages unless an
error is latched (then the request is refused and the axis stays IDLE); entering closed loop
holds the current position (input_pos = position, input_vel = torque_ff = 0), like the
firmware. In IDLE the torque is 0 and setpoints are ignored. The watchdog (timeout
``watchdog_timeout_s``, 0 disables it) is fed by every valid frame addressed to the axis and,
when it expires in closed loop, latches WATCHDOG_TIMER_EXPIRED and goes IDLE. Estop latches
ESTOP_REQUESTED and goes IDLE; Clear_Errors clears axis and motor errors (the axis stays
IDLE). Calibration requests complete at once (the emulated motor needs none).

Encoder estimates: the firmware's pos_estimate / vel_estimate come out of its encoder PLL
(8 kHz, bandwidth ``encoder_bandwidth_rad_s``) on a ``encoder_cpr`` counts/rev encoder. The
node reports the rotor's state plus a seeded draw of the PLL's quantisation noise, jointly
Gaussian with the covariance of :func:`sttw_stack.core.sensor_noise.encoder_noise_covariance`
(independent per message: the loop forgets in ~1 ms, messages are 10 ms apart); ``encoder_cpr
= 0`` reports the exact state. The cascade itself runs on the exact state (the emulated
firmware is an ideal servo; the noise is what the robot reads).

Faults set by the caller: ``silent = True`` (the node stops sending), ``inject_error(bits)``
(a motor error: MOTOR_FAILED, IDLE, Motor_Error_Flag in the heartbeat). Every fault and
state change is appended to ``events`` as ``(t_ns, text)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can
import numpy as np

from drivers.odrive import cansimple as odrive
from drivers.odrive.cansimple import AxisError, AxisState, BadFrame, Cmd, ControlMode, InputMode
from sim_bridge.errors import SimConfigError
from sttw_stack.core import sensor_noise

#: Requests the firmware completes by itself and returns to IDLE; the emulated motor and
#: encoder need no calibration, so they complete at once.
_INSTANT_STATES = frozenset(
    {
        AxisState.STARTUP_SEQUENCE,
        AxisState.FULL_CALIBRATION_SEQUENCE,
        AxisState.MOTOR_CALIBRATION,
        AxisState.ENCODER_INDEX_SEARCH,
        AxisState.ENCODER_OFFSET_CALIBRATION,
        AxisState.ENCODER_DIR_FIND,
    }
)
#: The input modes the node emulates (:meth:`EmulatedOdrive._update_setpoints`); others run as PASSTHROUGH.
_EMULATED_INPUT_MODES = frozenset({InputMode.PASSTHROUGH, InputMode.POS_FILTER, InputMode.VEL_RAMP})
#: The firmware's anti-windup: the velocity integrator's decay per update while torque-limited.
_INTEGRATOR_DECAY = 0.99


@dataclass(frozen=True)
class OdriveNodeConfig:
    """An emulated axis's firmware configuration, in the firmware's (motor) units.

    Defaults are firmware 0.5.6's where it has one (gains, vel_limit, cyclic rates,
    current_lim); the torque constant is 8.27 / 270 (a 270 KV motor).

    Attributes:
        heartbeat_rate_ms, encoder_rate_ms: cyclic periods (ms; 0 disables).
        watchdog_timeout_s: axis watchdog (s; 0 disables).
        pos_gain: (turns/s) per turn.  vel_gain: Nm per (turns/s).
        vel_integrator_gain: Nm per (turns/s) per s.  vel_limit: turns/s.
        torque_constant: Nm/A.  current_lim: A.  vbus_voltage: V (reported).
        control_mode, input_mode: at power-up (ODrive numbers).
        input_filter_bandwidth: POS_FILTER's bandwidth (1/s; firmware ``controller.config.
            input_filter_bandwidth``, default 2.0): a critically damped 2nd-order filter of the input.
        vel_ramp_rate: VEL_RAMP's rate limit of the velocity setpoint (turns/s^2; default 1.0).
        inertia: the feed-forward torque per setpoint acceleration of POS_FILTER / VEL_RAMP (Nm per
            turn/s^2; default 0).
        encoder_cpr: encoder counts per motor revolution (0, the default of a bare node: exact
            estimates, no noise; the virtual bike sets its ``[io] encoder_cpr``, 8192).
        encoder_bandwidth_rad_s: the encoder PLL's bandwidth (firmware ``encoder.config.bandwidth``).
    """

    heartbeat_rate_ms: int = 100
    encoder_rate_ms: int = 10
    watchdog_timeout_s: float = 0.5
    pos_gain: float = 20.0
    vel_gain: float = 1.0 / 6.0
    vel_integrator_gain: float = 1.0 / 3.0
    vel_limit: float = 2.0
    torque_constant: float = 8.27 / 270.0
    current_lim: float = 10.0
    vbus_voltage: float = 24.0
    control_mode: int = int(ControlMode.POSITION_CONTROL)
    input_mode: int = int(InputMode.PASSTHROUGH)
    input_filter_bandwidth: float = 2.0
    vel_ramp_rate: float = 1.0
    inertia: float = 0.0
    encoder_cpr: int = 0
    encoder_bandwidth_rad_s: float = sensor_noise.ENCODER_BANDWIDTH_RAD_S

    def __post_init__(self) -> None:
        if (
            isinstance(self.encoder_cpr, bool)
            or not isinstance(self.encoder_cpr, int)
            or self.encoder_cpr < 0
        ):
            raise SimConfigError(
                f"odrive node: encoder_cpr must be an integer >= 0 (0: exact), got {self.encoder_cpr!r}"
            )
        if not (math.isfinite(self.encoder_bandwidth_rad_s) and self.encoder_bandwidth_rad_s > 0):
            raise SimConfigError(
                f"odrive node: encoder_bandwidth_rad_s must be a finite number > 0, "
                f"got {self.encoder_bandwidth_rad_s!r}"
            )
        if self.encoder_cpr:
            try:
                sensor_noise.encoder_noise_covariance(self.encoder_cpr, self.encoder_bandwidth_rad_s)
            except ValueError as exc:
                raise SimConfigError(f"odrive node: {exc}") from None
        for name in ("heartbeat_rate_ms", "encoder_rate_ms"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise SimConfigError(
                    f"odrive node: {name} must be an integer >= 0 (ms; 0 disables), got {value!r}"
                )
        for name in (
            "watchdog_timeout_s",
            "pos_gain",
            "vel_gain",
            "vel_integrator_gain",
            "input_filter_bandwidth",
            "vel_ramp_rate",
            "inertia",
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise SimConfigError(f"odrive node: {name} must be a finite number >= 0, got {value!r}")
        for name in ("vel_limit", "torque_constant", "current_lim", "vbus_voltage"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise SimConfigError(f"odrive node: {name} must be a finite number > 0, got {value!r}")
        if self.control_mode not in tuple(ControlMode):
            raise SimConfigError(
                f"odrive node: control_mode must be 0..3 (ODrive ControlMode), got {self.control_mode!r}"
            )
        if self.input_mode not in tuple(InputMode):
            raise SimConfigError(
                f"odrive node: input_mode must be 0..8 (ODrive InputMode), got {self.input_mode!r}"
            )


@dataclass(frozen=True)
class NodeState:
    """Everything a frame can change in an :class:`EmulatedOdrive` (for tests and logs)."""

    axis_state: int
    axis_error: int
    motor_error: int
    control_mode: int
    input_mode: int
    input_pos: float
    input_vel: float
    input_torque: float
    vel_limit: float
    current_lim: float
    watchdog_fed_t_ns: int
    pending_answers: int


class EmulatedOdrive:
    """One emulated ODrive axis on CAN Simple (see the module docstring for the behaviour)."""

    def __init__(
        self, node_id: int, config: OdriveNodeConfig | None = None, t_ns: int = 0, seed: int = 0
    ) -> None:
        """``seed`` seeds the encoder noise (module docstring)."""
        if not isinstance(node_id, int) or not 0 <= node_id <= odrive.MAX_NODE_ID:
            raise SimConfigError(
                f"odrive node: node_id must be an integer 0..{odrive.MAX_NODE_ID}, got {node_id!r}"
            )
        self.node_id = node_id
        self.config = config or OdriveNodeConfig()
        cfg = self.config
        self.events: list[tuple[int, str]] = []
        self.frames = 0
        self.bad_frames = 0
        self.foreign_frames = 0
        self.last_bad: BadFrame | None = None
        self._t_ns = int(t_ns)
        self.axis_state = int(AxisState.IDLE)
        self.axis_error = 0
        self.motor_error = 0
        self.control_mode = cfg.control_mode
        self.input_mode = cfg.input_mode
        self.input_pos = self.input_vel = self.input_torque = 0.0
        self.vel_limit, self.current_lim = cfg.vel_limit, cfg.current_lim
        self.pos_estimate = self.vel_estimate = 0.0
        self.iq_setpoint = self.iq_measured = 0.0
        self.torque = 0.0
        self._integrator = 0.0
        # the firmware's pos_setpoint_ / vel_setpoint_ / torque_setpoint_ (what the input mode makes of
        # the inputs; PASSTHROUGH copies them)
        self.pos_setpoint = self.vel_setpoint = self.torque_setpoint = 0.0
        self._last_torque_t_ns: int | None = None
        self._watchdog_fed_t_ns = self._t_ns
        self._watchdog_timeout_ns = int(cfg.watchdog_timeout_s * 1e9)
        self._next_heartbeat_ns = self._t_ns
        self._next_encoder_ns = self._t_ns
        self._pending: list[Cmd] = []
        self._silent = False
        self._encoder_rng = np.random.default_rng(seed)
        # lower Cholesky factor of the [pos turns, vel turns/s] noise covariance (None: exact)
        self._encoder_noise = (
            None
            if not cfg.encoder_cpr
            else np.linalg.cholesky(
                sensor_noise.encoder_noise_covariance(cfg.encoder_cpr, cfg.encoder_bandwidth_rad_s)
                / (2.0 * math.pi) ** 2
            )
        )

    # -- caller-side fault hooks --------------------------------------------------------

    @property
    def silent(self) -> bool:
        """When True the node sends nothing (cyclic frames and answers); it still listens."""
        return self._silent

    @silent.setter
    def silent(self, value: bool) -> None:
        if bool(value) != self._silent:
            self._silent = bool(value)
            self._event("fault: silent (stops sending)" if value else "fault cleared: sending again")

    def inject_error(self, motor_error_bits: int, t_ns: int | None = None) -> None:
        """Latch a motor error (bits of the firmware's MotorError): MOTOR_FAILED, axis IDLE."""
        if t_ns is not None:
            self._advance(t_ns)
        self.motor_error |= int(motor_error_bits)
        self.axis_error |= AxisError.MOTOR_FAILED
        self._event(f"fault: motor error 0x{int(motor_error_bits):x} injected")
        self._go_idle("motor error")

    # -- the bus ------------------------------------------------------------------------

    def receive(self, msg: can.Message, t_ns: int, decoded: odrive.Decoded | BadFrame | None = None) -> None:
        """Handle one frame at ``t_ns``: frames for other nodes are ignored, bad ones counted.

        ``decoded``: ``odrive.decode(msg)`` when the caller has it already (a bus hands one
        frame to every node, and the decoding does not depend on the node).
        """
        self._advance(t_ns)
        self.frames += 1
        if decoded is None:
            decoded = odrive.decode(msg)
        if isinstance(decoded, BadFrame):
            self.bad_frames += 1
            self.last_bad = decoded
            return
        if decoded.node_id != self.node_id:
            self.foreign_frames += 1
            return
        self._watchdog_fed_t_ns = self._t_ns
        handler = self._HANDLERS.get(type(decoded))
        if handler is not None:  # data frames of axis->master messages: nothing to do (firmware too)
            handler(self, decoded)

    def poll(self, t_ns: int) -> list[can.Message]:
        """The frames the node sends at ``t_ns``: pending RTR answers, then the cyclic frames due."""
        self._advance(t_ns)
        if not self._pending and t_ns < self._next_heartbeat_ns and t_ns < self._next_encoder_ns:
            return []  # nothing due (the common case: called every physics step)
        pending, self._pending = self._pending, []
        if self._silent:
            return []
        out = [self._answer(cmd) for cmd in pending]
        if self._due("_next_heartbeat_ns", self.config.heartbeat_rate_ms):
            out.append(self._heartbeat())
        if self._due("_next_encoder_ns", self.config.encoder_rate_ms):
            out.append(self._answer(Cmd.GET_ENCODER_ESTIMATES))
        for frame in out:
            frame.timestamp = self._t_ns * 1e-9
        return out

    def torque_nm(self, position_turns: float, velocity_turns_s: float, t_ns: int) -> float:
        """The motor torque (Nm) at ``t_ns`` for the rotor at ``position_turns`` / ``velocity_turns_s``.

        Records them as the encoder estimate. 0 in IDLE (and the integrator resets).
        """
        self._advance(t_ns)
        self.pos_estimate, self.vel_estimate = float(position_turns), float(velocity_turns_s)
        dt = 0.0 if self._last_torque_t_ns is None else (self._t_ns - self._last_torque_t_ns) * 1e-9
        self._last_torque_t_ns = self._t_ns
        if (
            self.axis_state != AxisState.CLOSED_LOOP_CONTROL
            or self.control_mode == ControlMode.VOLTAGE_CONTROL
        ):
            self._integrator = 0.0
            return self._set_torque(0.0)
        cfg = self.config
        limit = cfg.torque_constant * self.current_lim
        if self.control_mode == ControlMode.TORQUE_CONTROL:
            return self._set_torque(min(max(self.input_torque, -limit), limit))
        self._update_setpoints(dt)
        vel_des = self.vel_setpoint
        if self.control_mode == ControlMode.POSITION_CONTROL:
            vel_des += cfg.pos_gain * (self.pos_setpoint - self.pos_estimate)
        vel_des = min(max(vel_des, -self.vel_limit), self.vel_limit)
        vel_err = vel_des - self.vel_estimate
        torque = cfg.vel_gain * vel_err + self._integrator + self.torque_setpoint
        if abs(torque) > limit:
            torque = math.copysign(limit, torque)
            self._integrator *= _INTEGRATOR_DECAY
        else:
            self._integrator += cfg.vel_integrator_gain * dt * vel_err
        return self._set_torque(torque)

    def _update_setpoints(self, dt: float) -> None:
        """The firmware's input modes (``Controller::update``, firmware 0.5.x): PASSTHROUGH copies the
        inputs; POS_FILTER runs input_pos / input_vel through a critically damped 2nd-order filter
        (ki = 2 bandwidth, kp = ki^2 / 4) and ignores input_torque (its torque feed-forward is the
        filter's acceleration x inertia); VEL_RAMP moves the velocity setpoint toward input_vel at
        most vel_ramp_rate x dt per update and ignores input_torque too. Their velocity setpoint is
        then clamped to +-vel_limit ("never command a setpoint beyond its limit"). Other modes run as
        PASSTHROUGH (an event says so when they are selected)."""
        cfg = self.config
        if self.input_mode == InputMode.POS_FILTER:
            ki = 2.0 * cfg.input_filter_bandwidth
            kp = 0.25 * ki * ki
            accel = kp * (self.input_pos - self.pos_setpoint) + ki * (self.input_vel - self.vel_setpoint)
            self.torque_setpoint = accel * cfg.inertia
            self.vel_setpoint += dt * accel
            self.pos_setpoint += dt * self.vel_setpoint
        elif self.input_mode == InputMode.VEL_RAMP:
            limit = abs(dt * cfg.vel_ramp_rate)
            step = min(max(self.input_vel - self.vel_setpoint, -limit), limit)
            self.vel_setpoint += step
            self.torque_setpoint = step / dt * cfg.inertia if dt > 0 else 0.0
        else:
            # (unclamped here: the cascade clamps vel_des, which bounds PASSTHROUGH alike)
            self.pos_setpoint, self.vel_setpoint, self.torque_setpoint = (
                self.input_pos,
                self.input_vel,
                self.input_torque,
            )
            return
        self.vel_setpoint = min(max(self.vel_setpoint, -self.vel_limit), self.vel_limit)

    def state(self) -> NodeState:
        """A snapshot of everything a frame can change."""
        return NodeState(
            self.axis_state,
            self.axis_error,
            self.motor_error,
            self.control_mode,
            self.input_mode,
            self.input_pos,
            self.input_vel,
            self.input_torque,
            self.vel_limit,
            self.current_lim,
            self._watchdog_fed_t_ns,
            len(self._pending),
        )

    @property
    def bus_current_a(self) -> float:
        """DC bus current from the power balance (mechanical power / bus voltage; ideal inverter)."""
        return self.torque * self.vel_estimate * 2.0 * math.pi / self.config.vbus_voltage

    # -- internals ----------------------------------------------------------------------

    def _event(self, text: str) -> None:
        self.events.append((self._t_ns, text))

    def _advance(self, t_ns: int) -> None:
        t_ns = int(t_ns)
        if t_ns < self._t_ns:
            raise ValueError(f"EmulatedOdrive: time cannot run backwards ({t_ns} < {self._t_ns})")
        self._t_ns = t_ns
        timeout_ns = self._watchdog_timeout_ns
        if (
            timeout_ns > 0
            and self.axis_state == AxisState.CLOSED_LOOP_CONTROL
            and t_ns - self._watchdog_fed_t_ns > timeout_ns
        ):
            # Stamp the expiry when it happened, not when it was noticed.
            self._t_ns = self._watchdog_fed_t_ns + timeout_ns
            self.axis_error |= AxisError.WATCHDOG_TIMER_EXPIRED
            self._event(f"watchdog expired: no frame for {self.config.watchdog_timeout_s} s")
            self._go_idle("watchdog")
            self._t_ns = t_ns

    def _due(self, attr: str, rate_ms: int) -> bool:
        if rate_ms <= 0 or self._t_ns < getattr(self, attr):
            return False
        period = rate_ms * 1_000_000
        nxt = getattr(self, attr) + period
        # A late poll sends one frame and resumes the grid; it never bursts to catch up.
        setattr(self, attr, nxt if nxt > self._t_ns else self._t_ns + period)
        return True

    def _set_torque(self, torque: float) -> float:
        self.torque = torque
        self.iq_setpoint = self.iq_measured = torque / self.config.torque_constant
        return torque

    def _go_idle(self, why: str) -> None:
        if self.axis_state != AxisState.IDLE:
            self._event(f"state {odrive.state_name(self.axis_state)} -> IDLE ({why})")
        self.axis_state = int(AxisState.IDLE)
        self._integrator = 0.0
        self._set_torque(0.0)

    def _heartbeat(self) -> can.Message:
        return odrive.encode_heartbeat(
            self.node_id,
            self.axis_error,
            self.axis_state,
            motor_error_flag=self.motor_error != 0,
            trajectory_done=True,
        )

    def _answer(self, cmd: Cmd) -> can.Message:
        if cmd == Cmd.GET_ENCODER_ESTIMATES:
            pos, vel = self.pos_estimate, self.vel_estimate
            if self._encoder_noise is not None:
                n = self._encoder_noise @ self._encoder_rng.standard_normal(2)
                pos, vel = pos + float(n[0]), vel + float(n[1])
            return odrive.encode_encoder_estimates(self.node_id, pos, vel)
        if cmd == Cmd.GET_IQ:
            return odrive.encode_iq(self.node_id, self.iq_setpoint, self.iq_measured)
        return odrive.encode_bus_voltage_current(self.node_id, self.config.vbus_voltage, self.bus_current_a)

    # handlers of master -> axis messages

    def _on_estop(self, _: odrive.Estop) -> None:
        self.axis_error |= AxisError.ESTOP_REQUESTED
        self._event("estop")
        self._go_idle("estop")

    def _on_clear_errors(self, _: odrive.ClearErrors) -> None:
        if self.axis_error or self.motor_error:
            self._event(
                f"errors cleared (axis {odrive.describe_axis_error(self.axis_error)}, motor "
                f"0x{self.motor_error:x})"
            )
        self.axis_error = self.motor_error = 0

    def _on_set_axis_state(self, msg: odrive.SetAxisState) -> None:
        requested = msg.requested_state
        if requested == AxisState.CLOSED_LOOP_CONTROL:
            if self.axis_error or self.motor_error:
                self._event(
                    f"closed loop refused: error latched ({odrive.describe_axis_error(self.axis_error)})"
                )
                return
            if self.axis_state != AxisState.CLOSED_LOOP_CONTROL:
                self._event("state IDLE -> CLOSED_LOOP_CONTROL")
                self.axis_state = int(AxisState.CLOSED_LOOP_CONTROL)
                # Entering closed loop holds where the rotor is (the firmware does the same).
                self.input_pos, self.input_vel, self.input_torque = self.pos_estimate, 0.0, 0.0
                self.pos_setpoint, self.vel_setpoint, self.torque_setpoint = self.pos_estimate, 0.0, 0.0
                self._integrator = 0.0
        elif requested == AxisState.IDLE:
            self._go_idle("requested")
        elif requested in _INSTANT_STATES:
            self._go_idle(f"{odrive.state_name(requested)} requested")
            self._event(f"{odrive.state_name(requested)} completed at once (emulated)")
        else:
            self.axis_error |= AxisError.INVALID_STATE
            self._event(f"invalid requested state {odrive.state_name(requested)}")
            self._go_idle("invalid state")

    def _on_set_controller_mode(self, msg: odrive.SetControllerMode) -> None:
        if msg.control_mode not in tuple(ControlMode) or msg.input_mode not in tuple(InputMode):
            self._event(f"controller mode refused: control {msg.control_mode}, input {msg.input_mode}")
            return
        if (msg.control_mode, msg.input_mode) != (self.control_mode, self.input_mode):
            self._event(
                (
                    f"controller mode {ControlMode(msg.control_mode).name}, input "
                    f"{InputMode(msg.input_mode).name}"
                )
                + ("" if msg.input_mode in _EMULATED_INPUT_MODES else " (emulated as PASSTHROUGH)")
            )
        self.control_mode, self.input_mode = msg.control_mode, msg.input_mode

    def _on_set_input_pos(self, msg: odrive.SetInputPos) -> None:
        if self.axis_state == AxisState.CLOSED_LOOP_CONTROL:
            self.input_pos, self.input_vel, self.input_torque = (
                msg.pos_turns,
                msg.vel_ff_turns_s,
                msg.torque_ff_nm,
            )

    def _on_set_input_vel(self, msg: odrive.SetInputVel) -> None:
        if self.axis_state == AxisState.CLOSED_LOOP_CONTROL:
            self.input_vel, self.input_torque = msg.vel_turns_s, msg.torque_ff_nm

    def _on_set_limits(self, msg: odrive.SetLimits) -> None:
        if msg.velocity_limit_turns_s > 0 and msg.current_limit_a > 0:
            self.vel_limit, self.current_lim = msg.velocity_limit_turns_s, msg.current_limit_a
        else:
            self._event(f"limits refused: vel {msg.velocity_limit_turns_s}, current {msg.current_limit_a}")

    def _on_request(self, msg: odrive.Request) -> None:
        self._pending.append(msg.cmd)

    _HANDLERS = {
        odrive.Estop: _on_estop,
        odrive.ClearErrors: _on_clear_errors,
        odrive.SetAxisState: _on_set_axis_state,
        odrive.SetControllerMode: _on_set_controller_mode,
        odrive.SetInputPos: _on_set_input_pos,
        odrive.SetInputVel: _on_set_input_vel,
        odrive.SetLimits: _on_set_limits,
        odrive.Request: _on_request,
    }
