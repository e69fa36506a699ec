"""Plant speed: physics steps per second through Plant.step (mj_step1 + rear-tyre hook + mj_step2 per physics
step).

Run: /work/venv/bin/pytest benchmarks/bench_plant.py --benchmark-enable
The reported time is per control period (10 physics steps of 1 ms); physics steps per
second = 10 / median. Includes one truth() per period. Goal: >= 50,000 on both floors.
"""

from __future__ import annotations

import math

import pytest

from sim_bridge import Plant, TileFloor
from sttw_stack.core.msgs import MotorCommand


class _Eq:
    steer_rad = -math.radians(15)
    roll_rad = 0.33
    yaw_rate_rad_s = 1.0
    front_wheel_rad_s = -28.4
    rear_wheel_rad_s = -31.9
    converged = True


@pytest.mark.parametrize("floor", ["uniform", "tiles"])
def test_plant_step_rate(benchmark, floor: str) -> None:
    plant = Plant(floor=TileFloor() if floor == "tiles" else None)
    plant.reset_to_equilibrium(_Eq())
    command = MotorCommand(0, 0.0, _Eq.rear_wheel_rad_s)
    benchmark(plant.step, command)
    steps_per_s = plant.substeps / benchmark.stats.stats.median
    benchmark.extra_info["physics_steps_per_s"] = steps_per_s
    print(f"\n{floor}: {steps_per_s:,.0f} physics steps/s (median)")
