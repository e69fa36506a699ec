"""The frame-speaking virtual bike: the MuJoCo plant behind emulated ODrives (CAN) and an
emulated flight controller (MAVLink), in one process, lock-step on the plant's clock.

The robot side (``drivers.odrive.axis.OdriveAxes`` on a python-can bus and
``drivers.mavlink.imu.MavlinkImuLink`` on a byte transport) cannot tell it from the
hardware: it sees only the frames the hardware sends (ODrive heartbeats, encoder
estimates and RTR answers; MAVLink HEARTBEAT, HIGHRES_IMU, ATTITUDE, COMMAND_ACK) and is
obeyed only through the frames the hardware obeys.

What it owns: a :class:`~sim_bridge.plant.mujoco_plant.Plant` with motor actuation (ctrl = joint torque),
three :class:`~sim_bridge.bike.odrive_node.EmulatedOdrive` nodes (steer: position control, rear:
velocity control, front: encoder only; the front wheel has no motor, so whatever torque its
node computes is discarded) and one :class:`~sim_bridge.bike.flight_controller.EmulatedFlightController`.

Servo equivalence (why the gains are what they are): the MPC was tuned on MuJoCo's servos
(:class:`~sttw_stack.core.actuators.ActuatorLimits`; for the paper's robot steer PD kp = 60 N m/rad,
kv = 1 N m s/rad, 10 N m; rear P kv = 10 N m s/rad, 8 N m; another robot's are derived from
its vehicle parameters by :func:`sttw_stack.core.actuators.derive_actuator_limits`, or set in the
run configuration's ``[actuators]`` table). Behind a gear G with direction s (motor turns =
joint turns x G x s, joint torque = motor torque x G x s), the ODrive cascade without
integrator gives the joint torque

    tau = G s vel_gain (pos_gain (p_in - p) + v_ff - v)         (motor units p, v)
        = vel_gain G^2 / (2 pi) (pos_gain (q_in - q) + qdot_ff - qdot)   (joint rad)

so ``vel_gain = 2 pi kv / G^2`` and ``pos_gain = kp / kv`` reproduce tau = kp (q_in - q) +
kv (qdot_ff - qdot): the servo's static stiffness kp and damping kv exactly, plus the
rate feed-forward the driver sends with Set_Input_Pos (MuJoCo's intvelocity servo has
none, so during a ramp the ODrive lags less, by kv rate / kp). The velocity integrator is
0: with it the steady state under load would differ from the servo plant the MPC was tuned
on (zero error instead of load / kp); set it to a real ODrive's value when the model learns
that. ``current_lim = tau_max / (G k_t)`` reproduces the torque limits and
``vel_limit = qdot_max G / (2 pi)`` the speed limits. :func:`odrive_gains` computes them.

Stepping (:meth:`VirtualBike.advance_to`): per physics step of 1 ms, from the state at t:
the step (integrated, or held), then at the new time t' every CAN frame waiting on the bus
is read (through the link impairments) and handed to every node (a CAN bus is a broadcast
medium), every node computes its motor torque from its joint's position and velocity at t'
(which it also records as its encoder estimate, so an estimate carries the rotor's state at
the time it is sent), the nodes are polled and their frames sent, the IMU is sampled into
the flight controller when a stream can be due and the flight controller exchanges bytes.
The torques act on the next step: a command read at t' acts from t' on.

Held until released: the bike starts placed in its configured drift (as
:mod:`sim_bridge.plant.sim_config` places the direct plant) and is held there, as if by hand,
until the steer and rear axes are both in CLOSED_LOOP_CONTROL and each has received a
setpoint (Set_Input_Pos / Set_Input_Vel) since it was armed. While held the dynamics are
not integrated (:meth:`~sim_bridge.plant.mujoco_plant.Plant.hold_physics`): time advances, the wheels'
angles advance at the held speeds, every sensor reports the held state and the motor
torques are not applied (the hand takes them). Release is an event; from then on the
physics runs free, whatever the axes do later.

Determinism: no wall clock, every random thing seeded from ``seed`` (the start
perturbation as the direct plant's, the IMU noise and the CAN faults on their own streams):
the same options and the same frames in give the same frames out, bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import queue
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import can.interfaces.virtual
import numpy as np

from drivers.hardware_io import DEFAULT_IMUS
from drivers.mavlink.imu import IMU_COUNTS, load_signing_key
from drivers.mavlink.position import GeodeticOrigin
from drivers.odrive import cansimple as odrive
from drivers.odrive.axis import (
    AxisConfig,
    OdriveConfigError,
    axes_from_tables,
    joint_to_motor,
    motor_to_joint,
)
from drivers.odrive.cansimple import AxisState, Cmd, ControlMode
from sim_bridge.bike.fault_schedule import RANDOM_FAULT_KINDS, RandomFault, RandomFaultSchedule
from sim_bridge.bike.faults import AXIS_NAMES, DRV_FAULT, BikeFaultError, BikeFaults, CanImpairment
from sim_bridge.bike.flight_controller import EmulatedFlightController
from sim_bridge.bike.imu_noise import NoiseTable
from sim_bridge.bike.odrive_node import EmulatedOdrive, OdriveNodeConfig
from sim_bridge.errors import SimConfigError
from sim_bridge.plant.floors import Floor
from sim_bridge.plant.mjcf import ActuatorLimits, SimOptions, derive_actuator_limits
from sim_bridge.plant.mujoco_plant import Plant
from sim_bridge.plant.position import SIM_GNSS_ORIGIN_DEG, PositionEmulator, PositionSourceSettings
from sim_bridge.plant.sim_config import (
    SimIoOptions,
    check_start,
    rest_point,
    start_equilibrium,
    start_point,
)
from sttw_stack.core import sensor_noise
from sttw_stack.core.config import ConfigError, RunFacts, table_from_mapping
from sttw_stack.core.msgs import GroundTruth
from sttw_stack.core.params import VehicleParams

__all__ = ["BikeIoOptions", "VirtualBike", "VirtualBikeOptions", "default_axes", "odrive_gains"]

TAU = 2.0 * math.pi
#: The emulated motors' torque constant (N m/A): a 270 KV motor, 8.27 / KV (the node's default).
TORQUE_CONSTANT_NM_A = 8.27 / 270.0
#: ``msg.channel`` of every frame the bike sends; a bus that loops a sender's own frames
#: back (python-can's udp_multicast does) keeps the channel, so the bike drops its own.
OWN_CHANNEL = "sttw-virtual-bike"
_SETPOINT_CMDS = frozenset({int(Cmd.SET_INPUT_POS), int(Cmd.SET_INPUT_VEL)})


class VirtualBikeConfigError(SimConfigError):
    """A refused virtual bike option; the message names the key."""


# ----------------------------------------------------------------------------------------
# Options


def default_axes() -> tuple[AxisConfig, ...]:
    """The robot's mechanics as the bike assumes by default (:data:`drivers.odrive.axis.DEFAULT_AXES`):
    steer node 0 (gear 10, +1, position), rear node 1 (gear 5, -1, velocity), front node 2 (gear 1, -1,
    encoder)."""
    return tuple(axes_from_tables(None, AXIS_NAMES))


@dataclass(frozen=True)
class BikeIoOptions:
    """The bike's own scalar ``[io]`` keys.

    Attributes:
        imu_rate_hz, attitude_rate_hz: the flight controller's default HIGHRES_IMU and
            ATTITUDE rates (Hz; SET_MESSAGE_INTERVAL may change them).
        heartbeat_rate_ms, encoder_rate_ms: every node's cyclic heartbeat and encoder
            estimate periods (ms; 0 disables).
        watchdog_timeout_s: every node's axis watchdog (s; 0 disables).
        encoder_cpr: every node's encoder counts per motor revolution (0: exact estimates,
            no noise); encoder_bandwidth_rad_s: their PLL's bandwidth (rad/s). The noise
            they give: :mod:`sttw_stack.core.sensor_noise` (the EKF's defaults read the same).
        bus_voltage_v: the DC bus voltage every node reports (Get_Bus_Voltage_Current, V): a
            low battery for the pre-arm check.
        input_filter_bandwidth: every node's POS_FILTER bandwidth (1/s; firmware default 2.0), used
            by an axis armed with ``[io.axes.NAME] input_mode = 3``.
        vel_ramp_rate: every node's VEL_RAMP rate (motor turns/s^2; firmware default 1.0), used by an
            axis armed with ``input_mode = 2``.
        imus: the flight controller's IMUs (1, 2 or 3), each with its own noise, biases and
            faults, each its own HIGHRES_IMU stream (``id`` = its index; ATTITUDE is IMU 0's lane,
            :class:`~sim_bridge.bike.flight_controller.EmulatedFlightController`).
    """

    imu_rate_hz: float = 500.0
    attitude_rate_hz: float = 100.0
    heartbeat_rate_ms: int = 100
    encoder_rate_ms: int = 10
    watchdog_timeout_s: float = 0.5
    encoder_cpr: int = sensor_noise.ENCODER_CPR
    encoder_bandwidth_rad_s: float = sensor_noise.ENCODER_BANDWIDTH_RAD_S
    bus_voltage_v: float = 24.0
    input_filter_bandwidth: float = 2.0
    vel_ramp_rate: float = 1.0
    imus: int = DEFAULT_IMUS

    def __post_init__(self) -> None:
        for key in ("input_filter_bandwidth", "vel_ramp_rate"):
            value = getattr(self, key)
            if isinstance(value, bool) or not (
                isinstance(value, (int, float)) and math.isfinite(value) and value > 0
            ):
                raise VirtualBikeConfigError(f"{key}: expected a finite number > 0, got {value!r}")
        if isinstance(self.imus, bool) or self.imus not in IMU_COUNTS:
            raise VirtualBikeConfigError(
                f"imus: expected 1, 2 or 3 (IMUs on the flight controller), got {self.imus!r}"
            )
        if not (math.isfinite(self.bus_voltage_v) and self.bus_voltage_v > 0):
            raise VirtualBikeConfigError(f"bus_voltage_v: expected a voltage > 0, got {self.bus_voltage_v!r}")
        for key in ("imu_rate_hz", "attitude_rate_hz", "watchdog_timeout_s", "encoder_bandwidth_rad_s"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise VirtualBikeConfigError(f"{key}: expected a finite number >= 0, got {value!r}")
        for key in ("heartbeat_rate_ms", "encoder_rate_ms"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise VirtualBikeConfigError(
                    f"{key}: expected an integer >= 0 (ms; 0 disables), got {value!r}"
                )
        if (
            isinstance(self.encoder_cpr, bool)
            or not isinstance(self.encoder_cpr, int)
            or self.encoder_cpr < 0
        ):
            raise VirtualBikeConfigError(
                f"encoder_cpr: expected an integer >= 0 (counts/rev; 0: exact), got {self.encoder_cpr!r}"
            )
        if self.encoder_cpr and not self.encoder_bandwidth_rad_s > 0:
            raise VirtualBikeConfigError(
                f"encoder_bandwidth_rad_s: expected a number > 0, got {self.encoder_bandwidth_rad_s!r}"
            )


@dataclass(frozen=True)
class VirtualBikeOptions:
    """Everything a :class:`VirtualBike` is built from (SI units, radians, paper signs).

    Attributes:
        params: the vehicle (builds the MJCF).
        floor: the friction floor (None: uniform at ``params.friction_coefficient``).
        seed: seeds the plant's generator, the IMU noise and the CAN faults.
        start_state: x = [delta, phi, phidot, psidot, omega_f] the bike is held in.
        start_input: u = [deltadot, omega_r] (omega_r: the rear wheel's held speed).
        axes: the steer, rear and front :class:`~drivers.odrive.axis.AxisConfig` (names
            "steer", "rear", "front"); the bike uses their node_id, gear_ratio and direction.
        limits: the actuator limits and the servo gains the ODrive gains reproduce (None:
            derived from ``params``, :func:`sttw_stack.core.actuators.derive_actuator_limits`).
        imu_noise: the flight controller's IMU error table.
        io: rates and the watchdog (:class:`BikeIoOptions`).
        faults: what to inject when (:class:`~sim_bridge.bike.faults.BikeFaults`).
        torque_constant_nm_a: the emulated motors' torque constant.
        stand: on a bring-up stand (:meth:`~sim_bridge.plant.mujoco_plant.Plant.mount_on_stand`): frame
            fixed upright, wheels off the floor and free; never held, start state unused.
        signing_key: the flight controller signs its MAVLink 2 frames with this 32-byte key
            (and refuses unsigned commands); None: unsigned.
        position: the emulated position source the flight controller's link carries (motion
            capture's ATT_POS_MOCAP or GNSS's GPS_RAW_INT, :mod:`sim_bridge.plant.position`), or None.
        mocap_message: the message motion capture goes out on ("att_pos_mocap",
            "vision_position_estimate" or "odometry", :mod:`drivers.mavlink.position`).
        launch_assist_m_s: once released, the launch / landing assist
            (:class:`~sim_bridge.plant.assist.LaunchAssist`) holds the frame upright below this forward
            speed (m/s), as on the direct plant; None: no assist. With an upright start at rest
            (``start_state`` zero but for the roll) the bike is then a robot on its launch stand:
            held still until armed, held upright by the assist until it rides faster.
    """

    params: VehicleParams = field(default_factory=VehicleParams)
    floor: Floor | None = None
    seed: int = 0
    start_state: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    start_input: tuple[float, ...] = (0.0, 0.0)
    axes: tuple[AxisConfig, ...] = field(default_factory=default_axes)
    limits: ActuatorLimits | None = None
    imu_noise: NoiseTable = field(default_factory=NoiseTable)
    io: BikeIoOptions = field(default_factory=BikeIoOptions)
    faults: BikeFaults = field(default_factory=BikeFaults)
    torque_constant_nm_a: float = TORQUE_CONSTANT_NM_A
    position: PositionSourceSettings | None = None
    mocap_message: str = "att_pos_mocap"
    stand: bool = False
    signing_key: bytes | None = None
    launch_assist_m_s: float | None = None

    def __post_init__(self) -> None:
        if self.launch_assist_m_s is not None and not (
            math.isfinite(self.launch_assist_m_s) and self.launch_assist_m_s > 0
        ):
            raise VirtualBikeConfigError(
                f"launch_assist_m_s: expected a speed > 0 (m/s) or None, got {self.launch_assist_m_s!r}"
            )
        if self.limits is None:
            object.__setattr__(self, "limits", derive_actuator_limits(self.params))
        names = tuple(a.name for a in self.axes)
        if sorted(names) != sorted(AXIS_NAMES) or len(names) != len(AXIS_NAMES):
            raise VirtualBikeConfigError(
                f"axes: expected exactly the axes {', '.join(AXIS_NAMES)}, got {', '.join(names)}"
            )
        ids = [a.node_id for a in self.axes]
        if len(set(ids)) != len(ids):
            raise VirtualBikeConfigError(f"axes: node ids must differ, got {ids}")
        if (
            len(self.start_state) != 5
            or len(self.start_input) != 2
            or not all(math.isfinite(v) for v in (*self.start_state, *self.start_input))
        ):
            raise VirtualBikeConfigError(
                "start_state/start_input: expected 5 and 2 finite values (x and u of the paper)"
            )
        if not (math.isfinite(self.torque_constant_nm_a) and self.torque_constant_nm_a > 0):
            raise VirtualBikeConfigError(
                f"torque_constant_nm_a: expected a number > 0, got {self.torque_constant_nm_a!r}"
            )
        if self.faults.imu_index >= self.io.imus:
            raise VirtualBikeConfigError(
                f"[io.faults] imu_index: expected 0..{self.io.imus - 1} ([io] imus = {self.io.imus}), "
                f"got {self.faults.imu_index!r}"
            )
        source = "none" if self.position is None else self.position.source
        for key in ("position_silent_at_s", "position_stuck_at_s", "gnss_fix_type_at_s"):
            wanted = "gnss" if key.startswith("gnss") else None
            if getattr(self.faults, key) is not None and (source == "none" or wanted not in (None, source)):
                needs = f'[io] position = "{wanted}"' if wanted else "a position source ([io] position)"
                raise VirtualBikeConfigError(f"[io.faults] {key}: needs {needs}, got {source!r}")
        if "imu-stuck" in self.faults.random_kinds and self.io.imus < 2:
            raise VirtualBikeConfigError(
                "[io.faults] random_kinds: imu-stuck needs [io] imus = 2 or more (one IMU stuck is fatal)"
            )

    def axis(self, name: str) -> AxisConfig:
        """The axis called ``name``."""
        return next(a for a in self.axes if a.name == name)


def odrive_gains(
    kp_nm_rad: float,
    kv_nms_rad: float,
    gear_ratio: float,
    torque_max_nm: float,
    speed_max_rad_s: float,
    torque_constant_nm_a: float = TORQUE_CONSTANT_NM_A,
) -> dict[str, float]:
    """ODrive gains and limits (motor units) that behave like a joint PD servo behind a gear.

    Joint servo: tau = kp (q_in - q) + kv (qdot_in - qdot), |tau| <= torque_max_nm,
    |qdot_in| <= speed_max_rad_s (SI, radians). Returns ``pos_gain`` (1/s) = kp / kv,
    ``vel_gain`` (N m per motor turn/s) = 2 pi kv / G^2, ``vel_integrator_gain`` = 0,
    ``current_lim`` (A) = torque_max / (G k_t), ``vel_limit`` (turns/s) = speed_max G / (2 pi).
    See the module docstring for the derivation. ``kp_nm_rad`` may be 0 (a velocity servo:
    pos_gain 0, unused in velocity control).
    """
    return {
        "pos_gain": kp_nm_rad / kv_nms_rad,
        "vel_gain": TAU * kv_nms_rad / gear_ratio**2,
        "vel_integrator_gain": 0.0,
        "current_lim": torque_max_nm / (gear_ratio * torque_constant_nm_a),
        "vel_limit": speed_max_rad_s * gear_ratio / TAU,
    }


# ----------------------------------------------------------------------------------------
# The bike


class _Transport:
    """Adapts ``send``-or-``write`` transports to the flight controller's ``exchange``."""

    def __init__(self, transport: Any) -> None:
        self.datagram = bool(getattr(transport, "datagram", True))
        self.write = getattr(transport, "write", None) or transport.send
        self.recv = transport.recv


class VirtualBike:
    """The plant behind emulated ODrives and a flight controller (see the module docstring).

    Args:
        options: what to build (validated dataclass).
        bus: the CAN bus the nodes talk on (a python-can ``BusABC``: a ``virtual`` channel
            in one process, ``udp_multicast`` between processes). The bike never shuts it down.
        transport: the flight controller's byte transport (``send`` or ``write``, and
            ``recv() -> bytes``, ``b""`` when nothing waits; e.g. one end of
            ``ByteLink.pair()``).

    Attributes:
        plant: the MuJoCo plant (motor actuation).
        nodes: axis name -> its :class:`~sim_bridge.bike.odrive_node.EmulatedOdrive`.
        fc: the :class:`~sim_bridge.bike.flight_controller.EmulatedFlightController`.
        released: the bike is no longer held.
        frames_sent, frames_received: CAN frames put on / read from the bus (after loss and
            delay for sending; before them for receiving).
    """

    def __init__(self, options: VirtualBikeOptions, bus: can.BusABC, transport: Any) -> None:
        self.options = options
        self.bus = bus
        #: python-can's ``virtual`` bus keeps its received frames in ``bus.queue`` (a queue.Queue):
        #: where it does, an empty queue is seen without a ``recv`` call (~3 us each, every physics step)
        pending = getattr(bus, "queue", None) if isinstance(bus, can.interfaces.virtual.VirtualBus) else None
        self._bus_queue: queue.Queue | None = pending if isinstance(pending, queue.Queue) else None
        self._transport = _Transport(transport)
        lim = options.limits
        self.plant = Plant(
            options.params,
            options.floor,
            seed=options.seed,
            timestep_s=0.001,
            control_period_s=0.001,
            limits=lim,
            options=SimOptions(actuation="motor"),
        )
        if options.stand:  # a bring-up stand: frame fixed upright, wheels in the air (start state unused)
            self.plant.mount_on_stand()
        else:
            self.plant.set_state(
                np.array(options.start_state, dtype=float), np.array(options.start_input, dtype=float)
            )
            # Kept across the hold: the assist only acts in integrated steps (after the release).
            self.plant.set_launch_assist(options.launch_assist_m_s)
        self._dt_ns = self.plant.timestep_ns
        t0 = self.plant.t_ns
        # Own random streams: the plant's rng (seed) gives the start perturbation exactly as
        # for the direct plant, so noise and faults must not share it.
        seq = np.random.SeedSequence(options.seed)
        # (spawn(3)'s first two children are spawn(2)'s: adding the encoders kept the old streams)
        fc_seed, can_seed, encoder_seed = (int(s.generate_state(1)[0]) for s in seq.spawn(3))
        io = options.io
        self.axes: dict[str, AxisConfig] = {a.name: a for a in options.axes}
        self.nodes: dict[str, EmulatedOdrive] = {}
        servo = {
            "steer": (
                lim.steer_kp_nm_rad,
                lim.steer_kv_nms_rad,
                lim.steer_torque_max_nm,
                lim.steer_rate_max_rad_s,
            ),
            "rear": (0.0, lim.rear_kv_nms_rad, lim.rear_torque_max_nm, lim.rear_wheel_max_rad_s),
            # The front wheel has no motor: its node only reports; gains as the rear's, never used.
            "front": (0.0, lim.rear_kv_nms_rad, lim.rear_torque_max_nm, lim.rear_wheel_max_rad_s),
        }
        for name in AXIS_NAMES:
            axis = self.axes[name]
            kp, kv, torque_max, speed_max = servo[name]
            gains = odrive_gains(kp, kv, axis.gear_ratio, torque_max, speed_max, options.torque_constant_nm_a)
            mode = axis.odrive_control_mode or ControlMode.POSITION_CONTROL
            config = OdriveNodeConfig(
                heartbeat_rate_ms=io.heartbeat_rate_ms,
                encoder_rate_ms=io.encoder_rate_ms,
                watchdog_timeout_s=io.watchdog_timeout_s,
                torque_constant=options.torque_constant_nm_a,
                control_mode=int(mode),
                encoder_cpr=io.encoder_cpr,
                encoder_bandwidth_rad_s=io.encoder_bandwidth_rad_s,
                vbus_voltage=io.bus_voltage_v,
                input_filter_bandwidth=io.input_filter_bandwidth,
                vel_ramp_rate=io.vel_ramp_rate,
                **gains,
            )
            self.nodes[name] = EmulatedOdrive(axis.node_id, config, t0, seed=encoder_seed + axis.node_id)
        self._by_node_id = {self.axes[n].node_id: n for n in AXIS_NAMES}
        index = self.plant.index
        #: (axis name, node, axis config, qpos address, qvel address) of each node's joint
        self._joints = tuple(
            (name, self.nodes[name], self.axes[name], index.qadr[joint], index.vadr[joint])
            for name, joint in (("steer", "steer"), ("rear", "rear_spin"), ("front", "front_spin"))
        )
        self.fc = EmulatedFlightController(
            noise=options.imu_noise,
            seed=fc_seed,
            imu_rate_hz=io.imu_rate_hz,
            attitude_rate_hz=io.attitude_rate_hz,
            boot_time_ns=t0,
            signing_key=options.signing_key,
            imus=io.imus,
        )
        if options.position is not None:  # its own generator: the other streams stay as they were
            emulator = PositionEmulator(options.position, np.random.default_rng([options.seed, 7]))
            self.fc.set_position_source(emulator, GeodeticOrigin(*SIM_GNSS_ORIGIN_DEG), options.mocap_message)
        can_rng = np.random.default_rng(can_seed)
        self._rx = CanImpairment(can_rng)
        self._tx = CanImpairment(can_rng)
        self.frames_sent = 0
        self.frames_received = 0
        self.released = False
        self._setpoint_seen = {name: False for name in AXIS_NAMES}
        #: setpoint frames (Set_Input_Pos / Set_Input_Vel) delivered per axis, for lock-step pacing
        self.setpoints_received = {name: 0 for name in AXIS_NAMES}
        self._torques = {name: 0.0 for name in AXIS_NAMES}
        self._events: list[tuple[int, str, str]] = []
        self._started = False
        self._next_sample_ns = t0
        self._schedule = self._fault_schedule(options.faults)
        self._random_faults = self._random_fault_schedule(options.faults, options.seed, io.imus)
        self._random_pending = self._random_faults.next_fault() if self._random_faults else None
        self._random_active: RandomFault | None = None
        if options.stand:
            self.released = True  # the stand holds the frame; steer and wheels answer their motors at once
            self._event("on the stand: frame fixed upright, wheels off the floor and free")
        else:
            self._event(
                f"held in the start state (steer {options.start_state[0]:.4f} rad, "
                f"roll {options.start_state[1]:.4f} rad, omega_r {options.start_input[1]:.3f} rad/s)"
                + (
                    f"; launch assist below {options.launch_assist_m_s:g} m/s once released"
                    if options.launch_assist_m_s is not None
                    else ""
                )
            )

    @classmethod
    def from_config(
        cls,
        io_options: Mapping[str, Any],
        facts: RunFacts,
        bus: can.BusABC,
        transport: Any,
        ignore_io_keys: Sequence[str] = (),
        stand: bool = False,
    ) -> VirtualBike:
        """The bike of :meth:`options_from_config` on ``bus`` and ``transport``."""
        return cls(cls.options_from_config(io_options, facts, ignore_io_keys, stand), bus, transport)

    @staticmethod
    def options_from_config(
        io_options: Mapping[str, Any],
        facts: RunFacts,
        ignore_io_keys: Sequence[str] = (),
        stand: bool = False,
    ) -> VirtualBikeOptions:
        """The options of the bike ``[io]`` (``io_options``) and the run's facts describe (no bus, no
        plant: a check of the keys).

        Reads the facts (the vehicle and its actuators, the seed, the first target: held near its
        NDESA equilibrium, perturbed exactly as :mod:`sim_bridge.plant.sim_config` places the
        direct plant, or at rest for a controller that starts there) and ``[io]``: the floor keys of
        :class:`~sim_bridge.plant.sim_config.SimIoOptions`, the keys of :class:`BikeIoOptions`,
        ``[io.axes.steer|rear|front]`` (read with ``AxisConfig.from_dict`` over the
        defaults of :func:`default_axes`; the bike uses node_id, gear_ratio, direction),
        ``[io.imu]`` (a :class:`~sim_bridge.bike.imu_noise.NoiseTable`) and ``[io.faults]``.
        ``ignore_io_keys``: ``[io]`` keys that belong to the robot side (e.g. HardwareIO's
        own); any other unknown key is refused.

        Raises:
            ConfigError: a one-line error naming the table and key.
        """
        io = io_options
        nested = ("axes", "imu", "faults")
        sim_keys = tuple(f.name for f in dataclasses.fields(SimIoOptions))
        bike_keys = tuple(f.name for f in dataclasses.fields(BikeIoOptions))
        # The signing key file is shared with the robot side ([io] mavlink_signing_key of HardwareIO).
        # ... and [io] imus: both ends read it (how many IMUs the bike emulates, how many the robot
        # side expects), so it is the bike's own key even where the robot side's keys are ignored.
        # ... and the position source's keys both ends have ([io] position, position_latency_s,
        # mocap_message: the bike emulates the source, the robot side decodes it).
        ignore = tuple(
            k for k in (*ignore_io_keys, "mavlink_signing_key") if k not in bike_keys and k not in sim_keys
        )
        key_path = io.get("mavlink_signing_key", "")
        signing_key = load_signing_key(key_path) if key_path else None
        sim = table_from_mapping(SimIoOptions, io, "io", ignore=(*bike_keys, *nested, *ignore))
        bike_io = table_from_mapping(BikeIoOptions, io, "io", ignore=(*sim_keys, *nested, *ignore))
        check_start(sim.start, facts)  # as for the direct plant
        if "watchdog_timeout_s" not in io:
            # The drives' watchdog is a [safety] key (what the robot's ODrives are configured to).
            bike_io = dataclasses.replace(bike_io, watchdog_timeout_s=facts.odrive_watchdog_timeout_s)
        faults = table_from_mapping(BikeFaults, _table(io, "faults"), "io.faults")
        try:
            noise = NoiseTable.from_mapping(_table(io, "imu"))
        except SimConfigError as exc:
            raise ConfigError(f"[io.imu] {exc}") from None
        limits = facts.limits
        axes = _axes_from_tables(_table(io, "axes"), limits)
        seed = facts.seed
        rng = np.random.default_rng(seed)
        if sim.start == "rest":
            start_equilibrium(facts)  # the same refusal of a target without a drift as the direct plant's
            x, u = rest_point(sim.perturb, rng)
            # Held still on the launch stand: the seeded lean stays, the roll-rate draw does not
            # (a held robot does not move; the direct plant's assist damps it within ~0.1 s).
            x[2] = 0.0
        else:
            x, u = start_point(start_equilibrium(facts), sim.perturb, rng)
        options = VirtualBikeOptions(
            params=facts.vehicle,
            floor=sim.build_floor(facts.vehicle.friction_coefficient, seed),
            seed=seed,
            start_state=tuple(float(v) for v in x),
            start_input=tuple(float(v) for v in u),
            axes=axes,
            limits=limits,
            imu_noise=noise,
            io=bike_io,
            faults=faults,
            stand=stand,
            signing_key=signing_key,
            launch_assist_m_s=sim.launch_assist_m_s,
            position=sim.position_settings(),
            mocap_message=sim.mocap_message,
        )
        return options

    # -- reading ----------------------------------------------------------------------------

    @property
    def start_pose(self) -> str:
        """The pose the bike is held in before it is armed, as ``[safety] prearm_pose`` names it:
        "stand" on a bring-up stand, "upright" when both wheels are held at rest (the full run's
        start at rest; the pose check then also catches a tilted start), otherwise "drift"."""
        if self.options.stand:
            return "stand"
        at_rest = self.options.start_state[4] == 0.0 and self.options.start_input[1] == 0.0
        return "upright" if at_rest else "drift"

    @property
    def t_ns(self) -> int:
        """The bike's time (the plant's clock, integer ns)."""
        return self.plant.t_ns

    def truth(self) -> GroundTruth:
        """The plant's ground truth (for the side channel), with ``steer_setpoint_rad`` the
        steer node's position setpoint in joint radians (NaN unless it is in closed loop)."""
        node = self.nodes["steer"]
        setpoint = (
            motor_to_joint(self.axes["steer"], node.input_pos)
            if node.axis_state == AxisState.CLOSED_LOOP_CONTROL
            else math.nan
        )
        return dataclasses.replace(self.plant.truth(), steer_setpoint_rad=setpoint)

    @property
    def events(self) -> list[tuple[int, str, str]]:
        """Every event so far, ``(t_ns, source, text)`` in time order: source "bike", "odrive/<axis>" or
        "fc"."""
        merged = list(self._events)
        for name, node in self.nodes.items():
            merged.extend((t, f"odrive/{name}", text) for t, text in node.events)
        merged.extend((t, "fc", text) for t, text in self.fc.events)
        return sorted(merged, key=lambda e: e[0])

    @property
    def bad_frames(self) -> int:
        """Received CAN frames the codec refused (every node sees every frame and the codec's
        verdict does not depend on the node, so any node's count is the bus's)."""
        return self.nodes["steer"].bad_frames

    @property
    def frames_dropped(self) -> int:
        """CAN frames lost by the frame-loss fault (both directions)."""
        return self._rx.dropped + self._tx.dropped

    @property
    def frames_corrupted(self) -> int:
        """CAN frames with a byte flipped by the corruption fault (both directions)."""
        return self._rx.corrupted + self._tx.corrupted

    # -- faults -----------------------------------------------------------------------------

    def set_frame_loss(self, percent: float) -> None:
        """Drop ``percent`` % of CAN frames from now on, both directions (seeded)."""
        _fault_value(BikeFaults, frame_loss_percent=percent)
        self._rx.loss = self._tx.loss = float(percent)
        self._event(f"fault: CAN frame loss {percent:g} %")

    def set_frame_delay(self, delay_ms: float) -> None:
        """Deliver CAN frames ``delay_ms`` late from now on, both directions (1 ms resolution)."""
        _fault_value(BikeFaults, frame_delay_ms=delay_ms)
        self._rx.delay_ns = self._tx.delay_ns = int(round(delay_ms * 1e6))
        self._event(f"fault: CAN frame delay {delay_ms:g} ms")

    def set_frame_corruption(self, percent: float, direction: str = "both") -> None:
        """Flip one random payload byte of ``percent`` % of CAN frames from now on (seeded), in
        ``direction`` ("both", "to_drives": the frames the nodes receive, "from_drives": the frames
        they send)."""
        _fault_value(BikeFaults, corrupt_percent=percent, corrupt_direction=direction)
        self._rx.corrupt = float(percent) if direction in ("both", "to_drives") else 0.0
        self._tx.corrupt = float(percent) if direction in ("both", "from_drives") else 0.0
        where = "" if direction == "both" else f" ({direction.replace('_', ' ')} only)"
        self._event(f"fault: CAN payload corruption {percent:g} %{where}")

    def silence_node(self, axis: str, silent: bool = True) -> None:
        """The node of ``axis`` stops (or resumes) sending; it still listens."""
        _fault_value(BikeFaults, silent_node=axis or "?")
        self.nodes[axis].silent = silent
        self._event(f"fault: node {axis} {'silent' if silent else 'sending again'}")

    def inject_motor_error(self, axis: str, bits: int = DRV_FAULT) -> None:
        """Latch motor error ``bits`` on ``axis``: MOTOR_FAILED, the axis goes IDLE."""
        _fault_value(BikeFaults, motor_error_node=axis or "?", motor_error_bits=bits)
        self.nodes[axis].inject_error(bits, self.plant.t_ns)
        self._event(f"fault: motor error 0x{bits:x} on {axis}")

    def _imu_name(self, imu_index: int) -> str:
        _fault_value(BikeFaults, imu_index=imu_index)
        return "IMU" if self.fc.imus == 1 else f"IMU {imu_index}"

    def imu_dropout(self, duration_s: float, imu_index: int = 0) -> None:
        """No HIGHRES_IMU of IMU ``imu_index`` (IMU 0: nor ATTITUDE) for ``duration_s`` from now
        (HEARTBEATs go on)."""
        _fault_value(BikeFaults, imu_dropout_at_s=0.0, imu_dropout_s=duration_s)
        name = self._imu_name(imu_index)
        self.fc.set_dropout(self.plant.t_ns + int(round(duration_s * 1e9)), imu_index)
        self._event(f"fault: {name} dropout for {duration_s:g} s")

    def imu_stuck(self, stuck: bool = True, imu_index: int = 0) -> None:
        """IMU ``imu_index``'s HIGHRES_IMU (IMU 0: and ATTITUDE) repeat their last values (times
        advance) while ``stuck``."""
        name = self._imu_name(imu_index)
        self.fc.set_stuck(stuck, imu_index)
        self._event(f"fault: {name} stuck" if stuck else f"fault cleared: {name} no longer stuck")

    def imu_nan(self, duration_s: float, imu_index: int = 0) -> None:
        """IMU ``imu_index``'s HIGHRES_IMU carries NaN gyro rates for ``duration_s`` from now (the
        frames stay valid MAVLink)."""
        _fault_value(BikeFaults, imu_nan_at_s=0.0, imu_nan_s=duration_s)
        name = self._imu_name(imu_index)
        self.fc.set_nan(self.plant.t_ns + int(round(duration_s * 1e9)), imu_index)
        self._event(f"fault: {name} sends NaN gyro rates for {duration_s:g} s")

    def gyro_bias_step(self, delta_rad_s: Sequence[float], imu_index: int = 0) -> None:
        """IMU ``imu_index``'s gyro bias jumps by ``delta_rad_s`` (3 values, rad/s, FRD) from now on."""
        _fault_value(BikeFaults, gyro_bias_step_rad_s=tuple(delta_rad_s))
        name = self._imu_name(imu_index)
        self.fc.gyro_bias_step(delta_rad_s, imu_index)
        self._event(f"fault: {name} gyro bias step {list(delta_rad_s)} rad/s")

    def _fault_schedule(self, f: BikeFaults) -> list[tuple[int, Any]]:
        """(t_ns, action) of the configured faults, in time order (stable for equal times)."""

        def at(seconds: float) -> int:
            return int(round(seconds * 1e9))

        plan: list[tuple[int, Any]] = []
        if f.frame_loss_percent:
            plan.append((0, lambda: self.set_frame_loss(f.frame_loss_percent)))
        if f.frame_delay_ms:
            plan.append((0, lambda: self.set_frame_delay(f.frame_delay_ms)))
        if f.corrupt_percent:
            plan.append((0, lambda: self.set_frame_corruption(f.corrupt_percent, f.corrupt_direction)))
        if f.silent_node:
            plan.append((at(f.silent_at_s), lambda: self.silence_node(f.silent_node)))
        if f.motor_error_node:
            plan.append(
                (
                    at(f.motor_error_at_s),
                    lambda: self.inject_motor_error(f.motor_error_node, f.motor_error_bits),
                )
            )
        n = f.imu_index
        if f.imu_dropout_at_s is not None:
            plan.append((at(f.imu_dropout_at_s), lambda: self.imu_dropout(f.imu_dropout_s, n)))
        if f.imu_stuck_at_s is not None:
            plan.append((at(f.imu_stuck_at_s), lambda: self.imu_stuck(True, n)))
        if f.imu_nan_at_s is not None:
            plan.append((at(f.imu_nan_at_s), lambda: self.imu_nan(f.imu_nan_s, n)))
        if f.gyro_bias_step_at_s is not None:
            plan.append((at(f.gyro_bias_step_at_s), lambda: self.gyro_bias_step(f.gyro_bias_step_rad_s, n)))
        source = self.fc.position_source
        if source is not None:
            if f.position_silent_at_s is not None:
                until = at(f.position_silent_at_s + f.position_silent_s)
                plan.append(
                    (
                        at(f.position_silent_at_s),
                        lambda: self._position_fault(f"silent until t_ns={until}", source.set_silent, until),
                    )
                )
            if f.position_stuck_at_s is not None:
                plan.append(
                    (
                        at(f.position_stuck_at_s),
                        lambda: self._position_fault("stuck: repeats its last pose", source.set_stuck, True),
                    )
                )
            if f.gnss_fix_type_at_s is not None:
                plan.append(
                    (
                        at(f.gnss_fix_type_at_s),
                        lambda: self._position_fault(
                            f"fix type {f.gnss_fix_type}", source.set_fix_type, f.gnss_fix_type
                        ),
                    )
                )
        return sorted(plan, key=lambda p: p[0])

    def _position_fault(self, text: str, action: Callable[[Any], None], value: Any) -> None:
        """Inject a fault of the position source, with its event."""
        action(value)
        self._event(f"position source {self.fc.position_source.settings.source}: {text}")

    @staticmethod
    def _random_fault_schedule(f: BikeFaults, seed: int, imus: int) -> RandomFaultSchedule | None:
        """The ``random_*`` keys' schedule (None when ``random_every_s`` is 0), seeded from ``seed``."""
        if not f.random_every_s:
            return None
        kinds = f.random_kinds or tuple(k for k in RANDOM_FAULT_KINDS if imus > 1 or k != "imu-stuck")
        # its own stream: the other random streams (noise, CAN faults) stay as they were
        return RandomFaultSchedule([seed, 11], f.random_every_s, f.random_from_s, imus, kinds)

    def _step_random_faults(self, t: int) -> None:
        """End the random fault whose time is over and start the next one that is due (one at a time)."""
        active = self._random_active
        if active is not None and active.end_ns <= t:
            if active.kind == "frame-loss-burst":
                self._rx.loss = self._tx.loss = self.options.faults.frame_loss_percent
            elif active.kind == "gyro-bias-step":
                self.fc.gyro_bias_step(tuple(0.0 - b for b in active.bias_rad_s), active.imu_index)
            elif active.kind == "imu-stuck":
                self.fc.set_stuck(False, active.imu_index)
            self._random_active = active = None
        pending = self._random_pending
        if active is None and pending is not None and pending.start_ns <= t:
            self._event(pending.describe())
            n = pending.imu_index
            if pending.kind == "frame-loss-burst":
                self._rx.loss = self._tx.loss = 100.0
            elif pending.kind == "imu-dropout":
                self.fc.set_dropout(pending.end_ns, n)
            elif pending.kind == "imu-nan":
                self.fc.set_nan(pending.end_ns, n)
            elif pending.kind == "gyro-bias-step":
                self.fc.gyro_bias_step(pending.bias_rad_s, n)
            elif pending.kind == "imu-stuck":
                self.fc.set_stuck(True, n)
            self._random_active = pending
            self._random_pending = self._random_faults.next_fault()

    # -- stepping ---------------------------------------------------------------------------

    def advance_to(self, t_ns: int) -> int:
        """Run 1 ms physics steps (with the nodes and the flight controller, see the module
        docstring) until the plant's time is at least ``t_ns``; returns the time reached.

        The first call also handles the start time itself (the first heartbeats, encoder
        estimates and IMU frames go out at t = 0). A time in the past does nothing.
        """
        if not self._started:
            self._started = True
            self._exchange(self.plant.t_ns)
        plant = self.plant
        while plant.t_ns < t_ns:
            if self.released:
                plant.step_physics(1)
            else:
                plant.hold_physics(1)
            self._exchange(plant.t_ns)
        return plant.t_ns

    def _exchange(self, t: int) -> None:
        """Everything of one physics step at time ``t`` except the step itself."""
        while self._schedule and self._schedule[0][0] <= t:
            self._schedule.pop(0)[1]()
        if self._random_pending is not None:
            self._step_random_faults(t)
        self._receive_can(t)
        plant, qpos, qvel = self.plant, self.plant.data.qpos, self.plant.data.qvel
        for name, node, axis, qadr, vadr in self._joints:
            motor_nm = node.torque_nm(
                joint_to_motor(axis, float(qpos[qadr])), joint_to_motor(axis, float(qvel[vadr])), t
            )
            # Joint torque = motor torque x gear ratio x direction (the same factor as turns).
            self._torques[name] = motor_nm * axis.gear_ratio * axis.direction
        if not self.released and self._ready():
            self.released = True
            self._event(
                "released: steer and rear in closed loop with their first setpoints; physics runs free"
            )
        if self.released:
            plant.apply_joint_torques(self._torques["steer"], self._torques["rear"])
        for node in self.nodes.values():
            for msg in node.poll(t):
                msg.channel = OWN_CHANNEL
                self._tx.offer(msg, t)
        for msg in self._tx.due(t):
            self.bus.send(msg)
            self.frames_sent += 1
        if t >= self._next_sample_ns:  # (every other physics step at the default 500 Hz)
            self._sample_imu(t)
        if self.fc.position_due(t):
            self.fc.sample_position(self.truth())
        self.fc.exchange(self._transport, t)

    def mark_period(self, index: int) -> None:
        """Lock-step: announce at once that everything up to the bike's time was sent (the flight
        controller's period marker, :data:`drivers.mavlink.imu.LOCKSTEP_MARKER`)."""
        self.fc.step_marker(self.plant.t_ns, index)
        self.fc.exchange(self._transport, self.plant.t_ns)

    def receive(self) -> None:
        """Deliver the frames waiting on the bus now, at the bike's current time, without stepping
        (lock-step pacing: the bike learns that a period's commands are in before it advances)."""
        self._receive_can(self.plant.t_ns)

    def _receive_can(self, t: int) -> None:
        bus = self.bus
        # Lock-step, the stack's frames arrive once a period: most physics steps find the bus empty.
        while self._bus_queue is None or not self._bus_queue.empty():
            msg = bus.recv(timeout=0.0)
            if msg is None:
                break
            if msg.channel == OWN_CHANNEL:
                continue  # our own frame looped back by the bus
            self.frames_received += 1
            self._rx.offer(msg, t)
        for msg in self._rx.due(t):
            self._deliver(msg, t)

    def _deliver(self, msg: can.Message, t: int) -> None:
        """Hand ``msg`` to every node; note a setpoint a closed-loop commanded axis accepted."""
        name = None
        if not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
            cmd = msg.arbitration_id & odrive.CMD_MASK
            if cmd in _SETPOINT_CMDS:
                name = self._by_node_id.get(msg.arbitration_id >> odrive.CMD_BITS)
        if name is not None:
            self.setpoints_received[name] += 1
        watched = self.nodes[name] if name is not None else None
        was_closed = watched is not None and watched.axis_state == AxisState.CLOSED_LOOP_CONTROL
        bad_before = watched.bad_frames if watched is not None else 0
        decoded = odrive.decode(msg)  # once for all nodes
        for node in self.nodes.values():
            was = node.axis_state
            node.receive(msg, t, decoded)
            if node.axis_state == AxisState.CLOSED_LOOP_CONTROL and was != AxisState.CLOSED_LOOP_CONTROL:
                # (Re-)armed: the release waits for a setpoint sent after this.
                self._setpoint_seen[self._by_node_id[node.node_id]] = False
        if (
            watched is not None
            and was_closed
            and watched.bad_frames == bad_before
            and watched.axis_state == AxisState.CLOSED_LOOP_CONTROL
        ):
            self._setpoint_seen[name] = True

    def _ready(self) -> bool:
        return all(
            self.nodes[n].axis_state == AxisState.CLOSED_LOOP_CONTROL and self._setpoint_seen[n]
            for n in ("steer", "rear")
        )

    def _sample_imu(self, t: int) -> None:
        """Feed the plant's ideal samples to the flight controller when a stream can be due.

        Sampled every min(HIGHRES_IMU, ATTITUDE, HEARTBEAT) period rounded down to whole
        physics steps (the controller's streams fire on the first sample at or after their
        period), so the ~15 us IMU evaluation runs at 500 Hz, not 1 kHz, by default; and
        each sample is computed only when its stream is due (ATTITUDE: 100 Hz).
        """
        if t < self._next_sample_ns:
            return
        fc, plant = self.fc, self.plant
        periods = [1e9] + [1e9 / r for r in (fc.imu_rate_hz, fc.attitude_rate_hz) if r > 0]
        step = max(1, int(min(periods) // self._dt_ns)) * self._dt_ns
        imu_due, attitude_due = fc.streams_due(t)
        fc.sample(
            t,
            plant.imu_sample(fc.system_id) if imu_due else None,
            plant.attitude_sample(fc.system_id) if attitude_due else None,
        )
        self._next_sample_ns = t + step

    def _event(self, text: str) -> None:
        self._events.append((self.plant.t_ns, "bike", text))


# ----------------------------------------------------------------------------------------
# Configuration helpers


def _table(io: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    value = io.get(key, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"[io] {key}: expected a table ([io.{key}]), got {value!r}")
    return value


def _axes_from_tables(
    tables: Mapping[str, Any], limits: ActuatorLimits | None = None
) -> tuple[AxisConfig, ...]:
    """The three axes: each ``[io.axes.NAME]`` over the defaults of ``limits``
    (:func:`drivers.odrive.axis.axes_from_tables`)."""
    try:
        return tuple(axes_from_tables(dict(tables), AXIS_NAMES, limits))
    except OdriveConfigError as exc:
        raise ConfigError(str(exc)) from None


def _fault_value(cls: type, **values: Any) -> None:
    """Validate fault method arguments with the ``[io.faults]`` table's own rules."""
    try:
        cls(**values)
    except BikeFaultError as exc:
        raise BikeFaultError(f"[io.faults] {exc}") from None
