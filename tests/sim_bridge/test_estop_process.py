"""Emergency stop and dry run across processes: `sttw bike` in its own process, the stack in another
(or in this one), over real loopback sockets (CAN on udp_multicast kept on this host, MAVLink on
UDP). What the drives saw is read from the bike's side (its event log) and from a third listener
on the CAN bus."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.can_link import CanBusOptions, open_can_link
from drivers.odrive.cansimple import CMD_MASK, Cmd
from sim_bridge.bike.virtual_bike import OWN_CHANNEL
from sttw_stack.app.config import load_config, shipped_config_text

AXES = ("steer", "rear", "front")
#: frames that command a drive: setpoints, state requests, controller modes, Estop
COMMAND_CMDS = {
    int(Cmd.SET_INPUT_POS),
    int(Cmd.SET_INPUT_VEL),
    int(Cmd.SET_AXIS_STATE),
    int(Cmd.SET_CONTROLLER_MODE),
    int(Cmd.ESTOP),
}


def _config_file(tmp_path: Path, group: str, can_port: int, mav_port: int) -> Path:
    path = tmp_path / "bike.toml"
    path.write_text(
        shipped_config_text("virtual-bike")
        .replace('can_channel = "239.74.163.2"', f'can_channel = "{group}"')
        .replace("can_port = 43113", f"can_port = {can_port}")
        .replace('mavlink = "udpin:127.0.0.1:14550"', f'mavlink = "udpin:127.0.0.1:{mav_port}"')
    )
    return path


def _wait_for(path: Path, text: str, timeout_s: float, proc: subprocess.Popen | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in path.read_text():
            return True
        if proc is not None and proc.poll() is not None:
            return text in path.read_text()
        time.sleep(0.1)
    return False


@pytest.mark.wall_clock
@pytest.mark.slow
@pytest.mark.parametrize(
    "sig, name", [(signal.SIGTERM, "SIGTERM"), (signal.SIGINT, "SIGINT (Ctrl-C)")], ids=["sigterm", "sigint"]
)
def test_a_signal_to_the_stack_estops_every_node_and_exits_4_with_the_reason(
    tmp_path, sttw_processes, free_udp_port, sig, name
):
    group, can_port, mav_port = "239.74.163.93", free_udp_port(), free_udp_port()
    config = _config_file(tmp_path, group, can_port, mav_port)
    bike_err, stack_err, log = tmp_path / "bike.err", tmp_path / "stack.err", tmp_path / "run.mcap"
    with open(bike_err, "w") as bf, open(stack_err, "w") as sf:
        bike = sttw_processes.start(
            "bike",
            "--can-channel",
            group,
            "--can-port",
            str(can_port),
            "--mavlink",
            f"udpout:127.0.0.1:{mav_port}",
            "--duration",
            "120",
            stderr=bf,
        )
        stack = sttw_processes.start(
            "run",
            str(config),
            "--arm",
            "--json",
            "--duration",
            "60",
            "--log",
            str(log),
            stderr=sf,
            stdin=subprocess.DEVNULL,
        )
        # armed and commanding: the bike lets go of the held drift
        released = _wait_for(bike_err, "released", 120, stack)
        assert released, (stack_err.read_text()[-2000:], bike_err.read_text()[-2000:])
        time.sleep(0.5)
        stack.send_signal(sig)
        out, _ = stack.communicate(timeout=30)
        time.sleep(0.3)  # the bike prints its events as they happen
        sttw_processes.stop(bike)
    err, bike_log = stack_err.read_text(), bike_err.read_text()
    assert stack.returncode == 4, err[-2000:]
    lines = [line for line in err.splitlines() if line.startswith("sttw run: emergency stop: ")]
    assert len(lines) == 1 and lines[0].startswith(
        f"sttw run: emergency stop: {name}: Estop sent to steer, rear, front"
    )
    summary = json.loads(out)
    assert summary["estop"] == {"reason": name, "sent_to": list(AXES)}
    assert summary["stop_reason"] == f"emergency stop: {name}"
    assert summary["drives_after_stop"] == {a: "IDLE" for a in AXES}
    # the bike's side: every node received the Estop and went IDLE
    for axis in AXES:
        assert f"[odrive/{axis}] estop" in bike_log, bike_log[-3000:]
    for axis in ("steer", "rear"):
        assert f"[odrive/{axis}] state CLOSED_LOOP_CONTROL -> IDLE (estop)" in bike_log, bike_log[-3000:]
    # the log was finished cleanly (indexed summary) and records why the run stopped
    from sttw_stack.telemetry.log_reader import read_messages
    from sttw_stack.telemetry.sinks import Topics

    events = [m for _, m in read_messages(log, [Topics.EVENT])]
    assert any(e.kind == "stop" and f"emergency stop: {name}" in e.detail for e in events)


@pytest.mark.wall_clock
@pytest.mark.slow
def test_a_low_bus_voltage_on_the_bike_refuses_arming_with_exit_3_and_the_bike_stays_held(
    tmp_path, sttw_processes, free_udp_port
):
    group, can_port, mav_port = "239.74.163.96", free_udp_port(), free_udp_port()
    config = _config_file(tmp_path, group, can_port, mav_port)
    bike_err = tmp_path / "bike.err"
    with open(bike_err, "w") as bf:
        bike = sttw_processes.start(
            "bike",
            "--can-channel",
            group,
            "--can-port",
            str(can_port),
            "--mavlink",
            f"udpout:127.0.0.1:{mav_port}",
            "--duration",
            "120",
            "--bus-voltage",
            "9.5",
            stderr=bf,
        )
        assert _wait_for(bike_err, "bike: real time", 60, bike), bike_err.read_text()
        stack = sttw_processes.start(
            "run", str(config), "--arm", "--json", "--duration", "5", stdin=subprocess.DEVNULL
        )
        out, err = stack.communicate(timeout=120)
        sttw_processes.stop(bike)
    assert stack.returncode == 3, err[-2000:]
    reasons = [line for line in err.splitlines() if line.startswith("sttw run: pre-arm: ")]
    assert reasons == [f"sttw run: pre-arm: {a}: bus voltage: 9.50 V, +0.00 A (pass > 10 V)" for a in AXES], (
        err
    )
    assert json.loads(out)["refused"] == [r.removeprefix("sttw run: pre-arm: ") for r in reasons]
    log = bike_err.read_text()
    assert "released" not in log and "CLOSED_LOOP_CONTROL" not in log  # never armed


@pytest.mark.wall_clock
@pytest.mark.slow
def test_a_dry_run_puts_no_command_frame_on_the_bus_and_still_logs_estimates_and_commands(
    sttw_processes, free_udp_port
):
    from sttw_stack.app.run import run
    from sttw_stack.telemetry.sinks import Topics

    group, can_port, mav_port = "239.74.163.94", free_udp_port(), free_udp_port()
    bike = sttw_processes.start(
        "bike",
        "--can-channel",
        group,
        "--can-port",
        str(can_port),
        "--mavlink",
        f"udpout:127.0.0.1:{mav_port}",
        "--duration",
        "120",
    )
    listener = open_can_link(CanBusOptions("udp_multicast", group, port=can_port), tag="test-listener")
    heard: list = []
    done = threading.Event()

    def listen() -> None:  # drained continuously: the socket buffer holds only ~256 frames
        while not done.is_set():
            heard.extend(listener.drain())
            time.sleep(0.005)

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    try:
        config = load_config("virtual-bike").with_overrides(run__duration_s=2.0)
        options = dict(
            config.io.options, can_channel=group, can_port=can_port, mavlink=f"udpin:127.0.0.1:{mav_port}"
        )
        outcome = run(config.replace(io=replace(config.io, options=options)), dry_run=True)
        time.sleep(0.2)
    finally:
        done.set()
        thread.join(timeout=5)
        listener.shutdown()
        log = sttw_processes.stop(bike)
    stack_frames = [m for m in heard if m.channel != OWN_CHANNEL]
    commands = [
        m for m in stack_frames if not m.is_remote_frame and (m.arbitration_id & CMD_MASK) in COMMAND_CMDS
    ]
    assert commands == []
    assert len(stack_frames) >= 3  # the listener hears the stack: its bus-voltage RTR requests
    assert sum(m.channel == OWN_CHANNEL for m in heard) > 100  # and the bike's frames
    assert "released" not in log and "CLOSED_LOOP_CONTROL" not in log  # nothing armed
    s = outcome.summary
    assert s["dry_run"] and s["io_counters"]["can_frames_withheld"] > 50
    assert (
        len(outcome.sink.messages(Topics.ESTIMATE)) > 50 and len(outcome.sink.messages(Topics.COMMAND)) > 50
    )
    assert s["mpc"]["steps"] > 50
