"""Real-time 50 Hz loop timing against `sttw bike` in another process, with telemetry on.

The stack runs in this process exactly as `sttw run virtual-bike --arm --log F.mcap --rerun
F.rrd` would: HardwareIO on the wall clock (the bike in real time, not lock-step), CAN on
udp_multicast kept on loopback, MAVLink on UDP, the sensor-direct estimator, the RTI MPC,
pre-arm checks, arming, and MCAP + Rerun (to a file) sinks. It reports the loop's period
jitter |actual - nominal| p50/p99 and overruns (periods > 1.5 nominal) from the run's own
summary (``sttw_stack.app.summary.loop_timing``); the goal is p99 <= 2 ms.

Run: PYTHONPATH=. MUJOCO_GL=egl python -m pytest benchmarks/bench_realtime.py --benchmark-enable -s
A benchmark, not a test: it asserts only that the run happened (armed, disarmed to IDLE, logs
written); on a loaded machine the late solves may let the bike fall, which ends a round early.
The "none" variant (no MCAP, no Rerun) measures what telemetry costs the loop, in the same run.
"""

from __future__ import annotations

import socket
import subprocess
import time
from dataclasses import replace

import pytest

from sttw_stack.app.config import load_config
from sttw_stack.app.run import run
from tests.conftest import SttwProcesses  # one way to start and always end `sttw` processes

#: seconds of real time per round
DURATION_S = 10.0
ROUNDS = 3


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_bike(processes: SttwProcesses, group: str, can_port: int, mav_port: int) -> subprocess.Popen:
    return processes.start(
        "bike",
        "--can-channel",
        group,
        "--can-port",
        str(can_port),
        "--mavlink",
        f"udpout:127.0.0.1:{mav_port}",
        "--duration",
        "300",
        stdout=subprocess.DEVNULL,
    )


def _wait_ready(proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    """Until the bike says it runs (its first stderr line), bounded; the stack would refuse a silent bus."""
    import select

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        ready, _, _ = select.select([proc.stderr], [], [], 0.5)
        if ready and proc.stderr.readline().startswith("bike: "):
            time.sleep(0.5)  # its first frames are on the bus
            return
    raise RuntimeError("sttw bike did not start")


@pytest.mark.parametrize("telemetry", ["mcap+rerun", "none"])
def test_realtime_50hz_loop_jitter_with_telemetry(benchmark, tmp_path, record_figure, telemetry) -> None:
    results: list[dict] = []
    processes = SttwProcesses()

    def one_round() -> None:
        group, can_port, mav_port = "239.74.163.95", _free_udp_port(), _free_udp_port()
        bike = _start_bike(processes, group, can_port, mav_port)
        try:
            _wait_ready(bike)
            n = len(results)
            config = load_config("virtual-bike").with_overrides(run__duration_s=DURATION_S)
            options = dict(
                config.io.options,
                can_channel=group,
                can_port=can_port,
                mavlink=f"udpin:127.0.0.1:{mav_port}",
                clock="wall",
            )
            config = config.replace(io=replace(config.io, options=options))
            if telemetry == "mcap+rerun":
                config = config.replace(
                    telemetry=replace(
                        config.telemetry,
                        sinks=("mcap", "rerun"),
                        mcap_path=str(tmp_path / f"run{n}.mcap"),
                        rerun_path=str(tmp_path / f"run{n}.rrd"),
                    )
                )
            outcome = run(config, confirm_arm=lambda: True)
        finally:
            processes.stop(bike)
        s = outcome.summary
        assert s["prearm"]["passed"] and s["drives_after_stop"] == {
            "steer": "IDLE",
            "rear": "IDLE",
            "front": "IDLE",
        }
        if telemetry == "mcap+rerun":
            assert (tmp_path / f"run{n}.mcap").stat().st_size > 0 and (
                tmp_path / f"run{n}.rrd"
            ).stat().st_size > 0
        results.append(s)

    try:
        benchmark.pedantic(one_round, rounds=ROUNDS, iterations=1)
    finally:
        processes.stop_all()
    for i, s in enumerate(results):
        loop, mpc = s["loop"], s["mpc"]
        print(
            f"\nround {i}: survived {s['survived']} ({s['stop_reason'] or 'duration'}), "
            f"period p50 {loop['period_ms_p50']:.3f} ms, jitter p50 {loop['jitter_ms_p50']:.3f} ms, "
            f"p99 {loop['jitter_ms_p99']:.3f} ms, overruns {loop['overruns']}, "
            f"MPC solve p50 {mpc['solve_ms_p50']:.2f} ms p99 {mpc['solve_ms_p99']:.2f} ms, late "
            f"{mpc['late']}, fallback steps {mpc['fallback_steps']}"
        )
    med = sorted(results, key=lambda s: s["loop"]["jitter_ms_p99"])[len(results) // 2]
    steps = med["mpc"]["steps"]
    record_figure(
        f"realtime 50 Hz, telemetry {telemetry}: jitter p50 (ms), median round", med["loop"]["jitter_ms_p50"]
    )
    record_figure(
        f"realtime 50 Hz, telemetry {telemetry}: jitter p99 (ms), median round", med["loop"]["jitter_ms_p99"]
    )
    record_figure(
        f"realtime 50 Hz, telemetry {telemetry}: overruns per period (%), median round",
        100.0 * med["loop"]["overruns"] / max(1, steps),
    )
