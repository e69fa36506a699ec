"""The ``[io] backend = "sim"`` table: the MuJoCo plant built, floored and placed from its ``[io]`` table.

:func:`plant_from_config` reads the table and the run's :class:`~sttw_stack.core.config.RunFacts`
(the vehicle, its actuators, the period, the seed, the first target, whether the controller
starts at rest); :meth:`sim_bridge.plant.sim_io.PlantIO.from_config` wraps the plant.

Keys of ``[io]`` for the simulator (SI; all optional)::

    floor = "uniform" | "tiles" | "patch" | "step"
    mu = 0.3               uniform: the floor's mu; patch: mu before the line; step: mu before the step
                           (default: [vehicle] friction_coefficient)
    mu_after = 0.2         patch: mu at and beyond x = line_x_m; step: mu from mu_step_at_s on
    line_x_m = 2.0         patch: where the friction changes (MuJoCo world x)
    mu_step_at_s = 2.0     step: when the whole floor's mu changes (s of the plant's clock, the
                           truth's t; the robot is placed at 0, the drives go live ~0.1 s later)
    friction_min = 0.25    tiles: lowest tile mu
    friction_max = 0.35    tiles: highest tile mu
    tile_m = 0.5           tiles: edge length
    perturb = true         start near the first equilibrium with a seeded perturbation ([run] seed)
    start = "equilibrium"  "equilibrium": in the first target's drift; "rest": upright at rest at the origin
    launch_assist_m_s = 0.8   hold the frame upright below this forward speed (a launch stand /
                           training wheels, sim_bridge.plant.assist); omitted: no assist
    position = "none"      an emulated position source: "mocap" | "gnss" | "none"
                           (sim_bridge.plant.position: rates, latency, noise)
    position_rate_hz, position_latency_s, position_std_m, position_dropout_percent
                           override that source's rate (Hz), latency (s), noise (m per axis) and
                           lost fixes (%)
    mocap_message = "att_pos_mocap"   the virtual bike's flight controller sends motion capture as
                           ATT_POS_MOCAP, "vision_position_estimate" or "odometry" (through frames;
                           the robot side's [io] key of the same name decodes it; the direct plant
                           has no wire and ignores it)

With ``start = "equilibrium"`` (the default) the robot starts in the drift equilibrium (NDESA,
on the controller's model) of the schedule's first target, perturbed in roll, roll rate, yaw
rate and front wheel speed by a draw from the plant's seeded generator. With ``start =
"rest"`` it starts upright, at rest, steer straight, heading +X, with a seeded roll and
roll rate perturbation of the same sigmas (the full-run scenario).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from sim_bridge.errors import SimConfigError
from sim_bridge.plant.floors import PatchFloor, TileFloor, TimedFloor, UniformFloor
from sim_bridge.plant.mujoco_plant import Plant
from sim_bridge.plant.position import PositionSourceSettings
from sttw_stack.core.config import ConfigError, RunFacts, table_from_mapping
from sttw_stack.equilibrium import ndesa

#: Initial perturbation scale (1 sigma) drawn from the seed: roll, roll rate, yaw rate, omega_f.
PERTURBATION_SIGMA = (0.01, 0.02, 0.03, 0.3)


@dataclass(frozen=True)
class SimIoOptions:
    """The simulator's ``[io]`` keys (see the module docstring)."""

    floor: Literal["uniform", "tiles", "patch", "step"] = "uniform"
    mu: float | None = None
    mu_after: float = 0.2
    line_x_m: float = 2.0
    mu_step_at_s: float = 2.0
    friction_min: float = 0.25
    friction_max: float = 0.35
    tile_m: float = 0.5
    perturb: bool = True
    start: Literal["equilibrium", "rest"] = "equilibrium"
    launch_assist_m_s: float | None = None
    position: Literal["none", "mocap", "gnss"] = "none"
    position_rate_hz: float | None = None
    position_latency_s: float | None = None
    position_std_m: float | None = None
    position_dropout_percent: float = 0.0
    mocap_message: Literal["att_pos_mocap", "vision_position_estimate", "odometry"] = "att_pos_mocap"

    def position_settings(self) -> PositionSourceSettings | None:
        """The emulated position source (None for "none"); ConfigError naming the key out of range."""
        if self.position == "none":
            return None
        return PositionSourceSettings.for_source(
            self.position,
            self.position_rate_hz,
            self.position_latency_s,
            self.position_std_m,
            self.position_dropout_percent,
        )

    def __post_init__(self) -> None:
        if self.launch_assist_m_s is not None and not 0.0 < self.launch_assist_m_s <= 3.0:
            raise ConfigError(
                f"launch_assist_m_s: expected a speed in (0, 3] m/s, got {self.launch_assist_m_s!r}"
            )
        if not 0.0 < self.friction_min <= self.friction_max <= 2.0:
            raise ConfigError(
                f"friction_min/friction_max: expected 0 < min <= max <= 2, got "
                f"{self.friction_min:g} and {self.friction_max:g}"
            )

    def build_floor(self, default_mu: float, seed: int):
        """The floor these options describe (tiles drawn with ``seed``)."""
        mu = self.mu if self.mu is not None else default_mu
        try:
            if self.floor == "tiles":
                return TileFloor(
                    tile_m=self.tile_m, mu_min=self.friction_min, mu_max=self.friction_max, seed=seed
                )
            if self.floor == "patch":
                return PatchFloor(mu_before=mu, mu_after=self.mu_after, line_x_m=self.line_x_m)
            if self.floor == "step":
                return TimedFloor.step(mu, self.mu_after, self.mu_step_at_s)
            return UniformFloor(mu)
        except (SimConfigError, ValueError) as exc:
            raise ConfigError(f"[io] {exc}") from None


def start_equilibrium(facts: RunFacts):
    """NDESA at the schedule's first target on the controller's model; ConfigError if there is none."""
    steer, yaw = facts.start_target
    start = ndesa(steer, yaw, facts.model_params or facts.vehicle)
    if not start.converged:
        raise ConfigError(
            f"[targets] steer_deg/yaw_rate_rad_s: no drift equilibrium at {math.degrees(steer):.2f} deg, "
            f"{yaw:.3f} rad/s (counter-steer: sign(steer) = -sign(yaw rate))"
        )
    return start


def check_start(start: str, facts: RunFacts) -> None:
    """``[io] start`` must be where the controller starts: "rest" for one that starts at rest (the
    full run's supervisor, in its upright phase), "equilibrium" otherwise (the drift MPC cannot
    ride off from rest); ConfigError naming both."""
    if facts.start_at_rest != (start == "rest"):
        raise ConfigError(
            f"[io] start: {start!r} does not go with [controller] name = "
            f'{facts.controller!r} (a full run starts at rest: start = "rest"; the drift MPC '
            'starts in the drift: start = "equilibrium")'
        )


def plant_from_config(io_options: Mapping[str, Any], facts: RunFacts) -> Plant:
    """The plant ``[io]`` (``io_options``) and the run's facts describe: built from the vehicle and its
    actuators, its floor from ``[io]``, stepped every ``facts.period_s``, placed near the first
    target's equilibrium (or at rest)."""
    options = table_from_mapping(SimIoOptions, io_options, "io")
    check_start(options.start, facts)
    start = start_equilibrium(facts)
    seed = facts.seed
    floor = options.build_floor(facts.vehicle.friction_coefficient, seed)
    plant = Plant(facts.vehicle, floor, seed=seed, control_period_s=facts.period_s, limits=facts.limits)
    plant.set_launch_assist(options.launch_assist_m_s)
    if options.start == "rest":
        plant.set_state(*rest_point(options.perturb, plant.rng))
    else:
        plant.set_state(*start_point(start, options.perturb, plant.rng))
    return plant


def rest_point(perturb: bool, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The start (x, u) upright at rest: zero but for a seeded roll and roll rate (one draw of the first two
    :data:`PERTURBATION_SIGMA` from ``rng`` when ``perturb``)."""
    x = np.zeros(5)
    if perturb:
        x[1:3] = rng.normal(0.0, PERTURBATION_SIGMA[:2])
    return x, np.zeros(2)


def start_point(start, perturb: bool, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The start (x, u) near the equilibrium ``start`` (from :func:`start_equilibrium`):
    perturbed in roll, roll rate, yaw rate and omega_f by one draw of :data:`PERTURBATION_SIGMA`
    from ``rng`` when ``perturb`` (a plant's ``rng``, i.e. ``default_rng([run] seed)``)."""
    perturbation = rng.normal(0.0, PERTURBATION_SIGMA) if perturb else np.zeros(4)
    return start.state + np.concatenate([[0.0], perturbation]), start.input
