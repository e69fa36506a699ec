"""Pre-arm checks, arming / disarming and Estop against the real emulated ODrive nodes and flight
controller in this process (FramesIO: the virtual bike on a python-can ``virtual`` bus and an
in-memory MAVLink link, behind the robot's own HardwareIO).

Each failing case injects one fault into the bike and asserts that the pre-arm report fails
exactly the check a user would need to read, with its reason, and that no node left IDLE.
"""

from __future__ import annotations

import json
import os
import pty
import time

import pytest

from drivers.odrive.cansimple import AxisError, AxisState
from sttw_stack.app.config import ConfigError, load_config, parse_config
from sttw_stack.app.plugins import estimator_from_config, io_from_config
from sttw_stack.app.run import prearm_checks
from sttw_stack.loop.estop import EstopSwitch, KeyReader

AXES = ("steer", "rear", "front")


def _frames_config(io=None, safety=None, controller=None, estimator="sensors"):
    """The shipped steady drift through the frames back-end, with [io] / [safety] / [controller] keys
    added."""
    base = load_config("steady-drift")
    doc = base.to_document()
    doc["io"] = {**doc["io"], "backend": "frames", **(io or {})}
    doc["safety"] = {**doc["safety"], **(safety or {})}
    doc["controller"] = {**doc["controller"], **(controller or {})}
    doc["estimator"] = {"name": estimator}
    return parse_config(doc, "test.toml")


@pytest.fixture
def frames():
    """open(config) -> (FramesIO, estimator), both closed at teardown."""
    opened = []

    def open_(config):
        io = io_from_config(config)
        io.open()
        opened.append(io)
        estimator = estimator_from_config(config, io)
        return io, estimator

    yield open_
    for io in opened:
        io.close()


def _failed(report) -> list[str]:
    return [c.name for c in report.checks if c.status == "fail"]


def _all_idle(io) -> bool:
    return all(io.bike.nodes[a].axis_state == AxisState.IDLE for a in AXES)


def test_every_prearm_check_passes_against_the_bike_held_in_its_drift(frames):
    config = _frames_config()
    io, estimator = frames(config)
    report = prearm_checks(config, io, estimator)
    assert report.passed, report.table()
    names = [c.name for c in report.checks]
    for name in (
        "steer: heartbeat",
        "rear: state",
        "front: bus voltage",
        "imu: HIGHRES_IMU rate",
        "imu: ATTITUDE rate",
        "pose: roll",
        "pose: steer",
        "limits: steer angle",
        "limits: steer rate",
        "limits: rear wheel",
        "can: plausibility",
        "estimator",
    ):
        assert name in names
    # "auto" on the in-process bike means its held drift: the drift's signs were checked
    assert "counter-steer" in report.by_name("pose: steer").detail
    assert "'sensors': valid" in report.by_name("estimator").detail
    assert _all_idle(io) and not io.bike.released  # listening only
    json.dumps(report.to_dict())


@pytest.mark.parametrize(
    "io_keys, safety, controller, check, reason",
    [
        (
            {"faults": {"silent_node": "rear", "silent_at_s": 0.0}},
            {},
            {},
            "rear: heartbeat",
            "no heartbeat from node 1",
        ),
        (
            {"faults": {"motor_error_node": "steer", "motor_error_at_s": 0.0}},
            {},
            {},
            "steer: state",
            "motor error flag",
        ),
        ({"bus_voltage_v": 9.0}, {}, {}, "front: bus voltage", "9.00 V"),
        (
            {"faults": {"imu_dropout_at_s": 0.3, "imu_dropout_s": 0.5}},
            {},
            {},
            "imu: HIGHRES_IMU rate",
            "requested 500 Hz",
        ),
        ({}, {"prearm_pose": "upright"}, {}, "pose: roll", "tilted"),
        (
            {"axes": {"steer": {"max_angle_rad": 1.0}}},
            {},
            {},
            "limits: steer angle",
            "beyond the fork's range",
        ),
        (
            {},
            {},
            {"u_min": [-6.0, -300.0], "u_max": [6.0, 300.0]},
            "limits: rear wheel",
            "the drive would clip the plan",
        ),
        ({"faults": {"corrupt_percent": 20.0}}, {}, {}, "can: plausibility", "refused as implausible"),
    ],
    ids=[
        "silent-node",
        "motor-error",
        "low-bus-voltage",
        "imu-dropout",
        "tilted",
        "steer-beyond-fork",
        "mpc-beyond-drive",
        "corrupting-bus",
    ],
)
def test_each_fault_fails_its_own_prearm_check_with_its_reason(
    frames, io_keys, safety, controller, check, reason
):
    config = _frames_config(io_keys, safety, controller)
    io, estimator = frames(config)
    report = prearm_checks(config, io, estimator)
    assert not report.passed
    assert check in _failed(report), report.table()
    assert reason in report.by_name(check).detail, report.by_name(check)
    assert any(line.startswith(f"{check}: ") and reason in line for line in report.failures())
    assert _all_idle(io)


def test_a_low_bus_voltage_fails_every_node_and_nothing_else(frames):
    config = _frames_config({"bus_voltage_v": 9.0})
    report = prearm_checks(config, *frames(config))
    assert _failed(report) == [f"{a}: bus voltage" for a in AXES], report.table()


def test_an_estimator_without_sensors_fails_the_estimator_check(frames):
    """The IMU silent for the whole window: rates, gravity and the estimator fail (the EKF never starts)."""
    config = _frames_config({"faults": {"imu_dropout_at_s": 0.0, "imu_dropout_s": 5.0}}, estimator="ekf")
    report = prearm_checks(config, *frames(config))
    assert "estimator" in _failed(report), report.table()
    assert report.by_name("estimator").detail.startswith("'ekf': ")


def test_a_pose_of_any_skips_the_pose_and_stand_skips_only_the_wheels(frames):
    config = _frames_config(safety={"prearm_pose": "any"})
    report = prearm_checks(config, *frames(config))
    assert report.by_name("pose").status == "skip" and report.passed, report.table()
    config = _frames_config(safety={"prearm_pose": "stand"})
    report = prearm_checks(config, *frames(config))
    assert report.by_name("pose: wheels").status == "skip"
    assert "pose: roll" in _failed(report)  # held leaning 20.8 deg: not on a stand


def test_bad_safety_keys_are_one_line_errors():
    with pytest.raises(ConfigError, match=r"test.toml: \[safety\] prearm_pose: expected one of"):
        _frames_config(safety={"prearm_pose": "sideways"})
    with pytest.raises(ConfigError, match=r"\[safety\] prearm_window_s: expected a positive number"):
        _frames_config(safety={"prearm_window_s": 0.0})
    with pytest.raises(ConfigError, match=r"\[safety\] nonsense: unknown key"):
        _frames_config(safety={"nonsense": 1})


def test_arming_closes_the_loop_on_every_commanded_node_and_disarming_returns_them_to_idle(frames):
    io, _ = frames(_frames_config())
    io.arm()
    nodes = io.bike.nodes
    assert nodes["steer"].axis_state == AxisState.CLOSED_LOOP_CONTROL
    assert nodes["rear"].axis_state == AxisState.CLOSED_LOOP_CONTROL
    assert nodes["front"].axis_state == AxisState.IDLE  # an encoder axis is never armed
    io.safe_stop()
    states = io.confirm_idle()
    assert states == {a: "IDLE" for a in AXES}  # from the nodes' own heartbeats
    assert _all_idle(io)
    assert all(nodes[a].axis_error == 0 for a in AXES)  # a disarm latches nothing: re-arming works
    io.arm()
    assert nodes["steer"].axis_state == AxisState.CLOSED_LOOP_CONTROL


def test_estop_idles_every_node_and_latches_until_cleared(frames):
    io, _ = frames(_frames_config())
    io.arm()
    switch = EstopSwitch()
    switch.attach(io)
    with switch.running():  # inside the loop a trigger only stops: it does not raise
        switch.trigger("test")
    assert switch.reason == "test" and switch.stop_reason() == "emergency stop: test"
    assert switch.sent_to == list(AXES)
    assert io.confirm_idle() == {a: "IDLE" for a in AXES}
    for a in AXES:
        assert io.bike.nodes[a].axis_error & AxisError.ESTOP_REQUESTED
    with pytest.raises(Exception, match="not in closed-loop control"):
        io.arm(timeout_s=0.3)  # latched: the drives refuse closed loop until Clear_Errors


def test_a_dry_run_sends_no_command_frame_and_still_runs_the_controller():
    from sttw_stack.app.run import run
    from sttw_stack.telemetry.sinks import Topics

    config = _frames_config().with_overrides(run__duration_s=0.5)
    outcome = run(config, dry_run=True)
    s = outcome.summary
    assert s["dry_run"] and s["prearm"]["passed"] and s["drives_after_stop"] == {}
    c = s["io_counters"]
    assert c["can_frames_withheld"] > 0
    # What reached the bike: the pre-arm's three bus-voltage RTR requests and the bus-voltage
    # watchdog's periodic ones (HardwareIO lets only RTR frames out in a dry run), nothing else
    assert c["bike_frames_received"] == 3 + c["can_frames_sent"]
    assert not any("CLOSED_LOOP" in str(event) for event in s["sim_events"]), s["sim_events"]
    assert (
        len(outcome.sink.messages(Topics.ESTIMATE)) > 10 and len(outcome.sink.messages(Topics.COMMAND)) == 25
    )
    assert s["mpc"]["steps"] > 0


def test_the_estop_key_at_a_terminal_triggers_the_switch():
    """A real pseudo-terminal: the key reader puts it in cbreak mode, sees the key, restores the mode."""
    import termios

    master, slave = pty.openpty()
    try:
        before = termios.tcgetattr(slave)
        switch = EstopSwitch(key="e", key_fd=slave)
        with switch.running():
            os.write(master, b"x")  # any other key is ignored
            time.sleep(0.2)
            assert switch.reason == ""
            os.write(master, b"e")
            deadline = time.monotonic() + 2.0
            while not switch.reason and time.monotonic() < deadline:
                time.sleep(0.01)
        assert switch.reason == "key 'e' pressed"
        assert termios.tcgetattr(slave) == before  # the terminal is left as it was
    finally:
        os.close(master)
        os.close(slave)


def test_the_key_reader_does_nothing_for_another_key():
    master, slave = pty.openpty()
    try:
        switch = EstopSwitch()
        reader = KeyReader(slave, "e", switch)
        reader.start()
        os.write(master, b"q ")
        time.sleep(0.2)
        reader.stop()
        assert switch.reason == ""
    finally:
        os.close(master)
        os.close(slave)


def test_sttw_run_refuses_to_arm_with_one_reason_per_line_and_exit_3(tmp_path, capsys):
    from sttw_stack.app.cli import main

    doc_path = tmp_path / "tilted.toml"
    text = (
        '[run]\nname = "tilted"\nduration_s = 1.0\n[io]\nbackend = "frames"\n'
        '[safety]\nprearm_pose = "upright"\n'
    )
    doc_path.write_text(text)
    code = main(["run", str(doc_path), "--arm", "--json"])
    out, err = capsys.readouterr()
    assert code == 3
    lines = [line for line in err.splitlines() if line.startswith("sttw run: pre-arm: ")]
    assert any(line.startswith("sttw run: pre-arm: pose: roll: ") and "tilted" in line for line in lines), err
    assert any(line.startswith("sttw run: pre-arm: pose: wheels: ") for line in lines), err
    assert "the drives stay IDLE" in err
    summary = json.loads(out)
    assert summary["armed"] is False and summary["prearm"]["passed"] is False
    assert len(summary["refused"]) == len(lines)


def test_a_dry_run_on_a_back_end_without_drives_is_a_one_line_error(capsys):
    from sttw_stack.app.cli import main

    assert main(["run", "steady-drift", "--dry-run", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "sttw: error: --dry-run: [io] backend 'sim' has no drives to keep silent "
        "(expected a back-end with drives: hardware, frames)"
    )
    assert main(["run", "virtual-bike", "--dry-run", "--arm"]) == 2
    assert "a dry run never arms" in capsys.readouterr().err
