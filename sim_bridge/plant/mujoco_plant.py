"""The MuJoCo plant: the STTW robot as independent ground truth, in the paper's convention.

:class:`Plant` composes one job per module:

* :mod:`sim_bridge.plant.frames`: MuJoCo's world (z up, y left) vs the paper's (z down, y
  right), the Z-X-Y attitude decomposition and the FRD body frame (public);
* :mod:`sim_bridge.plant.tyre`: the rear tyre's Coulomb friction, applied every physics step;
* :mod:`sim_bridge.plant.placement`: setting the paper's state x and input u with both tyres down;
* :mod:`sim_bridge.plant.actuators`: clipping commands to the actuator limits;
* :mod:`sim_bridge.plant.truth`: the ground truth in the paper's frames and signs;
* :mod:`sim_bridge.plant.imu`: ideal IMU and attitude readings;
* :mod:`sim_bridge.plant.indices`: where the named parts live in the compiled model.

Actuation. With ``SimOptions(actuation="servo")`` (the default) the steer and rear drive
are MuJoCo servos commanded by :meth:`Plant.apply_command`; with ``actuation="motor"``
they are torque motors commanded by :meth:`Plant.apply_joint_torques` (the servo loops
then run outside, e.g. in the virtual bike's emulated ODrives).

Stepping. A control period (:meth:`Plant.step`) is ``substeps`` physics steps
(:meth:`Plant.step_physics`), each ``mj_step1`` (positions, velocities and contacts of the
current state) / rear tyre hook / ``mj_step2`` (forces, solver, acceleration-stage
sensors, integration), with the command held. ``data.qfrc_applied`` belongs to the tyre.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Protocol

import mujoco
import numpy as np

from sim_bridge.errors import SimConfigError
from sim_bridge.plant.actuators import clip_command, write_controls
from sim_bridge.plant.assist import LaunchAssist
from sim_bridge.plant.floors import Floor, TimedFloor, UniformFloor
from sim_bridge.plant.frames import attitude_zxy, rates_zxy
from sim_bridge.plant.imu import ImuReader
from sim_bridge.plant.indices import RobotIndex
from sim_bridge.plant.measure import tire_contact_point
from sim_bridge.plant.mjcf import ActuatorLimits, SimOptions, build_model, derive_actuator_limits
from sim_bridge.plant.placement import place
from sim_bridge.plant.truth import read_truth
from sim_bridge.plant.tyre import RearTyre, floor_mu
from sttw_stack.core.msgs import AppliedCommand, AttitudeSample, GroundTruth, ImuSample, MotorCommand
from sttw_stack.core.params import VehicleParams

__all__ = ["EquilibriumLike", "Plant", "attitude_zxy"]


class EquilibriumLike(Protocol):
    """What :meth:`Plant.reset_to_equilibrium` reads (duck-typed; SI units, paper signs)."""

    steer_rad: float
    roll_rad: float
    yaw_rate_rad_s: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float


class Plant:
    """The virtual bike's physics: one MuJoCo model and data, stepped per control period.

    Deterministic: no wall clock, no hidden randomness; the same construction arguments
    and command sequence give bit-identical trajectories, whether or not the IMU is
    sampled in between. ``seed`` seeds :attr:`rng`, the generator for anything random a
    caller asks of the plant (e.g. sampling states).

    Args:
        params: vehicle parameters (Table I defaults); they build the MJCF.
        floor: friction floor (default: uniform at ``params.friction_coefficient``), or a
            :class:`~sim_bridge.plant.floors.TimedFloor` whose active floor changes with :attr:`t_ns`.
        seed: seed of :attr:`rng`.
        control_period_s: duration of one :meth:`step`; a whole number of timesteps.
        timestep_s: MuJoCo physics timestep.
        limits: actuator gains and limits (default: derived from ``params``,
            :func:`sttw_stack.core.actuators.derive_actuator_limits`).
        options: MuJoCo and rear-tyre options (:class:`~sim_bridge.plant.mjcf.SimOptions`);
            its timestep is replaced by ``timestep_s``.

    Attributes:
        model, data: the compiled physics model (no visual-only floor geoms) and its MjData.
        index: :class:`~sim_bridge.plant.indices.RobotIndex` of :attr:`model`.
        tyre: the rear tyre's friction hook (:class:`~sim_bridge.plant.tyre.RearTyre`).
        t_ns: simulation time since the last reset (integer ns; advanced by the steps).
        last_command: the command the actuators hold, after clipping.

    Raises:
        SimConfigError: bad timestep/control period or options.
    """

    #: Pre-load of the tyres at a reset: MuJoCo ignores contacts at exactly zero distance,
    #: and with the stiff solimp the static sink under the robot's weight is ~4 um, so the
    #: robot is placed with both tyres this deep to start with its weight already carried.
    RESET_SINK_M = 4e-6

    #: (yawdot, rolldot, pitchdot) from the world angular velocity; see
    #: :func:`sim_bridge.plant.frames.rates_zxy`.
    rates_zxy = staticmethod(rates_zxy)

    def __init__(
        self,
        params: VehicleParams | None = None,
        floor: Floor | None = None,
        seed: int = 0,
        control_period_s: float = 0.01,
        timestep_s: float = 0.001,
        limits: ActuatorLimits | None = None,
        options: SimOptions | None = None,
    ) -> None:
        self.params = params or VehicleParams()
        floor = floor if floor is not None else UniformFloor(self.params.friction_coefficient)
        #: the floor's changes in time (a friction step), or None for a static floor
        self.timeline: TimedFloor | None = floor if isinstance(floor, TimedFloor) else None
        #: the floor under the robot now (the timeline's active floor; it changes with time)
        self.floor: Floor = floor if self.timeline is None else self.timeline.first
        self._changes_ns: tuple[int, ...] = self.timeline.change_times_ns() if self.timeline else ()
        self._next_change = 0  # index into _changes_ns of the next change still to apply
        self.limits = limits or derive_actuator_limits(self.params)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.timestep_ns = int(round(timestep_s * 1e9))
        self.control_period_ns = int(round(control_period_s * 1e9))
        if self.timestep_ns <= 0 or self.control_period_ns <= 0:
            raise SimConfigError(
                f"timestep_s/control_period_s: expected positive durations, got {timestep_s!r}, "
                f"{control_period_s!r}"
            )
        if self.control_period_ns % self.timestep_ns:
            raise SimConfigError(
                f"control_period_s ({control_period_s}) must be a whole number of timesteps ({timestep_s})"
            )
        self.substeps = self.control_period_ns // self.timestep_ns
        self.options = dataclasses.replace(options or SimOptions(), timestep_s=timestep_s)
        # Physics model without the floor's visual-only geoms (they cost ~35 us per step
        # on a tile floor); :meth:`visual_model` builds the full one for pictures.
        self.model = build_model(self.params, self.floor, self.limits, self.options, visuals=False)
        self.data = mujoco.MjData(self.model)
        self.index = RobotIndex.of(self.model)
        self.tyre = RearTyre(self.model, self.data, self.index, self.floor, self.options)
        self._imu = ImuReader(self.model, self.data, self.index, self.tyre, self.floor, self.options)
        self.t_ns = 0
        self.last_command = AppliedCommand(0, 0.0, 0.0)
        self._stand_qpos: np.ndarray | None = None  # the frame's pose while on a stand
        #: the launch / landing assist (:mod:`sim_bridge.plant.assist`), None: the bike is on its own
        self.assist: LaunchAssist | None = None
        self.reset()

    # ------------------------------------------------------------------ physics
    def step_physics(self, count: int) -> None:
        """Advance ``count`` physics steps (``count * timestep_ns`` of time) with the command held.

        Each step is mj_step1 / rear tyre hook / mj_step2; :attr:`t_ns` advances with it.
        Afterwards positions, velocities and the kinematics are those of the new state
        (for :meth:`truth` and :meth:`attitude_sample`); MuJoCo's forces, contacts and
        acceleration-stage ``sensordata`` stay those of the last step's start state
        (:meth:`imu_sample` evaluates the new state itself). Cheap enough to call per
        emulated sensor tick: the stepping is the same as inside :meth:`step`.

        Raises:
            ValueError: if ``count`` is negative.
        """
        if count < 0:
            raise ValueError(f"step_physics: count must be >= 0, got {count!r}")
        while self._next_change < len(self._changes_ns) and count > 0:
            # A floor change falls within these steps: the steps before it on the old floor.
            before = -(-(self._changes_ns[self._next_change] - self.t_ns) // self.timestep_ns)  # ceil
            if before >= count:
                break
            self._step_physics(max(before, 0))
            self._apply_floor_changes()
            count -= max(before, 0)
        self._step_physics(count)
        if self._next_change < len(self._changes_ns) and self.t_ns >= self._changes_ns[self._next_change]:
            self._apply_floor_changes()  # the truth at the change's time reads the new floor

    def _step_physics(self, count: int) -> None:
        m, d = self.model, self.data
        step1, step2, hook, tyre = mujoco.mj_step1, mujoco.mj_step2, self.tyre.apply, self.tyre
        sensordata, adr = d.sensordata, self.index.touch_adr
        stand = self._stand_qpos
        assist = self.assist
        root_q, root_v = self.index.qadr["root"], self.index.vadr["root"]
        for _ in range(count):
            step1(m, d)
            hook()
            if assist is not None:
                assist.apply()
            step2(m, d)
            tyre.normal_n = float(sensordata[adr])
            if stand is not None:  # on the stand: the frame stays put, steer and wheels move
                d.qpos[root_q : root_q + 7] = stand
                d.qvel[root_v : root_v + 6] = 0.0
        # mj_step2 leaves the position/velocity-derived quantities (xpos, xmat, cvel) at the
        # state *before* its integration; bring them to the new state for truth(). The
        # contact forces stay those of the last physics step (computed at its start).
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        self.t_ns += count * self.timestep_ns

    def set_launch_assist(self, speed_m_s: float | None) -> None:
        """Hold the frame upright below ``speed_m_s`` of forward speed
        (:class:`~sim_bridge.plant.assist.LaunchAssist`); None removes the assist. Kept across
        :meth:`set_state`."""
        self.data.xfrc_applied[self.index.frame] = 0.0
        self.assist = (
            None
            if speed_m_s is None
            else LaunchAssist(self.data, self.index, self.params.wheel_radius_m, speed_m_s)
        )

    def _apply_floor_changes(self) -> None:
        """Make the timeline's floor for :attr:`t_ns` the active one (tyre, IMU and truth read it)."""
        if self.timeline is None:
            return
        while self._next_change < len(self._changes_ns) and self.t_ns >= self._changes_ns[self._next_change]:
            self._next_change += 1
        self._use_floor(self.timeline.floor_at(self.t_ns))

    def _use_floor(self, floor: Floor) -> None:
        self.floor = floor
        self.tyre.floor = floor
        self._imu.set_floor(floor)

    def mount_on_stand(self, lift_m: float = 0.05) -> GroundTruth:
        """Put the robot on a bring-up stand: upright, at rest, wheels ``lift_m`` off the floor.

        From then on :meth:`step_physics` keeps the frame fixed (its free joint is reset to
        the stand pose with zero velocity after every step) while the steer and both wheels
        move freely under their motors and their own inertia; no tyre touches the floor.
        Returns the truth on the stand.
        """
        if not lift_m > 0:
            raise ValueError(f"lift_m: expected a positive height, got {lift_m!r}")
        self.set_state(np.zeros(5), np.zeros(2))
        q = self.index.qadr["root"]
        self.data.qpos[q + 2] += lift_m
        self._stand_qpos = self.data.qpos[q : q + 7].copy()
        self._imu.fixed_frame = True
        self.data.qvel[:] = 0.0
        self.forward()
        return self.truth()

    def hold_physics(self, count: int) -> None:
        """Advance ``count`` physics steps of time *without* integrating the dynamics.

        The robot is held in its current pose and velocities (as by hand, e.g. in a
        drift until the motor controllers are ready): only the wheels' spin angles advance
        at their current speeds, so encoders keep counting; everything else, and therefore
        :meth:`truth`, :meth:`imu_sample` and :meth:`attitude_sample` (apart from their
        time), stays that of the held state. The wheels are bodies of revolution about
        their spin axes, so their angle changes no contact.

        Raises:
            ValueError: if ``count`` is negative.
        """
        if count < 0:
            raise ValueError(f"hold_physics: count must be >= 0, got {count!r}")
        m, d, q, v = self.model, self.data, self.index.qadr, self.index.vadr
        dt = count * self.timestep_ns * 1e-9
        for joint in ("front_spin", "rear_spin"):
            d.qpos[q[joint]] += d.qvel[v[joint]] * dt
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        self.t_ns += count * self.timestep_ns
        self._apply_floor_changes()

    #: Fixed-point iteration of :meth:`forward`: tolerance (N) and iteration cap.
    _NORMAL_TOL_N = 1e-9
    _NORMAL_ITERATIONS = 50

    def forward(self) -> float:
        """``mj_forward`` of the current state with a rear tyre force consistent with it.

        The Coulomb force needs N, and N depends on the force (through the dynamics), so
        this iterates mj_forward -> N -> force until N changes by less than 1e-9 N
        (~15 iterations at an equilibrium). Used after every reset and
        by the fidelity probes, where no previous physics step exists. Returns N_r.

        Raises:
            RuntimeError: if the iteration does not converge (never observed).
        """
        m, d, tyre = self.model, self.data, self.tyre
        sensordata, adr = d.sensordata, self.index.touch_adr
        mujoco.mj_forward(m, d)
        normal = float(sensordata[adr])
        for _ in range(self._NORMAL_ITERATIONS):
            tyre.normal_n = normal
            tyre.apply()
            mujoco.mj_forward(m, d)
            normal = float(sensordata[adr])
            if abs(normal - tyre.normal_n) < self._NORMAL_TOL_N:
                tyre.normal_n = normal
                return normal
        raise RuntimeError(f"forward: rear normal force did not converge (last {normal!r} N)")

    def visual_model(self) -> mujoco.MjModel:
        """The same robot and floor with the floor's visual geoms, for rendering.

        Same qpos layout as :attr:`model`: copy ``data.qpos`` into an MjData of it and run
        ``mj_forward`` (or ``mj_kinematics``) to draw the plant's current pose.
        """
        return build_model(self.params, self.floor, self.limits, self.options, visuals=True)

    # ----------------------------------------------------------------- resets
    def reset(self) -> GroundTruth:
        """Upright at rest at the origin, heading +x, steer zero, time zero."""
        return self.set_state(np.zeros(5), np.zeros(2))

    def reset_to_equilibrium(self, eq: Any) -> GroundTruth:
        """Place the robot in the steady drift ``eq`` describes (duck-typed, see EquilibriumLike).

        phidot = deltadot = 0; the whole robot rotates rigidly about a vertical axis at
        psidot, the front tyre rolling without slip on its actual (MuJoCo) contact point,
        the rear tyre spinning at omega_r. See :meth:`set_state`.

        Raises:
            ValueError: if ``eq.converged`` is false.
        """
        if not getattr(eq, "converged", True):
            raise ValueError("reset_to_equilibrium: the equilibrium did not converge")
        x = np.array([eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s], dtype=float)
        return self.set_state(x, np.array([0.0, eq.rear_wheel_rad_s], dtype=float))

    def set_state(
        self,
        x: np.ndarray,
        u: np.ndarray,
        position_m: tuple[float, float] = (0.0, 0.0),
        heading_rad: float = 0.0,
    ) -> GroundTruth:
        """Set the plant to the paper's state x and input u, both tyres on the ground.

        Positions: roll phi about the heading axis, steer delta; the pitch and height are
        solved so that both tyres' lowest points sit :attr:`RESET_SINK_M` below the floor;
        the rear contact is at ``position_m`` (paper world X, Y) with paper heading
        ``heading_rad``. Velocities: the front tyre's material at its contact is at rest and
        the rear contact has no vertical velocity (see :func:`sim_bridge.plant.placement.place`).
        The rear contact velocity (v_rx, v_ry) follows; it matches the paper's constraint
        up to the paper's simplification that the front contact sits at (b, 0) with
        heading delta_f.

        Time restarts at zero; the steering setpoint is delta, the commands are u (with
        motor actuation: the joint torques are zero and :attr:`last_command` records u).
        Returns the truth after :meth:`forward` (rear normal force and friction consistent).

        Raises:
            SimConfigError: if ``position_m`` puts the rear contact off the floor.
        """
        self._stand_qpos = None  # back on the floor
        self._imu.fixed_frame = False
        m, d = self.model, self.data
        deltadot, omega_r = (float(v) for v in np.asarray(u, dtype=float)[:2])
        place(m, d, self.index, x, u, position_m, heading_rad, self.RESET_SINK_M, self.params.wheel_radius_m)
        self.t_ns = 0
        if self.timeline is not None:  # time restarts: so does the floor's timeline
            self._next_change = 0
            self._use_floor(self.timeline.first)
        if self.options.actuation == "motor":
            self.last_command = clip_command(MotorCommand(0, deltadot, omega_r), self.limits)
            self.apply_joint_torques(0.0, 0.0)
        else:
            self.apply_command(MotorCommand(0, deltadot, omega_r))
        # Start the friction hook from scratch (no previous physics step exists).
        self.tyre.reset(floor_mu(self.floor, tire_contact_point(m, d, self.index.rear_geom)))
        if math.isnan(self.tyre.mu):
            raise SimConfigError(f"position_m: the rear contact at {tuple(position_m)} m is off the floor")
        self.forward()
        return self.truth()

    # ------------------------------------------------------------------ stepping
    def apply_command(self, command: MotorCommand) -> AppliedCommand:
        """Set the actuators to ``command`` (clipped to the limits), without stepping; returns what was
        applied.

        Raises:
            RuntimeError: with motor actuation (ctrl is a torque there; use
                :meth:`apply_joint_torques`).
        """
        if self.options.actuation == "motor":
            raise RuntimeError("apply_command: the plant has motor actuation; use apply_joint_torques")
        self.last_command = clip_command(command, self.limits)
        write_controls(self.data, self.index, self.last_command)
        return self.last_command

    def apply_joint_torques(self, steer_nm: float, rear_nm: float) -> tuple[float, float]:
        """Set the steer and rear_spin joint torques (N m, paper signs: about the joints' axes),
        held until the next call; motor actuation only. Returns them as applied, clamped to
        +-``steer_torque_max_nm`` / +-``rear_torque_max_nm`` (what MuJoCo's ctrlrange does).

        Raises:
            RuntimeError: with servo actuation (ctrl is a rate/speed there).
            ValueError: for a non-finite torque.
        """
        if self.options.actuation != "motor":
            raise RuntimeError("apply_joint_torques: the plant has servo actuation; use apply_command")
        if not (math.isfinite(steer_nm) and math.isfinite(rear_nm)):
            raise ValueError(f"apply_joint_torques: torques must be finite, got {steer_nm!r}, {rear_nm!r}")
        lim = self.limits
        steer = min(max(float(steer_nm), -lim.steer_torque_max_nm), lim.steer_torque_max_nm)
        rear = min(max(float(rear_nm), -lim.rear_torque_max_nm), lim.rear_torque_max_nm)
        self.data.ctrl[self.index.act_steer] = steer
        self.data.ctrl[self.index.act_rear] = rear
        return steer, rear

    def step(self, command: MotorCommand) -> GroundTruth:
        """Apply ``command`` (clipped to the limits, held) for one control period.

        The steering rate is integrated by MuJoCo into the servo setpoint (clamped to
        +-steer_max_rad); the rear velocity servo tracks ``rear_wheel_rad_s`` within its
        torque limit. The rear tyre's friction is applied every physics step (see
        :mod:`sim_bridge.plant.tyre`). Equal, bit for bit, to :meth:`apply_command` followed by
        :meth:`step_physics` of :attr:`substeps` and :meth:`truth`. Returns the truth at the end.
        """
        self.apply_command(command)
        self.step_physics(self.substeps)
        return self.truth()

    # ------------------------------------------------------------------ reading
    def truth(self) -> GroundTruth:
        """Ground truth now, in the paper's convention (see :class:`GroundTruth` and
        :mod:`sim_bridge.plant.truth`)."""
        return read_truth(self.model, self.data, self.index, self.tyre, self.floor, self.t_ns)

    def imu_sample(self, device_id: int = 1) -> ImuSample:
        """Ideal IMU reading now: gyro (rad/s) and specific force (m/s^2) in the IMU's FRD frame.

        FRD: x forward, y right, z down, fixed to the robot's frame (it rolls with it); at
        rest the specific force is (0, 0, -g). The reading is of the current state (the
        one :meth:`truth` describes), under the command in effect: exactly what the next
        physics step's mj_step2 computes for it (see :mod:`sim_bridge.plant.imu`). ``t_ns`` and
        ``sample_time_ns`` are both :attr:`t_ns`. Does not change the plant (~15 us).
        """
        return self._imu.imu(self.t_ns, device_id)

    def attitude_sample(self, device_id: int = 1) -> AttitudeSample:
        """Ideal attitude now: the truth's roll, pitch, heading (paper signs) and the FRD body rates.

        The rates are body rates (as MAVLink's ATTITUDE), equal to :meth:`imu_sample`'s
        gyro, not the Euler rates; see :meth:`sim_bridge.plant.imu.ImuReader.attitude`.
        """
        return self._imu.attitude(self.t_ns, device_id)
