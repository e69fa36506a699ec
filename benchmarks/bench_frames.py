"""Frames: the virtual bike through the drivers.

Run: PYTHONPATH=. MUJOCO_GL=egl python -m pytest benchmarks/bench_frames.py --benchmark-enable -s
(the figures are printed at the end of the run by conftest.py).

- realtime factor: the steady-drift scenario, 5 s, sensor-direct estimator, through
  ``--io frames`` (the in-process virtual bike behind HardwareIO) and ``--io direct``, and the
  EKF through frames, a few rounds each in the same run; the median of each and the frames /
  direct ratio (goals: frames >= 4x; frames + EKF >= 3x: see docs/results.md for
  where its time goes, and benchmarks/realtime_ab.py to compare two trees in the same minutes).
- the stack side's decode + encode of one control period (20 ms): one period's frames as the
  bike sends them (10 HIGHRES_IMU, 2 ATTITUDE and a flight-controller HEARTBEAT as MAVLink 2
  datagrams; 3 axes x 2 Get_Encoder_Estimates and 3 ODrive heartbeats as CAN frames) decoded
  by MavlinkDecoder.feed and OdriveAxes.receive, plus OdriveAxes.command of one MotorCommand
  (goal: <= 0.3 ms).
- cross-process one-way latency on this host, p50 / p99: a CAN frame over udp_multicast
  (open_can_link, kept on loopback) and a MAVLink HIGHRES_IMU datagram over UDP 127.0.0.1.
  A child process sends, stamping each frame with time.monotonic_ns() (one clock for all
  processes on Linux); this process receives and subtracts. The child is this file run as a
  script (``python bench_frames.py can|mavlink PORT COUNT``).
"""

from __future__ import annotations

import os
import select
import socket
import statistics
import struct
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

PERIOD_NS = 20_000_000
RUN_S = 5.0
ROUNDS = 3
GROUP = "239.74.163.95"
#: latency: frames per measurement, the sender's pace and the receiver's overall bound
LATENCY_COUNT = 2000
LATENCY_PACE_S = 0.001
LATENCY_BOUND_S = 20.0


# ----------------------------------------------------------------------------------------
# Realtime factor


def _config(io: str, estimator: str = "sensors"):
    from sim_bridge.experiments.scenarios import scenario_config

    config = scenario_config("steady-drift", duration_s=RUN_S)
    return config.replace(io=replace(config.io, name=io), estimator=replace(config.estimator, name=estimator))


#: (I/O back-end, estimator, the figure's name)
REALTIME_RUNS = [
    ("sim", "sensors", "direct"),
    ("frames", "sensors", "frames"),
    ("frames", "ekf", "frames + EKF"),
]


@pytest.mark.parametrize("io, estimator, label", REALTIME_RUNS, ids=[r[2] for r in REALTIME_RUNS])
def test_realtime_factor(benchmark, record_figure, io: str, estimator: str, label: str) -> None:
    """Simulated time / loop wall time of a 5 s steady drift (the run summary's realtime_factor)."""
    from sttw_stack.app.run import run

    config = _config(io, estimator)
    factors: list[float] = []

    def one_run() -> None:
        outcome = run(config, confirm_arm=lambda: True)
        assert outcome.summary["survived"], outcome.summary["stop_reason"]
        factors.append(outcome.summary["realtime_factor"])

    benchmark.pedantic(one_run, rounds=ROUNDS, iterations=1, warmup_rounds=0)
    median = statistics.median(factors)
    benchmark.extra_info["realtime_factor_median"] = median
    benchmark.extra_info["realtime_factors"] = factors
    record_figure(f"realtime factor, {label}", median)


# ----------------------------------------------------------------------------------------
# The stack side's decode + encode of one period


def _period_frames():
    """One 20 ms period of what the bike sends: MAVLink datagrams (one per 2 ms physics step,
    as the flight controller's exchange groups them) and CAN frames."""
    from drivers.odrive import cansimple as odrive
    from drivers.odrive.cansimple import AxisState
    from sim_bridge.bike.flight_controller import EmulatedFlightController
    from sttw_stack.core.msgs import AttitudeSample, ImuSample

    imu = ImuSample(0, 0, 1, 0.1, -0.2, 1.0, 0.3, 2.0, -9.7)
    attitude = AttitudeSample(0, 0, 1, 0.3, 0.0, 1.2, 0.1, 0.0, 1.0)
    fc = EmulatedFlightController(seed=1)  # default noise, 1 ms output latency
    datagrams = []
    for t in range(0, PERIOD_NS + 1_000_000, 1_000_000):  # the first period, with the 1 Hz heartbeat
        if t % 2_000_000 == 0:
            fc.sample(t, imu, attitude)
        fc.incoming(b"", t)  # the clock moves on: frames are released after the latency
        data = fc.outgoing()
        if data:
            datagrams.append(data)
    can_frames = []
    for node in (0, 1, 2):
        can_frames.append(
            odrive.encode_heartbeat(node, 0, AxisState.CLOSED_LOOP_CONTROL, trajectory_done=True)
        )
        can_frames += [odrive.encode_encoder_estimates(node, 1.5 + k, -2.5) for k in range(2)]
    return datagrams, can_frames


def test_stack_decode_encode_period(benchmark, record_figure) -> None:
    from drivers.mavlink.imu import MavlinkDecoder
    from drivers.odrive.axis import OdriveAxes
    from sim_bridge.bike.virtual_bike import default_axes
    from sttw_stack.core.msgs import AttitudeSample, AxisFeedback, ImuSample, MotorCommand

    datagrams, can_frames = _period_frames()
    decoder = MavlinkDecoder()
    axes = OdriveAxes(default_axes())
    clock = {"t": 0}

    def period() -> list:
        clock["t"] += PERIOD_NS
        t = clock["t"]
        out = []
        for frame in can_frames:
            out += axes.receive(frame, t)
        for data in datagrams:
            out += decoder.feed(data, t, datagram=True)
        out.append(axes.command(MotorCommand(t, 0.1, -30.0), 0.02))
        return out

    out = benchmark(period)
    kinds = [type(m) for m in out]
    assert (
        kinds.count(ImuSample) == 10 and kinds.count(AttitudeSample) == 2 and kinds.count(AxisFeedback) == 6
    )
    assert decoder.bad_frames == 0 and axes.bad_frames == 0
    stats = getattr(benchmark, "stats", None)
    if stats is not None:  # None under --benchmark-disable
        record_figure("stack decode + encode, one 20 ms period (ms, median)", stats.stats.median * 1e3)


# ----------------------------------------------------------------------------------------
# Cross-process one-way latency


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_sender(kind: str, port: int) -> subprocess.Popen:
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join(
            [str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]
        ),
    )
    return subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), kind, str(port), str(LATENCY_COUNT)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        os.kill(proc.pid, 15)
    try:
        _, err = proc.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, 9)
        _, err = proc.communicate()
    return (err or b"").decode(errors="replace")[-2000:]


def _percentiles(record_figure, name: str, latencies_ns: list[int]) -> None:
    assert len(latencies_ns) >= LATENCY_COUNT // 2, (
        f"{name}: only {len(latencies_ns)} of {LATENCY_COUNT} frames arrived"
    )
    q = statistics.quantiles(latencies_ns, n=100)
    record_figure(f"{name} one-way latency p50 (us)", q[49] / 1e3)
    record_figure(f"{name} one-way latency p99 (us)", q[98] / 1e3)


def test_can_udp_multicast_latency(record_figure) -> None:
    from drivers.can_link import CanBusOptions, open_can_link

    port = _free_udp_port()
    link = open_can_link(CanBusOptions("udp_multicast", GROUP, port=port), tag="bench-frames-rx")
    latencies: list[int] = []
    proc = _start_sender("can", port)
    try:
        deadline = time.monotonic() + LATENCY_BOUND_S
        while len(latencies) < LATENCY_COUNT and time.monotonic() < deadline:
            msg = link.recv(0.5)
            if msg is None:
                if proc.poll() is not None:
                    break
                continue
            now = time.monotonic_ns()
            if msg.arbitration_id == 0x29 and len(msg.data) == 8:
                latencies.append(now - struct.unpack("<Q", bytes(msg.data))[0])
    finally:
        err = _stop(proc)
        link.shutdown()
    assert latencies, f"no CAN frame from the sender: {err}"
    _percentiles(record_figure, "CAN udp_multicast", latencies)


def test_mavlink_udp_latency(record_figure) -> None:
    from drivers.mavlink.imu import MavlinkDecoder, PymavlinkTransport
    from sttw_stack.core.msgs import ImuSample

    port = _free_udp_port()
    transport = PymavlinkTransport(f"udpin:127.0.0.1:{port}")
    decoder = MavlinkDecoder()
    sock = transport.conn.port
    latencies: list[int] = []
    proc = _start_sender("mavlink", port)
    try:
        deadline = time.monotonic() + LATENCY_BOUND_S
        while len(latencies) < LATENCY_COUNT and time.monotonic() < deadline:
            if not select.select([sock], [], [], 0.5)[0]:
                if proc.poll() is not None:
                    break
                continue
            data = transport.recv()
            now = time.monotonic_ns()
            for m in decoder.feed(data, now, datagram=True):
                if isinstance(m, ImuSample):  # time_usec carries the sender's monotonic_ns // 1000
                    latencies.append(now - m.sample_time_ns)
    finally:
        err = _stop(proc)
        transport.close()
    assert latencies, f"no HIGHRES_IMU from the sender: {err}"
    _percentiles(record_figure, "MAVLink HIGHRES_IMU UDP", latencies)


# ----------------------------------------------------------------------------------------
# The sender (a child process)


def _send_can(port: int, count: int) -> None:
    import can

    from drivers.can_link import CanBusOptions, open_can_link

    link = open_can_link(CanBusOptions("udp_multicast", GROUP, port=port), tag="bench-frames-tx")
    try:
        time.sleep(0.2)  # the receiver is open already; let this socket settle
        for _ in range(count):
            link.send(
                can.Message(
                    arbitration_id=0x29, is_extended_id=False, data=struct.pack("<Q", time.monotonic_ns())
                )
            )
            time.sleep(LATENCY_PACE_S)
    finally:
        link.shutdown()


def _send_mavlink(port: int, count: int) -> None:
    from drivers.mavlink.imu import GYRO_ACCEL_UPDATED, MavlinkEncoder, PymavlinkTransport

    transport = PymavlinkTransport(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    encoder = MavlinkEncoder(1, 1)
    try:
        time.sleep(0.2)
        for _ in range(count):
            msg = encoder.mav.highres_imu_encode(
                time.monotonic_ns() // 1000,
                0.3,
                2.0,
                -9.7,
                0.1,
                -0.2,
                1.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                GYRO_ACCEL_UPDATED,
                0,
            )
            transport.write(encoder.pack(msg))
            time.sleep(LATENCY_PACE_S)
    finally:
        transport.close()


if __name__ == "__main__":
    kind, port_arg, count_arg = sys.argv[1:4]
    (_send_can if kind == "can" else _send_mavlink)(int(port_arg), int(count_arg))
