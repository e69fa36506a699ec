"""Parameter sweeps: run ``--set`` values over logs and scenarios, score each run by a named cost, rank.

A sweep is a list of *settings* (each a ``{"table.key": value}``: one ``--set`` per key) times a
list of *targets*:

- a log (``--log FILE.mcap``): the logged run is replayed with the setting
  (:func:`sttw_stack.app.replay.replay_config`; open loop: the recorded vehicle does not react, so a
  log scores what the estimator and controller *compute* on the recorded measurements);
- a scenario (``--scenario NAME|FILE.toml``): a closed-loop run of that configuration with the
  setting (:func:`sttw_stack.app.run.run`), on whatever ``[io]`` it names (the simulator, usually).

Every (setting, target) pair is one *trial*; a trial that raises is recorded with its error and
does not stop the sweep. The ranking aggregates over targets: a setting's score is the mean of
its trials' costs (every target weighs the same); a setting with a failed trial, a fall or a
non-finite cost ranks after every setting that has a finite mean, in setting order.

Search spaces (:func:`build_settings`): ``--grid TABLE.KEY=v1,v2,...`` (the Cartesian product of
every grid), ``--random TABLE.KEY=lo:hi`` (uniform; integers when both bounds are integers)
drawn ``--samples N`` times from ``numpy.random.default_rng(seed)``. With both, every grid
point is combined with the same N random draws.

Trials run in parallel on Ray (:func:`run_on_ray`): a local Ray instance by default (``workers``
CPUs, every process bound to 127.0.0.1, no dashboard, no usage statistics), or an existing
cluster (``address``). Logs travel through Ray's object store, so a cluster's nodes need the
project installed but not the log files. :func:`run_serial` runs the same trials in this process
(the benchmark's baseline; no Ray).

Costs (:data:`COSTS`) are named functions of a finished run; every applicable cost is recorded
in every trial, the ranking uses one. The MPC's horizon, period, solver and model are compiled
into it (:func:`compiled_keys`): a sweep over them compiles each new formulation once (about two
minutes, then cached on disk, :mod:`sttw_stack.model.compiled`); its weights and bounds, estimator
keys, ``controller.mu``, targets, seeds and friction are runtime values and cost nothing extra.
"""

from __future__ import annotations

import itertools
import math
import os
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sttw_stack.app.config import TABLES, ConfigError, RunConfig, load_config, parse_config
from sttw_stack.core.errors import UserError

#: A setting: "table.key" -> value (TOML types), applied like ``--set table.key=value``.
Setting = dict[str, Any]


class TuneError(UserError):
    """A sweep that cannot be run as asked (a bad search space, an unknown cost); one line, exit 2."""


# ----------------------------------------------------------------------------------------
# The search space


def _split_key(spec: str, flag: str) -> tuple[str, str, str]:
    """``TABLE.KEY=REST`` -> (table, key, rest); TuneError naming ``flag`` and ``spec`` otherwise."""
    name, sep, rest = spec.partition("=")
    table, dot, key = name.strip().partition(".")
    if not sep or not dot or not table or not key or "." in key or not rest.strip():
        example = "controller.mu=0.3,0.4" if flag == "--grid" else "controller.mu=0.25:0.5"
        raise TuneError(
            f"{flag} {spec}: expected TABLE.KEY={'v1,v2,...' if flag == '--grid' else 'lo:hi'} "
            f"(e.g. {example})"
        )
    if table not in TABLES:
        raise TuneError(f"{flag} {spec}: unknown table [{table}] (expected one of {', '.join(TABLES)})")
    return table, key, rest.strip()


def _toml_value(text: str) -> Any:
    """A value as TOML (``0.3``, ``[10,300,1,50,0.1]``, ``true``, ``"x"``); a bare word is itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def _split_values(text: str) -> list[str]:
    """``0.3,[1,2],"a,b"`` -> ["0.3", "[1,2]", '"a,b"']: commas inside brackets or quotes do not split."""
    parts, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def parse_grid(spec: str) -> tuple[str, list[Any]]:
    """``"controller.mu=0.3,0.4"`` -> ("controller.mu", [0.3, 0.4]); values as TOML (lists allowed)."""
    table, key, rest = _split_key(spec, "--grid")
    texts = _split_values(rest)
    if any(not t for t in texts):
        raise TuneError(f"--grid {spec}: an empty value (expected v1,v2,... with no empty item)")
    return f"{table}.{key}", [_toml_value(t) for t in texts]


def parse_random(spec: str) -> tuple[str, float | int, float | int]:
    """``"controller.mu=0.25:0.5"`` -> ("controller.mu", 0.25, 0.5); both integers: an integer
    range (inclusive)."""
    table, key, rest = _split_key(spec, "--random")
    lo_text, sep, hi_text = rest.partition(":")
    bounds = [_toml_value(lo_text), _toml_value(hi_text)] if sep else []
    if (
        len(bounds) != 2
        or not all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in bounds)
        or not all(math.isfinite(b) for b in bounds)
        or not bounds[0] < bounds[1]
    ):
        raise TuneError(
            f"--random {spec}: expected TABLE.KEY=lo:hi with finite numbers lo < hi (e.g. "
            "controller.mu=0.25:0.5)"
        )
    return f"{table}.{key}", bounds[0], bounds[1]


def build_settings(
    grid: Sequence[str] = (), random: Sequence[str] = (), samples: int = 0, seed: int = 0
) -> list[Setting]:
    """Every setting of the search space (see the module docstring), in a reproducible order.

    The grid's product varies its last ``--grid`` fastest. Random draws: ``samples`` per grid
    point (the same draws for every grid point, so grid values are compared on equal terms).
    Raises TuneError for a malformed spec, a key given twice, ``--random`` without a positive
    ``samples`` or an empty space.
    """
    grids = [parse_grid(s) for s in grid]
    ranges = [parse_random(s) for s in random]
    names = [name for name, *_ in grids] + [name for name, *_ in ranges]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise TuneError(f"{twice[0]}: given more than once (one --grid or --random per key)")
    if ranges and samples <= 0:
        raise TuneError(f"--samples: expected a positive number of random draws for --random, got {samples}")
    if not grids and not ranges:
        raise TuneError(
            "nothing to tune: give at least one --grid TABLE.KEY=v1,v2,... or --random TABLE.KEY=lo:hi"
        )
    points = [dict(zip([n for n, _ in grids], combo)) for combo in itertools.product(*[v for _, v in grids])]
    if not ranges:
        return points
    rng = np.random.default_rng(seed)
    draws: list[Setting] = []
    for _ in range(samples):
        draw: Setting = {}
        for name, lo, hi in ranges:
            if isinstance(lo, int) and isinstance(hi, int):
                draw[name] = int(rng.integers(lo, hi, endpoint=True))
            else:
                draw[name] = float(rng.uniform(lo, hi))
        draws.append(draw)
    return [{**point, **draw} for point in points for draw in draws]


def overrides_of(setting: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``{"controller.mu": 0.3}`` -> ``{"controller": {"mu": 0.3}}`` (the shape replay and --set use)."""
    out: dict[str, dict[str, Any]] = {}
    for name, value in setting.items():
        table, _, key = name.partition(".")
        out.setdefault(table, {})[key] = value
    return out


def describe(setting: Mapping[str, Any]) -> str:
    """``controller.mu=0.3 run.seed=2`` (what a user would pass as --set)."""
    return " ".join(f"{k}={_text(v)}" for k, v in setting.items())


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_text(v) for v in value) + "]"
    return str(value).lower() if isinstance(value, bool) else str(value)


# ----------------------------------------------------------------------------------------
# Targets


@dataclass(frozen=True)
class Target:
    """What a setting is tried on: a log (replayed) or a scenario (run closed loop).

    Attributes:
        kind: "log" or "scenario".
        name: the log's path (absolute) or the scenario's name or file.
        label: how results name it (the log's file name, the scenario's name; the full
            name where two would read alike).
        duration_s: a scenario's duration (None: the scenario's own); unused for a log.
    """

    kind: str
    name: str
    label: str
    duration_s: float | None = None


def targets_from(
    logs: Iterable[str] = (), scenarios: Iterable[str] = (), duration_s: float | None = None
) -> list[Target]:
    """Targets for ``--log`` files and ``--scenario`` names; TuneError if there are none or one is
    repeated."""
    named = [("log", str(Path(p).resolve()), Path(p).name) for p in logs]
    named += [("scenario", s, Path(s).stem) for s in scenarios]
    if not named:
        raise TuneError("nothing to tune on: give at least one --log FILE.mcap or --scenario NAME")
    names = [n for _, n, _ in named]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise TuneError(f"{twice[0]}: given more than once as a target")
    labels = [label for *_, label in named]
    return [
        Target(
            kind,
            name,
            label if labels.count(label) == 1 else name,
            duration_s if kind == "scenario" else None,
        )
        for kind, name, label in named
    ]


def trial_config(target: Target, setting: Mapping[str, Any], log_path: str | None = None) -> RunConfig:
    """The run configuration of one trial (validated: an unknown key or a bad value raises ConfigError).

    ``log_path``: where the log is on this machine, when not at ``target.name`` (a Ray worker's copy).
    """
    overrides = overrides_of(setting)
    if target.kind == "log":
        from sttw_stack.app.replay import replay_config

        return replay_config(log_path or target.name, overrides)
    config = load_config(target.name)
    document = config.to_document()
    for table, values in overrides.items():
        document.setdefault(table, {}).update(values)
    if target.duration_s is not None:
        document["run"]["duration_s"] = target.duration_s
    return parse_config(document, f"{config.source} (--set {describe(setting)})")


def compiled_keys() -> list[str]:
    """The ``controller.*`` keys compiled into the MPC: a new value of one builds (compiles) a new solver.

    Every :class:`~sttw_stack.control.mpc.controller.MPCConfig` field but the runtime ones
    (:data:`~sttw_stack.control.mpc.controller.RUNTIME_FIELDS`: weights, bounds, deadline, shift limit),
    which the solver's compile key leaves out, and the solver's own options
    (:data:`~sttw_stack.control.mpc.controller.SOLVER_OPTION_FIELDS`: a new solver on the same compiled
    library, :func:`solver_option_keys`).
    """
    from dataclasses import fields

    from sttw_stack.control.mpc.controller import RUNTIME_FIELDS, SOLVER_OPTION_FIELDS, MPCConfig

    return [
        f"controller.{f.name}"
        for f in fields(MPCConfig)
        if f.name not in RUNTIME_FIELDS and f.name not in SOLVER_OPTION_FIELDS
    ]


def solver_option_keys() -> list[str]:
    """The ``controller.*`` keys that are the RTI solver's options: a new value builds a new solver
    object from the compiled library already on disk (no compile)."""
    from sttw_stack.control.mpc.controller import SOLVER_OPTION_FIELDS

    return [f"controller.{name}" for name in sorted(SOLVER_OPTION_FIELDS)]


def check_trials(settings: Sequence[Setting], targets: Sequence[Target]) -> None:
    """Build every trial's configuration, its I/O back-end (unopened) and its estimator before anything runs.

    So a typo in a key (``controller.horizn``), a value of the wrong type or a log that cannot
    be replayed stops the sweep with one line before Ray starts. Cheap: nothing is simulated.
    """
    from sttw_stack.app.run import io_and_estimator_from_config, with_source

    for target in targets:
        if target.kind == "log":
            from sttw_stack.telemetry.log_reader import log_info

            log_info(target.name)  # a missing or non-MCAP file: one line
        for setting in settings:
            config = trial_config(target, setting)
            try:  # the back-end and the estimator check their own [io] / [estimator] keys (nothing is opened)
                io_and_estimator_from_config(config)
            except ConfigError as exc:
                raise with_source(exc, config.source) from None


# ----------------------------------------------------------------------------------------
# Costs


@dataclass(frozen=True)
class Cost:
    """A named cost of a finished run (lower is better).

    Attributes:
        name: the registry's key (``--cost NAME``).
        unit: the cost's unit (SI).
        help: one line for ``--help``.
        func: ``func(outcome, target, log_path) -> float``; raises :class:`CostNotApplicable`
            when the run lacks what it needs (no truth, not a log).
    """

    name: str
    unit: str
    help: str
    func: Callable[[Any, Target, str | None], float]


class CostNotApplicable(Exception):
    """This cost cannot be computed for this kind of run (recorded as NaN, not as a failure)."""


def _rms(values: Iterable[float]) -> float:
    data = np.asarray(list(values), dtype=float)
    data = data[np.isfinite(data)]
    if not data.size:
        raise CostNotApplicable("no finite samples")
    return float(np.sqrt(np.mean(data * data)))


def _tracking(field_name: str) -> Callable[[Any, Target, str | None], float]:
    """RMS of (estimate - reference) of one state over the periods that have both."""

    def cost(outcome: Any, _target: Target, _log: str | None) -> float:
        from sttw_stack.telemetry import Topics

        refs = {m.t_ns: getattr(m, field_name) for m in outcome.sink.messages(Topics.REFERENCE)}
        return _rms(
            getattr(m, field_name) - refs[m.t_ns]
            for m in outcome.sink.messages(Topics.ESTIMATE)
            if m.t_ns in refs and m.valid
        )

    return cost


def _estimate_error(field_name: str) -> Callable[[Any, Target, str | None], float]:
    """RMS of (estimate - truth) of one state (runs with the simulator's truth, live or logged)."""

    def cost(outcome: Any, _target: Target, _log: str | None) -> float:
        from sttw_stack.telemetry import Topics

        truths = {m.t_ns: getattr(m, field_name) for m in outcome.sink.messages(Topics.TRUTH)}
        if not truths:
            raise CostNotApplicable("no truth")
        return _rms(
            getattr(m, field_name) - truths[m.t_ns]
            for m in outcome.sink.messages(Topics.ESTIMATE)
            if m.t_ns in truths
        )

    return cost


def _command_diff(outcome: Any, target: Target, log: str | None) -> float:
    """RMS over periods of |replayed command - logged command|, both inputs (rad/s) together."""
    if target.kind != "log":
        raise CostNotApplicable("not a log")
    from sttw_stack.app.replay import compare
    from sttw_stack.telemetry import Topics

    fields = compare(log or target.name, outcome.sink)["differences"][Topics.COMMAND]["fields"]
    return float(math.sqrt(sum(v["rms"] ** 2 for v in fields.values())))


def _steer_rate_std(outcome: Any, _target: Target, _log: str | None) -> float:
    from sttw_stack.telemetry import Topics

    values = [m.steer_rate_rad_s for m in outcome.sink.messages(Topics.COMMAND)]
    if len(values) < 2:
        raise CostNotApplicable("fewer than two commands")
    return float(np.std(values))


def _solve_p99(outcome: Any, _target: Target, _log: str | None) -> float:
    value = outcome.summary.get("mpc", {}).get("solve_ms_p99")
    if value is None or not math.isfinite(value):
        raise CostNotApplicable("no solves")
    return float(value)


#: The costs by name. Tracking costs compare the estimate (what the controller regulates) with the
#: reference; on a log, only the estimator's settings move the estimate and the controller's move
#: the reference and the commands.
COSTS: dict[str, Cost] = {
    c.name: c
    for c in (
        Cost(
            "yaw_rate_rms", "rad/s", "RMS of estimated minus reference yaw rate", _tracking("yaw_rate_rad_s")
        ),
        Cost("roll_rms", "rad", "RMS of estimated minus reference roll", _tracking("roll_rad")),
        Cost("steer_rms", "rad", "RMS of estimated minus reference steer", _tracking("steer_rad")),
        Cost(
            "command_diff_rms",
            "rad/s",
            "logs only: RMS of the replayed minus the logged command (steer rate and rear wheel together)",
            _command_diff,
        ),
        Cost(
            "steer_rate_std",
            "rad/s",
            "standard deviation of the commanded steer rate (chatter)",
            _steer_rate_std,
        ),
        Cost(
            "yaw_rate_estimate_rms",
            "rad/s",
            "runs with truth: RMS of estimated minus true yaw rate (estimator tuning)",
            _estimate_error("yaw_rate_rad_s"),
        ),
        Cost(
            "roll_estimate_rms",
            "rad",
            "runs with truth: RMS of estimated minus true roll",
            _estimate_error("roll_rad"),
        ),
        Cost(
            "solve_time_p99_ms",
            "ms",
            "99th percentile of the MPC's solve time (depends on the machine's load)",
            _solve_p99,
        ),
    )
}


def check_cost(name: str) -> Cost:
    """The cost called ``name``; TuneError naming the known ones otherwise."""
    if name not in COSTS:
        raise TuneError(f"--cost {name}: unknown cost (expected one of {', '.join(COSTS)})")
    return COSTS[name]


# ----------------------------------------------------------------------------------------
# Trials


@dataclass(frozen=True)
class Trial:
    """One (setting, target) pair; ``index`` orders the results."""

    index: int
    setting_index: int
    setting: Setting
    target: Target


def make_trials(settings: Sequence[Setting], targets: Sequence[Target]) -> list[Trial]:
    """Every setting on every target, setting-major."""
    return [
        Trial(i * len(targets) + j, i, dict(s), t)
        for i, s in enumerate(settings)
        for j, t in enumerate(targets)
    ]


def _empty_record(trial: Trial, error: str = "") -> dict[str, Any]:
    """A trial's record before (or without) its run: every cost NaN, not survived."""
    return {
        "index": trial.index,
        "setting_index": trial.setting_index,
        "setting": trial.setting,
        "target": trial.target.label,
        "target_kind": trial.target.kind,
        "costs": {name: math.nan for name in COSTS},
        "survived": False,
        "stop_reason": "",
        "error": error,
        "wall_s": math.nan if error else 0.0,
    }


def run_trial(trial: Trial, log_data: bytes | None = None) -> dict[str, Any]:
    """Run one trial; its record (never raises for a failing run: the error is in the record).

    Record keys: ``index``, ``setting_index``, ``setting``, ``target`` (label), ``target_kind``,
    ``costs`` (every cost by name; NaN where not applicable), ``survived``, ``stop_reason``,
    ``error`` ("" when it ran), ``wall_s``. ``log_data``: the log's bytes, written to a
    temporary copy first (a Ray worker on another node has no file at the log's path).
    """
    start = time.perf_counter()
    record = _empty_record(trial)
    copy: str | None = None
    try:
        if log_data is not None:
            handle, copy = tempfile.mkstemp(suffix=".mcap", prefix="sttw-tune-")
            with os.fdopen(handle, "wb") as f:
                f.write(log_data)
        from sttw_stack.app.run import run

        config = trial_config(trial.target, trial.setting, copy)
        # the costs are over the whole run: the record keeps all of it (a run's keeps its last
        # [telemetry] memory_history_s)
        history = max(config.telemetry.memory_history_s, config.run.duration_s + 1.0)
        config = config.replace(telemetry=replace(config.telemetry, memory_history_s=history))
        outcome = run(config, confirm_arm=lambda: True)
        record["survived"] = bool(outcome.summary.get("survived"))
        record["stop_reason"] = outcome.summary.get("stop_reason", "")
        for name, cost in COSTS.items():
            try:
                record["costs"][name] = float(cost.func(outcome, trial.target, copy))
            except CostNotApplicable:
                pass
    except Exception as exc:  # noqa: BLE001 - a failed trial is a result, not the end of the sweep
        record["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0]
    finally:
        if copy is not None:
            Path(copy).unlink(missing_ok=True)
    record["wall_s"] = time.perf_counter() - start
    return record


ProgressFn = Callable[[int, int, dict[str, Any]], None]


def run_serial(trials: Sequence[Trial], progress: ProgressFn | None = None) -> list[dict[str, Any]]:
    """Every trial in this process, in order (no Ray)."""
    records = []
    for trial in trials:
        records.append(run_trial(trial))
        if progress:
            progress(len(records), len(trials), records[-1])
    return records


#: Environment of a local Ray instance: no usage statistics sent anywhere; the node's address is
#: the loopback one (Ray's servers then bind 127.0.0.1 only; see :func:`_loopback_ray`); and the
#: workers at the driver's priority: Ray starts them at nice 15, and on a machine shared with other
#: work they then starve (measured: 4-34 s per trial against 0.5-1.6 s in this process).
RAY_ENV = {
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    "RAY_worker_niceness": "0",
}


def _loopback_ray() -> Any:
    """Import Ray so that a local instance lives on 127.0.0.1 only.

    Ray picks the node's address with ``ray._private.services.get_node_ip_address``; on Linux
    that is the default-route address and every server then listens on all interfaces. With
    ``ENABLE_RAY_CLUSTER`` off (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, read when Ray is
    imported, so the module's attribute is set too) it is 127.0.0.1, and Ray's gRPC servers
    (GCS, raylet, workers, runtime-env agent) bind 127.0.0.1. :func:`run_on_ray` checks the
    address it got and refuses to run otherwise.
    """
    os.environ.update(RAY_ENV)
    import ray
    import ray._private.ray_constants as ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False
    return ray


def run_on_ray(
    trials: Sequence[Trial], workers: int = 2, address: str | None = None, progress: ProgressFn | None = None
) -> list[dict[str, Any]]:
    """Every trial on Ray, at most ``workers`` at a time; records in trial order.

    ``address`` None: a local instance with ``workers`` CPUs on 127.0.0.1, shut down at the end
    (its processes are gone when this returns). Otherwise ``ray.init(address=...)`` joins that
    cluster (left running). Each log is put into the object store once and handed to the trials.
    """
    if workers < 1:
        raise TuneError(f"--workers: expected at least 1, got {workers}")
    if address is None:
        ray = _loopback_ray()
        if ray.is_initialized():
            raise TuneError("Ray is already running in this process: cannot start a loopback-only instance")
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, logging_level="warning")
        node_ip = ray.util.get_node_ip_address()
        if node_ip != "127.0.0.1":
            ray.shutdown()
            raise TuneError(
                f"Ray chose the node address {node_ip}, not 127.0.0.1: refusing to run a sweep that "
                "listens on other interfaces"
            )
    else:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        import ray

        try:
            ray.init(address=address, log_to_driver=False, logging_level="warning")
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise TuneError(f"--address {address}: cannot join the Ray cluster ({exc})") from None
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_trial)
        data = {
            t.target.name: ray.put(Path(t.target.name).read_bytes()) for t in trials if t.target.kind == "log"
        }
        pending = list(trials)
        running: dict[Any, Trial] = {}
        records: dict[int, dict[str, Any]] = {}
        while pending or running:
            while pending and len(running) < workers:
                trial = pending.pop(0)
                ref = remote.remote(trial, data.get(trial.target.name))
                running[ref] = trial
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                trial = running.pop(ref)
                try:
                    records[trial.index] = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a worker that died: the trial failed
                    first_line = str(exc).splitlines()[0] if str(exc) else ""
                    records[trial.index] = _empty_record(trial, f"ray: {type(exc).__name__}: {first_line}")
                if progress:
                    progress(len(records), len(trials), records[trial.index])
        return [records[t.index] for t in trials]
    finally:
        ray.shutdown()


# ----------------------------------------------------------------------------------------
# Ranking and results


@dataclass
class Ranked:
    """One setting's place in the ranking.

    Attributes:
        rank: 1 for the best.
        setting_index: its index in the sweep's settings.
        setting: the values.
        mean_cost: mean of its trials' costs (inf when any trial failed, fell or had no finite cost).
        costs: per target label, that trial's cost (NaN where it failed).
        failures: "target: error" of the trials that failed or fell.
    """

    rank: int
    setting_index: int
    setting: Setting
    mean_cost: float
    costs: dict[str, float] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)


def rank(records: Sequence[dict[str, Any]], cost: str) -> list[Ranked]:
    """Settings sorted by the mean of ``cost`` over their targets (see the module docstring); stable."""
    by_setting: dict[int, list[dict[str, Any]]] = {}
    for record in records:
        by_setting.setdefault(record["setting_index"], []).append(record)
    rows = []
    for index, group in sorted(by_setting.items()):
        costs, failures = {}, []
        for r in group:
            value = r["costs"].get(cost, math.nan)
            costs[r["target"]] = value
            if r["error"]:
                failures.append(f"{r['target']}: {r['error']}")
            elif not r["survived"]:
                failures.append(f"{r['target']}: {r['stop_reason'] or 'did not survive'}")
            elif not math.isfinite(value):
                failures.append(f"{r['target']}: {cost} not applicable")
        mean = float(np.mean(list(costs.values()))) if not failures else math.inf
        rows.append(Ranked(0, index, group[0]["setting"], mean, costs, failures))
    rows.sort(
        key=lambda r: (
            not math.isfinite(r.mean_cost),
            r.mean_cost if math.isfinite(r.mean_cost) else 0.0,
            r.setting_index,
        )
    )
    for i, row in enumerate(rows, 1):
        row.rank = i
    return rows


def results_document(
    records: Sequence[dict[str, Any]],
    ranking: Sequence[Ranked],
    cost: str,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON results: the cost, the ranking (best first) and every trial's record."""
    return {
        "cost": cost,
        "unit": COSTS[cost].unit,
        **(extra or {}),
        "ranking": [
            {
                "rank": r.rank,
                "setting_index": r.setting_index,
                "setting": r.setting,
                "mean_cost": _json_number(r.mean_cost),
                "costs": {k: _json_number(v) for k, v in r.costs.items()},
                "failures": r.failures,
            }
            for r in ranking
        ],
        "trials": [
            {
                **rec,
                "costs": {k: _json_number(v) for k, v in rec["costs"].items()},
                "wall_s": _json_number(rec["wall_s"]),
            }
            for rec in records
        ],
    }


def _json_number(value: float) -> float | None:
    """JSON has no NaN or infinity: None stands for them (the ranking says why)."""
    return value if math.isfinite(value) else None


def write_results(
    path: str | Path,
    records: Sequence[dict[str, Any]],
    ranking: Sequence[Ranked],
    cost: str,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write the results to ``path``: ``.json`` (:func:`results_document`) or ``.csv`` (one row per trial).

    CSV columns: ``rank``, ``setting_index``, one per tuned key, ``target``, ``target_kind``,
    ``mean_cost`` (the setting's), ``cost`` (this trial's ranking cost), every cost by name,
    ``survived``, ``stop_reason``, ``error``, ``wall_s``. Written atomically (no half-written file).
    """
    import csv
    import io
    import json

    from sttw_stack.core.fileio import atomic_write

    path = Path(path)
    if path.suffix == ".json":
        text = json.dumps(results_document(records, ranking, cost, extra), indent=1)
    elif path.suffix == ".csv":
        places = {r.setting_index: r for r in ranking}
        keys = list(dict.fromkeys(k for rec in records for k in rec["setting"]))
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(
            [
                "rank",
                "setting_index",
                *keys,
                "target",
                "target_kind",
                "mean_cost",
                "cost",
                *COSTS,
                "survived",
                "stop_reason",
                "error",
                "wall_s",
            ]
        )
        for rec in sorted(records, key=lambda r: (places[r["setting_index"]].rank, r["index"])):
            place = places[rec["setting_index"]]
            writer.writerow(
                [
                    place.rank,
                    rec["setting_index"],
                    *[_text(rec["setting"].get(k, "")) for k in keys],
                    rec["target"],
                    rec["target_kind"],
                    repr(place.mean_cost),
                    repr(rec["costs"][cost]),
                    *[repr(rec["costs"][name]) for name in COSTS],
                    rec["survived"],
                    rec["stop_reason"],
                    rec["error"],
                    f"{rec['wall_s']:.3f}",
                ]
            )
        text = buffer.getvalue()
    else:
        raise TuneError(f"--out {path}: expected a .csv or .json file")
    with atomic_write(path, "w") as handle:
        handle.write(text)
    return path
