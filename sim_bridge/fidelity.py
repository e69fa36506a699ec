"""Model against simulator: MuJoCo's instantaneous accelerations vs the paper's model.

Two experiments, both at a single instant (no controller, no integration):

1. At NDESA equilibria over the paper's grid (counter-steer 5, 10, 15 deg; yaw rate
   0.6 ... 1.5 rad/s) the plant is set to the equilibrium and MuJoCo's roll, yaw and
   front-wheel accelerations are read. The model says all three are zero.
2. At random sliding states near those equilibria, MuJoCo's accelerations are compared
   with ``DriftModel.accelerations`` at the same (x, u).

In both, the inputs are held as the paper holds them (delta is integrated from deltadot,
omega_r is prescribed): for the probe, the steer and rear-spin joints get a huge armature
so that MuJoCo's solution has their accelerations ~0, exactly as the model assumes.
This module imports :mod:`sttw_stack.model` only to *compare*; the plant never uses it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from sttw_stack.params import VehicleParams

from sim_bridge.plant import Plant, _rot_z, attitude_zxy

#: Armature (kg m^2) that freezes a joint's acceleration for the probe (vs ~1e-2 inertias).
_HOLD_ARMATURE = 1e6
PAPER_STEER_DEG = (5.0, 10.0, 15.0)
PAPER_YAW_RATES = tuple(float(v) for v in np.round(np.linspace(0.6, 1.5, 10), 3))


def mujoco_accelerations(plant: Plant) -> np.ndarray:
    """[phiddot, psiddot, omegadot_f] (paper signs) of the plant's current state.

    Holds the inputs (steer and rear spin accelerations ~0) as the paper's model does.
    Roll and yaw accelerations are the second derivatives of the Z-X-Y attitude angles
    (see :mod:`sim_bridge.plant`), from the frame's angular acceleration:
    with w' = Rz^T w, dw'/dt = Rz^T wdot - yawdot z x w', and w' = (rolldot,
    pitchdot cos(roll), yawdot + pitchdot sin(roll)).
    """
    m, d = plant.model, plant.data
    held = [plant._vadr["steer"], plant._vadr["rear_spin"]]
    saved = m.dof_armature[held].copy()
    try:
        m.dof_armature[held] = _HOLD_ARMATURE
        mujoco.mj_forward(m, d)
        qacc = d.qacc.copy()
    finally:
        m.dof_armature[held] = saved
        mujoco.mj_forward(m, d)
    v = plant._vadr["root"]
    rot = d.xmat[plant._frame].reshape(3, 3)
    yaw, roll, _ = attitude_zxy(rot)
    omega_w = rot @ d.qvel[v + 3 : v + 6]
    alpha_w = rot @ qacc[v + 3 : v + 6]
    rz = _rot_z(yaw)
    w = rz.T @ omega_w
    yawdot, rolldot, pitchdot = plant.rates_zxy(omega_w, rot)
    dw = rz.T @ alpha_w - np.cross([0.0, 0.0, yawdot], w)
    rollddot = dw[0]
    pitchddot = (dw[1] + pitchdot * rolldot * math.sin(roll)) / math.cos(roll)
    yawddot = dw[2] - pitchddot * math.sin(roll) - pitchdot * rolldot * math.cos(roll)
    return np.array([rollddot, -yawddot, qacc[plant._vadr["front_spin"]]])


@dataclass(frozen=True)
class EquilibriumRow:
    steer_deg: float
    yaw_rate_rad_s: float
    converged: bool
    roll_rad: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float
    mujoco_roll_acc: float
    mujoco_yaw_acc: float
    mujoco_front_acc: float
    model_roll_acc: float
    model_yaw_acc: float
    model_front_acc: float


def equilibrium_table(
    params: VehicleParams | None = None,
    steer_deg: tuple[float, ...] = PAPER_STEER_DEG,
    yaw_rates: tuple[float, ...] = PAPER_YAW_RATES,
) -> list[EquilibriumRow]:
    """Experiment 1: MuJoCo's accelerations at NDESA equilibria (the model says 0)."""
    from sttw_stack.equilibrium import ndesa
    from sttw_stack.model import DriftModel

    p = params or VehicleParams()
    plant = Plant(p)
    model = DriftModel(p)
    rows = []
    for angle in steer_deg:
        for rate in yaw_rates:
            eq = ndesa(-math.copysign(math.radians(angle), rate), rate, p)
            if not eq.converged:
                rows.append(EquilibriumRow(angle, rate, False, *([math.nan] * 9)))
                continue
            truth = plant.reset_to_equilibrium(eq)
            acc = mujoco_accelerations(plant)
            ref = model.accelerations(truth.state, np.array([0.0, eq.rear_wheel_rad_s]))
            rows.append(
                EquilibriumRow(angle, rate, True, eq.roll_rad, eq.front_wheel_rad_s, eq.rear_wheel_rad_s, *acc, *ref)
            )
    return rows


@dataclass(frozen=True)
class SlidingComparison:
    samples: int
    seed: int
    rms_mujoco: tuple[float, float, float]
    rms_model: tuple[float, float, float]
    rms_difference: tuple[float, float, float]
    relative_difference: tuple[float, float, float]
    mujoco: list[list[float]]
    model: list[list[float]]


def sliding_comparison(params: VehicleParams | None = None, samples: int = 60, seed: int = 0) -> SlidingComparison:
    """Experiment 2: accelerations at random sliding states near the paper's equilibria.

    States: an NDESA equilibrium drawn from the grid, perturbed uniformly by +-0.05 rad
    steer, +-0.1 rad roll, +-0.5 rad/s roll rate, +-0.2 rad/s yaw rate, +-3 rad/s front
    wheel; inputs: steer rate +-0.5 rad/s, rear wheel the equilibrium's +-5 rad/s.
    """
    from sttw_stack.equilibrium import ndesa
    from sttw_stack.model import DriftModel

    p = params or VehicleParams()
    rng = np.random.default_rng(seed)
    plant = Plant(p, seed=seed)
    model = DriftModel(p)
    sim, ref = [], []
    while len(sim) < samples:
        angle = float(rng.choice(PAPER_STEER_DEG))
        rate = float(rng.uniform(0.6, 1.5)) * float(rng.choice([-1.0, 1.0]))
        eq = ndesa(-math.copysign(math.radians(angle), rate), rate, p)
        if not eq.converged:
            continue
        x = np.array([eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s])
        x = x + rng.uniform(-1, 1, 5) * np.array([0.05, 0.1, 0.5, 0.2, 3.0])
        u = np.array([rng.uniform(-0.5, 0.5), eq.rear_wheel_rad_s + rng.uniform(-5.0, 5.0)])
        truth = plant.set_state(x, u)
        sim.append(mujoco_accelerations(plant))
        ref.append(model.accelerations(truth.state, u))
    a, b = np.array(sim), np.array(ref)
    rms = lambda v: tuple(float(x) for x in np.sqrt(np.mean(v**2, axis=0)))  # noqa: E731
    diff = rms(a - b)
    scale = rms(b)
    return SlidingComparison(
        samples, seed, rms(a), scale, diff, tuple(dv / s if s > 0 else math.nan for dv, s in zip(diff, scale)),
        a.tolist(), b.tolist(),
    )


def as_json(rows: list[EquilibriumRow], sliding: SlidingComparison) -> dict:
    return {"equilibria": [asdict(r) for r in rows], "sliding": asdict(sliding)}
