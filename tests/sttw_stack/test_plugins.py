"""The plug-in table's contract: every entry builds from a shipped configuration into an instance of
its interface (:mod:`sttw_stack.app.plugins`), and a name not in a table is a one-line error."""

from __future__ import annotations

from dataclasses import replace

import pytest

from sttw_stack.app import plugins
from sttw_stack.app.config import ConfigError, NamedTable, RunConfig, load_config
from sttw_stack.loop.interfaces import Controller, Estimator, Sink, VehicleIO

#: A shipped configuration for each I/O back-end (replay: any, with its [io] pointed at a log).
IO_CONFIGS = {
    "sim": lambda: load_config("steady-drift"),
    "frames": lambda: load_config("friction-step"),
    "hardware": lambda: load_config("robot"),
    "replay": lambda: load_config("steady-drift").replace(io=NamedTable("replay", {"path": "run.mcap"})),
}
#: A shipped configuration naming each estimator (the truth needs a simulator under it).
ESTIMATOR_CONFIGS = {"truth": "steady-drift", "sensors": "robot", "ekf": "friction-step"}
#: ... and each controller.
CONTROLLER_CONFIGS = {"mpc": "steady-drift", "full-run": "full-run", "figure-eight": "figure-eight"}


def test_every_entry_has_a_shipped_configuration_here():
    assert set(plugins.IO_BACKENDS) == set(IO_CONFIGS)
    assert set(plugins.ESTIMATORS) == set(ESTIMATOR_CONFIGS)
    assert set(plugins.CONTROLLERS) == set(CONTROLLER_CONFIGS)


@pytest.mark.parametrize("name", sorted(plugins.IO_BACKENDS))
def test_each_io_backend_builds_from_its_table_and_is_a_vehicle_io(name):
    config = IO_CONFIGS[name]()
    assert config.io.name == name
    io = plugins.io_from_config(config)  # not opened: nothing is connected or simulated yet
    assert isinstance(io, VehicleIO) and isinstance(io, plugins.io_class(name))


@pytest.mark.parametrize("name", sorted(plugins.ESTIMATORS))
def test_each_estimator_builds_from_its_table_and_is_an_estimator(name):
    config = load_config(ESTIMATOR_CONFIGS[name])
    assert config.estimator.name == name
    io, estimator = plugins.io_and_estimator_from_config(config)
    assert isinstance(estimator, Estimator)
    assert isinstance(estimator.health_summary(), dict) and isinstance(estimator.drain_messages(), list)


@pytest.mark.parametrize("name", sorted(plugins.CONTROLLERS))
def test_each_controller_builds_from_its_table_and_is_a_controller(name):
    config = load_config(CONTROLLER_CONFIGS[name])
    assert config.controller.name == name
    controller = plugins.controller_from_config(config, start_ns=0)
    assert isinstance(controller, Controller)
    assert controller.has_own_stop == (name in ("full-run", "figure-eight")) and not controller.finished
    assert isinstance(controller.summary(), dict)


@pytest.mark.parametrize("name", sorted(plugins.SINKS))
def test_each_sink_builds_from_its_table_and_is_a_sink(name, tmp_path):
    config = load_config("steady-drift")
    telemetry = replace(
        config.telemetry,
        sinks=(name,),
        mcap_path=str(tmp_path / "run.mcap"),
        rerun_path=str(tmp_path / "run.rrd"),
    )
    with plugins.sink_from_config(name, config.replace(telemetry=telemetry)) as sink:
        assert isinstance(sink, Sink)


def test_an_unknown_name_is_a_one_line_error_naming_the_known_ones():
    config = RunConfig()
    with pytest.raises(ConfigError, match=r"^\[io\] backend 'cannon': unknown \(expected one of frames, "):
        plugins.io_from_config(config.replace(io=NamedTable("cannon")))
    with pytest.raises(ConfigError, match=r"^\[estimator\] name 'oracle': unknown \(expected one of ekf, "):
        plugins.estimator_from_config(config.with_overrides(estimator__name="oracle"), None)
    with pytest.raises(ConfigError, match=r"^\[telemetry\] sinks 'paper': unknown \(expected one of mcap, "):
        plugins.sink_from_config("paper", config)
