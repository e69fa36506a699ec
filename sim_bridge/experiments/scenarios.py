"""Named closed-loop scenarios on the virtual bike: the paper's Section V experiments.

A scenario is a run configuration shipped with the package (``sttw_stack/configs/NAME.toml``;
``sttw sim show NAME`` prints it) and :func:`run_scenario` runs one through the composition
root (:func:`sttw_stack.app.run.run`) with the keyword overrides the CLI offers.

Runs are lock-step and deterministic: the plant's clock drives the loop, every random
thing takes the seed, and the MPC's wall-clock deadline is not enforced unless asked
(``enforce_deadline``), because a noisy machine would otherwise change the trajectory.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from sttw_stack.app.config import ConfigError, RunConfig, TargetsTable, load_config
from sttw_stack.app.plugins import FRICTION_ESTIMATORS, estimates_friction
from sttw_stack.app.run import RunOutcome, run
from sttw_stack.control.mpc.controller import MPCConfig
from sttw_stack.core.errors import UserError
from sttw_stack.core.params import VehicleParams

#: The friction hand-off gate ``adapt=True`` uses when the scenario sets none (the shipped
#: friction scenarios' value: the EKF's mu std settles at ~0.01 while the rear tyre slides).
DEFAULT_FRICTION_STD_MAX = 0.02
#: The scenarios shipped with the package, by name.
SCENARIOS: tuple[str, ...] = ("steady-drift", "transition", "variable-friction")


class ScenarioError(UserError):
    """A scenario that cannot be set up; the message names the input."""


def scenario_config(
    name: str | Path,
    *,
    duration_s: float | None = None,
    seed: int | None = None,
    steer_rad: float | None = None,
    yaw_rate_rad_s: float | None = None,
    friction_min: float | None = None,
    friction_max: float | None = None,
    params: VehicleParams | None = None,
    mpc_config: MPCConfig | None = None,
    controller_model: str | None = None,
    enforce_deadline: bool | None = None,
    io: str | None = None,
    estimator: str | None = None,
    drift_s: float | None = None,
    adapt: bool | None = None,
    centre_m: tuple[float, float] | None = None,
    radius_m: float | None = None,
    position: str | None = None,
) -> RunConfig:
    """The configuration of scenario ``name`` (a shipped name or a .toml path) with overrides applied.

    ``steer_rad``/``yaw_rate_rad_s`` replace the targets by a steady drift there (either alone
    keeps the other's first waypoint). ``io`` names the [io] back-end ("sim", "frames"; the
    floor keys are kept), ``estimator`` the [estimator] name (a different estimator than the
    scenario's drops the scenario's own keys for its estimator, such as the EKF's tuning, and
    keeps the common ones, ``friction_std_max``). ``drift_s`` sets a full run's
    ``[controller] drift_s`` (:class:`ScenarioError` for a scenario whose controller is not
    "full-run"). ``adapt`` turns friction adaptation on (``[estimator] friction_std_max``: the
    scenario's, else :data:`DEFAULT_FRICTION_STD_MAX`; :class:`ScenarioError` for an estimator
    that estimates no mu) or off. ``centre_m`` / ``radius_m`` place the drift circle in the world
    (``[targets] centre_m`` / ``radius_m``); ``position`` sets ``[io] position``. Omitted, an
    estimator that estimates mu
    (:data:`~sttw_stack.app.plugins.FRICTION_ESTIMATORS`) adapts by default, with the same gate;
    another estimator than the scenario's that estimates none drops the file's gate (its
    estimator's); a scenario file of its own that asks an estimator without mu to adapt is
    refused by the run (``[estimator] friction_std_max``).
    """
    try:
        config = load_config(name)
    except ConfigError as exc:
        raise ScenarioError(f"--scenario: {exc}") from None
    if drift_s is not None and config.controller.name != "full-run":
        raise ScenarioError(
            f'--drift-s: only for a full run ([controller] name = "full-run"); scenario '
            f"{name} has [controller] name = {config.controller.name!r}"
        )
    overrides = {
        "run__duration_s": duration_s,
        "run__seed": seed,
        "controller__model": controller_model,
        "controller__enforce_deadline": enforce_deadline,
        "controller__drift_s": drift_s,
    }
    try:
        config = config.with_overrides(**{k: v for k, v in overrides.items() if v is not None})
    except ConfigError as exc:
        raise ScenarioError(str(exc)) from None
    if params is not None:
        config = config.replace(vehicle=params)
    if mpc_config is not None:
        config = config.replace(controller_mpc=mpc_config)
    if steer_rad is not None or yaw_rate_rad_s is not None:
        steer = steer_rad if steer_rad is not None else config.targets.steer_rad[0][1]
        yaw = yaw_rate_rad_s if yaw_rate_rad_s is not None else config.targets.yaw_rate_rad_s[0][1]
        config = config.replace(
            targets=replace(
                config.targets, steer_rad=((0.0, float(steer)),), yaw_rate_rad_s=((0.0, float(yaw)),)
            )
        )
    if centre_m is not None or radius_m is not None:
        table = config.targets.as_toml_values()
        table.update({"centre_m": centre_m} if centre_m is not None else {})
        table.update({"radius_m": radius_m} if radius_m is not None else {})
        try:
            config = config.replace(targets=TargetsTable.from_mapping(table))
        except ConfigError as exc:
            # the flags' names, not the file's keys
            message = str(exc).replace("centre_m = [x, y]", "--centre X Y")
            message = message.replace("[targets] centre_m", "--centre").replace(
                "[targets] radius_m", "--radius"
            )
            raise ScenarioError(message) from None
    io_options = dict(config.io.options)
    for key, value in (
        ("friction_min", friction_min),
        ("friction_max", friction_max),
        ("position", position),
    ):
        if value is not None:
            io_options[key] = value
    config = config.replace(io=replace(config.io, name=io or config.io.name, options=io_options))
    switched = estimator is not None and estimator != config.estimator.name
    if switched:
        # the scenario's tuning of its estimator (e.g. the EKF's friction_change_sigma) is not the
        # other estimator's: running friction-step with --estimator truth must not be refused for it
        config = config.replace(estimator=replace(config.estimator, name=estimator), estimator_options={})
    with_mu = estimates_friction(config.estimator.name)
    if adapt and not with_mu:
        raise ScenarioError(
            f"--adapt: estimator {config.estimator.name!r} estimates no friction (mu), so nothing would "
            f"adapt; add --estimator {' or '.join(sorted(FRICTION_ESTIMATORS))}, or drop --adapt"
        )
    if adapt is False or (switched and not with_mu):
        # off as asked; or the file's gate was its own estimator's, and this one has no mu to hand over
        gate = None
    elif with_mu:
        # on as asked, or by default: an estimator that estimates mu adapts unless told --no-adapt (a
        # new user's --estimator ekf on a 0.20 floor must not keep the prior 0.30 and fall)
        gate = config.estimator.friction_std_max or DEFAULT_FRICTION_STD_MAX
    else:
        gate = config.estimator.friction_std_max  # the file's own: refused by the run if it names a gate
    return config.replace(estimator=replace(config.estimator, friction_std_max=gate))


def run_scenario(
    name: str | Path, *, progress: Callable[[int, int], None] | None = None, **overrides
) -> RunOutcome:
    """Run scenario ``name`` (see :func:`scenario_config` for the overrides) and summarise it.

    The summary's keys are :func:`sttw_stack.app.summary.summarise`'s plus what ran (see
    :func:`sttw_stack.app.run.run`).
    """
    config = scenario_config(name, **overrides)
    try:
        return run(config, progress, confirm_arm=lambda: True)  # a simulation: arming moves nothing real
    except ConfigError as exc:
        raise ScenarioError(str(exc)) from None
