"""Friction adaptation a new user cannot get wrong (issue 21, item 5): ``--adapt`` with an estimator
that estimates no mu, or a file asking for it, is refused in one line; an estimator that estimates mu
adapts by default; the run's summary (text and JSON) says which ran."""

from __future__ import annotations

import json

import pytest

from sim_bridge.experiments.scenarios import DEFAULT_FRICTION_STD_MAX, scenario_config
from sttw_stack.app.cli import main
from sttw_stack.app.config import ConfigError, load_config
from sttw_stack.app.plugins import ESTIMATORS, FRICTION_ESTIMATORS, io_and_estimator_from_config


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("estimator", ["truth", "sensors"])
def test_adapt_with_an_estimator_without_mu_is_refused_in_one_line(estimator, capsys):
    code = main(
        ["sim", "--scenario", "steady-drift", "--estimator", estimator, "--adapt", "--duration", "0.1"]
    )
    err = _one_line_error(capsys)
    assert code == 2 and "--adapt" in err and f"{estimator!r} estimates no friction" in err


def test_a_file_asking_an_estimator_without_mu_to_adapt_is_refused_naming_the_key(tmp_path, capsys):
    path = tmp_path / "truth-adapting.toml"
    path.write_text(
        '[run]\nname = "truth-adapting"\nduration_s = 0.1\n[estimator]\nname = "truth"\n'
        "friction_std_max = 0.02\n[targets]\nsteer_deg = -15.0\nyaw_rate_rad_s = 1.5\n"
    )
    code = main(["sim", "--scenario", str(path)])
    err = _one_line_error(capsys)
    assert code == 2 and "[estimator] friction_std_max" in err and "'truth' estimates no friction" in err
    with pytest.raises(ConfigError, match=r"\[estimator\] friction_std_max"):
        io_and_estimator_from_config(load_config(path))  # `sttw run`'s path too, before any back-end
    # --no-adapt is the user's way out: it runs (the controller keeps its prior)
    assert scenario_config(path, adapt=False).estimator.friction_std_max is None


def test_the_estimators_that_estimate_mu_are_registered_ones():
    assert FRICTION_ESTIMATORS <= set(ESTIMATORS) and "ekf" in FRICTION_ESTIMATORS
    assert not {"truth", "sensors"} & FRICTION_ESTIMATORS


def test_an_estimator_with_mu_adapts_by_default_and_one_without_drops_the_files_gate():
    # steady-drift's file sets no gate: --estimator ekf adapts with the default one, --no-adapt does not
    assert (
        scenario_config("steady-drift", estimator="ekf").estimator.friction_std_max
        == DEFAULT_FRICTION_STD_MAX
    )
    assert scenario_config("steady-drift", estimator="ekf", adapt=False).estimator.friction_std_max is None
    # the shipped EKF file without a gate adapts too under `sttw sim`
    assert scenario_config("steady-drift-100hz").estimator.friction_std_max == DEFAULT_FRICTION_STD_MAX
    # friction-step's gate is its EKF's: truth has no mu to hand over, so it is dropped, not refused
    assert scenario_config("friction-step", estimator="truth").estimator.friction_std_max is None
    # the full runs name truth: no gate of their own; with the EKF they adapt by default
    assert scenario_config("full-run").estimator.friction_std_max is None
    assert scenario_config("full-run", estimator="ekf").estimator.friction_std_max == DEFAULT_FRICTION_STD_MAX


@pytest.mark.parametrize(
    "flags, adapted, words",
    [
        ([], True, "adapted: ekf's mu reaches the controller once its std is at most 0.02"),
        (["--no-adapt"], False, "not adapted ([estimator] friction_std_max unset; sttw sim: --no-adapt)"),
    ],
    ids=["default", "no-adapt"],
)
def test_the_summary_says_whether_the_ekfs_mu_adapts(flags, adapted, words, capsys):
    base = ["sim", "--scenario", "steady-drift", "--io", "frames", "--estimator", "ekf", "--duration", "0.2"]
    assert main([*base, *flags, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["friction_adapted"] is adapted and s["friction_adaptation"].startswith(words)
    assert (s["friction_std_max"] is not None) is adapted
    assert main([*base, *flags]) == 0
    assert f"  friction: {words}" in capsys.readouterr().out


def test_the_summary_says_an_estimator_without_mu_does_not_adapt(capsys):
    assert main(["sim", "--scenario", "steady-drift", "--duration", "0.1", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["friction_adapted"] is False
    assert (
        s["friction_adaptation"]
        == "not adapted: estimator 'truth' estimates no mu; the controller keeps mu 0.3"
    )
