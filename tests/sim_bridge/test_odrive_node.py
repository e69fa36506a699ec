"""The emulated ODrive node: state machine, watchdog, estop, RTR answers, cyclic rates, the
cascade, faults; a client written like ODrive's own examples; our driver against it.

Buses are python-can ``virtual`` buses in this process; time is simulated (t_ns), never
the wall clock.
"""

from __future__ import annotations

import math
import uuid
from importlib import resources

import can
import cantools
import pytest

from drivers.odrive import cansimple as odrive
from drivers.odrive.axis import AxisConfig, OdriveAxes, joint_to_motor
from drivers.odrive.cansimple import AxisError, AxisState, Cmd, ControlMode
from sim_bridge.bike.odrive_node import EmulatedOdrive, OdriveNodeConfig
from sim_bridge.errors import SimConfigError
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AxisFeedback, MotorCommand, SourceHealth

MS = 1_000_000
NODE = 3


def decoded(frames: list[can.Message]) -> list:
    return [odrive.decode(f) for f in frames]


def heartbeats(frames: list[can.Message]) -> list[odrive.Heartbeat]:
    return [m for m in decoded(frames) if isinstance(m, odrive.Heartbeat)]


def arm(node: EmulatedOdrive, t_ns: int, mode: ControlMode = ControlMode.VELOCITY_CONTROL) -> None:
    node.receive(odrive.encode_set_controller_mode(node.node_id, mode), t_ns)
    node.receive(odrive.encode_set_axis_state(node.node_id, AxisState.CLOSED_LOOP_CONTROL), t_ns)


def test_idle_at_start_ignores_setpoints_and_gives_no_torque() -> None:
    node = EmulatedOdrive(NODE)
    [hb] = heartbeats(node.poll(0))
    assert (hb.axis_state, hb.axis_error) == (AxisState.IDLE, 0)
    node.receive(odrive.encode_set_input_vel(NODE, 5.0, 0.1), 1 * MS)
    node.receive(odrive.encode_set_input_pos(NODE, 2.0, 1.0)[0], 2 * MS)
    state = node.state()
    assert (state.input_pos, state.input_vel, state.input_torque) == (0.0, 0.0, 0.0)
    assert node.torque_nm(0.0, 0.0, 3 * MS) == 0.0 and node.torque_nm(1.0, -3.0, 4 * MS) == 0.0


def test_arm_engages_closed_loop_holding_the_current_position() -> None:
    node = EmulatedOdrive(NODE)
    node.torque_nm(0.75, 0.0, 0)  # the rotor sits at 0.75 turn
    arm(node, 1 * MS, ControlMode.POSITION_CONTROL)
    assert node.axis_state == AxisState.CLOSED_LOOP_CONTROL and node.input_pos == 0.75
    assert node.torque_nm(0.75, 0.0, 2 * MS) == 0.0  # no jump on arming
    [hb] = heartbeats(node.poll(2 * MS))
    assert hb.axis_state == AxisState.CLOSED_LOOP_CONTROL
    assert (1 * MS, "state IDLE -> CLOSED_LOOP_CONTROL") in node.events


def test_frames_for_other_nodes_are_ignored() -> None:
    node = EmulatedOdrive(NODE)
    before = node.state()
    node.receive(odrive.encode_set_axis_state(NODE + 1, AxisState.CLOSED_LOOP_CONTROL), 0)
    node.receive(odrive.encode_estop(NODE + 1), 0)
    assert node.state() == before and node.foreign_frames == 2 and node.events == []


def test_watchdog_expiry_goes_idle_with_the_watchdog_bit_in_the_heartbeat() -> None:
    node = EmulatedOdrive(NODE, OdriveNodeConfig(watchdog_timeout_s=0.5))
    arm(node, 0)
    for t in range(100, 1000, 100):  # fed every 100 ms: stays armed
        node.receive(odrive.encode_set_input_vel(NODE, 1.0), t * MS)
    assert node.axis_state == AxisState.CLOSED_LOOP_CONTROL and node.poll(900 * MS)
    frames = node.poll(1400 * MS)  # 500 ms after the last frame: still in time
    assert heartbeats(frames)[0].axis_state == AxisState.CLOSED_LOOP_CONTROL
    node.poll(1401 * MS)  # 1 ms later: expired
    assert node.axis_state == AxisState.IDLE
    [hb] = heartbeats(node.poll(1500 * MS))  # the next heartbeat says so
    assert hb.axis_state == AxisState.IDLE and hb.axis_error == AxisError.WATCHDOG_TIMER_EXPIRED == 0x800
    assert any("watchdog expired" in text and t == 1400 * MS for t, text in node.events)  # stamped at expiry
    assert node.torque_nm(0.0, 0.0, 1501 * MS) == 0.0
    # The error is latched: re-arming is refused until Clear_Errors.
    arm(node, 1550 * MS)
    assert node.axis_state == AxisState.IDLE and "refused" in node.events[-1][1]
    node.receive(odrive.encode_clear_errors(NODE), 1600 * MS)
    arm(node, 1600 * MS)
    assert node.axis_state == AxisState.CLOSED_LOOP_CONTROL and node.axis_error == 0


def test_watchdog_disabled_with_zero_timeout() -> None:
    node = EmulatedOdrive(NODE, OdriveNodeConfig(watchdog_timeout_s=0.0))
    arm(node, 0)
    node.poll(10_000 * MS)
    assert node.axis_state == AxisState.CLOSED_LOOP_CONTROL and node.axis_error == 0


def test_estop_latches_its_error_and_clear_errors_clears_it() -> None:
    node = EmulatedOdrive(NODE)
    arm(node, 0)
    node.receive(odrive.encode_set_input_vel(NODE, 1.0), 1 * MS)
    node.receive(odrive.encode_estop(NODE), 2 * MS)
    [hb] = heartbeats(node.poll(2 * MS))
    assert hb.axis_state == AxisState.IDLE and hb.axis_error == AxisError.ESTOP_REQUESTED == 0x4000
    assert node.torque_nm(0.0, 0.0, 3 * MS) == 0.0
    arm(node, 4 * MS)
    assert node.axis_state == AxisState.IDLE
    node.receive(odrive.encode_clear_errors(NODE), 5 * MS)
    assert node.axis_error == 0 and node.axis_state == AxisState.IDLE  # clearing does not re-arm
    texts = [text for _, text in node.events]
    assert "estop" in texts and any(t.startswith("errors cleared") for t in texts)


def test_rtr_requests_are_answered_with_data_frames_at_the_next_poll() -> None:
    node = EmulatedOdrive(NODE, OdriveNodeConfig(heartbeat_rate_ms=0, encoder_rate_ms=0, vbus_voltage=36.0))
    arm(node, 0)
    node.receive(odrive.encode_set_input_vel(NODE, 1.0), 0)
    torque = node.torque_nm(0.25, 0.5, 1 * MS)
    for cmd in (Cmd.GET_ENCODER_ESTIMATES, Cmd.GET_IQ, Cmd.GET_BUS_VOLTAGE_CURRENT):
        node.receive(odrive.encode_request(NODE, cmd), 2 * MS)
    enc, iq, bus = decoded(node.poll(2 * MS))
    assert enc == odrive.EncoderEstimates(NODE, 0.25, 0.5)
    assert (
        iq.setpoint_a == pytest.approx(torque / node.config.torque_constant)
        and iq.measured_a == iq.setpoint_a
    )
    assert bus.voltage_v == 36.0 and bus.current_a == pytest.approx(
        torque * 0.5 * 2 * math.pi / 36.0, rel=1e-6
    )
    assert node.poll(3 * MS) == []  # answered once; cyclic frames disabled
    node.receive(
        can.Message(arbitration_id=NODE << 5 | Cmd.SET_INPUT_VEL, is_remote_frame=True, is_extended_id=False),
        4 * MS,
    )
    assert node.bad_frames == 1 and node.poll(5 * MS) == []  # an RTR for a command is no request


@pytest.mark.parametrize(
    "heartbeat_ms, encoder_ms, n_hb, n_enc", [(100, 10, 10, 100), (20, 5, 50, 200), (0, 10, 0, 100)]
)
def test_cyclic_rates_over_one_simulated_second(
    heartbeat_ms: int, encoder_ms: int, n_hb: int, n_enc: int
) -> None:
    node = EmulatedOdrive(NODE, OdriveNodeConfig(heartbeat_rate_ms=heartbeat_ms, encoder_rate_ms=encoder_ms))
    frames = [f for t in range(1000) for f in node.poll(t * MS)]  # polled every 1 ms for 1 s
    cmds = [f.arbitration_id & 0x1F for f in frames]
    assert cmds.count(Cmd.HEARTBEAT) == n_hb and cmds.count(Cmd.GET_ENCODER_ESTIMATES) == n_enc
    assert all(f.arbitration_id >> 5 == NODE and not f.is_extended_id for f in frames)


def test_late_polls_send_one_frame_and_do_not_burst() -> None:
    node = EmulatedOdrive(NODE)
    node.poll(0)
    frames = node.poll(350 * MS)  # 3.5 heartbeat periods late
    assert len(heartbeats(frames)) == 1
    assert heartbeats(node.poll(400 * MS)) == [] and len(heartbeats(node.poll(450 * MS))) == 1


def test_vel_ff_past_its_range_arrives_saturated_not_wrapped() -> None:
    node = EmulatedOdrive(NODE)
    arm(node, 0, ControlMode.POSITION_CONTROL)
    frame, sat = odrive.encode_set_input_pos(NODE, 1.0, 40.0, -50.0)
    assert sat.vel_ff and sat.torque_ff
    node.receive(frame, 1 * MS)
    assert node.input_vel == pytest.approx(32.767) and node.input_torque == pytest.approx(-32.768)
    # What a wrapping encoder would have told the firmware instead: full speed backwards.
    wrapped = int(40.0 / 0.001) & 0xFFFF
    assert wrapped - 0x10000 == -25536


def simulate_rotor(
    node: EmulatedOdrive,
    seconds: float,
    inertia: float,
    friction: float = 0.0,
    t0_ns: int = 0,
    pos: float = 0.0,
    vel: float = 0.0,
) -> tuple[float, float, list[float]]:
    """Explicit-Euler 1-DOF rotor (turns, turns/s) driven by the node at 1 kHz."""
    torques = []
    for k in range(int(seconds * 1000)):
        t = t0_ns + k * MS
        torque = node.torque_nm(pos, vel, t) - friction * vel
        torques.append(torque)
        vel += torque / (inertia * 2 * math.pi) * 1e-3  # Nm / (kg m^2) = rad/s^2 -> turns/s^2
        pos += vel * 1e-3
    return pos, vel, torques


def test_position_cascade_settles_on_the_setpoint_and_respects_vel_limit() -> None:
    node = EmulatedOdrive(NODE, OdriveNodeConfig(watchdog_timeout_s=0.0, vel_limit=2.0))
    arm(node, 0, ControlMode.POSITION_CONTROL)
    node.receive(odrive.encode_set_input_pos(NODE, 1.0)[0], 0)
    vels = []
    pos, vel = 0.0, 0.0
    for k in range(3000):
        torque = node.torque_nm(pos, vel, k * MS)
        vel += torque / (1e-3 * 2 * math.pi) * 1e-3
        pos += vel * 1e-3
        vels.append(vel)
    assert pos == pytest.approx(1.0, abs=1e-3) and abs(vel) < 1e-3
    # Unclamped, pos_gain 20 would ask 20 turns/s at the start; vel_limit holds it near 2
    # (the velocity loop's integrator overshoots a little).
    assert 1.9 < max(vels) < 2.2


def test_torque_is_limited_to_torque_constant_times_current_limit() -> None:
    cfg = OdriveNodeConfig(watchdog_timeout_s=0.0, torque_constant=0.05, current_lim=4.0, vel_limit=100.0)
    node = EmulatedOdrive(NODE, cfg)
    arm(node, 0, ControlMode.VELOCITY_CONTROL)
    node.receive(odrive.encode_set_input_vel(NODE, 100.0), 0)
    assert node.torque_nm(0.0, 0.0, 1 * MS) == pytest.approx(0.2)
    node.receive(odrive.encode_set_limits(NODE, 100.0, 2.0), 2 * MS)  # Set_Limits lowers it
    assert node.torque_nm(0.0, 0.0, 3 * MS) == pytest.approx(0.1)


def test_silent_and_injected_errors_are_faults_with_events() -> None:
    node = EmulatedOdrive(NODE)
    arm(node, 0)
    node.silent = True
    assert node.poll(0) == [] and node.poll(300 * MS) == []
    node.receive(odrive.encode_set_input_vel(NODE, 1.0), 400 * MS)  # it still listens
    assert node.axis_state == AxisState.CLOSED_LOOP_CONTROL
    node.silent = False
    node.inject_error(0x1000, 600 * MS)  # CURRENT_LIMIT_VIOLATION
    [hb] = heartbeats(node.poll(600 * MS))
    assert hb.axis_state == AxisState.IDLE and hb.axis_error == AxisError.MOTOR_FAILED and hb.motor_error_flag
    arm(node, 700 * MS)
    assert node.axis_state == AxisState.IDLE
    texts = [text for _, text in node.events]
    assert texts[2:6] == [
        "fault: silent (stops sending)",
        "fault cleared: sending again",
        "fault: motor error 0x1000 injected",
        "state CLOSED_LOOP_CONTROL -> IDLE (motor error)",
    ]


def test_unknown_requested_state_latches_invalid_state_and_calibration_completes() -> None:
    node = EmulatedOdrive(NODE)
    node.receive(odrive.encode_set_axis_state(NODE, AxisState.FULL_CALIBRATION_SEQUENCE), 0)
    assert node.axis_state == AxisState.IDLE and node.axis_error == 0
    node.receive(odrive.encode_set_axis_state(NODE, 42), 1)
    assert node.axis_error == AxisError.INVALID_STATE


def test_node_refuses_bad_configuration_with_user_errors() -> None:
    with pytest.raises(SimConfigError, match="heartbeat_rate_ms") as err:
        OdriveNodeConfig(heartbeat_rate_ms=-1)
    assert isinstance(err.value, UserError)
    with pytest.raises(SimConfigError, match="current_lim"):
        OdriveNodeConfig(current_lim=0.0)
    with pytest.raises(SimConfigError, match="node_id"):
        EmulatedOdrive(64)
    with pytest.raises(ValueError, match="backwards"):
        node = EmulatedOdrive(NODE, t_ns=10)
        node.poll(5)


# ----------------------------------------------------------------------------------------
# Over a python-can virtual bus


def pump(node: EmulatedOdrive, node_bus: can.BusABC, t_ns: int) -> None:
    """Deliver every queued frame to the node, then send what it has to send."""
    while (msg := node_bus.recv(0)) is not None:
        node.receive(msg, t_ns)
    for frame in node.poll(t_ns):
        node_bus.send(frame)


def test_client_written_like_odrives_examples_drives_the_emulated_axis() -> None:
    """ODrive's python-can + cantools example style, with our DBC's (vendor) names, unchanged."""
    channel = f"odrive-{uuid.uuid4()}"
    client_bus = can.interface.Bus(channel=channel, interface="virtual")
    node_bus = can.interface.Bus(channel=channel, interface="virtual")
    try:
        with resources.as_file(resources.files("drivers.odrive") / "odrive_cansimple.dbc") as path:
            db = cantools.database.load_file(str(path))
        node_id = 7
        node = EmulatedOdrive(node_id)
        inertia, friction = 1e-3, 0.002  # kg m^2; Nm per turn/s (the integrator must remove its error)
        pos = vel = 0.0
        t_ns = 0
        heartbeat_id = node_id << 5 | db.get_message_by_name("Axis0_Heartbeat").frame_id
        encoder_id = node_id << 5 | db.get_message_by_name("Axis0_Get_Encoder_Estimates").frame_id

        def send(name: str, signals: dict) -> None:
            msg = db.get_message_by_name(name)
            data = msg.encode(signals)
            client_bus.send(
                can.Message(arbitration_id=msg.frame_id | node_id << 5, is_extended_id=False, data=data)
            )

        def step() -> list[can.Message]:
            """One simulated millisecond: the node, the rotor, and what the client receives."""
            nonlocal t_ns, pos, vel
            pump(node, node_bus, t_ns)
            torque = node.torque_nm(pos, vel, t_ns) - friction * vel
            vel += torque / (inertia * 2 * math.pi) * 1e-3
            pos += vel * 1e-3
            t_ns += MS
            received = []
            while (msg := client_bus.recv(0)) is not None:
                received.append(msg)
            return received

        def wait_for_state(state: str, limit_ms: int = 500) -> None:
            for _ in range(limit_ms):
                for msg in step():
                    if msg.arbitration_id == heartbeat_id:
                        # Axis_State decodes to a NamedSignalValue: compare with its name.
                        if db.decode_message("Axis0_Heartbeat", msg.data)["Axis_State"] == state:
                            return
            raise AssertionError(f"no heartbeat with Axis_State {state}")

        wait_for_state("IDLE")
        send("Axis0_Set_Limits", {"Velocity_Limit": 10.0, "Current_Limit": 10.0})
        send("Axis0_Set_Controller_Mode", {"Control_Mode": "VELOCITY_CONTROL", "Input_Mode": "PASSTHROUGH"})
        send("Axis0_Set_Axis_State", {"Axis_Requested_State": 8})
        wait_for_state("CLOSED_LOOP_CONTROL")
        target = 3.0
        velocities = []
        for k in range(1500):
            if k % 10 == 0:  # 100 Hz setpoints also feed the watchdog
                send("Axis0_Set_Input_Vel", {"Input_Vel": target, "Input_Torque_FF": 0.0})
            for msg in step():
                if msg.arbitration_id == encoder_id:
                    velocities.append(
                        db.decode_message("Axis0_Get_Encoder_Estimates", msg.data)["Vel_Estimate"]
                    )
        assert len(velocities) == pytest.approx(150, abs=2)  # 10 ms cyclic encoder frames
        assert velocities[-1] == pytest.approx(target, rel=0.01)
        assert all(v == pytest.approx(target, rel=0.02) for v in velocities[-50:])
        assert velocities[0] < 0.5 * target  # it really accelerated from rest
        # Stop talking: the watchdog takes the axis to IDLE and says so.
        for _ in range(700):
            step()
        wait_for_state("IDLE")
        error = db.decode_message(
            "Axis0_Heartbeat", node.poll(t_ns + 100 * MS)[0].data, decode_choices=False
        )["Axis_Error"]
        assert error == 0x800
    finally:
        client_bus.shutdown()
        node_bus.shutdown()


def test_our_driver_against_emulated_nodes_on_a_virtual_bus() -> None:
    steer = AxisConfig("steer", 1, 8.0, -1, "position", max_velocity_rad_s=4.0, max_angle_rad=0.6)
    rear = AxisConfig("rear", 2, 1.0, 1, "velocity", max_velocity_rad_s=60.0)
    axes = OdriveAxes([steer, rear])
    nodes = {
        1: EmulatedOdrive(1, OdriveNodeConfig(vel_limit=40.0, current_lim=40.0)),
        2: EmulatedOdrive(2, OdriveNodeConfig(vel_limit=40.0, current_lim=40.0)),
    }
    rotor = {1: [0.0, 0.0], 2: [0.0, 0.0]}
    channel = f"odrive-{uuid.uuid4()}"
    host_bus = can.Bus(channel=channel, interface="virtual")
    node_bus = can.Bus(channel=channel, interface="virtual")
    received: list = []
    try:

        def tick(t_ns: int) -> None:
            while (msg := node_bus.recv(0)) is not None:
                for node in nodes.values():
                    node.receive(msg, t_ns)
            for nid, node in nodes.items():
                pos, vel = rotor[nid]
                torque = node.torque_nm(pos, vel, t_ns)
                vel += torque / (1e-3 * 2 * math.pi) * 1e-3
                rotor[nid] = [pos + vel * 1e-3, vel]
                for frame in node.poll(t_ns):
                    node_bus.send(frame)
            while (msg := host_bus.recv(0)) is not None:
                received.extend(axes.receive(msg, t_ns))

        for frame in axes.arm_frames():
            host_bus.send(frame)
        t = 0
        for k in range(2000):  # 2 s: steer at +0.5 rad/s for 1 s, rear wheel at -20 rad/s
            if k % 10 == 0:
                result = axes.command(MotorCommand(t, 0.5 if k < 1000 else 0.0, -20.0), 0.01)
                for frame in result.frames:
                    host_bus.send(frame)
            tick(t)
            t += MS
        feedback = {m.axis: m for m in received if isinstance(m, AxisFeedback)}
        health = [m for m in received if isinstance(m, SourceHealth)]
        assert feedback["steer"].position_rad == pytest.approx(0.5, abs=0.01)
        assert feedback["steer"].axis_state == AxisState.CLOSED_LOOP_CONTROL
        assert feedback["rear"].velocity_rad_s == pytest.approx(-20.0, rel=0.01)
        assert rotor[2][1] == pytest.approx(joint_to_motor(rear, -20.0), rel=0.01)  # in motor units
        assert rotor[1][0] == pytest.approx(joint_to_motor(steer, 0.5), abs=0.02)
        assert health and all(h.ok for h in health[-4:]) and axes.bad_frames == 0
        # Safe stop: both axes go IDLE and report it.
        for frame in axes.disarm_frames():
            host_bus.send(frame)
        for _ in range(200):
            tick(t)
            t += MS
        assert {n.axis_state for n in nodes.values()} == {AxisState.IDLE}
        assert received[-1].axis_state == AxisState.IDLE
    finally:
        host_bus.shutdown()
        node_bus.shutdown()


def test_a_setpoint_beyond_the_limits_is_clamped_by_the_cascade_as_the_firmware_does() -> None:
    """A corrupted setpoint (a byte flipped past the CRC) is not refused: firmware 0.5.6's CAN Simple
    callbacks store input_vel / input_torque as they come and Controller::update clamps vel_des to
    vel_limit and the torque to the current limit. The emulation does the same, so a corrupted
    setpoint drives the axis at its limits for one setpoint period (what the stack's controlled
    stop on implausible values is for)."""
    cfg = OdriveNodeConfig(watchdog_timeout_s=0.0, torque_constant=0.05, current_lim=4.0, vel_limit=10.0)
    node = EmulatedOdrive(NODE, cfg)
    arm(node, 0, ControlMode.VELOCITY_CONTROL)
    node.receive(odrive.encode_set_input_vel(NODE, -2.8e7), 0)  # a flipped exponent byte
    assert node.state().input_vel == pytest.approx(-2.8e7)  # taken as it came
    # vel_des clamped to -vel_limit: vel_gain * (-10 - 9.9) = -3.3 Nm > the 0.2 Nm limit -> -0.2
    assert node.torque_nm(0.0, 9.9, 1 * MS) == pytest.approx(-0.2)
    assert node.torque_nm(0.0, -9.99, 2 * MS) == pytest.approx(
        cfg.vel_gain * -0.01, abs=1e-9
    )  # at the limit: ~0
    node.receive(odrive.encode_set_input_vel(NODE, 0.0, torque_ff_nm=27.9), 3 * MS)
    assert node.torque_nm(0.0, 0.0, 4 * MS) == pytest.approx(
        0.2
    )  # a wild torque feed-forward: the current limit


def test_pos_filter_and_vel_ramp_ignore_the_torque_feed_forward_and_smooth_the_input() -> None:
    """Firmware 0.5.x Controller::update: POS_FILTER runs input_pos / input_vel through a critically
    damped 2nd-order filter (ki = 2 bandwidth, kp = ki^2 / 4) and makes its own torque feed-forward
    (acceleration x inertia, 0 here); VEL_RAMP moves the velocity setpoint at most vel_ramp_rate x dt
    per update. Neither passes input_torque: a garbled torque_ff byte does nothing."""
    cfg = OdriveNodeConfig(
        watchdog_timeout_s=0.0,
        torque_constant=0.05,
        current_lim=4.0,
        vel_limit=10.0,
        input_filter_bandwidth=20.0,
    )
    node = EmulatedOdrive(NODE, cfg)
    node.receive(odrive.encode_set_controller_mode(NODE, ControlMode.POSITION_CONTROL, 3), 0)
    node.receive(odrive.encode_set_axis_state(NODE, AxisState.CLOSED_LOOP_CONTROL), 0)
    node.torque_nm(0.0, 0.0, 0)
    node.receive(odrive.encode_set_input_pos(NODE, 0.0, 0.0, 27.9)[0], 0)  # a wild torque_ff, at rest
    assert node.torque_nm(0.0, 0.0, 1 * MS) == pytest.approx(0.0, abs=1e-12)  # ignored (PASSTHROUGH: 0.2)
    # a step of the input position: the setpoint follows it as the filter does, not at once
    node.receive(odrive.encode_set_input_pos(NODE, 1.0, 0.0, 0.0)[0], 1 * MS)
    for k in range(2, 52):  # 50 ms at 1 ms: 1 - (1 + w t) exp(-w t) at w t = 1.0 -> 0.26
        node.torque_nm(0.0, 0.0, k * MS)
    assert node.pos_setpoint == pytest.approx(1.0 - 2.0 * math.exp(-1.0), abs=0.02)
    ramp = EmulatedOdrive(NODE, OdriveNodeConfig(watchdog_timeout_s=0.0, vel_ramp_rate=100.0, vel_limit=10.0))
    ramp.receive(odrive.encode_set_controller_mode(NODE, ControlMode.VELOCITY_CONTROL, 2), 0)
    ramp.receive(odrive.encode_set_axis_state(NODE, AxisState.CLOSED_LOOP_CONTROL), 0)
    ramp.torque_nm(0.0, 0.0, 0)
    ramp.receive(odrive.encode_set_input_vel(NODE, -2.8e7, 27.9), 0)  # a flipped exponent byte, a wild ff
    for k in range(1, 21):  # one setpoint period: 20 ms
        ramp.torque_nm(0.0, 0.0, k * MS)
    assert ramp.vel_setpoint == pytest.approx(-100.0 * 0.020) and ramp.torque_setpoint == 0.0
    assert not any("emulated as PASSTHROUGH" in text for _, text in node.events + ramp.events)


def test_our_driver_switches_the_steer_to_torque_control_and_the_node_applies_the_torque() -> None:
    # The free-steer exit (sttw_stack.loop.failsafe.ExitManoeuvre): Set_Controller_Mode TORQUE_CONTROL
    # once, then Set_Input_Vel whose float32 Torque_FF firmware 0.5.6 takes as input_torque in that
    # mode; the joint torque becomes the motor torque through the gear ratio and direction.
    steer = AxisConfig("steer", 1, 8.0, -1, "position", max_velocity_rad_s=4.0, max_angle_rad=0.6)
    rear = AxisConfig("rear", 2, 1.0, 1, "velocity", max_velocity_rad_s=60.0)
    axes = OdriveAxes([steer, rear])
    node = EmulatedOdrive(1, OdriveNodeConfig(vel_limit=40.0, current_lim=40.0))
    for frame in axes.arm_frames():
        node.receive(frame, 0)
    assert node.control_mode == ControlMode.POSITION_CONTROL
    first = axes.command(MotorCommand(MS, 0.3, -20.0), 0.01, steer_torque_nm=0.4)
    second = axes.command(MotorCommand(2 * MS, 0.3, -20.0), 0.01, steer_torque_nm=-0.2)
    kinds = [type(m).__name__ for m in decoded(list(first.frames))]
    assert kinds == ["SetControllerMode", "SetInputVel", "SetInputVel"]  # the mode once, then the rear
    assert [type(m).__name__ for m in decoded(list(second.frames))] == ["SetInputVel", "SetInputVel"]
    assert math.isnan(first.applied.steer_rate_rad_s)
    assert first.applied.rear_wheel_rad_s == pytest.approx(-20.0)
    assert first.per_axis["steer"].applied == pytest.approx(0.4)
    for frame in first.frames:
        node.receive(frame, MS)
    assert node.control_mode == ControlMode.TORQUE_CONTROL
    assert node.torque_nm(0.0, 0.0, 3 * MS) == pytest.approx(0.4 / (8.0 * -1))  # motor N m
    for frame in second.frames:
        node.receive(frame, 4 * MS)
    assert node.torque_nm(0.0, 0.0, 5 * MS) == pytest.approx(-0.2 / (8.0 * -1))
    # arming again returns the drive to its configured mode
    arming = decoded(axes.arm_frames())
    assert arming[0].control_mode == ControlMode.POSITION_CONTROL and not axes.axes["steer"].torque_mode
