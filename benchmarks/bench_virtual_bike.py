"""Virtual bike cost: one 20 ms control period (20 physics steps + 3 ODrive nodes + the
flight controller, frames on a python-can ``virtual`` bus and a ByteLink) against the bare
plant's 20 physics steps, in the same run.

Run: PYTHONPATH=. python -m pytest benchmarks/bench_virtual_bike.py --benchmark-enable
The bike is released (armed over the wire, a setpoint each period) so the physics is
integrated, as in a run; the robot side drains the frames each period (not timed).
"""

from __future__ import annotations

import itertools
import math

import can

from drivers.mavlink.imu import ByteLink
from drivers.odrive.axis import OdriveAxes
from sim_bridge.bike.virtual_bike import VirtualBike, VirtualBikeOptions, default_axes
from sim_bridge.plant.mjcf import SimOptions
from sim_bridge.plant.mujoco_plant import Plant
from sttw_stack.core.msgs import MotorCommand

PERIOD_NS = 20_000_000
START_X = (-math.radians(15.0), 0.33, 0.0, 1.0, -28.4)
START_U = (0.0, -31.9)
_channels = itertools.count()


def _report(benchmark, name: str) -> float | None:
    stats = getattr(benchmark, "stats", None)
    if stats is None:  # --benchmark-disable
        return None
    median = stats.stats.median
    print(f"\n{name}: median {median * 1e6:.0f} us per 20 ms period")
    return median


_MEDIANS: dict[str, float] = {}


def test_bare_plant_20_steps(benchmark) -> None:
    import numpy as np

    plant = Plant(options=SimOptions(actuation="motor"))
    plant.set_state(np.array(START_X), np.array(START_U))
    plant.apply_joint_torques(0.0, 0.0)

    def period() -> None:
        if plant.t_ns > 400_000_000:  # keep the state near the drift (it falls when free)
            plant.set_state(np.array(START_X), np.array(START_U))
        plant.step_physics(20)

    benchmark(period)
    median = _report(benchmark, "bare plant, 20 physics steps")
    if median is not None:
        _MEDIANS["plant"] = median


def test_virtual_bike_period(benchmark) -> None:
    channel = f"bench-virtual-bike-{next(_channels)}"
    bike_bus, robot_bus = (
        can.Bus(interface="virtual", channel=channel),
        can.Bus(interface="virtual", channel=channel),
    )
    fc_end, robot_end = ByteLink.pair()
    axes = OdriveAxes(default_axes())
    state = {"bike": None, "t": 0}

    def fresh() -> None:
        state["bike"] = VirtualBike(
            VirtualBikeOptions(start_state=START_X, start_input=START_U), bike_bus, fc_end
        )
        state["t"] = 0
        drain()
        for f in axes.arm_frames():
            robot_bus.send(f)
        advance()

    def drain() -> None:
        while robot_bus.recv(0.0) is not None:
            pass
        while robot_end.recv():
            pass

    def advance() -> None:
        state["t"] += PERIOD_NS
        state["bike"].advance_to(state["t"])

    def period() -> None:
        if state["t"] > 400_000_000:  # rebuild before the free bike has fallen
            fresh()
        for f in axes.command(MotorCommand(state["t"], 0.0, START_U[1]), 0.02).frames:
            robot_bus.send(f)
        advance()
        drain()

    try:
        fresh()
        benchmark(period)
        assert state["bike"].released
        median = _report(benchmark, "virtual bike, one control period")
        if median is not None and "plant" in _MEDIANS:
            print(f"virtual bike / bare plant: {median / _MEDIANS['plant']:.2f}x")
    finally:
        bike_bus.shutdown()
        robot_bus.shutdown()
