"""Fixtures of the control tests: one compiled RTI MPC per session (the disk cache makes
every later session load it in well under a second; a cold cache compiles it once at -O0, in seconds)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sttw_stack.control import DriftMPC, MPCConfig, ReferenceGenerator, rk4_function, steady
from sttw_stack.core.params import VehicleParams
from sttw_stack.model.drift import param_vector

#: The paper's default steady drift: counter-steer 15 deg, yaw rate 1.5 rad/s (right turn).
STEER_RAD = math.radians(-15.0)
YAW_RATE_RAD_S = 1.5
CONTROL_DT_S = 0.02
PLANT_DT_S = 0.005


@pytest.fixture(scope="session")
def params() -> VehicleParams:
    return VehicleParams()


@pytest.fixture(scope="session")
def rti_mpc(params) -> DriftMPC:
    # -O0: a cold cache compiles in seconds instead of ~100 s (the -O3 default); same
    # numbers, slower solves (timing is the benchmark's business, not the tests').
    # No deadline: on shared CPUs a solve can take 20+ ms, and tests must not depend on
    # timing (lateness is tested with an impossible deadline instead).
    return DriftMPC(
        params, MPCConfig(solver="rti", cflags=("-O0",), deadline_s=math.inf)
    )  # the reference solver


@pytest.fixture()
def mpc(rti_mpc) -> DriftMPC:
    rti_mpc.reset()
    return rti_mpc


@pytest.fixture(scope="session")
def steady_generator(params, rti_mpc) -> ReferenceGenerator:
    cfg = rti_mpc.config
    return ReferenceGenerator(steady(STEER_RAD, YAW_RATE_RAD_S), cfg.horizon, cfg.dt_s, params)


class NominalPlant:
    """The nominal model integrated by RK4 at 5 ms with the command held for one control period."""

    def __init__(self, x0: np.ndarray, params: VehicleParams, mu: float | None = None) -> None:
        self.x = np.array(x0, dtype=float)
        self.p = param_vector(params, mu)
        self.F = rk4_function(PLANT_DT_S)
        self.substeps = round(CONTROL_DT_S / PLANT_DT_S)

    def step(self, u: np.ndarray) -> np.ndarray:
        for _ in range(self.substeps):
            self.x = np.asarray(self.F(self.x, u, self.p)).ravel()
        return self.x
