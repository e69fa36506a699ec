"""Model against simulator: MuJoCo's accelerations vs the paper's model.

Two experiments, run for each rear-tyre friction model (``SimOptions.rear_friction``):

1. At NDESA equilibria over the paper's grid (counter-steer 5, 10, 15 deg; yaw rate
   0.6 ... 1.5 rad/s) the plant is set to the equilibrium. The model says the roll, yaw
   and front-wheel accelerations are zero.
2. At random sliding states near those equilibria, MuJoCo's accelerations are compared
   with ``DriftModel.accelerations`` at the same (x, u).

Each state is probed twice (:func:`probe`): the *instantaneous* accelerations of one
``Plant.forward`` at the placed state, and the *window* mean over the first ``window_s``
of free motion, (rate(T) - rate(0)) / T, against the model's accelerations averaged over
the same MuJoCo trajectory. The window is the meaningful figure: MuJoCo's constraint rows
are J qacc = a_ref without the J' qvel terms of the rolling front contact and its soft
constraints settle within a few ms, so a single forward pass at a freshly placed state is
not what the robot then does (measured: the roll acceleration moves by ~5 rad/s^2 within
the first 5 ms, then stays within ~1 rad/s^2 from 10 to 50 ms).

In both, the inputs are held as the paper holds them (delta is integrated from deltadot,
omega_r is prescribed): the steer and rear-spin joints get a huge armature so that their
accelerations are ~0, exactly as the model assumes.
This module imports :mod:`sttw_stack.model` only to *compare*; the plant never uses it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from sim_bridge.plant.frames import attitude_zxy, rates_zxy, rot_z
from sim_bridge.plant.mjcf import REAR_FRICTION_MODELS, SimOptions
from sim_bridge.plant.mujoco_plant import Plant
from sttw_stack.core.params import VehicleParams

#: Armature (kg m^2) that freezes a joint's acceleration for the probe (vs ~1e-2 inertias).
_HOLD_ARMATURE = 1e6
PAPER_STEER_DEG = (5.0, 10.0, 15.0)
PAPER_YAW_RATES = tuple(float(v) for v in np.round(np.linspace(0.6, 1.5, 10), 3))
#: Default averaging window (s): long enough for MuJoCo's contact settling (~5-10 ms) to
#: be a small part, short enough that the state stays near the probed one.
DEFAULT_WINDOW_S = 0.03


def mujoco_accelerations(plant: Plant, forward: bool = True) -> np.ndarray:
    """[phiddot, psiddot, omegadot_f] (paper signs) of the plant's current state.

    Holds the inputs (steer and rear spin accelerations ~0) as the paper's model does;
    ``forward=False``: the caller already holds them and ran ``plant.forward()``.
    Roll and yaw accelerations are the second derivatives of the Z-X-Y attitude angles
    (see :mod:`sim_bridge.plant.frames`), from the frame's angular acceleration:
    with w' = Rz^T w, dw'/dt = Rz^T wdot - yawdot z x w', and w' = (rolldot,
    pitchdot cos(roll), yawdot + pitchdot sin(roll)).
    """
    d = plant.data
    if forward:
        with _HeldInputs(plant):
            qacc = d.qacc.copy()
        plant.forward()
    else:  # the caller holds the inputs and has just run plant.forward()
        qacc = d.qacc.copy()
    v = plant.index.vadr["root"]
    rot = d.xmat[plant.index.frame].reshape(3, 3)
    yaw, roll, _ = attitude_zxy(rot)
    omega_w = rot @ d.qvel[v + 3 : v + 6]
    alpha_w = rot @ qacc[v + 3 : v + 6]
    rz = rot_z(yaw)
    w = rz.T @ omega_w
    yawdot, rolldot, pitchdot = rates_zxy(omega_w, rot)
    dw = rz.T @ alpha_w - np.cross([0.0, 0.0, yawdot], w)
    rollddot = dw[0]
    pitchddot = (dw[1] + pitchdot * rolldot * math.sin(roll)) / math.cos(roll)
    yawddot = dw[2] - pitchddot * math.sin(roll) - pitchdot * rolldot * math.cos(roll)
    return np.array([rollddot, -yawddot, qacc[plant.index.vadr["front_spin"]]])


class _HeldInputs:
    """Context manager: the steer and rear-spin joints get :data:`_HOLD_ARMATURE`."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.dofs = [plant.index.vadr["steer"], plant.index.vadr["rear_spin"]]

    def __enter__(self) -> None:
        m = self.plant.model
        self.saved = m.dof_armature[self.dofs].copy()
        m.dof_armature[self.dofs] = _HOLD_ARMATURE
        self.plant.forward()

    def __exit__(self, *exc: object) -> None:
        self.plant.model.dof_armature[self.dofs] = self.saved


@dataclass(frozen=True)
class Probe:
    """MuJoCo vs model at one placed state (rad/s^2; normal sums as multiples of m g).

    ``mujoco_instant``/``model_instant``: [phiddot, psiddot, omegadot_f] at the placed
    state. ``mujoco_window``: mean over the window, (rate(T) - rate(0)) / T.
    ``model_window``: the model's accelerations averaged over MuJoCo's trajectory in the
    window (same held inputs). ``normal_instant``/``normal_window``: (N_f + N_r) / (m g),
    at the placed state and averaged over the window's physics steps.
    """

    mujoco_instant: tuple[float, float, float]
    model_instant: tuple[float, float, float]
    mujoco_window: tuple[float, float, float]
    model_window: tuple[float, float, float]
    normal_instant: float
    normal_window: float


def probe(plant: Plant, model, u: np.ndarray, window_s: float = DEFAULT_WINDOW_S) -> Probe:
    """Probe the plant's current (just placed) state with the inputs ``u`` held.

    Leaves the plant at the end of the window (with its armature restored).
    """
    weight = plant.params.mass_kg * plant.params.gravity_m_s2
    steps = max(1, int(round(window_s * 1e9 / plant.timestep_ns)))
    with _HeldInputs(plant):
        truth = plant.truth()
        start = truth.state
        instant = mujoco_accelerations(plant, forward=False)
        model_instant = model.accelerations(start, u)
        normal_instant = (truth.rear_normal_n + truth.front_normal_n) / weight
        model_sum, normal_sum = np.zeros(3), 0.0
        for _ in range(steps):
            model_sum += model.accelerations(truth.state, u)
            plant.step_physics(1)
            truth = plant.truth()
            normal_sum += truth.rear_normal_n + truth.front_normal_n
    duration = steps * plant.timestep_ns * 1e-9
    window = (truth.state[2:] - start[2:]) / duration
    as3 = lambda v: tuple(float(x) for x in v)  # noqa: E731
    return Probe(
        as3(instant),
        as3(model_instant),
        as3(window),
        as3(model_sum / steps),
        float(normal_instant),
        float(normal_sum / steps / weight),
    )


@dataclass(frozen=True)
class EquilibriumRow:
    steer_deg: float
    yaw_rate_rad_s: float
    converged: bool
    roll_rad: float
    front_wheel_rad_s: float
    rear_wheel_rad_s: float
    probe: Probe | None


def _plant(params: VehicleParams, rear_friction: str, seed: int = 0) -> Plant:
    return Plant(params, seed=seed, options=SimOptions(rear_friction=rear_friction))


def equilibrium_table(
    params: VehicleParams | None = None,
    rear_friction: str = "coulomb",
    window_s: float = DEFAULT_WINDOW_S,
    steer_deg: tuple[float, ...] = PAPER_STEER_DEG,
    yaw_rates: tuple[float, ...] = PAPER_YAW_RATES,
) -> list[EquilibriumRow]:
    """Experiment 1: MuJoCo's accelerations at NDESA equilibria (the model says 0)."""
    from sttw_stack.equilibrium import ndesa
    from sttw_stack.model import DriftModel

    p = params or VehicleParams()
    plant = _plant(p, rear_friction)
    model = DriftModel(p)
    rows = []
    for angle in steer_deg:
        for rate in yaw_rates:
            eq = ndesa(-math.copysign(math.radians(angle), rate), rate, p)
            if not eq.converged:
                rows.append(EquilibriumRow(angle, rate, False, math.nan, math.nan, math.nan, None))
                continue
            plant.reset_to_equilibrium(eq)
            result = probe(plant, model, np.array([0.0, eq.rear_wheel_rad_s]), window_s)
            rows.append(
                EquilibriumRow(
                    angle, rate, True, eq.roll_rad, eq.front_wheel_rad_s, eq.rear_wheel_rad_s, result
                )
            )
    return rows


@dataclass(frozen=True)
class SlidingComparison:
    """RMS over samples of [phiddot, psiddot, omegadot_f] (rad/s^2), instant and window."""

    samples: int
    seed: int
    rms_model_instant: tuple[float, float, float]
    rms_difference_instant: tuple[float, float, float]
    rms_model_window: tuple[float, float, float]
    rms_difference_window: tuple[float, float, float]
    probes: list[Probe]

    @staticmethod
    def relative(diff: tuple[float, ...], scale: tuple[float, ...]) -> tuple[float, ...]:
        return tuple(d / s if s > 0 else math.nan for d, s in zip(diff, scale))


def sliding_comparison(
    params: VehicleParams | None = None,
    samples: int = 60,
    seed: int = 0,
    rear_friction: str = "coulomb",
    window_s: float = DEFAULT_WINDOW_S,
) -> SlidingComparison:
    """Experiment 2: accelerations at random sliding states near the paper's equilibria.

    States: an NDESA equilibrium drawn from the grid, perturbed uniformly by +-0.05 rad
    steer, +-0.1 rad roll, +-0.5 rad/s roll rate, +-0.2 rad/s yaw rate, +-3 rad/s front
    wheel; inputs: steer rate +-0.5 rad/s, rear wheel the equilibrium's +-5 rad/s. The
    draw depends on ``seed`` only (not on the friction model), so both models see the
    same states.
    """
    from sttw_stack.equilibrium import ndesa
    from sttw_stack.model import DriftModel

    p = params or VehicleParams()
    rng = np.random.default_rng(seed)
    plant = _plant(p, rear_friction, seed)
    model = DriftModel(p)
    probes: list[Probe] = []
    while len(probes) < samples:
        angle = float(rng.choice(PAPER_STEER_DEG))
        rate = float(rng.uniform(0.6, 1.5)) * float(rng.choice([-1.0, 1.0]))
        eq = ndesa(-math.copysign(math.radians(angle), rate), rate, p)
        if not eq.converged:
            continue
        x = np.array([eq.steer_rad, eq.roll_rad, 0.0, eq.yaw_rate_rad_s, eq.front_wheel_rad_s])
        x = x + rng.uniform(-1, 1, 5) * np.array([0.05, 0.1, 0.5, 0.2, 3.0])
        u = np.array([rng.uniform(-0.5, 0.5), eq.rear_wheel_rad_s + rng.uniform(-5.0, 5.0)])
        plant.set_state(x, u)
        probes.append(probe(plant, model, u, window_s))

    def rms(rows: list[tuple[float, float, float]]) -> tuple[float, float, float]:
        return tuple(float(v) for v in np.sqrt(np.mean(np.square(rows), axis=0)))  # type: ignore[return-value]

    def diff(a: str, b: str) -> tuple[float, float, float]:
        return rms([tuple(np.subtract(getattr(q, a), getattr(q, b))) for q in probes])

    return SlidingComparison(
        samples,
        seed,
        rms([q.model_instant for q in probes]),
        diff("mujoco_instant", "model_instant"),
        rms([q.model_window for q in probes]),
        diff("mujoco_window", "model_window"),
        probes,
    )


def fidelity_report(
    params: VehicleParams | None = None,
    samples: int = 60,
    seed: int = 0,
    window_s: float = DEFAULT_WINDOW_S,
    rear_friction: tuple[str, ...] = REAR_FRICTION_MODELS,
) -> dict[str, tuple[list[EquilibriumRow], SlidingComparison]]:
    """Both experiments for each rear-friction model: {model name: (rows, sliding)}."""
    return {
        mode: (
            equilibrium_table(params, mode, window_s),
            sliding_comparison(params, samples, seed, mode, window_s),
        )
        for mode in rear_friction
    }


def as_json(report: dict[str, tuple[list[EquilibriumRow], SlidingComparison]]) -> dict:
    return {
        mode: {"equilibria": [asdict(r) for r in rows], "sliding": asdict(sl)}
        for mode, (rows, sl) in report.items()
    }
