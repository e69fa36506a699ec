"""The run configuration: one TOML file describes a whole run, validated with one-line errors.

Tables (every one optional; defaults are the paper's setup on the virtual bike)::

    [run]         name, description, duration_s, seed
    [vehicle]     the vehicle parameters (sttw_stack.core.params; the paper's Table I by default)
    [io]          backend = "sim" | ... (sttw_stack.app.plugins), plus that back-end's own keys
    [estimator]   name = "truth" | ... (sttw_stack.app.plugins), friction_std_max, plus its keys
    [controller]  name = "mpc" | "full-run", model = "extended" | "paper", mu, enforce_deadline,
                  target_integral_time_s, full-run's drift_s, entry_speed_m_s, stop_request_at_s, entry_plan,
                  exit_plan,
                  and every MPCConfig field (horizon, dt_s, q_diag, r_diag, solver, ...); the
                  interval, weights and bounds not given are scaled from [vehicle]
                  (sttw_stack.control.mpc.controller.scaled_mpc_config; the paper's tuning for Table I)
    [actuators]   servo gains and limits (sttw_stack.core.actuators.ActuatorLimits keys); those not
                  given are derived from [vehicle] (derive_actuator_limits)
    [targets]     steer_deg and yaw_rate_rad_s: a number (hold it) or [[t_s, value], ...]
                  waypoints; interpolation = "linear" | "smoothstep"
    [telemetry]   sinks = [...] (names of telemetry sinks beyond the in-memory one: "mcap", "rerun"),
                  mcap_path, rerun_path, rerun_live, rerun_port
    [safety]      the pre-arm checks (prearm, prearm_window_s, prearm_pose, limits), the
                  emergency-stop key, and the watchdogs' and failsafe ladder's thresholds
                  (stale_warn_s, hold_max_s, roll_limit_deg, deadline_miss_streak,
                  min_bus_voltage_v, odrive_watchdog_timeout_s, ...) (:class:`SafetyTable`;
                  docs/deploy.md)

Keys are SI with their unit in the name; degrees only where the key says ``_deg``. An
unknown table or key, a wrong type or an impossible value raises :class:`ConfigError`
whose message starts with the file, table and key: ``steady.toml: [controller] horizon:
expected an integer, got 'x'``. The table machinery (:class:`ConfigError`, ``coerce``,
``table_from_mapping``) is :mod:`sttw_stack.core.config`'s, shared with the parts that own
their tables: the ``[io]`` and ``[estimator]`` keys are checked by the back-end and estimator
they configure, ``[safety]`` is the failsafe ladder's table (:mod:`sttw_stack.loop.failsafe`).

The configurations shipped with the package (``sttw sim show NAME`` prints one) live in
``sttw_stack/configs/NAME.toml``; :func:`load_config` takes a shipped name or a path.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from sttw_stack.core.config import ConfigError, check_positive, coerce, table_from_mapping, unknown_key_hint
from sttw_stack.core.errors import UserError
from sttw_stack.core.fileio import parse_toml, read_toml
from sttw_stack.core.params import DEFAULT_PARAMS, MODEL_VARIANTS, VehicleParams
from sttw_stack.loop.failsafe import SafetyTable
from sttw_stack.loop.scheduling import check_priority

#: Tables a run configuration may have.
TABLES = ("run", "vehicle", "actuators", "io", "estimator", "controller", "targets", "telemetry", "safety")


# ----------------------------------------------------------------------------------------
# The tables


@dataclass(frozen=True)
class RunTable:
    """``[run]``: what the run is and how long it lasts.

    Attributes:
        name: a short name for summaries and logs.
        description: one line for people.
        duration_s: I/O time to run for (s).
        seed: seed of everything random in the run (initial perturbation, friction tiles,
            sensor noise).
        realtime_priority: run the control loop under SCHED_FIFO at this priority (1-99; 0: the
            normal scheduler). For a loop on the wall clock (a robot, the virtual bike in its own
            process): a busy computer's other processes then cannot make its periods late
            (:mod:`sttw_stack.loop.scheduling`). Needs root or CAP_SYS_NICE; without it the run goes on
            under the normal scheduler and its summary's ``scheduling`` says so.
    """

    name: str = "run"
    description: str = ""
    duration_s: float = 15.0
    seed: int = 0
    realtime_priority: int = 0

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ConfigError(f"duration_s: expected a positive number of seconds, got {self.duration_s!r}")
        if self.seed < 0:
            raise ConfigError(f"seed: expected a non-negative integer, got {self.seed!r}")
        try:
            check_priority(self.realtime_priority)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None


@dataclass(frozen=True)
class NamedTable:
    """A table that picks an implementation from a registry by name and passes it the rest.

    Attributes:
        name: the registry name (``[io] backend``, ``[estimator] name``).
        options: the table's other keys; the implementation validates them (its own
            dataclass through :func:`table_from_mapping`).
    """

    name: str
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EstimatorTable:
    """``[estimator]`` keys the loop itself reads (the rest belong to the named estimator).

    Attributes:
        name: the estimator ("truth": the simulator's ground truth; more in sttw_stack.app.plugins).
        friction_std_max: an estimated friction reaches the controller only when its
            standard deviation is at most this; omitted: the controller keeps its prior.
        max_age_s: an estimate older than this is stale and the safe command is sent
            (omitted: three control periods).
    """

    name: str = "truth"
    friction_std_max: float | None = None
    max_age_s: float | None = None

    def __post_init__(self) -> None:
        for key in ("friction_std_max", "max_age_s"):
            value = getattr(self, key)
            if value is not None and not value > 0:
                raise ConfigError(f"{key}: expected a positive number, got {value!r}")


#: ``[controller]`` keys of the drift circle's outer loop: ``path_X`` is CircleTrackerConfig's ``X``.
PATH_KEYS = (
    "path_gain_1_s",
    "path_lead_s",
    "path_max_radius_offset_m",
    "path_radius_return_s",
    "path_centre_integral_s",
    "path_max_integral_m",
    "path_integrate_within_m",
)


@dataclass(frozen=True)
class ControllerTable:
    """``[controller]`` keys beyond the MPC's own (which are
    :class:`~sttw_stack.control.mpc.controller.MPCConfig`'s).

    Attributes:
        model: the controller's model: "extended" (adds the front wheel's gyroscopic moment
            and the trail's motion of the front contact, which the bike has) or "paper".
        mu: the friction coefficient the controller assumes at the start (omitted: the
            vehicle's ``friction_coefficient``).
        enforce_deadline: replace late solves (wall time > dt_s) by the fallback; makes a
            simulated run depend on machine load.
        target_integral_time_s: T_i of the offset-free target integrator (omitted or 0:
            none, the paper's plain tracking).
        hold_speed_below_mu: below this mu (the controller's, the prior or the estimate handed
            to it) the yaw-rate target is scaled by mu / hold_speed_below_mu, which keeps the
            drift's speed at this mu's (omitted: the targets as written; docs/ekf.md, "The
            friction envelope").
        name: the controller: "mpc" (the drift MPC from a start in the drift), "full-run"
            (the phase supervisor of sttw_stack.control.full_run.supervisor: from rest into the drift
            and out again; the MPC's keys still configure its drift phases) or "figure-eight" (the
            same with the drift and its mirror on two tangent circles in turn:
            sttw_stack.control.full_run.figure_eight; needs ``[targets] centre_m``).
        drift_s: full-run: how long the drift phase holds the drift (s).
        entry_speed_m_s: full-run: the speed to accelerate to before the entry (omitted: the
            target equilibrium's front-contact speed).
        stop_request_at_s: full-run: a (simulated) operator stop request at this run time (s).
        entry_plan: full-run: the entry's reference: "blend" (default: the target equilibrium, the
            MPC warm-started from a straight blend of the riding state into it) or "ocp" (a
            trajectory planned once per target and start by an OCP on the drift model, cached on
            disk, tracked by the MPC: sttw_stack.control.full_run.entry_plan; docs/full_run.md compares them).
        entry: full-run: what the entry starts from: "turn" (default: a settled rolling pre-entry
            turn in the drift's direction) or "straight" (straight riding, then a brief roll-in by the
            balance law, the MPC taking over on the way into the turn; docs/full_run.md).
        exit_plan: full-run: the exit: "ramp" (the balance LQR with its roll and steer references
            ramped from the drift's to 0) or "ocp" (the MPC tracks a plan from the drift
            equilibrium to the model's lowest-slip state, solved before the run and cached, then
            hands over to the balance LQR when the rear slip is at the plan's floor;
            docs/full_run.md compares them).
        path_gain_1_s, path_lead_s, path_max_radius_offset_m, path_radius_return_s,
            path_centre_integral_s, path_max_integral_m, path_integrate_within_m: the drift circle's
            outer loop (``[targets] centre_m``; omitted: the defaults of
            :class:`~sttw_stack.control.path.circle.CircleTrackerConfig`): its gain (1/s), the inner
            loop's lag it leads by (s), the limit of its radius offset (m), the time constant of that
            offset's return to zero (s), T_I of its integral on the centre error (s), that
            integral's limit (m) and the error below which it integrates (m).
        figure_eight_laps: figure-eight: figure-8 laps (each once round both circles), >= 1.
        figure_eight_circle_laps: figure-eight: laps on a circle before the switch to the other.
        figure_eight_transition: figure-eight: "direct" (from one drift straight into its mirror) or
            "upright" (out to upright riding and into the mirrored drift again).
        figure_eight_switch_blend_s: figure-eight: the direct switch's reference blends into the
            mirrored drift over this long (s; 0: the mirrored equilibrium at once).
    """

    model: Literal["extended", "paper"] = "extended"
    mu: float | None = None
    enforce_deadline: bool = False
    target_integral_time_s: float | None = 2.0
    hold_speed_below_mu: float | None = None
    name: Literal["mpc", "full-run", "figure-eight"] = "mpc"
    drift_s: float = 10.0
    entry_speed_m_s: float | None = None
    stop_request_at_s: float | None = None
    entry_plan: Literal["ocp", "blend"] = "blend"
    entry: Literal["turn", "straight"] = "turn"
    exit_plan: Literal["ocp", "ramp"] = "ramp"
    path_gain_1_s: float | None = None
    path_lead_s: float | None = None
    path_max_radius_offset_m: float | None = None
    path_radius_return_s: float | None = None
    path_centre_integral_s: float | None = None
    path_max_integral_m: float | None = None
    path_integrate_within_m: float | None = None
    figure_eight_laps: int = 3
    figure_eight_circle_laps: float = 2.0
    figure_eight_transition: Literal["direct", "upright"] = "direct"
    figure_eight_switch_blend_s: float = 0.8

    def __post_init__(self) -> None:
        check_positive(self, ControllerTable, dict.fromkeys(PATH_KEYS, "a finite number >= 0"), PATH_KEYS)
        if isinstance(self.figure_eight_laps, bool) or not self.figure_eight_laps >= 1:
            raise ConfigError(
                f"figure_eight_laps: expected a whole number of laps >= 1, got {self.figure_eight_laps!r}"
            )
        if not (math.isfinite(self.figure_eight_circle_laps) and self.figure_eight_circle_laps > 0):
            raise ConfigError(
                "figure_eight_circle_laps: expected a positive number of laps, got "
                f"{self.figure_eight_circle_laps!r}"
            )
        if not (math.isfinite(self.figure_eight_switch_blend_s) and self.figure_eight_switch_blend_s >= 0):
            raise ConfigError(
                "figure_eight_switch_blend_s: expected a time >= 0 s, got "
                f"{self.figure_eight_switch_blend_s!r}"
            )
        if self.figure_eight_transition not in ("direct", "upright"):
            raise ConfigError(
                'figure_eight_transition: expected "direct" or "upright", got '
                f"{self.figure_eight_transition!r}"
            )
        if self.entry_plan not in ("ocp", "blend"):
            raise ConfigError(f'entry_plan: expected "ocp" or "blend", got {self.entry_plan!r}')
        if self.entry not in ("turn", "straight"):
            raise ConfigError(f'entry: expected "turn" or "straight", got {self.entry!r}')
        if self.exit_plan not in ("ocp", "ramp"):
            raise ConfigError(f'exit_plan: expected "ocp" or "ramp", got {self.exit_plan!r}')
        if not (math.isfinite(self.drift_s) and self.drift_s > 0):
            raise ConfigError(f"drift_s: expected a positive number of seconds, got {self.drift_s!r}")
        if self.entry_speed_m_s is not None and not 0.8 <= self.entry_speed_m_s <= 4.0:
            raise ConfigError(
                f"entry_speed_m_s: expected a speed in [0.8, 4] m/s, got {self.entry_speed_m_s!r}"
            )
        if self.stop_request_at_s is not None and not self.stop_request_at_s >= 0:
            raise ConfigError(f"stop_request_at_s: expected a time >= 0 s, got {self.stop_request_at_s!r}")
        if self.mu is not None and not 0.0 < self.mu <= 2.0:
            raise ConfigError(f"mu: expected a friction coefficient in (0, 2], got {self.mu!r}")
        if self.target_integral_time_s is not None and self.target_integral_time_s < 0:
            raise ConfigError(
                f"target_integral_time_s: expected a time >= 0, got {self.target_integral_time_s!r}"
            )
        if self.hold_speed_below_mu is not None and not 0.0 < self.hold_speed_below_mu <= 2.0:
            raise ConfigError(
                "hold_speed_below_mu: expected a friction coefficient in (0, 2], got "
                f"{self.hold_speed_below_mu!r}"
            )


Waypoints = tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class TargetsTable:
    """``[targets]``: the steer and yaw-rate schedule, SI inside.

    Attributes:
        steer_rad: ((t_s, steer_rad), ...) waypoints (from ``steer_deg`` in the file).
        yaw_rate_rad_s: ((t_s, yaw_rate_rad_s), ...) waypoints.
        interpolation: "linear" (the paper's ramps) or "smoothstep".
        centre_m: (X, Y) of the drift circle wanted in the world (m; the paper's world frame: X forward
            at the start, Y right), or None: the drift lies where it began. Needs held targets.
        radius_m: that circle's radius (m), or None: the target drift's own radius.
        figure_eight_deg: ``[controller] name = "figure-eight"``: the direction (deg, from X toward Y)
            from the first circle's centre (``centre_m``) to the second's, 2 ``radius_m`` away
            (default 90: the second circle to the right).
    """

    steer_rad: Waypoints = ((0.0, math.radians(-15.0)),)
    yaw_rate_rad_s: Waypoints = ((0.0, 1.5),)
    interpolation: Literal["linear", "smoothstep"] = "linear"
    centre_m: tuple[float, float] | None = None
    radius_m: float | None = None
    figure_eight_deg: float | None = None

    def schedule(self):
        """The :class:`~sttw_stack.control.mpc.reference.Schedule` (validated: ScheduleError names the
        field)."""
        from sttw_stack.control.mpc.reference import Schedule

        return Schedule(steer=self.steer_rad, yaw_rate=self.yaw_rate_rad_s, interpolation=self.interpolation)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> TargetsTable:
        known = {"steer_deg", "yaw_rate_rad_s", "interpolation", "centre_m", "radius_m", "figure_eight_deg"}
        for key in data:
            if key not in known:
                raise ConfigError(f"[targets] {key}: {unknown_key_hint(key, known)}")
        values: dict[str, Any] = {}
        if "steer_deg" in data:
            values["steer_rad"] = tuple(
                (t, math.radians(v)) for t, v in _waypoints(data["steer_deg"], "steer_deg")
            )
        if "yaw_rate_rad_s" in data:
            values["yaw_rate_rad_s"] = _waypoints(data["yaw_rate_rad_s"], "yaw_rate_rad_s")
        if "interpolation" in data:
            values["interpolation"] = coerce(
                Literal["linear", "smoothstep"], data["interpolation"], "[targets] interpolation"
            )
        if "centre_m" in data:
            values["centre_m"] = _centre(data["centre_m"])
        if "radius_m" in data:
            radius = data["radius_m"]
            if isinstance(radius, bool) or not isinstance(radius, int | float) or not 0 < radius < math.inf:
                raise ConfigError(f"[targets] radius_m: expected a positive number of metres, got {radius!r}")
            values["radius_m"] = float(radius)
        if "figure_eight_deg" in data:
            angle = data["figure_eight_deg"]
            if isinstance(angle, bool) or not isinstance(angle, int | float) or not math.isfinite(angle):
                raise ConfigError(
                    f"[targets] figure_eight_deg: expected a finite angle in degrees, got {angle!r}"
                )
            values["figure_eight_deg"] = float(angle)
        targets = cls(**values)
        if targets.centre_m is None and targets.radius_m is not None:
            raise ConfigError("[targets] radius_m: needs centre_m = [x, y] (the circle's centre, m)")
        if targets.centre_m is not None and (len(targets.steer_rad) > 1 or len(targets.yaw_rate_rad_s) > 1):
            raise ConfigError(
                "[targets] centre_m: a drift circle needs held targets (one steer_deg and one yaw_rate_rad_s)"
            )
        for key, points in (("steer_deg", targets.steer_rad), ("yaw_rate_rad_s", targets.yaw_rate_rad_s)):
            if key == "steer_deg" and any(abs(v) >= math.pi / 2 for _, v in points):
                raise ConfigError("[targets] steer_deg: expected |steer| < 90 deg")
        try:
            targets.schedule()
        except UserError as exc:
            raise ConfigError(f"[targets] {exc}") from None
        return targets

    def as_toml_values(self) -> dict[str, Any]:
        """The table as the file writes it (degrees for the steer)."""
        values: dict[str, Any] = {
            "steer_deg": [[t, math.degrees(v)] for t, v in self.steer_rad],
            "yaw_rate_rad_s": [[t, v] for t, v in self.yaw_rate_rad_s],
            "interpolation": self.interpolation,
        }
        if self.centre_m is not None:
            values["centre_m"] = list(self.centre_m)
        if self.radius_m is not None:
            values["radius_m"] = self.radius_m
        if self.figure_eight_deg is not None:
            values["figure_eight_deg"] = self.figure_eight_deg
        return values


def _centre(value: Any) -> tuple[float, float]:
    """``[targets] centre_m``: [x, y] in metres."""
    if (
        not isinstance(value, list | tuple)
        or len(value) != 2
        or any(isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) for v in value)
    ):
        raise ConfigError(f"[targets] centre_m: expected [x, y], two finite numbers of metres, got {value!r}")
    return float(value[0]), float(value[1])


def _waypoints(value: Any, key: str) -> Waypoints:
    """A number (held from t = 0) or a list of [t_s, value] pairs."""
    where = f"[targets] {key}"
    if not isinstance(value, (list, tuple)):
        return ((0.0, coerce(float, value, where)),)
    points = []
    for item in value:
        if not (isinstance(item, (list, tuple)) and len(item) == 2):
            raise ConfigError(f"{where}: expected a number or a list of [t_s, value] pairs, got {item!r}")
        points.append((coerce(float, item[0], where), coerce(float, item[1], where)))
    if not points:
        raise ConfigError(f"{where}: expected at least one [t_s, value] pair")
    return tuple(points)


@dataclass(frozen=True)
class TelemetryTable:
    """``[telemetry]``: where messages go besides the run's in-memory record.

    Attributes:
        sinks: names of telemetry sinks (``sttw_stack.app.plugins.SINKS``: "mcap", "rerun", "memory").
        mcap_path: the "mcap" sink's log file (``.mcap``; its folder must exist).
        rerun_path: the "rerun" sink's recording file (``.rrd``; "" for none).
        rerun_live: the "rerun" sink also serves the recording live (gRPC on 127.0.0.1 only).
        rerun_port: the port of that live server (Rerun's default 9876).
        mcap_encoding: "protobuf" (default: typed fields in Foxglove and in Rerun's own MCAP
            import, plus Foxglove's 3D transforms and log) or "json" (JSON Schema channels).
        memory_history_s: how many seconds of the loop's own messages (states, references,
            commands, solver statistics, phases, events) the run keeps in memory for its figure
            (``--plot``) and for callers (s; the summary needs none of them: it is accumulated as
            the run goes). A longer run plots its last this many seconds; its log has them all.
            With "memory" among ``sinks`` the run keeps every message of every topic instead.
    """

    sinks: tuple[str, ...] = ()
    mcap_path: str = ""
    mcap_encoding: Literal["protobuf", "json"] = "protobuf"
    rerun_path: str = ""
    rerun_live: bool = False
    rerun_port: int = 9876
    memory_history_s: float = 30.0

    def __post_init__(self) -> None:
        if not 0 < self.rerun_port < 65536:
            raise ConfigError(f"rerun_port: expected a TCP port in 1..65535, got {self.rerun_port!r}")
        history = self.memory_history_s
        if (
            isinstance(history, bool)
            or not isinstance(history, (int, float))
            or not (math.isfinite(history) and history > 0)
        ):
            raise ConfigError(f"memory_history_s: expected a positive number of seconds, got {history!r}")


# ----------------------------------------------------------------------------------------
# The whole configuration


@dataclass(frozen=True)
class RunConfig:
    """A validated run configuration (see the module docstring for its tables).

    ``controller_mpc`` is an :class:`~sttw_stack.control.mpc.controller.MPCConfig`, built from the
    ``[controller]`` keys that are its fields; those of its
    :data:`~sttw_stack.control.mpc.controller.SCALED_FIELDS` not given (not in ``mpc_keys``) are scaled
    from the vehicle (:func:`~sttw_stack.control.mpc.controller.scaled_mpc_config`), again whenever
    :meth:`replace` changes the vehicle. ``actuators`` holds the ``[actuators]`` overrides;
    :attr:`actuator_limits` lays them over the limits derived from the vehicle.
    """

    run: RunTable = field(default_factory=RunTable)
    vehicle: VehicleParams = DEFAULT_PARAMS
    io: NamedTable = field(default_factory=lambda: NamedTable("sim"))
    estimator: EstimatorTable = field(default_factory=EstimatorTable)
    estimator_options: Mapping[str, Any] = field(default_factory=dict)
    controller: ControllerTable = field(default_factory=ControllerTable)
    controller_mpc: Any = None
    targets: TargetsTable = field(default_factory=TargetsTable)
    telemetry: TelemetryTable = field(default_factory=TelemetryTable)
    safety: SafetyTable = field(default_factory=SafetyTable)
    source: str = "<defaults>"
    actuators: Mapping[str, float] = field(default_factory=dict)
    #: the MPCConfig fields the configuration gave explicitly (never rescaled with the vehicle)
    mpc_keys: frozenset[str] = field(default=frozenset(), compare=False)

    def __post_init__(self) -> None:
        if self.controller_mpc is None:
            from sttw_stack.control.mpc.controller import MPCConfig

            object.__setattr__(
                self, "controller_mpc", _mpc_for_vehicle(MPCConfig(), self.vehicle, self.mpc_keys)
            )

    @property
    def actuator_limits(self):
        """The robot's :class:`~sttw_stack.core.actuators.ActuatorLimits`: derived from ``[vehicle]``,
        overridden by ``[actuators]``."""
        from sttw_stack.core.actuators import actuator_limits_from_mapping

        return actuator_limits_from_mapping(self.vehicle, self.actuators)

    @property
    def model_params(self) -> VehicleParams:
        """The controller's model: the vehicle with the ``[controller] model`` choice applied."""
        return self.vehicle.replace(**MODEL_VARIANTS[self.controller.model])

    def replace(self, **tables: Any) -> RunConfig:
        """A copy with whole tables replaced; a new ``vehicle`` (without a new ``controller_mpc``)
        rescales the MPC fields the configuration did not give (``mpc_keys``)."""
        if "vehicle" in tables and "controller_mpc" not in tables:
            tables["controller_mpc"] = _mpc_for_vehicle(self.controller_mpc, tables["vehicle"], self.mpc_keys)
        return dataclasses.replace(self, **tables)

    def to_document(self) -> dict[str, Any]:
        """The configuration as a TOML-like document: ``parse_config(doc, self.source) == self``.

        Every table, every key (SI, degrees only for ``[targets] steer_deg``), lists for
        tuples; keys whose value is None are left out (their default is None), except
        ``[controller] target_integral_time_s``, where TOML has no None and 0 means "none"
        (the run treats both alike). ``source`` is not part of the document. Logs store it
        (``sttw/run`` metadata, key ``document``) so a replay rebuilds the run exactly.
        """

        def table(obj: Any) -> dict[str, Any]:
            out: dict[str, Any] = {}
            for f in fields(obj):
                value = getattr(obj, f.name)
                if value is None:
                    continue
                out[f.name] = list(value) if isinstance(value, tuple) else value
            return out

        controller = table(self.controller)
        if self.controller.target_integral_time_s is None:
            controller["target_integral_time_s"] = 0.0
        controller.update(table(self.controller_mpc))
        targets = self.targets.as_toml_values()
        targets["steer_deg"] = [[t, _degrees_exact(v)] for t, v in self.targets.steer_rad]
        return {
            "run": table(self.run),
            "vehicle": self.vehicle.as_dict(),
            "actuators": dict(self.actuators),
            "io": {"backend": self.io.name, **_plain(self.io.options)},
            "estimator": {**table(self.estimator), **_plain(self.estimator_options)},
            "controller": controller,
            "targets": targets,
            "telemetry": table(self.telemetry),
            "safety": table(self.safety),
        }

    def with_overrides(self, **changes: Any) -> RunConfig:
        """A copy with ``table__key=value`` overrides (e.g. ``run__seed=3``), validated as in a file."""
        config = self
        for name, value in changes.items():
            table, _, key = name.partition("__")
            current = getattr(config, table)
            try:
                config = config.replace(**{table: dataclasses.replace(current, **{key: value})})
            except UserError as exc:
                raise ConfigError(f"[{table}] {exc}") from None
            if table == "controller_mpc":
                config = dataclasses.replace(config, mpc_keys=config.mpc_keys | {key})
        return config


def _mpc_for_vehicle(current: Any, vehicle: VehicleParams, explicit: frozenset[str]) -> Any:
    """``current`` (an MPCConfig) with its scaled fields not in ``explicit`` scaled for ``vehicle``."""
    from sttw_stack.control.mpc.controller import SCALED_FIELDS, scaled_mpc_config

    scaled = scaled_mpc_config(vehicle)
    return dataclasses.replace(current, **{f: getattr(scaled, f) for f in SCALED_FIELDS if f not in explicit})


def _plain(value: Any) -> Any:
    """Mappings as dicts and tuples as lists, recursively (what a TOML or JSON document holds)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _degrees_exact(rad: float) -> float:
    """Degrees ``d`` with ``math.radians(d) == rad`` exactly, where one exists near ``degrees(rad)``.

    ``degrees(radians(x))`` is not always ``x`` to the last bit, and a document must parse
    back into the very same radians: a value that came from a file (``radians(d)``) is
    found among the few floats next to ``degrees(rad)``. Anything else gets the nearest.
    """
    guess = math.degrees(rad)
    candidates = [guess]
    up = down = guess
    for _ in range(4):
        up, down = math.nextafter(up, math.inf), math.nextafter(down, -math.inf)
        candidates += [up, down]
    for d in candidates:
        if math.radians(d) == rad:
            return d
    return guess


def parse_config(document: Mapping[str, Any], source: str = "<config>") -> RunConfig:
    """A :class:`RunConfig` from a parsed TOML document (errors prefixed with ``source``)."""
    try:
        return _parse(document, source)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _table(document: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    table = document.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(f"[{name}]: expected a table, got {table!r}")
    return table


def _parse(document: Mapping[str, Any], source: str) -> RunConfig:
    from sttw_stack.control.mpc.controller import MPCConfig

    for name in document:
        if name not in TABLES:
            raise ConfigError(f"[{name}]: unknown table (expected {', '.join(f'[{t}]' for t in TABLES)})")
    run = table_from_mapping(RunTable, _table(document, "run"), "run")
    try:
        vehicle = VehicleParams.from_mapping(_table(document, "vehicle"))
    except UserError as exc:
        raise ConfigError(f"[vehicle] {exc}") from None
    from sttw_stack.core.actuators import actuator_limits_from_mapping, check_actuator_keys

    try:
        actuators = check_actuator_keys(_table(document, "actuators"))
        actuator_limits_from_mapping(vehicle, actuators)  # refuse an impossible set now, by name
    except UserError as exc:
        raise ConfigError(f"[actuators] {exc}") from None
    io_table = dict(_table(document, "io"))
    backend = coerce(str, io_table.pop("backend", "sim"), "[io] backend")
    est_table = dict(_table(document, "estimator"))
    est_keys = tuple(f.name for f in fields(EstimatorTable))
    estimator = table_from_mapping(
        EstimatorTable, {k: v for k, v in est_table.items() if k in est_keys}, "estimator"
    )
    estimator_options = {k: v for k, v in est_table.items() if k not in est_keys}
    ctl_table = _table(document, "controller")
    mpc_keys = tuple(f.name for f in fields(MPCConfig))
    ctl_keys = tuple(f.name for f in fields(ControllerTable))
    for key in ctl_table:
        if key not in mpc_keys + ctl_keys:
            raise ConfigError(f"[controller] {key}: {unknown_key_hint(key, mpc_keys + ctl_keys)}")
    controller = table_from_mapping(
        ControllerTable, {k: v for k, v in ctl_table.items() if k in ctl_keys}, "controller"
    )
    mpc = table_from_mapping(MPCConfig, {k: v for k, v in ctl_table.items() if k in mpc_keys}, "controller")
    given = frozenset(k for k in ctl_table if k in mpc_keys)
    try:
        mpc = _mpc_for_vehicle(mpc, vehicle, given)
    except UserError as exc:  # e.g. a given x_max below the scaled x_min
        raise ConfigError(f"[controller] {exc}") from None
    targets = TargetsTable.from_mapping(_table(document, "targets"))
    figure_eight = controller.name == "figure-eight"
    if figure_eight and targets.centre_m is None:
        raise ConfigError(
            '[targets] centre_m: [controller] name = "figure-eight" needs the first '
            "circle's centre [x, y] (m)"
        )
    if targets.figure_eight_deg is not None and not figure_eight:
        raise ConfigError('[targets] figure_eight_deg: only for [controller] name = "figure-eight"')
    telemetry = table_from_mapping(TelemetryTable, _table(document, "telemetry"), "telemetry")
    safety = table_from_mapping(SafetyTable, _table(document, "safety"), "safety")
    try:
        safety.check_period(mpc.dt_s)
    except UserError as exc:
        raise ConfigError(f"[safety] {exc} ([controller] dt_s = {mpc.dt_s:g} s)") from None
    try:
        safety.check_grip(vehicle)
    except UserError as exc:
        raise ConfigError(
            f"[safety] {exc} ([vehicle] friction_coefficient = {vehicle.friction_coefficient:g})"
        ) from None
    return RunConfig(
        run=run,
        vehicle=vehicle,
        io=NamedTable(backend, io_table),
        estimator=estimator,
        estimator_options=estimator_options,
        controller=controller,
        controller_mpc=mpc,
        targets=targets,
        telemetry=telemetry,
        safety=safety,
        source=source,
        actuators=actuators,
        mpc_keys=given,
    )


def shipped_configs() -> list[str]:
    """Names of the configurations shipped with the package (``sttw sim show NAME``)."""
    folder = resources.files("sttw_stack").joinpath("configs")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def shipped_config_text(name: str) -> str:
    """The text of a shipped configuration (comments included)."""
    if name not in shipped_configs():
        raise ConfigError(
            f"{name}: no shipped configuration of that name (expected one of {', '.join(shipped_configs())} "
            "or a path to a .toml file)"
        )
    return resources.files("sttw_stack").joinpath("configs", f"{name}.toml").read_text(encoding="utf-8")


def load_config(name_or_path: str | Path) -> RunConfig:
    """A shipped configuration by name, or a TOML file by path (a name ending in .toml is a path)."""
    text_name = str(name_or_path)
    if not text_name.endswith(".toml") and Path(text_name).suffix == "" and text_name in shipped_configs():
        return parse_config(parse_toml(shipped_config_text(text_name), text_name, ConfigError), text_name)
    path = Path(name_or_path)
    if not text_name.endswith(".toml") and not path.exists():
        shipped_config_text(text_name)  # raises naming the shipped ones
    return parse_config(read_toml(path, "configuration file", ConfigError), str(path))
