"""Run configurations: shipped ones parse, bad files are one-line errors naming table and key."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from sttw_stack.app.config import ConfigError, load_config, parse_config, shipped_config_text, shipped_configs


def test_every_shipped_configuration_parses_and_names_itself():
    names = shipped_configs()
    assert {"steady-drift", "transition", "variable-friction"} <= set(names)
    for name in names:
        config = load_config(name)
        assert config.run.name == name
        assert shipped_config_text(name).startswith("#")  # commented, for a person to copy


def test_the_transition_schedule_is_the_papers():
    targets = load_config("transition").targets
    assert targets.steer_rad == ((2.0, math.radians(-15.0)), (7.0, math.radians(-5.0)))
    assert targets.yaw_rate_rad_s == ((2.0, 1.5), (20.0, 0.6))


def test_a_copied_and_edited_file_runs_the_edit(tmp_path: Path):
    text = shipped_config_text("steady-drift").replace("duration_s = 15.0", "duration_s = 2.5")
    text = text.replace("horizon = 30", "horizon = 20")
    path = tmp_path / "mine.toml"
    path.write_text(text)
    config = load_config(path)
    assert config.run.duration_s == 2.5 and config.controller_mpc.horizon == 20
    assert config.source == str(path)


@pytest.mark.parametrize(
    "document, message",
    [
        ({"runn": {}}, "[runn]: unknown table"),
        ({"run": {"duraton_s": 3}}, "[run] duraton_s: unknown key"),
        ({"run": {"duration_s": "long"}}, "[run] duration_s: expected a number, got 'long'"),
        ({"run": {"duration_s": -1.0}}, "[run] duration_s: expected a positive number"),
        ({"run": {"seed": 1.5}}, "[run] seed: expected an integer"),
        ({"vehicle": {"mass_kg": -1}}, "[vehicle] mass_kg: expected a positive value"),
        ({"vehicle": {"mas_kg": 1}}, "[vehicle] mas_kg: unknown vehicle parameter"),
        ({"controller": {"horizon": "x"}}, "[controller] horizon: expected an integer, got 'x'"),
        ({"controller": {"horizon": 0}}, "[controller] horizon/integrator_steps"),
        ({"controller": {"solver": "qp"}}, "[controller] solver: expected one of"),
        ({"controller": {"q_diag": [1, 2]}}, "[controller] q_diag: expected 5 finite numbers"),
        ({"controller": {"model": "mine"}}, "[controller] model: expected one of 'extended', 'paper'"),
        ({"controller": {"wobble": 1}}, "[controller] wobble: unknown key (expected one of "),
        # a typo of a known key names it instead of listing them all
        ({"run": {"duraton_s": 3}}, "[run] duraton_s: unknown key (did you mean duration_s?)"),
        ({"controller": {"max_iterr": 3}}, "[controller] max_iterr: unknown key (did you mean max_iter?)"),
        ({"targets": {"yaw_rate": 1.5}}, "[targets] yaw_rate: unknown key (did you mean yaw_rate_rad_s?)"),
        (
            {"controller": {"max_iter": 0}},
            "[controller] max_iter: expected a positive integer (omit it for the solver's default",
        ),
        ({"controller": {"max_iter": 2.5}}, "[controller] max_iter: expected an integer, got 2.5"),
        ({"controller": {"max_iter": True}}, "[controller] max_iter: expected an integer, got True"),
        ({"controller": {"tol_pr": -1.0}}, "[controller] tol_pr: expected a positive tolerance, got -1.0"),
        ({"controller": {"tol_du": 0}}, "[controller] tol_du: expected a positive tolerance, got 0.0"),
        ({"controller": {"tol_du": float("nan")}}, "[controller] tol_du: expected a finite number, got nan"),
        ({"controller": {"tol_pr": "small"}}, "[controller] tol_pr: expected a number, got 'small'"),
        ({"targets": {"steer_deg": 95}}, "[targets] steer_deg: expected |steer| < 90 deg"),
        (
            {"targets": {"yaw_rate_rad_s": [[0, 1.0], [0, 2.0]]}},
            "[targets] yaw_rate: waypoint times must increase",
        ),
        (
            {"targets": {"steer_deg": [[0, 1, 2]]}},
            "[targets] steer_deg: expected a number or a list of [t_s, value] pairs",
        ),
        ({"telemetry": {"sinks": "rerun"}}, "[telemetry] sinks: expected a list of strings"),
        (
            {"estimator": {"friction_std_max": -1.0}},
            "[estimator] friction_std_max: expected a positive number",
        ),
        ({"io": "sim"}, "[io]: expected a table"),
    ],
)
def test_bad_configurations_are_one_line_errors_naming_table_and_key(document, message):
    with pytest.raises(ConfigError) as err:
        parse_config(document, "my.toml")
    text = str(err.value)
    assert text.startswith("my.toml: ") and message in text and "\n" not in text


def test_files_that_cannot_be_read_are_named(tmp_path: Path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match=r"no shipped configuration .*expected one of .*steady-drift"):
        load_config("steady-drfit")


def test_overrides_are_validated_like_the_file():
    config = load_config("steady-drift")
    assert config.with_overrides(run__seed=4).run.seed == 4
    with pytest.raises(ConfigError, match=r"\[run\] duration_s"):
        config.with_overrides(run__duration_s=0.0)
