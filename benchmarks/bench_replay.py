"""Replay speed: simulated time over wall time of replaying a 3 s log.

Run: PYTHONPATH=. MUJOCO_GL=egl python -m pytest benchmarks/bench_replay.py -s

Logs: steady-drift, 3 s (150 periods of 20 ms), written by ``sttw sim --log``: the direct
simulator (truth estimator) and the virtual bike's frames (sensor estimator, raw CAN and
MAVLink frames decoded again by the drivers). Measured, each as simulated s / wall s:

- the full replay loop (``summary["realtime_factor"]``: the loop only, the MPC rerun every
  period without its deadline; building the MPC, which loads the compiled solver, is not
  in it);
- ``ReplayIO`` alone (read + write per period, no estimator or controller): what reading and
  redecoding the log costs.

Measured here (shared 2-core machine): full replay 6.8x (direct log) and 5.1x (frames log,
redecoded); ReplayIO alone 60x (direct) and 13x (frames: ~40 messages a period read from
JSON and ~17 raw frames decoded again). Goal >= 20x real time: not met with the MPC rerun.
The MPC's solve alone is ~1.6-4 ms of each 20 ms period on this
shared 2-core machine, which caps a replay that reruns it near 5-12x: reaching 20x needs the
solver off the critical path (many logs in parallel, the later `sttw tune`), not a faster reader.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from sttw_stack.app.cli import main

DURATION_S = 3.0


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bench-replay")
    out = {}
    for name, extra in (("direct", []), ("frames", ["--io", "frames", "--estimator", "sensors"])):
        out[name] = folder / f"{name}.mcap"
        assert (
            main(
                [
                    "sim",
                    "--scenario",
                    "steady-drift",
                    "--duration",
                    str(DURATION_S),
                    *extra,
                    "--log",
                    str(out[name]),
                    "--json",
                ]
            )
            == 0
        )
    return out


@pytest.mark.parametrize("name", ["direct", "frames"])
def test_replay_realtime_factor(logs, record_figure, name: str) -> None:
    from sttw_stack.app.commands.replay import replay_report

    replay_report(logs[name])  # warm: the compiled MPC loaded once
    best = 0.0
    for _ in range(3):
        report, _outcome = replay_report(logs[name])
        assert report["commands_identical"]
        best = max(best, report["realtime_factor"])
    record_figure(f"replay realtime factor, {name} log, MPC rerun", best)


@pytest.mark.parametrize("name", ["direct", "frames"])
def test_replay_io_alone(logs, record_figure, name: str) -> None:
    from sttw_stack.app.replay import ReplayIO, ReplayOptions

    best = 0.0
    for _ in range(3):
        io = ReplayIO(ReplayOptions(str(logs[name])))
        wall = time.perf_counter()
        io.open()
        for _period in range(io.periods):
            frame = io.read()
            io.write(_command(frame.t_ns))
        wall = time.perf_counter() - wall
        io.close()
        best = max(best, io.periods * 0.02 / wall)
    record_figure(f"replay realtime factor, {name} log, ReplayIO alone", best)


def _command(t_ns: int):
    from sttw_stack.core.msgs import MotorCommand

    return MotorCommand(t_ns, 0.0, 0.0)
