"""The virtual bike as its own process (`sttw bike`) and the stack in this one, over real loopback
sockets: CAN on python-can's udp_multicast (kept on this host), MAVLink 2 on UDP."""

from __future__ import annotations

import select
import threading
import time
from dataclasses import replace

import pytest

from sttw_stack.app.config import load_config
from sttw_stack.app.run import io_and_estimator_from_config, prearm_checks, run


def _bike_args(group: str, can_port: int, mav_port: int, *extra: str) -> list[str]:
    return [
        "bike",
        "--can-channel",
        group,
        "--can-port",
        str(can_port),
        "--mavlink",
        f"udpout:127.0.0.1:{mav_port}",
        "--duration",
        "60",
        *extra,
    ]


@pytest.mark.wall_clock
@pytest.mark.slow
def test_the_stack_drifts_the_bike_in_another_process_in_lock_step(sttw_processes, free_udp_port):
    group, can_port, mav_port = "239.74.163.91", free_udp_port(), free_udp_port()
    bike = sttw_processes.start(*_bike_args(group, can_port, mav_port, "--lockstep"))
    try:
        config = load_config("virtual-bike").with_overrides(run__duration_s=6.0)
        options = dict(
            config.io.options,
            can_channel=group,
            can_port=can_port,
            mavlink=f"udpin:127.0.0.1:{mav_port}",
            lockstep_timeout_s=15.0,
        )
        outcome = run(config.replace(io=replace(config.io, options=options)), confirm_arm=lambda: True)
    finally:
        log = sttw_processes.stop(bike)
    s = outcome.summary
    assert s["survived"], (s["stop_reason"], log[-2000:])
    assert s["steady_state_source"] == "estimate"
    # the drift held from the sensors alone: within 5 % of the yaw-rate target, 1.5 deg of steer
    assert abs(s["steady_state"]["yaw_rate_rad_s"] - 1.5) < 0.075
    assert abs(s["steady_state"]["steer_rad"] - (-0.2618)) < 0.026
    c = s["io_counters"]
    assert c["can_bad_frames"] == 0 and c["mavlink_bad_frames"] == 0 and c["can_frames"] > 1000
    # lock-step: the clock follows the bike's period markers, so the periods are exactly 20 ms; the
    # bike released during the arming advances one period per setpoint pair the arming sends, so
    # the loop's first read may find it 1-6 periods on (seen in 2 of 6 runs: one 40-140 ms period)
    loop = s["loop"]
    assert loop["period_ms_p50"] == 20.0 and loop["jitter_ms_p50"] == 0.0 and loop["overruns"] <= 3, loop
    assert "released" in log and "CLOSED_LOOP_CONTROL -> IDLE (requested)" in log  # the run's safe stop


# ---------------------------------------------------------------------------------------
# The two-terminal pair of docs/getting_started.md, whichever starts first: the stack's own pre-arm
# checks and arming through the real drivers, against `sttw bike --lockstep` in its own process.
# The MPC is left out (these tests are about the start-up), but not the time its build takes.

#: How long `sttw run` spends between opening the I/O and the pre-arm checks when it loads a
#: compiled MPC (s): long enough for the receive buffers (~0.5 s of frames) to overflow.
BUILD_GAP_S = 2.5


def _stack_side(group: str, can_port: int, mav_port: int, announce=None):
    """The stack's I/O and estimator for the shipped virtual-bike configuration on these ports (not open)."""
    config = load_config("virtual-bike")
    options = dict(
        config.io.options,
        can_channel=group,
        can_port=can_port,
        mavlink=f"udpin:127.0.0.1:{mav_port}",
        vehicle_timeout_s=20.0,
    )
    config = config.replace(io=replace(config.io, options=options))
    io, estimator = io_and_estimator_from_config(config)
    if announce is not None:
        io.announce = announce
    return config, io, estimator


def _prearm_and_arm(config, io, estimator) -> None:
    """The run's sequence after open (sttw_stack.app.run): the build's pause, the pre-arm checks, arming,
    then the safe stop; asserts each step."""
    assert io.lockstep  # the clock follows the bike's period markers
    assert io.mavlink.rates_acknowledged()  # open() returned once the stream rates were answered
    time.sleep(BUILD_GAP_S)  # nobody reads while the MPC is loaded
    report = prearm_checks(config, io, estimator)
    assert report.passed, report.table()
    for name in ("steer: heartbeat", "rear: encoder", "imu: HIGHRES_IMU rate"):
        assert report.by_name(name).status == "pass"
    io.arm()
    assert io.armed
    io.safe_stop()
    assert io.confirm_idle() == {"steer": "IDLE", "rear": "IDLE", "front": "IDLE"}
    # no estimate refused: not across the switch to the bike's clock, nor across the frames the full queue
    # lost
    assert io.counters["can_implausible_frames"] == 0 and io.counters["can_bad_frames"] == 0


@pytest.mark.wall_clock
@pytest.mark.slow
def test_the_lock_step_bike_started_first_passes_the_prearm_checks_and_arms(sttw_processes, free_udp_port):
    group, can_port, mav_port = "239.74.163.98", free_udp_port(), free_udp_port()
    bike = sttw_processes.start(*_bike_args(group, can_port, mav_port, "--lockstep"))
    config, io, estimator = _stack_side(group, can_port, mav_port)
    try:
        # the bike's first line comes once it paces itself and sends (bounded: a bike that hangs fails here)
        assert select.select([bike.stderr], [], [], 30.0)[0], "sttw bike said nothing within 30 s"
        assert bike.stderr.readline().startswith("bike: lock-step")
        io.open()
        _prearm_and_arm(config, io, estimator)
    finally:
        io.close()
        log = sttw_processes.stop(bike)
    assert "[odrive/steer] state IDLE -> CLOSED_LOOP_CONTROL" in log, log[-2000:]


@pytest.mark.wall_clock
@pytest.mark.slow
def test_the_stack_started_first_waits_for_the_lock_step_bike_then_arms(sttw_processes, free_udp_port):
    group, can_port, mav_port = "239.74.163.99", free_udp_port(), free_udp_port()
    lines: list[str] = []
    config, io, estimator = _stack_side(group, can_port, mav_port, announce=lines.append)
    started = []
    later = threading.Timer(
        1.5,
        lambda: started.append(sttw_processes.start(*_bike_args(group, can_port, mav_port, "--lockstep"))),
    )
    later.start()
    try:
        io.open()  # waits for the bike's frames
        _prearm_and_arm(config, io, estimator)
    finally:
        later.cancel()
        later.join()
        io.close()
        log = sttw_processes.stop(started[0]) if started else ""
    assert lines[0].startswith(
        f"waiting for the vehicle's frames (MAVLink udpin:127.0.0.1:{mav_port}, "
        f"CAN udp_multicast {group} port {can_port}; up to 20 s)"
    ), lines
    assert lines[1].startswith("the vehicle's frames arrive (after "), lines
    assert "[odrive/rear] state IDLE -> CLOSED_LOOP_CONTROL" in log, log[-2000:]
