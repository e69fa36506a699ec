"""The plug-in table: every interchangeable part of a run, by the name its configuration uses.

The real plug-in points, one table each, every entry built from its own table plus the run's
facts (the composition root, :mod:`sttw_stack.app.run`, asks here and nowhere else):

- :data:`IO_BACKENDS` (``[io] backend``): a :class:`~sttw_stack.loop.interfaces.VehicleIO` class as
  ``"module:Class"``, built by its ``from_config(options, facts)``;
- :data:`ESTIMATORS` (``[estimator] name``): an :class:`~sttw_stack.loop.interfaces.Estimator`;
- :data:`CONTROLLERS` (``[controller] name``): a :class:`~sttw_stack.loop.interfaces.Controller`;
- :data:`SINKS` (``[telemetry] sinks``): a :class:`~sttw_stack.telemetry.sinks.Sink`.

Everything is imported lazily, when a name is used: a back-end class by its string (python-can's
``BACKENDS`` table), the others inside their builders here (plain imports, function-local). So
``import sttw_stack`` and ``sttw --help`` never import MuJoCo, Ray, python-can or pymavlink, and a
missing dependency is a one-line error naming it. The ``sttw`` command groups are dispatched by
:mod:`sttw_stack.app.cli` itself (its own lazy table): they are the command line's, not the run's.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from sttw_stack.app.config import PATH_KEYS, ConfigError, RunConfig
from sttw_stack.control.mpc.controller import MPCConfig
from sttw_stack.core.config import RunFacts
from sttw_stack.core.errors import UserError
from sttw_stack.loop.interfaces import Controller, Estimator, PrearmSpec, VehicleIO
from sttw_stack.telemetry.sinks import MemorySink, Sink

if TYPE_CHECKING:
    from sttw_stack.control.mpc.reference import ReferenceGenerator
    from sttw_stack.control.path.circle import CircleTracker

#: ``[io] backend`` -> "module:Class" of the :class:`~sttw_stack.loop.interfaces.VehicleIO` back-ends.
IO_BACKENDS: dict[str, str] = {
    "sim": "sim_bridge.plant.sim_io:PlantIO",
    "frames": "sim_bridge.bike.frames_io:FramesIO",
    "hardware": "drivers.hardware_io:HardwareIO",
    "replay": "sttw_stack.app.replay:ReplayIO",
}
#: The back-ends whose simulated floor the Rerun sink draws
#: (:func:`sim_bridge.plant.floor_view.floor_rectangles`).
SIMULATED_FLOORS = frozenset({"sim", "frames"})


def resolve(registry: dict[str, str], name: str, what: str, error: type[UserError] = UserError) -> Any:
    """The attribute ``registry[name]`` names; ``error`` (naming ``what``) if unknown or not importable."""
    if name not in registry:
        raise error(f"{what} {name!r}: unknown (expected one of {', '.join(sorted(registry))})")
    module_name, _, attribute = registry[name].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise error(
            f"{what} {name!r}: cannot import {module_name} ({exc}; install its dependencies)"
        ) from None
    return getattr(module, attribute)


def io_class(name: str, error: type[UserError] = UserError) -> type[VehicleIO]:
    """The back-end class ``[io] backend = name`` names (imported now)."""
    return resolve(IO_BACKENDS, name, "[io] backend", error)


def create_io(name: str, **kwargs: Any) -> VehicleIO:
    """Back-end ``name`` built in code from its constructor's ``kwargs`` (not opened)."""
    return resolve(IO_BACKENDS, name, "io backend")(**kwargs)


# ----------------------------------------------------------------------------------------
# What each part is told of the run


def run_facts(config: RunConfig) -> RunFacts:
    """What a vehicle back-end must know of ``config``'s run beyond its own ``[io]`` table."""
    steer, yaw = config.targets.schedule()(np.array([0.0]))
    return RunFacts(
        vehicle=config.vehicle,
        limits=config.actuator_limits,
        period_s=config.controller_mpc.dt_s,
        seed=config.run.seed,
        model_params=config.model_params,
        start_target=(float(steer[0]), float(yaw[0])),
        # the supervisors start upright, at rest
        start_at_rest=config.controller.name in ("full-run", "figure-eight"),
        controller=config.controller.name,
        odrive_watchdog_timeout_s=config.safety.odrive_watchdog_timeout_s,
    )


def prearm_spec(config: RunConfig) -> PrearmSpec:
    """What a back-end's pre-arm checks compare the vehicle with, from ``config``."""
    yaw = config.targets.yaw_rate_rad_s
    return PrearmSpec(
        safety=config.safety,
        mpc=config.controller_mpc,
        steer_targets_rad=tuple(v for _, v in config.targets.steer_rad),
        yaw_rate_target_rad_s=float(yaw[0][1]) if yaw else 0.0,
    )


# ----------------------------------------------------------------------------------------
# I/O back-ends and estimators


def io_from_config(config: RunConfig) -> VehicleIO:
    """The ``[io]`` back-end, built by its ``from_config`` from its table and the run's facts (not opened)."""
    return io_class(config.io.name, ConfigError).from_config(config.io.options, run_facts(config))


def _truth(config: RunConfig, io: VehicleIO) -> Estimator:
    from estimators.ground_truth import GroundTruthEstimator

    return GroundTruthEstimator.from_config(config.estimator_options, io)


def _sensors(config: RunConfig, io: VehicleIO) -> Estimator:
    from estimators.sensor_direct import SensorDirectEstimator

    return SensorDirectEstimator.from_config(config.estimator_options)


def _ekf(config: RunConfig, io: VehicleIO) -> Estimator:
    from estimators.ekf.filter import EkfEstimator

    return EkfEstimator.from_config(config.estimator_options, config.model_params, io)


#: ``[estimator] name`` -> a builder ``(config, io) -> Estimator`` (it checks its own keys).
ESTIMATORS: dict[str, Callable[[RunConfig, VehicleIO], Estimator]] = {
    "truth": _truth,
    "sensors": _sensors,
    "ekf": _ekf,
}
#: The estimators whose estimate carries the friction coefficient (a finite ``friction_std``): only
#: these can hand a mu to the controller (``[estimator] friction_std_max``); "truth" and "sensors"
#: leave it NaN. A registered estimator that estimates mu joins this set.
FRICTION_ESTIMATORS: frozenset[str] = frozenset({"ekf"})


def estimates_friction(name: str) -> bool:
    """Whether ``[estimator] name = name`` estimates the friction coefficient (so can adapt mu)."""
    return name in FRICTION_ESTIMATORS


def check_friction_adaptation(config: RunConfig) -> None:
    """:class:`ConfigError` naming ``[estimator] friction_std_max`` when ``config`` asks for friction
    adaptation from an estimator that estimates no mu (the gate would silently never open)."""
    name = config.estimator.name
    if config.estimator.friction_std_max is not None and not estimates_friction(name):
        able = ", ".join(sorted(FRICTION_ESTIMATORS))
        raise ConfigError(
            f"[estimator] friction_std_max: estimator {name!r} estimates no friction (mu), so nothing "
            f"would adapt; remove the key or name an estimator that does ({able})"
        )


def estimator_from_config(config: RunConfig, io: VehicleIO) -> Estimator:
    """The ``[estimator]`` on ``io`` (not opened yet: nothing is read at construction)."""
    build = ESTIMATORS.get(config.estimator.name)
    if build is None:
        known = ", ".join(sorted(ESTIMATORS))
        raise ConfigError(f"[estimator] name {config.estimator.name!r}: unknown (expected one of {known})")
    check_friction_adaptation(config)
    estimator = build(config, io)
    if io.position_source == "none" or config.estimator.name == "truth":  # the truth has its pose
        return estimator
    # the pose filter beside the drift state's estimator, on the back-end's fixes (estimators.pose)
    from estimators.pose import PosedEstimator
    from sttw_stack.model.drift import DriftModel

    model = DriftModel(config.model_params)
    return PosedEstimator(estimator, model, io.position_source, latency_s=io.position_latency_s)


def io_and_estimator_from_config(config: RunConfig) -> tuple[VehicleIO, Estimator]:
    """The ``[io]`` back-end (not opened) and the ``[estimator]`` built on it.

    Both check their own keys here (the file's parser leaves them to them), so this is also the
    check a caller makes before it writes anything (a run's log, a sweep's trials). Raises
    :class:`ConfigError` (or :class:`UserError`) for a refused key or value.
    """
    check_friction_adaptation(config)  # before the back-end (a simulator) is built
    io = io_from_config(config)
    return io, estimator_from_config(config, io)


# ----------------------------------------------------------------------------------------
# Controllers


def mpc_config_for_run(config: RunConfig) -> MPCConfig:
    """The run's MPC configuration: a simulated run's deadline only reported (``enforce_deadline``
    false: the run must not depend on machine load)."""
    mpc = config.controller_mpc
    if not config.controller.enforce_deadline:
        from dataclasses import replace

        mpc = replace(mpc, deadline_s=float("inf"))
    return mpc


def _drift_mpc(config: RunConfig, start_ns: int, announce: Callable[[str], None]) -> Controller:
    """``[controller] name = "mpc"``: the drift MPC tracking the schedule (its first build compiles it)."""
    from sttw_stack.control.loop_controller import MPCController
    from sttw_stack.control.mpc.controller import BUILD_TIME_NOTE, DriftMPC
    from sttw_stack.control.mpc.reference import ReferenceGenerator

    mpc_config = mpc_config_for_run(config)
    announce(
        f"building the MPC ({mpc_config.solver}: a first build of a formulation compiles it, "
        f"{BUILD_TIME_NOTE.get(mpc_config.solver, 'a while')}; later runs load it)"
    )
    model_params = config.model_params
    references = ReferenceGenerator(
        config.targets.schedule(), mpc_config.horizon, mpc_config.dt_s, model_params
    )
    integral = config.controller.target_integral_time_s or None
    return MPCController(
        DriftMPC(model_params, mpc_config),
        references,
        start_ns=start_ns,
        mu=config.controller.mu,
        target_integral_time_s=integral,
        hold_speed_below_mu=config.controller.hold_speed_below_mu,
        path=_circle_tracker(config, references),
    )


def _circle_tracker(
    config: RunConfig,
    references: ReferenceGenerator,
    centre_m: tuple[float, float] | None = None,
    sign: float = 1.0,
) -> CircleTracker | None:
    """The outer loop on ``[targets] centre_m`` / ``radius_m`` (None without a centre): the yaw rate of
    the wanted radius and the equilibria's dR/dpsidot there from NDESA, at the controller's mu.
    ``centre_m`` (another circle's centre) and ``sign`` (-1: the mirrored drift, steer and yaw rate
    negated) make the figure-8's second tracker."""
    from sttw_stack.control.path.circle import (
        CircleTracker,
        CircleTrackerConfig,
        model_rear_contact_velocity,
        plan_circle,
    )
    from sttw_stack.model.drift import DriftModel

    targets = config.targets
    centre_m = centre_m if centre_m is not None else targets.centre_m
    if centre_m is None:
        return None
    (_, steer), (_, yaw) = targets.steer_rad[0], targets.yaw_rate_rad_s[0]
    steer, yaw = sign * steer, sign * yaw
    chosen = {key: getattr(config.controller, key) for key in PATH_KEYS}
    settings = {key.removeprefix("path_"): value for key, value in chosen.items() if value is not None}
    model = DriftModel(config.model_params)

    def equilibrium_at(yaw_rate: float):
        return references.steady_reference(steer, yaw_rate, config.controller.mu).x_target

    try:
        plan = plan_circle(equilibrium_at, model, yaw, targets.radius_m)
    except ValueError as exc:
        raise ConfigError(f"[targets] {exc}") from None
    return CircleTracker(
        CircleTrackerConfig(centre_m=centre_m, **settings),
        model_rear_contact_velocity(model),
        plan.radius_slope_m_per_rad_s,
        base_yaw_offset_rad_s=plan.yaw_rate_rad_s - yaw,
        radius_m=plan.radius_m,
        yaw_rate_rad_s=plan.yaw_rate_rad_s,
    )


def _full_run(config: RunConfig, start_ns: int, announce: Callable[[str], None]) -> Controller:
    """``[controller] name = "full-run"``: the phase supervisor around the drift MPC
    (:mod:`sttw_stack.control.full_run.supervisor`). The planned entry / exit (``entry_plan`` /
    ``exit_plan = "ocp"``) are solved (or loaded from the cache) here, before the run, so no
    control step waits for ipopt."""
    from sttw_stack.control.full_run.supervisor import FullRunController

    supervisor = FullRunController(
        _drift_mpc(config, start_ns, announce),
        config.model_params,
        config.controller_mpc.dt_s,
        _full_run_config(config),
    )
    return _prepared(config, supervisor, announce)


def _full_run_config(config: RunConfig):
    """The full-run supervisor's settings from ``[controller]``."""
    from sttw_stack.control.full_run.supervisor import FullRunConfig

    ctl = config.controller
    return FullRunConfig(
        drift_s=ctl.drift_s,
        entry_speed_m_s=ctl.entry_speed_m_s,
        stop_request_at_s=ctl.stop_request_at_s,
        entry_plan=ctl.entry_plan,
        entry=ctl.entry,
        exit_plan=ctl.exit_plan,
    )


def _prepared(config: RunConfig, supervisor, announce: Callable[[str], None]) -> Controller:
    """``supervisor`` at the controller's mu, its plans solved before the run."""
    ctl = config.controller
    if ctl.mu is not None:
        supervisor.set_mu(ctl.mu)
    supervisor.prepare(announce)
    return supervisor


def _figure_eight(config: RunConfig, start_ns: int, announce: Callable[[str], None]) -> Controller:
    """``[controller] name = "figure-eight"``: the full run's supervisor with the drift and its mirror
    on two tangent circles (:mod:`sttw_stack.control.full_run.figure_eight`): the first about ``[targets]
    centre_m``, the second 2 ``radius_m`` away at ``figure_eight_deg``, one outer loop on each."""
    from sttw_stack.control.full_run.figure_eight import (
        FigureEight,
        FigureEightConfig,
        FigureEightController,
    )

    mpc = _drift_mpc(config, start_ns, announce)
    first = mpc.path
    targets, ctl = config.targets, config.controller
    direction = 90.0 if targets.figure_eight_deg is None else targets.figure_eight_deg
    figure = FigureEight(targets.centre_m, first.circle.radius_m, direction)
    second = _circle_tracker(config, mpc.references, tuple(figure.centres[1].tolist()), sign=-1.0)
    supervisor = FigureEightController(
        mpc,
        config.model_params,
        config.controller_mpc.dt_s,
        (first, second),
        figure,
        _full_run_config(config),
        FigureEightConfig(
            laps=int(ctl.figure_eight_laps),
            circle_laps=ctl.figure_eight_circle_laps,
            transition=ctl.figure_eight_transition,
            switch_blend_s=ctl.figure_eight_switch_blend_s,
        ),
    )
    return _prepared(config, supervisor, announce)


#: ``[controller] name`` -> a builder ``(config, start_ns, announce) -> Controller``; ``start_ns``:
#: the I/O time at which the schedule's t = 0 falls; ``announce`` hears about slow steps first.
CONTROLLERS: dict[str, Callable[[RunConfig, int, Callable[[str], None]], Controller]] = {
    "mpc": _drift_mpc,
    "full-run": _full_run,
    "figure-eight": _figure_eight,
}


def controller_from_config(
    config: RunConfig, start_ns: int, announce: Callable[[str], None] = lambda _text: None
) -> Controller:
    """The ``[controller]`` (its name is checked by the file's parser, a Literal of these names)."""
    return CONTROLLERS[config.controller.name](config, start_ns, announce)


# ----------------------------------------------------------------------------------------
# Telemetry sinks


def _mcap(config: RunConfig) -> Sink:
    from sttw_stack.telemetry.mcap_sink import RUN_METADATA, McapSink, run_metadata

    table = config.telemetry
    if not table.mcap_path:
        raise UserError(
            f"{config.source}: [telemetry] mcap_path: the mcap sink needs a file name "
            "(or pass --log FILE.mcap)"
        )
    metadata = {RUN_METADATA: run_metadata(config)}
    return McapSink(table.mcap_path, metadata=metadata, encoding=table.mcap_encoding)


def _rerun(config: RunConfig) -> Sink:
    from sttw_stack.telemetry.rerun_sink import RerunSink

    table = config.telemetry
    if not table.rerun_path and not table.rerun_live:
        raise UserError(
            f"{config.source}: [telemetry] the rerun sink needs rerun_path or rerun_live = true "
            "(or pass --rerun FILE.rrd / --rerun-live)"
        )
    floor = None
    if config.io.name in SIMULATED_FLOORS:
        from sim_bridge.plant.floor_view import floor_rectangles

        floor = floor_rectangles(config.io.options, run_facts(config))
    return RerunSink(
        table.rerun_path or None,
        table.rerun_live,
        table.rerun_port,
        recording_name=config.run.name,
        vehicle=config.vehicle,
        floor=floor,
    )


#: ``[telemetry] sinks`` -> a builder ``(config) -> Sink`` (it reads its ``[telemetry]`` keys). A run
#: always keeps its own in-memory record; naming "memory" makes it keep every message
#: (:func:`sttw_stack.app.run.run_record`).
SINKS: dict[str, Callable[[RunConfig], Sink]] = {
    "memory": lambda config: MemorySink(),
    "mcap": _mcap,
    "rerun": _rerun,
}


def sink_from_config(name: str, config: RunConfig) -> Sink:
    """The ``[telemetry] sinks`` entry ``name``, built (a log file is opened, a live server started)."""
    build = SINKS.get(name)
    if build is None:
        raise ConfigError(f"[telemetry] sinks {name!r}: unknown (expected one of {', '.join(sorted(SINKS))})")
    return build(config)
