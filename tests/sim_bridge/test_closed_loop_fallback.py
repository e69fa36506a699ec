"""A real MPC solver failure in the closed loop on the MuJoCo bike: safe command, and the loop says so."""

import math

import numpy as np

from estimators import GroundTruthEstimator
from sim_bridge.plant.mujoco_plant import Plant
from sim_bridge.plant.sim_io import PlantIO
from sttw_stack.control.loop_controller import MPCController
from sttw_stack.control.mpc.controller import DriftMPC, MPCConfig
from sttw_stack.control.mpc.reference import ReferenceGenerator, steady
from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium import ndesa
from sttw_stack.loop.control_loop import ControlLoop
from sttw_stack.telemetry import MemorySink, Topics


def test_solver_failure_mid_run_sends_the_fallback_and_reports_it():
    params = VehicleParams().replace(front_gyro_factor=1.0, trail_geometry_factor=1.0)
    config = MPCConfig(deadline_s=math.inf)
    steer, yaw = math.radians(-15.0), 1.5
    eq = ndesa(steer, yaw, params)
    plant = Plant(VehicleParams(), control_period_s=config.dt_s)
    plant.reset_to_equilibrium(eq)
    io = PlantIO(plant)
    io.open()
    mpc = DriftMPC(params, config)
    controller = MPCController(
        mpc, ReferenceGenerator(steady(steer, yaw), config.horizon, config.dt_s, params)
    )
    sink = MemorySink()
    loop = ControlLoop(io, GroundTruthEstimator(io), controller, config.dt_s, [sink])
    for _ in range(25):
        loop.step()
    # poison the warm start: the next solve fails for real (NaN in the solver's input)
    N = config.horizon
    mpc.set_warm_start(np.full((N + 1, 5), np.nan), np.full((N, 2), np.nan))
    for _ in range(50):
        loop.step()
    stats = sink.messages(Topics.SOLVER)
    failed = [s for s in stats if not s.success]
    assert failed, "the poisoned solve should have failed"
    assert failed[0].mode != "mpc"  # the command came from the fallback
    applied = sink.messages(Topics.APPLIED)
    assert all(np.isfinite([c.steer_rate_rad_s, c.rear_wheel_rad_s]).all() for c in applied)
    kinds = [e.kind for e in sink.messages(Topics.EVENT)]
    assert "fallback" in kinds and "recovered" in kinds  # said so, and came back to the MPC
    assert stats[-1].mode == "mpc"
    truth = sink.messages(Topics.TRUTH)[-1]
    assert abs(truth.roll_rad) < math.radians(60.0)  # still drifting upright
