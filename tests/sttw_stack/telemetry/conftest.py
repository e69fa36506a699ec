"""A short steady-drift run through the virtual bike's frames, with both file sinks on (shared by the
tests)."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

# The viewer's first-run banner and usage statistics have no place in a test run.
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")


@dataclass
class LoggedRun:
    outcome: object  # sttw_stack.app.run.RunOutcome
    mcap: Path
    rrd: Path


@pytest.fixture(scope="session")
def logged_run(tmp_path_factory) -> LoggedRun:
    """steady-drift, 1 s, --io frames, sensor estimator, with --log (default encoding: protobuf) and --rerun
    (every topic there is), the run's in-memory record keeping every message ("memory") to compare with."""
    from sim_bridge.experiments.scenarios import scenario_config
    from sttw_stack.app.run import run

    folder = tmp_path_factory.mktemp("logged-run")
    config = scenario_config("steady-drift", duration_s=1.0, io="frames", estimator="sensors")
    config = config.replace(
        telemetry=replace(
            config.telemetry,
            sinks=("memory", "mcap", "rerun"),
            mcap_path=str(folder / "run.mcap"),
            rerun_path=str(folder / "run.rrd"),
        )
    )
    outcome = run(config, confirm_arm=lambda: True)
    return LoggedRun(outcome, folder / "run.mcap", folder / "run.rrd")


@pytest.fixture(scope="session")
def json_log(logged_run, tmp_path_factory) -> Path:
    """The same run's messages, in the loop's order, through a JSON-encoded McapSink (with its metadata)."""
    from sttw_stack.telemetry.mcap_sink import RUN_METADATA, McapSink, run_metadata

    path = tmp_path_factory.mktemp("json-log") / "run.json.mcap"
    with McapSink(
        path, metadata={RUN_METADATA: run_metadata(logged_run.outcome.config)}, encoding="json"
    ) as sink:
        for topic, msg in logged_run.outcome.sink.records:
            sink.write(topic, msg)
    return path
