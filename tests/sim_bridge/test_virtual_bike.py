"""The frame-speaking virtual bike against the robot side's own drivers.

Real MuJoCo, real python-can ``virtual`` buses (a unique channel per test, always shut
down), real pymavlink bytes over ByteLink. The "robot" is drivers.odrive.axis.OdriveAxes
and drivers.mavlink.imu.MavlinkImuLink, exactly as HardwareIO drives them.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import can
import numpy as np
import pytest

from drivers.mavlink.imu import ByteLink, MavlinkImuLink
from drivers.mavlink.position import GeodeticOrigin, PositionDecoding
from drivers.odrive import cansimple as odrive
from drivers.odrive.axis import OdriveAxes
from drivers.odrive.cansimple import AxisError, AxisState
from sim_bridge.bike.fault_schedule import (
    BIAS_STEP_RAD_S,
    DURATION_S,
    MIN_GAP_S,
    RANDOM_FAULT_KINDS,
    RandomFault,
    RandomFaultSchedule,
)
from sim_bridge.bike.faults import BikeFaultError, BikeFaults
from sim_bridge.bike.imu_noise import NoiseTable
from sim_bridge.bike.odrive_node import EmulatedOdrive, OdriveNodeConfig
from sim_bridge.bike.virtual_bike import (
    BikeIoOptions,
    VirtualBike,
    VirtualBikeConfigError,
    VirtualBikeOptions,
    default_axes,
    odrive_gains,
)
from sim_bridge.plant.mjcf import SimOptions
from sim_bridge.plant.mujoco_plant import Plant
from sim_bridge.plant.position import SIM_GNSS_ORIGIN_DEG, PositionSourceSettings
from sttw_stack.app.config import ConfigError, NamedTable, RunConfig
from sttw_stack.app.plugins import run_facts
from sttw_stack.core.msgs import (
    AttitudeSample,
    AxisFeedback,
    ImuSample,
    MotorCommand,
    PositionFix,
    SourceHealth,
)

PERIOD_NS = 20_000_000
MS = 1_000_000
#: A drift-like start (close to the NDESA equilibrium at -15 deg, 1 rad/s).
DRIFT_X = (-math.radians(15.0), 0.33, 0.0, 1.0, -28.4)
DRIFT_U = (0.0, -31.9)
#: Upright, rolling forward slowly (forward rolling: negative wheel spins).
ROLL_X = (0.0, 0.0, 0.0, 0.0, -10.0)
ROLL_U = (0.0, -10.0)
ZERO_NOISE = NoiseTable(
    gyro_noise_density_rad_s_sqrt_hz=0.0,
    accel_noise_density_m_s2_sqrt_hz=0.0,
    gyro_initial_bias_rad_s=0.0,
    accel_initial_bias_m_s2=0.0,
    attitude_wander_std_rad=0.0,
    attitude_white_std_rad=0.0,
    attitude_rate_std_rad_s=0.0,
)
#: exact encoder estimates (no PLL noise): with ZERO_NOISE, sensors that read the truth
EXACT_IO = BikeIoOptions(encoder_cpr=0)
_channels = itertools.count()


def _bike_from_config(config: RunConfig, bus, transport) -> VirtualBike:
    """The bike of a run configuration: its ``[io]`` table and the run's facts."""
    return VirtualBike.from_config(config.io.options, run_facts(config), bus, transport)


def _assert_same_state(a, b) -> None:
    """Equal truths but for time; the wheels' turned geoms move the contact points by ~1e-17 m."""
    from dataclasses import fields

    for f in fields(a):
        if f.name != "t_ns":
            assert getattr(a, f.name) == pytest.approx(getattr(b, f.name), abs=1e-12, nan_ok=True), f.name


def f32(x: float) -> float:
    return float(np.float32(x))


class Rig:
    """A bike, the robot-side drivers and a spy on the same virtual CAN channel."""

    def __init__(self, options: VirtualBikeOptions) -> None:
        name = f"test-virtual-bike-{next(_channels)}"
        self.bike_bus = can.Bus(interface="virtual", channel=name)
        self.robot_bus = can.Bus(interface="virtual", channel=name)
        self.spy = can.Bus(interface="virtual", channel=name)
        self.fc_end, robot_end = ByteLink.pair()
        self.mav_bytes: list[bytes] = []
        recv = robot_end.recv

        def recording_recv() -> bytes:
            chunk = recv()
            if chunk:
                self.mav_bytes.append(chunk)
            return chunk

        robot_end.recv = recording_recv  # type: ignore[method-assign]
        self.bike = VirtualBike(options, self.bike_bus, self.fc_end)
        self.axes = OdriveAxes(default_axes())
        source = options.position
        decoding = (
            None
            if source is None
            else PositionDecoding(source.source, origin=GeodeticOrigin(*SIM_GNSS_ORIGIN_DEG))
        )
        self.imu = MavlinkImuLink(robot_end, position=decoding)  # the position source's fixes too
        self.t = 0
        self.messages: list = []

    def read(self) -> list:
        out = []
        while (msg := self.robot_bus.recv(0.0)) is not None:
            out.extend(self.axes.receive(msg, self.t))
        out.extend(self.imu.poll(self.t))
        self.messages.extend(out)
        return out

    def send(self, frames) -> None:
        for frame in frames:
            self.robot_bus.send(frame)

    def run(self, until_ns: int, command: MotorCommand | None = None, period_ns: int = PERIOD_NS) -> None:
        """Advance in periods: read, command (if any), advance the bike by one period."""
        while self.t < until_ns:
            self.read()
            if command is not None:
                self.send(self.axes.command(replace(command, t_ns=self.t), period_ns * 1e-9).frames)
            self.t += period_ns
            self.bike.advance_to(self.t)
        self.read()

    def arm(self) -> None:
        self.send(self.axes.arm_frames())
        self.t += PERIOD_NS
        self.bike.advance_to(self.t)
        self.read()

    def spied(self) -> list[tuple[int, bytes]]:
        frames = []
        while (msg := self.spy.recv(0.0)) is not None:
            frames.append((msg.arbitration_id, bytes(msg.data)))
        return frames

    def of(self, kind: type, **match) -> list:
        return [
            m
            for m in self.messages
            if isinstance(m, kind) and all(getattr(m, k) == v for k, v in match.items())
        ]

    def close(self) -> None:
        for bus in (self.bike_bus, self.robot_bus, self.spy):
            bus.shutdown()


def _recorded_ideal_samples(rig: Rig) -> dict[int, ImuSample]:
    """The ideal IMU sample the plant hands the flight controller at each time (filled as the rig runs),
    to compare what the driver decodes (noise, bias, faults) against."""
    ideal: dict[int, ImuSample] = {}
    sample = rig.bike.fc.sample

    def recording_sample(t_ns, imu, attitude=None):
        ideal[t_ns] = imu
        sample(t_ns, imu, attitude)

    rig.bike.fc.sample = recording_sample  # type: ignore[method-assign]
    return ideal


@pytest.fixture
def rig_factory():
    rigs: list[Rig] = []

    def make(**kwargs) -> Rig:
        kwargs.setdefault("start_state", DRIFT_X)
        kwargs.setdefault("start_input", DRIFT_U)
        rig = Rig(VirtualBikeOptions(**kwargs))
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()


# ----------------------------------------------------------------------------------------
# The torque-actuated plant and the gains


def test_motor_actuation_is_torque_and_servo_default_unchanged() -> None:
    servo = Plant()
    assert servo.options.actuation == "servo" and servo.index.steer_act_adr >= 0
    plant = Plant(options=SimOptions(actuation="motor"))
    assert plant.index.steer_act_adr == -1 and math.isnan(plant.truth().steer_setpoint_rad)
    assert plant.apply_joint_torques(25.0, -30.0) == (10.0, -8.0)  # clamped to the torque limits
    plant.apply_joint_torques(0.5, 0.0)
    plant.step_physics(50)
    assert plant.truth().steer_rad > 0.01  # a positive steer torque steers right (paper sign)
    with pytest.raises(RuntimeError):
        plant.apply_command(MotorCommand(0, 0.1, 0.0))
    with pytest.raises(RuntimeError):
        servo.apply_joint_torques(0.0, 0.0)
    with pytest.raises(Exception, match="actuation"):
        SimOptions(actuation="hydraulic")


def test_hold_physics_advances_only_time_and_wheel_angles() -> None:
    plant = Plant(options=SimOptions(actuation="motor"))
    plant.set_state(np.array(DRIFT_X), np.array(DRIFT_U))
    before, qpos = plant.truth(), plant.data.qpos.copy()
    plant.hold_physics(10)
    after = plant.truth()
    assert plant.t_ns == 10 * MS
    _assert_same_state(after, before)
    q = plant.index.qadr
    assert plant.data.qpos[q["rear_spin"]] - qpos[q["rear_spin"]] == pytest.approx(
        DRIFT_U[1] * 0.01, rel=1e-12
    )
    assert plant.data.qpos[q["front_spin"]] - qpos[q["front_spin"]] == pytest.approx(
        DRIFT_X[4] * 0.01, rel=1e-6
    )


def test_odrive_gains_reproduce_the_joint_servo() -> None:
    """Through gear and direction, the node's torque is kp (q_in - q) + kv (qdot_ff - qdot)."""
    g = odrive_gains(60.0, 1.0, 10.0, 10.0, 6.0)
    assert g["pos_gain"] == 60.0 and g["vel_gain"] == pytest.approx(2 * math.pi / 100.0)
    assert g["current_lim"] == pytest.approx(10.0 / (10.0 * 8.27 / 270.0))
    assert g["vel_limit"] == pytest.approx(6.0 * 10.0 / (2 * math.pi)) and g["vel_integrator_gain"] == 0.0
    rng = np.random.default_rng(3)
    for gear, direction in ((10.0, 1), (7.0, -1)):
        gains = odrive_gains(60.0, 1.0, gear, 10.0, 6.0)
        node = EmulatedOdrive(0, OdriveNodeConfig(**gains))
        node.receive(odrive.encode_set_axis_state(0, AxisState.CLOSED_LOOP_CONTROL), 0)
        k = gear * direction / (2 * math.pi)  # joint rad -> motor turns
        for i in range(20):
            q_in, q, ff, qd = rng.uniform(-0.05, 0.05, 4)
            node.receive(odrive.encode_set_input_pos(0, q_in * k, ff * k, 0.0)[0], i * MS)
            motor = node.torque_nm(q * k, qd * k, i * MS)
            wire_in = float(np.float32(q_in * k)) / k
            wire_ff = round(ff * k * 1000) / 1000 / k
            expected = 60.0 * (wire_in - q) + 1.0 * (wire_ff - qd)
            assert motor * gear * direction == pytest.approx(expected, rel=1e-9, abs=1e-12)


# ----------------------------------------------------------------------------------------
# Frames and rates


def test_robot_side_sees_the_hardware_rates(rig_factory) -> None:
    rig = rig_factory(imu_noise=ZERO_NOISE, io=EXACT_IO)
    rig.run(1000 * MS)
    for name in ("steer", "rear", "front"):
        beats = rig.of(SourceHealth, source=f"axis/{name}")
        assert len(beats) == 11  # 10 Hz: t = 0, 0.1, ..., 1.0 s
        assert len(rig.of(AxisFeedback, axis=name)) == 101  # 100 Hz: t = 0, 0.01, ..., 1.0 s
    att = rig.of(AttitudeSample)
    # The flight controller's 1 ms latency pushes the t = 1.0 s samples past the end. Two IMUs by
    # default ([io] imus), each its own HIGHRES_IMU stream at the same sample times.
    by_index = {i: [m for m in rig.of(ImuSample) if m.imu_index == i] for i in (0, 1)}
    assert len(rig.of(ImuSample)) == 1000 and len(att) == 100
    for imu in by_index.values():
        assert len(imu) == 500
        assert set(np.diff([m.sample_time_ns for m in imu])) == {2 * MS}
    assert [m.sample_time_ns for m in by_index[0]] == [m.sample_time_ns for m in by_index[1]]
    assert set(np.diff([m.sample_time_ns for m in att])) == {10 * MS}
    assert rig.bike.frames_sent == 3 * (11 + 101) and rig.bike.bad_frames == 0


def test_held_until_armed_and_first_setpoints_then_released(rig_factory) -> None:
    rig = rig_factory(imu_noise=ZERO_NOISE, io=EXACT_IO)
    start = rig.bike.truth()
    rig.run(100 * MS)
    # Setpoints before arming are ignored by the IDLE nodes: still held.
    rig.run(200 * MS, command=MotorCommand(0, 1.0, -40.0))
    held = rig.bike.truth()
    assert not rig.bike.released
    _assert_same_state(held, start)
    assert held.t_ns == 200 * MS
    rear = rig.of(AxisFeedback, axis="rear")
    # The held wheels spin at the start speeds: the encoder positions (every 10 ms) advance at omega dt.
    steps = np.diff([m.position_rad for m in rear])
    assert np.allclose(steps, DRIFT_U[1] * 0.01, rtol=1e-5)
    assert all(m.velocity_rad_s == pytest.approx(DRIFT_U[1], rel=1e-6) for m in rear)
    rig.arm()
    rig.run(rig.t + 100 * MS)  # armed, but no setpoint yet: still held
    assert not rig.bike.released and rig.bike.truth().roll_rad == start.roll_rad
    rig.run(rig.t + 100 * MS, command=MotorCommand(0, 0.0, DRIFT_U[1]))
    assert rig.bike.released
    released = [e for e in rig.bike.events if e[1] == "bike" and e[2].startswith("released")]
    assert len(released) == 1
    assert rig.bike.truth().roll_rad != start.roll_rad  # the physics runs free


def test_motor_plant_tracks_like_the_servo_plant(rig_factory) -> None:
    """A steer ramp (0.5 rad/s for 0.3 s) then hold, at a constant rear speed, through the
    wire vs MuJoCo's servos, both from the same upright rolling start (both fall slowly).

    Tolerances and why. Ramp: the servo (no feed-forward) lags by at least rate kv / kp =
    8.3 mrad (more as the falling bike loads the steer); the ODrive gets the rate as
    feed-forward and each period's midpoint setpoint, so it stays within 5 mrad of the
    planned ramp and closer to it than the servo. Hold: both are a stiffness kp = 60 N m/rad against the load,
    so both errors stay within 7 mrad and agree within 2.5 mrad (the loads differ a little: the bike acts
    1 ms later and its steer took the ramp closer). Rear at a constant command: both are
    kv (omega_in - omega) against the same rolling load, so the speeds agree to 1e-3 rad/s
    before the fall loads them differently (within 0.05 rad/s, 0.5 %, of the command
    throughout: the steer's stop at the ramp's end loads the rear for a period).
    """
    rig = rig_factory(start_state=ROLL_X, start_input=ROLL_U, imu_noise=ZERO_NOISE, io=EXACT_IO)
    rig.run(3 * PERIOD_NS)
    rig.arm()
    servo = Plant(control_period_s=0.02)
    servo.set_state(np.array(ROLL_X), np.array(ROLL_U))
    errors = []
    for k in range(20):
        rate = 0.5 if k < 15 else 0.0
        cmd = MotorCommand(rig.t, rate, ROLL_U[1])
        rig.send(rig.axes.command(cmd, 0.02).frames)
        rig.t += PERIOD_NS
        rig.bike.advance_to(rig.t)
        rig.read()
        b, s = rig.bike.truth(), servo.step(cmd)
        # the driver sends each period's midpoint (SteerSetpoint), half a step behind the servo's end value
        assert b.steer_setpoint_rad + 0.5 * rate * 0.02 == pytest.approx(s.steer_setpoint_rad, abs=1e-6)
        errors.append(
            (
                b.steer_rad - s.steer_setpoint_rad,
                s.steer_rad - s.steer_setpoint_rad,
                b.rear_wheel_rad_s,
                s.rear_wheel_rad_s,
            )
        )
    e = np.array(errors)
    ramp, held = e[3:15], e[16:]
    assert np.all(ramp[:, 1] < -(0.5 / 60.0 - 5e-4))  # the servo's lag rate kv / kp, at least
    assert np.all(np.abs(ramp[:, 0]) < 5e-3) and np.all(np.abs(ramp[:, 0]) < np.abs(ramp[:, 1]))
    assert np.all(np.abs(held[:, 0]) < 7e-3) and np.all(np.abs(held[:, 0] - held[:, 1]) < 2.5e-3)
    assert np.all(np.abs(e[2:10, 2] - e[2:10, 3]) < 1e-3)
    assert np.all(np.abs(e[2:, 2] - ROLL_U[1]) < 0.05)


def test_feedback_agrees_with_truth_to_wire_precision(rig_factory) -> None:
    rig = rig_factory(start_state=ROLL_X, start_input=ROLL_U, imu_noise=ZERO_NOISE, io=EXACT_IO)
    ideal: dict[int, tuple] = {}
    sample = rig.bike.fc.sample

    def recording_sample(t_ns, imu, attitude=None):
        ideal[t_ns] = (imu, attitude, rig.bike.plant.truth())
        sample(t_ns, imu, attitude)

    rig.bike.fc.sample = recording_sample  # type: ignore[method-assign]
    rig.run(2 * PERIOD_NS)
    rig.arm()
    for _ in range(10):  # advance 1 ms at a time: each encoder estimate is read when sent
        rig.send(rig.axes.command(MotorCommand(rig.t, 0.2, ROLL_U[1]), 0.01).frames)
        for _ in range(10):
            rig.t += MS
            rig.bike.advance_to(rig.t)
            out = rig.read()
            truth = rig.bike.plant.truth()
            for m in out:
                if not isinstance(m, AxisFeedback):
                    continue
                axis = rig.axes.axes[m.axis].config
                res = 2.0 * math.pi / axis.gear_ratio * 2.0**-23  # float32 spacing per motor turn
                joint = {
                    "steer": (truth.steer_rad, truth.steer_rate_rad_s),
                    "rear": (math.nan, truth.rear_wheel_rad_s),
                    "front": (math.nan, truth.front_wheel_rad_s),
                }
                pos, vel = joint[m.axis]
                scale = axis.gear_ratio / (2 * math.pi)
                assert m.velocity_rad_s == pytest.approx(
                    f32(vel * scale * axis.direction) / scale / axis.direction, rel=1e-12
                )
                assert m.velocity_rad_s == pytest.approx(vel, rel=1e-6, abs=res)
                if m.axis == "steer":
                    assert m.position_rad == pytest.approx(pos, abs=res * max(1.0, abs(pos * scale)) * 2)
    wheels = [m for m in rig.of(AxisFeedback) if m.axis in ("rear", "front") and m.t_ns > 0]
    assert wheels and all(m.velocity_rad_s < -9.0 for m in wheels)  # forward rolling: negative
    imu = rig.of(ImuSample)
    assert len(imu) > 50
    for m in imu:
        ref, att_ref, truth = ideal[m.sample_time_ns]
        for axis_name in (
            "gyro_x_rad_s",
            "gyro_y_rad_s",
            "gyro_z_rad_s",
            "accel_x_m_s2",
            "accel_y_m_s2",
            "accel_z_m_s2",
        ):
            assert getattr(m, axis_name) == f32(getattr(ref, axis_name))
    for m in rig.of(AttitudeSample):
        _, att_ref, truth = ideal[m.sample_time_ns]
        assert m.roll_rad == f32(truth.roll_rad) and m.yaw_rate_rad_s == f32(att_ref.yaw_rate_rad_s)


def test_noise_stays_within_its_table(rig_factory) -> None:
    table = NoiseTable()
    rig = rig_factory(imu_noise=table, seed=4)
    ideal = _recorded_ideal_samples(rig)
    rig.run(200 * MS)
    gyro = np.array(
        [
            [
                m.gyro_x_rad_s - ideal[m.sample_time_ns].gyro_x_rad_s,
                m.gyro_z_rad_s - ideal[m.sample_time_ns].gyro_z_rad_s,
            ]
            for m in rig.of(ImuSample, imu_index=0)
        ]
    )
    assert np.all(np.abs(gyro) <= table.gyro_initial_bias_rad_s + 5 * table.gyro_sigma_rad_s)
    assert np.std(gyro[:, 0]) == pytest.approx(table.gyro_sigma_rad_s, rel=0.3)


# ----------------------------------------------------------------------------------------
# Faults


def _armed_and_commanded(rig: Rig, until_ns: int) -> None:
    rig.run(2 * PERIOD_NS)
    rig.arm()
    rig.run(until_ns, command=MotorCommand(0, 0.0, DRIFT_U[1]))


def test_frame_loss_drops_both_directions(rig_factory) -> None:
    rig = rig_factory(faults=BikeFaults(frame_loss_percent=50.0))
    _armed_and_commanded(rig, 1000 * MS)
    received = len(rig.of(AxisFeedback, axis="steer"))
    assert 25 < received < 75  # 101 sent, half lost (seeded; binomial sd 5)
    assert rig.bike.frames_dropped > 100
    # The master's frames: all read from the bus, about half reach the nodes.
    received, delivered = rig.bike.frames_received, rig.bike.nodes["steer"].frames
    assert received >= 90 and 0.35 * received < delivered < 0.65 * received
    assert any(e[1] == "bike" and "frame loss 50 %" in e[2] for e in rig.bike.events)


def test_frame_delay_delivers_late_both_directions(rig_factory) -> None:
    rig = rig_factory(faults=BikeFaults(frame_delay_ms=5.0))
    first_beat = None
    while first_beat is None:
        rig.t += MS
        rig.bike.advance_to(rig.t)
        rig.read()
        if rig.of(SourceHealth, source="axis/steer"):
            first_beat = rig.t
    assert first_beat == 5 * MS  # sent at t = 0, delivered 5 ms late
    rig.run(30 * MS)
    rig.send(rig.axes.arm_frames())
    armed_at = rig.t
    rig.run(armed_at + PERIOD_NS)
    closed = [e for e in rig.bike.events if e[1] == "odrive/steer" and "CLOSED_LOOP" in e[2]]
    assert closed[0][0] == armed_at + MS + 5 * MS  # read at the next step, then 5 ms late


def test_corruption_flips_one_byte_of_each_frame(rig_factory) -> None:
    clean = rig_factory()
    bad = rig_factory(faults=BikeFaults(corrupt_percent=100.0))
    for rig in (clean, bad):
        rig.run(200 * MS)
    a, b = clean.spied(), bad.spied()
    assert len(a) == len(b) > 50
    for (id_a, data_a), (id_b, data_b) in zip(a, b):
        assert id_a == id_b
        assert sum(x != y for x, y in zip(data_a, data_b)) == 1
    assert bad.bike.frames_corrupted == bad.bike.frames_sent
    assert any("corruption 100 %" in e[2] for e in bad.bike.events)


def test_corruption_in_one_direction_leaves_the_other_clean(rig_factory) -> None:
    # "to_drives": a node that garbles what it receives (the setpoints), its own frames clean;
    # "from_drives": the reverse (what test_corruption_flips_one_byte_of_each_frame sees, alone)
    to_drives = rig_factory(faults=BikeFaults(corrupt_percent=100.0, corrupt_direction="to_drives"))
    from_drives = rig_factory(faults=BikeFaults(corrupt_percent=100.0, corrupt_direction="from_drives"))
    for rig in (to_drives, from_drives):
        rig.run(200 * MS)
        rig.send(rig.axes.arm_frames())
        rig.run(400 * MS)
    # (the link's two impairments: _rx what the nodes receive, _tx what they send)
    assert to_drives.bike._tx.corrupted == 0 and to_drives.bike._rx.corrupted > 0
    assert (
        from_drives.bike._rx.corrupted == 0
        and from_drives.bike.frames_corrupted == from_drives.bike.frames_sent
    )
    assert any("corruption 100 % (to drives only)" in e[2] for e in to_drives.bike.events)
    with pytest.raises(BikeFaultError, match="corrupt_direction"):
        BikeFaults(corrupt_direction="sideways")


def test_silent_node(rig_factory) -> None:
    rig = rig_factory(faults=BikeFaults(silent_node="rear", silent_at_s=0.2))
    rig.run(800 * MS)
    rear = rig.of(AxisFeedback, axis="rear")
    assert rear and max(m.t_ns for m in rear) <= 200 * MS
    assert max(m.t_ns for m in rig.of(AxisFeedback, axis="steer")) == 800 * MS
    stale = rig.axes.check(rig.t)
    assert [h.source for h in stale if not h.ok] == ["axis/rear"]
    assert any(e[1] == "bike" and e[0] == 200 * MS and "node rear silent" in e[2] for e in rig.bike.events)


def test_motor_error(rig_factory) -> None:
    rig = rig_factory(faults=BikeFaults(motor_error_node="steer", motor_error_at_s=0.3))
    _armed_and_commanded(rig, 600 * MS)
    last = rig.axes.axes["steer"].last_heartbeat
    assert (
        last.axis_state == AxisState.IDLE
        and last.axis_error & AxisError.MOTOR_FAILED
        and last.motor_error_flag
    )
    assert rig.axes.axes["rear"].last_heartbeat.axis_state == AxisState.CLOSED_LOOP_CONTROL
    assert any(
        e[1] == "bike" and e[0] == 300 * MS and "motor error 0x8 on steer" in e[2] for e in rig.bike.events
    )


def test_imu_dropout_stuck_and_bias_step(rig_factory) -> None:
    faults = BikeFaults(
        imu_dropout_at_s=0.1,
        imu_dropout_s=0.05,
        gyro_bias_step_at_s=0.2,
        gyro_bias_step_rad_s=(0.0, 0.0, 0.1),
        imu_stuck_at_s=0.3,
    )
    rig = rig_factory(imu_noise=ZERO_NOISE, io=EXACT_IO, faults=faults)
    ideal = _recorded_ideal_samples(rig)
    _armed_and_commanded(rig, 400 * MS)
    imu = rig.of(ImuSample, imu_index=0)  # the faults' IMU ([io.faults] imu_index, default 0)
    # the other IMU goes on undisturbed: its own stream, noise and bias
    other = rig.of(ImuSample, imu_index=1)
    assert [m.sample_time_ns for m in other] == list(range(0, other[-1].sample_time_ns + 1, 2 * MS))
    assert all(abs(m.gyro_z_rad_s - ideal[m.sample_time_ns].gyro_z_rad_s) < 1e-6 for m in other)
    times = [m.sample_time_ns for m in imu]
    assert not [t for t in times if 100 * MS <= t < 150 * MS] and 98 * MS in times and 150 * MS in times
    for m in imu:
        dz = m.gyro_z_rad_s - ideal[m.sample_time_ns].gyro_z_rad_s
        if m.sample_time_ns < 200 * MS:
            assert abs(dz) < 1e-6
        elif m.sample_time_ns < 300 * MS:
            assert dz == pytest.approx(0.1, abs=1e-6)
    stuck = [m for m in imu if m.sample_time_ns >= 300 * MS]
    assert len(stuck) > 10 and len({(m.gyro_x_rad_s, m.accel_y_m_s2) for m in stuck}) == 1
    assert len({m.sample_time_ns for m in stuck}) == len(stuck)  # times still advance
    texts = [e[2] for e in rig.bike.events if e[1] == "bike"]
    assert (
        any("IMU 0 dropout" in t for t in texts)
        and any("IMU 0 gyro bias step" in t for t in texts)
        and any("IMU 0 stuck" in t for t in texts)
    )


def test_a_silent_then_stuck_motion_capture(rig_factory) -> None:
    faults = BikeFaults(position_silent_at_s=0.1, position_silent_s=0.1, position_stuck_at_s=0.3)
    rig = rig_factory(position=PositionSourceSettings.for_source("mocap"), faults=faults)
    rig.run(450 * MS)
    fixes = rig.of(PositionFix)
    times = [f.sample_time_ns for f in fixes]
    assert not [t for t in times if 100 * MS <= t < 200 * MS] and min(times) < 100 * MS
    assert [t for t in times if 200 * MS <= t < 300 * MS]  # back after the silence
    stuck = [f for f in fixes if f.sample_time_ns >= 300 * MS]
    assert len(stuck) > 5 and len({(f.x_m, f.y_m, f.heading_rad) for f in stuck}) == 1
    assert len({f.sample_time_ns for f in stuck}) == len(stuck)  # times still advance
    texts = [e[2] for e in rig.bike.events if e[1] == "bike"]
    assert any("position source mocap: silent" in t for t in texts)
    assert any("position source mocap: stuck" in t for t in texts)


def test_a_gnss_fix_that_drops_from_rtk_is_no_position_for_the_robot(rig_factory) -> None:
    faults = BikeFaults(gnss_fix_type_at_s=0.3, gnss_fix_type=3)
    rig = rig_factory(position=PositionSourceSettings.for_source("gnss"), faults=faults)
    rig.run(600 * MS)
    times = [f.sample_time_ns for f in rig.of(PositionFix)]
    assert times and max(times) < 300 * MS  # the 3D fixes from 0.3 s on are not decoded as positions
    assert any("position source gnss: fix type 3" in e[2] for e in rig.bike.events)


def test_sttw_bike_reads_the_position_keys_both_ends_share() -> None:
    # sttw bike ignores the robot side's [io] keys, but not the position source's: it emulates what
    # the robot side decodes ([io] position, position_latency_s, mocap_message)
    from dataclasses import fields

    from drivers.hardware_io import HardwareOptions

    hardware_keys = (*(f.name for f in fields(HardwareOptions)), "backend")
    io = {"backend": "hardware", "position": "mocap", "mocap_message": "odometry", "mocap_std_m": 0.003}
    options = VirtualBike.options_from_config(io, run_facts(RunConfig()), hardware_keys)
    assert options.position is not None and options.position.source == "mocap"
    assert options.mocap_message == "odometry"


def test_a_position_fault_needs_its_position_source() -> None:
    with pytest.raises(
        VirtualBikeConfigError, match=r"^\[io\.faults\] position_stuck_at_s: needs a position"
    ):
        VirtualBikeOptions(faults=BikeFaults(position_stuck_at_s=1.0))
    mocap = PositionSourceSettings.for_source("mocap")
    with pytest.raises(VirtualBikeConfigError, match=r'gnss_fix_type_at_s: needs \[io\] position = "gnss"'):
        VirtualBikeOptions(position=mocap, faults=BikeFaults(gnss_fix_type_at_s=1.0))
    with pytest.raises(BikeFaultError, match="position_silent_s"):
        BikeFaults(position_silent_at_s=1.0)
    with pytest.raises(BikeFaultError, match="gnss_fix_type"):
        BikeFaults(gnss_fix_type=9)


def test_watchdog_trips_when_the_master_goes_silent(rig_factory) -> None:
    rig = rig_factory(io=replace(VirtualBikeOptions().io, watchdog_timeout_s=0.2))
    _armed_and_commanded(rig, 300 * MS)
    stopped = rig.t
    rig.run(stopped + 400 * MS)  # no frames from the master
    for name in ("steer", "rear"):
        hb = rig.axes.axes[name].last_heartbeat
        assert hb.axis_state == AxisState.IDLE and hb.axis_error & AxisError.WATCHDOG_TIMER_EXPIRED
    expired = [e for e in rig.bike.events if e[1] == "odrive/steer" and "watchdog" in e[2]]
    assert expired and stopped < expired[0][0] <= stopped + 220 * MS


def test_fault_validation_names_the_key() -> None:
    with pytest.raises(BikeFaultError, match=r"^frame_loss_percent: expected a percentage"):
        BikeFaults(frame_loss_percent=120.0)
    with pytest.raises(BikeFaultError, match="silent_node"):
        BikeFaults(silent_node="middle")
    with pytest.raises(BikeFaultError, match="gyro_bias_step_rad_s"):
        BikeFaults(gyro_bias_step_rad_s=(0.0, 1.0))
    with pytest.raises(BikeFaultError, match="imu_dropout_s"):
        BikeFaults(imu_dropout_at_s=1.0)
    config = RunConfig(io=NamedTable("sim", {"faults": {"corrupt_percent": -1.0}}))
    bus = can.Bus(interface="virtual", channel=f"test-virtual-bike-{next(_channels)}")
    try:
        with pytest.raises(ConfigError, match=r"^\[io\.faults\] corrupt_percent: expected a percentage"):
            _bike_from_config(config, bus, ByteLink.pair()[0])
        bike = VirtualBike(VirtualBikeOptions(), bus, ByteLink.pair()[0])
        with pytest.raises(BikeFaultError, match=r"^\[io\.faults\] frame_delay_ms"):
            bike.set_frame_delay(-1.0)
    finally:
        bus.shutdown()


def test_imus_and_the_faults_imu_index_are_refused_in_one_line(capsys) -> None:
    from sttw_stack.app.cli import main

    with pytest.raises(VirtualBikeConfigError, match=r"^imus: expected 1, 2 or 3 .* got 4$"):
        replace(VirtualBikeOptions().io, imus=4)
    with pytest.raises(
        VirtualBikeConfigError, match=r"^\[io\.faults\] imu_index: expected 0\.\.1 \(\[io\] imus = 2\)"
    ):
        VirtualBikeOptions(faults=BikeFaults(imu_stuck_at_s=1.0, imu_index=2))
    VirtualBikeOptions(faults=BikeFaults(imu_stuck_at_s=1.0, imu_index=1))  # the second of two
    with pytest.raises(BikeFaultError, match=r"^imu_index: expected an IMU index"):
        BikeFaults(imu_index=-1)
    # on the command line: one line, exit 2, before any socket is opened
    assert main(["bike", "--imus", "4"]) == 2
    err = capsys.readouterr().err
    assert err == "sttw: error: --imus: expected 1, 2 or 3 (IMUs on the flight controller), got 4\n"


# ----------------------------------------------------------------------------------------
# Configuration and determinism


def test_from_config_places_like_the_direct_plant() -> None:
    from sim_bridge.plant.sim_io import PlantIO

    config = RunConfig(
        io=NamedTable(
            "sim", {"axes": {"rear": {"node_id": 5}}, "imu_rate_hz": 250.0, "imu": {"latency_ns": 0}}
        )
    )
    config = config.with_overrides(run__seed=7)
    bus = can.Bus(interface="virtual", channel=f"test-virtual-bike-{next(_channels)}")
    try:
        bike = _bike_from_config(config, bus, ByteLink.pair()[0])
        # The direct plant refuses the bike's keys: the same run without them.
        direct = PlantIO.from_config({}, run_facts(config))
        direct.open()
        b, d = bike.truth(), direct.latest_truth()
        for key in (
            "steer_rad",
            "roll_rad",
            "roll_rate_rad_s",
            "yaw_rate_rad_s",
            "front_wheel_rad_s",
            "rear_wheel_rad_s",
        ):
            assert getattr(b, key) == getattr(d, key)
        assert bike.nodes["rear"].node_id == 5 and bike.axes["rear"].gear_ratio == 5.0
        assert bike.fc.imu_rate_hz == 250.0 and bike.fc.noise_table.latency_ns == 0
        with pytest.raises(ConfigError, match=r"^\[io\] imu_rate: unknown key"):
            _bike_from_config(RunConfig(io=NamedTable("sim", {"imu_rate": 1.0})), bus, ByteLink.pair()[0])
        with pytest.raises(ConfigError, match=r"^\[io.axes.steer\] axis 'steer': unknown key 'gear'"):
            _bike_from_config(
                RunConfig(io=NamedTable("sim", {"axes": {"steer": {"gear": 3}}})), bus, ByteLink.pair()[0]
            )
    finally:
        bus.shutdown()


def _scripted_run(rig_factory, seed: int) -> tuple[list, list, tuple]:
    rig = rig_factory(seed=seed, faults=BikeFaults(frame_loss_percent=10.0, corrupt_percent=5.0))
    _armed_and_commanded(rig, 400 * MS)
    rig.run(600 * MS, command=MotorCommand(0, 0.3, -30.0))
    return (
        rig.spied(),
        list(rig.mav_bytes),
        (rig.bike.truth(), rig.bike.frames_dropped, rig.bike.frames_corrupted),
    )


def test_determinism_for_a_seed(rig_factory) -> None:
    first, second = _scripted_run(rig_factory, 11), _scripted_run(rig_factory, 11)
    assert first == second
    other = _scripted_run(rig_factory, 12)
    assert other[0] != first[0] and other[1] != first[1]


def test_on_the_stand_the_frame_stays_and_the_steer_and_wheels_answer_their_motors(rig_factory) -> None:
    """A bring-up stand: frame fixed upright, wheels in the air; the drives move only steer and wheels."""
    rig = rig_factory(stand=True, imu_noise=ZERO_NOISE, io=EXACT_IO)
    start = rig.bike.truth()
    assert rig.bike.released and start.roll_rad == 0.0 and start.rear_normal_n == 0.0
    rig.run(3 * PERIOD_NS)
    rig.arm()
    rig.run(rig.t + 50 * PERIOD_NS, command=MotorCommand(0, 0.2, -20.0))  # 1 s
    truth = rig.bike.truth()
    assert (truth.x_m, truth.y_m, truth.roll_rad, truth.heading_rad) == pytest.approx(
        (start.x_m, start.y_m, 0.0, start.heading_rad), abs=1e-9
    )  # the frame did not move
    assert truth.rear_wheel_rad_s == pytest.approx(-20.0, rel=1e-3)  # a free wheel reaches its speed
    assert truth.steer_rad == pytest.approx(0.2 * 1.0, abs=0.01)  # 1 s at 0.2 rad/s from straight
    assert truth.rear_normal_n == 0.0 and truth.front_normal_n == 0.0  # no tyre touches the floor
    imu = rig.of(ImuSample)[-1]
    assert (imu.accel_x_m_s2, imu.accel_y_m_s2, imu.accel_z_m_s2) == pytest.approx(
        (0.0, 0.0, -9.81), abs=0.05
    )
    assert any("on the stand" in text for _, _, text in rig.bike.events)


# ----------------------------------------------------------------------------------------
# The random schedule of the non-fatal faults (soaks)


def test_the_random_schedule_is_seeded_one_fault_at_a_time_within_its_sizes() -> None:
    def draw(seed: int, n: int = 2000) -> list[RandomFault]:
        schedule = RandomFaultSchedule([seed, 11], 20.0, 5.0, imus=2)
        return [schedule.next_fault() for _ in range(n)]

    faults = draw(3)
    assert faults[:50] == draw(3, 50) and faults[:50] != draw(4, 50)
    assert faults[0].start_ns >= 5 * 10**9
    gaps = [(b.start_ns - a.end_ns) / 1e9 for a, b in zip(faults, faults[1:], strict=False)]
    assert min(gaps) >= MIN_GAP_S
    # the mean gap is the key's (exponential waits: the mean of 2000 within 3 % at 4 sigma)
    assert np.mean(gaps) == pytest.approx(20.0, rel=0.03)
    assert {f.kind for f in faults} == set(RANDOM_FAULT_KINDS) and {f.imu_index for f in faults} == {0, 1}
    for f in faults:
        lo, hi = DURATION_S[f.kind]
        assert lo <= (f.end_ns - f.start_ns) / 1e9 <= hi
        bias = np.abs(f.bias_rad_s)
        assert (sorted(bias) == [0.0, 0.0, BIAS_STEP_RAD_S]) == (f.kind == "gyro-bias-step")
    only = RandomFaultSchedule([0, 11], 5.0, 0.0, imus=1, kinds=("imu-nan",))
    assert {only.next_fault().kind for _ in range(20)} == {"imu-nan"}


def test_random_fault_keys_are_refused_in_one_line() -> None:
    with pytest.raises(
        BikeFaultError, match=r"^random_every_s: expected 0 \(none\) or a mean time .* got 1\.5$"
    ):
        BikeFaults(random_every_s=1.5)
    with pytest.raises(BikeFaultError, match=r"^random_kinds: expected kinds among frame-loss-burst"):
        BikeFaults(random_every_s=10.0, random_kinds=("imu-explodes",))
    with pytest.raises(BikeFaultError, match=r"^random_from_s: expected a time >= 0 s"):
        BikeFaults(random_from_s=-1.0)
    with pytest.raises(VirtualBikeConfigError, match=r"^\[io\.faults\] random_kinds: imu-stuck needs"):
        VirtualBikeOptions(
            io=replace(VirtualBikeOptions().io, imus=1),
            faults=BikeFaults(random_every_s=10.0, random_kinds=("imu-stuck",)),
        )
    # by default the kinds are those the IMU count allows: one IMU never gets stuck
    one = VirtualBikeOptions(
        io=replace(VirtualBikeOptions().io, imus=1), faults=BikeFaults(random_every_s=10.0)
    )
    assert "imu-stuck" not in VirtualBike._random_fault_schedule(one.faults, 0, 1)._kinds


@pytest.mark.parametrize("kind", ["imu-stuck", "frame-loss-burst", "gyro-bias-step"])
def test_a_random_fault_begins_and_ends_when_its_schedule_says(rig_factory, kind: str) -> None:
    faults = BikeFaults(random_every_s=2.5, random_from_s=0.1, random_kinds=(kind,))
    rig = rig_factory(imu_noise=ZERO_NOISE, io=EXACT_IO, faults=faults)
    first = RandomFaultSchedule([0, 11], 2.5, 0.1, 2, (kind,)).next_fault()  # the rig's seed is 0
    ideal = _recorded_ideal_samples(rig)
    _armed_and_commanded(rig, first.end_ns + 300 * MS)
    start, end = first.start_ns, first.end_ns
    during = lambda t: start + 2 * MS < t < end - 2 * MS  # noqa: E731 - a window, off its 1 ms edges
    after = lambda t: end + 2 * MS < t  # noqa: E731
    if kind == "frame-loss-burst":
        received = [m.t_ns for m in rig.of(AxisFeedback, axis="steer")]
        assert not [t for t in received if during(t)] and [t for t in received if after(t)]
    else:
        imu = rig.of(ImuSample, imu_index=first.imu_index)
        if kind == "imu-stuck":
            stuck = {(m.gyro_x_rad_s, m.accel_y_m_s2) for m in imu if during(m.sample_time_ns)}
            live = {(m.gyro_x_rad_s, m.accel_y_m_s2) for m in imu if after(m.sample_time_ns)}
            assert len(stuck) == 1 and len(live) > 10
        else:
            axis = int(np.flatnonzero(first.bias_rad_s)[0])
            names = ("gyro_x_rad_s", "gyro_y_rad_s", "gyro_z_rad_s")
            delta = {
                "during": [
                    getattr(m, names[axis]) - getattr(ideal[m.sample_time_ns], names[axis])
                    for m in imu
                    if during(m.sample_time_ns)
                ],
                "after": [
                    getattr(m, names[axis]) - getattr(ideal[m.sample_time_ns], names[axis])
                    for m in imu
                    if after(m.sample_time_ns)
                ],
            }
            assert np.allclose(delta["during"], first.bias_rad_s[axis], atol=1e-6)
            assert delta["after"] and np.allclose(delta["after"], 0.0, atol=1e-6)
    texts = [e[2] for e in rig.bike.events if e[1] == "bike"]
    assert f"random fault {kind}" in " ".join(texts)
