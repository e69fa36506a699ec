"""HardwareIO against emulated ODrive nodes and an emulated flight controller, over a real python-can
virtual bus and real MAVLink 2 bytes (no plant: a scripted rig stands in for the robot's motion)."""

from __future__ import annotations

import itertools
import socket
import struct

import can
import pytest

from drivers.can_link import CanBusOptions, CanConfigError, CanLink, open_can_link
from drivers.hardware_io import ArmError, HardwareIO, HardwareOptions
from drivers.mavlink.imu import ByteLink
from drivers.odrive.axis import OdriveConfigError, axes_from_tables, joint_to_motor, motor_to_joint
from drivers.odrive.cansimple import AxisState
from sim_bridge.bike.flight_controller import EmulatedFlightController
from sim_bridge.bike.imu_noise import NoiseTable
from sim_bridge.bike.odrive_node import EmulatedOdrive, OdriveNodeConfig
from sttw_stack.app.config import ConfigError
from sttw_stack.core.clock import ManualClock
from sttw_stack.core.msgs import AttitudeSample, AxisFeedback, CanFrame, ImuSample, MotorCommand, SourceHealth

_channels = itertools.count()
QUIET = NoiseTable(
    0.0,
    0.0,
    0.0,
    0.0,
    latency_ns=0,
    attitude_wander_std_rad=0.0,
    attitude_white_std_rad=0.0,
    attitude_rate_std_rad_s=0.0,
)


class Rig:
    """Emulated nodes + flight controller on the far end of the bus and the byte link, stepped at 1 ms.

    Each joint follows its node's setpoint ideally (position axes jump to input_pos, velocity
    axes to input_vel): enough to see the frames' values, units and signs end to end.
    """

    def __init__(self, axes):
        channel = f"hwio-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.hw_bus = can.Bus(interface="virtual", channel=channel)
        config = OdriveNodeConfig(vel_limit=1000.0, current_lim=50.0)
        self.axes = {c.name: c for c in axes}
        self.nodes = {c.name: EmulatedOdrive(c.node_id, config) for c in axes}
        self.joint = {
            name: [0.3 if name == "steer" else 0.0, -20.0 if name != "steer" else 0.0] for name in self.nodes
        }
        self.fc = EmulatedFlightController(noise=QUIET, imu_rate_hz=500, attitude_rate_hz=100)
        self.link_hw, self.link_fc = ByteLink.pair()
        self.clock = ManualClock()
        self.t_ns = 0
        #: applied to every frame the nodes receive (a node garbling its input past the CRC)
        self.garble = lambda msg: msg

    def step(self, ms: int = 1):
        for _ in range(ms):
            while (msg := self.bus.recv(0)) is not None:
                msg = self.garble(msg)
                for node in self.nodes.values():
                    node.receive(msg, self.t_ns)
            while chunk := self.link_fc.recv():
                self.fc.incoming(chunk, self.t_ns)
            for name, node in self.nodes.items():
                cfg, (pos, vel) = self.axes[name], self.joint[name]
                state = node.state()
                if state.axis_state == AxisState.CLOSED_LOOP_CONTROL:
                    if cfg.control_mode == "position":
                        pos = motor_to_joint(cfg, state.input_pos)
                    elif cfg.control_mode == "velocity":
                        vel = motor_to_joint(cfg, state.input_vel)
                pos += vel * 1e-3 if cfg.control_mode != "position" else 0.0
                self.joint[name] = [pos, vel]
                node.torque_nm(joint_to_motor(cfg, pos), joint_to_motor(cfg, vel), self.t_ns)
                for out in node.poll(self.t_ns):
                    self.bus.send(out)
            imu = ImuSample(self.t_ns, self.t_ns, 1, 0.01, 0.0, 1.5, 0.0, 0.0, -9.81)
            att = AttitudeSample(self.t_ns, self.t_ns, 1, 0.25, 0.0, 0.0, 0.0, 0.0, 1.5)
            self.fc.sample(self.t_ns, imu, att)
            self.link_fc.send(self.fc.outgoing())
            self.t_ns += 1_000_000
        self.clock.set(self.t_ns)

    def close(self):
        self.bus.shutdown()


@pytest.fixture
def rig():
    axes = axes_from_tables(None)
    r = Rig(axes)
    hw = HardwareIO(
        HardwareOptions(),
        axes,
        period_s=0.02,
        clock=r.clock,
        can_link=CanLink(r.hw_bus),
        mavlink_transport=r.link_hw,
    )
    hw.open()
    yield r, hw
    hw.close()
    r.close()


def test_sensors_arrive_in_si_units_with_the_papers_signs(rig):
    r, hw = rig
    r.step(200)
    frame = hw.read()
    axes = {m.axis: m for m in frame.of_type(AxisFeedback)}
    assert set(axes) == {"steer", "rear", "front"}
    assert axes["steer"].position_rad == pytest.approx(0.3, abs=1e-6)
    assert axes["rear"].velocity_rad_s == pytest.approx(-20.0, rel=1e-6)  # forward rolling is negative
    imus = frame.of_type(ImuSample)
    assert len(imus) >= 50  # the requested 500 Hz reached the FC during the 0.2 s
    assert imus[-1].gyro_z_rad_s == pytest.approx(1.5, rel=1e-6)
    assert imus[-1].accel_z_m_s2 == pytest.approx(-9.81, rel=1e-6)
    assert frame.of_type(AttitudeSample)[-1].roll_rad == pytest.approx(0.25, rel=1e-6)
    assert all(m.t_ns == r.t_ns for m in frame.messages)  # receive time on the injected clock
    assert frame.of_type(CanFrame)  # raw frames for the log
    assert {h.source for h in frame.of_type(SourceHealth)} >= {"axis/steer", "axis/rear", "axis/front"}


def test_arm_write_and_safe_stop_drive_the_axes(rig):
    r, hw = rig
    r.step(50)
    hw.read()
    assert hw.has_encoders() and not hw.armed
    ignored = hw.write(MotorCommand(0, 1.0, -30.0))  # before arming: the drives ignore it
    r.step(100)
    hw.read()
    assert r.joint["rear"][1] == -20.0
    hw.arm(timeout_s=5.0, wait=lambda: r.step(1))
    assert hw.armed
    assert hw.read().of_type(AxisFeedback)  # what arrived while arming is not lost
    applied = hw.write(MotorCommand(r.t_ns, 1.0, -30.0))
    assert applied.steer_rate_rad_s == pytest.approx(1.0, abs=2e-3)  # Vel_FF carries 0.001 turn/s steps
    assert applied.rear_wheel_rad_s == pytest.approx(-30.0, rel=1e-6)
    r.step(30)
    frame = hw.read()
    axes = {m.axis: m for m in frame.of_type(AxisFeedback)}
    assert axes["rear"].velocity_rad_s == pytest.approx(-30.0, rel=1e-5)
    # the setpoint sent is the period's midpoint of the 1 rad/s ramp (see SteerSetpoint)
    assert axes["steer"].position_rad == pytest.approx(0.3 + 0.5 * 1.0 * 0.02, abs=1e-4)
    hw.safe_stop()
    r.step(200)
    hw.read()
    assert all(n.state().axis_state == AxisState.IDLE for n in r.nodes.values())
    assert ignored.rear_wheel_rad_s == pytest.approx(-30.0)


def test_arming_names_the_axis_that_does_not_answer(rig):
    r, hw = rig
    r.nodes["rear"].silent = True
    with pytest.raises(ArmError, match="axis 'rear' \\(node 1\\)"):
        hw.arm(timeout_s=0.3, wait=lambda: r.step(1))


def test_arming_is_sent_again_after_a_set_axis_state_the_drive_read_garbled(rig):
    # Measured in the corruption case (seed 5): Set_Axis_State(CLOSED_LOOP_CONTROL = 8) reached the
    # steer drive as 196616 (one byte flipped past the CRC); the firmware latches INVALID_STATE and
    # stays IDLE. Arming again (Clear_Errors first: that error is the garbled request's) arms it.
    r, hw = rig
    garbled = []

    def garble(msg):
        if not garbled and msg.arbitration_id == (0 << 5) | 0x07:  # the steer's Set_Axis_State
            garbled.append(msg)
            return can.Message(
                arbitration_id=msg.arbitration_id, data=struct.pack("<I", 196616), is_extended_id=False
            )
        return msg

    r.garble = garble
    r.step(50)
    hw.arm(timeout_s=5.0, wait=lambda: r.step(1))
    assert garbled and hw.armed
    events = [text for _, text in r.nodes["steer"].events]
    assert any("invalid requested state" in e for e in events) and any("errors cleared" in e for e in events)
    assert r.nodes["rear"].state().axis_state == AxisState.CLOSED_LOOP_CONTROL  # fed meanwhile, not expired


def test_arming_again_never_clears_a_drive_fault(rig):
    r, hw = rig
    r.nodes["steer"].inject_error(0x1000)  # a motor error: MOTOR_FAILED latched, the axis IDLE
    r.step(50)
    with pytest.raises(ArmError, match="axis 'steer' \\(state 1\\)"):
        hw.arm(timeout_s=0.8, wait=lambda: r.step(1))
    assert not any("errors cleared" in text for _, text in r.nodes["steer"].events)


def test_a_garbled_frame_is_counted_and_changes_nothing(rig):
    r, hw = rig
    r.step(50)
    hw.read()
    before = hw.axes.axes["steer"].last_feedback
    r.bus.send(can.Message(arbitration_id=(0 << 5) | 0x09, data=b"\x01\x02", is_extended_id=False))  # short
    frame = hw.read()
    assert hw.counters["can_bad_frames"] == 1 and not frame.of_type(AxisFeedback)
    assert hw.axes.axes["steer"].last_feedback == before


def test_bad_axis_and_bus_configurations_are_one_line_errors():
    with pytest.raises(
        OdriveConfigError, match=r"\[io.axes.steer\] axis .steer.: direction must be \+1 or -1"
    ):
        axes_from_tables({"steer": {"direction": 2}})
    with pytest.raises(CanConfigError, match="can_channel: udp_multicast needs an IPv4 multicast group"):
        CanBusOptions("udp_multicast", "ff02::1")
    with pytest.raises(CanConfigError, match="cannot open the bus"):
        open_can_link(CanBusOptions("socketcan", "can0"))  # no SocketCAN in this kernel / no device


def test_multicast_bus_stays_on_this_host_and_drops_its_own_frames():
    group = "239.74.163.77"
    a = open_can_link(CanBusOptions("udp_multicast", group, port=43177))
    b = open_can_link(CanBusOptions("udp_multicast", group, port=43177))
    try:
        sock = a.bus._multicast._socket
        assert struct.unpack("@I", sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 4))[0] == 0
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4) == socket.inet_aton("127.0.0.1")
        a.send(can.Message(arbitration_id=0x29, data=b"\x00" * 8, is_extended_id=False))
        got = b.recv(2.0)
        assert got is not None and got.arbitration_id == 0x29
        assert a.recv(0.2) is None and a.own_dropped == 1  # its own frame came back and was dropped
    finally:
        a.shutdown()
        b.shutdown()


def test_the_shipped_robot_and_virtual_bike_configurations_build_a_hardware_io():
    from sttw_stack.app.config import load_config
    from sttw_stack.app.plugins import io_from_config

    robot = io_from_config(load_config("robot"))
    assert robot.options.can_interface == "socketcan" and robot.period_s == 0.02
    assert {c.name: c.node_id for c in robot.axis_configs} == {"steer": 0, "rear": 1, "front": 2}
    bike = io_from_config(load_config("virtual-bike"))
    assert bike.options.can.interface == "udp_multicast" and bike.options.mavlink.startswith(
        "udpin:127.0.0.1"
    )


def test_unknown_hardware_keys_are_named():
    from sttw_stack.app.config import parse_config
    from sttw_stack.app.plugins import io_from_config

    config = parse_config({"io": {"backend": "hardware", "can_chanel": "can0"}}, "r.toml")
    with pytest.raises(ConfigError, match=r"\[io\] can_chanel: unknown key"):
        io_from_config(config)


def test_open_waits_for_a_silent_vehicle_with_one_line_then_names_each_silent_link(free_udp_port):
    """Nothing answers on real sockets (udp_multicast on loopback, MAVLink udpin): one progress line,
    then after [io] vehicle_timeout_s one error naming both links, and the sockets are closed."""
    import time

    from drivers.hardware_io import VehicleSilentError

    group, can_port, mav_port = "239.74.163.78", free_udp_port(), free_udp_port()
    options = HardwareOptions(
        can_interface="udp_multicast",
        can_channel=group,
        can_port=can_port,
        mavlink=f"udpin:127.0.0.1:{mav_port}",
        vehicle_timeout_s=0.8,
    )
    lines: list[str] = []
    hw = HardwareIO(options, announce=lines.append)
    start = time.monotonic()
    with pytest.raises(VehicleSilentError) as exc:
        hw.open()
    assert 0.8 <= time.monotonic() - start < 5.0
    assert lines == [
        f"waiting for the vehicle's frames (MAVLink udpin:127.0.0.1:{mav_port}, CAN udp_multicast "
        f"{group} port {can_port}; up to 0.8 s) ..."
    ]
    assert str(exc.value) == (
        f"no frames from the vehicle within 0.8 s ([io] vehicle_timeout_s): no MAVLink frame from the flight "
        f"controller on udpin:127.0.0.1:{mav_port}; no CAN frame from steer (node 0), rear (node 1), front "
        f"(node 2) on udp_multicast {group} port {can_port} (is `sttw bike` running, the robot powered?)"
    )
    assert hw.can is None and hw.mavlink is None  # closed: the port is free again
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", mav_port))
    with pytest.raises(ConfigError, match="vehicle_timeout_s: expected a positive number"):
        HardwareOptions(vehicle_timeout_s=0.0)
