"""The EKF's friction change detection (``[estimator] friction_change_sigma``; docs/ekf.md,
"Friction changes"): a windowed score of the rate sensors' innovations along mu's direction, and
the window's own estimate of the change applied at once, on the virtual bike through frames."""

from __future__ import annotations

import dataclasses
import json
import re

import pytest

from estimators.ekf.filter import HEALTH_SOURCE, EkfOptions
from sim_bridge.experiments.scenarios import scenario_config
from sttw_stack.app.commands.run import friction_lines
from sttw_stack.app.config import ConfigError, table_from_mapping
from sttw_stack.app.run import run
from sttw_stack.core.msgs import SourceHealth, topic_of
from sttw_stack.telemetry import Topics


def _run(name: str, duration_s: float, **estimator_options):
    config = scenario_config(name, duration_s=duration_s, adapt=True, io="frames", estimator="ekf")
    config = config.replace(estimator_options={**config.estimator_options, **estimator_options})
    return run(config, confirm_arm=lambda: True)


def test_a_friction_drop_is_detected_within_30_ms_and_mu_jumps_to_the_new_floor():
    # friction-step with the detection on (5 sigma): the floor steps 0.30 -> 0.20 at 2 s of the
    # plant's clock. Measured (seed 0): detected at 2.020 s (score -5.0), mu 0.303 -> 0.197 (std
    # 0.0055 -> 0.022), the estimate 0.200 at 2.04 s; with the walk alone mu was 0.281 at 2.1 s.
    # The loop starts after the 1.1 s pre-arm window: 1.3 s of it ends at 2.38 s, before the hold-off
    # (0.5 s) ends and before the drift's transient ends.
    outcome = _run("friction-step", duration_s=1.3, friction_change_sigma=5.0)
    changes = outcome.summary["estimator_health"]["friction_changes"]
    assert len(changes) == 1, changes  # one step, one detection (the hold-off covers the transient)
    change = changes[0]
    assert 2.0 < change["t_s"] <= 2.03, change
    assert change["score"] < -5.0 and change["mu_before"] == pytest.approx(0.30, rel=0.05), change
    # the EKF's mu carries its +2-3 % against MuJoCo (docs/ekf.md, Known gaps): 0.2 +- 10 %
    assert change["mu_after"] == pytest.approx(0.20, rel=0.1) and change["std_after"] <= 0.03, change
    # the user sees it in the health topic, one line
    records = [m for m in outcome.sink.messages(topic_of(SourceHealth)) if m.source == HEALTH_SOURCE]
    assert len(records) == 1 and records[0].ok, records
    detail = records[0].detail
    assert re.match(
        r"friction change detected at 2\.0\d\d s: mu 0\.[23]\d\d -> 0\.(18|19|20|21)\d ", detail
    ), detail
    # and in the text summary (`sttw sim` without --json)
    assert (
        f"friction changes detected: 1: at {change['t_s']:.3f} s mu {change['mu_before']:.3f} -> "
        f"{change['mu_after']:.3f}" in friction_lines(outcome.summary)
    ), friction_lines(outcome.summary)
    # the estimate handed to the controller: the new floor within 40 ms of the step, under the hand-off gate
    after = [e for e in outcome.sink.messages(Topics.ESTIMATE) if e.valid and 2.04e9 <= e.t_ns <= 2.05e9]
    assert after and all(
        abs(e.friction_coefficient - 0.2) <= 0.02 and e.friction_std <= 0.025 for e in after
    ), [(e.friction_coefficient, e.friction_std) for e in after]


def _estimator_records(path) -> list[str]:
    """The details of the EKF's health records in an MCAP log (its /health topic)."""
    from sttw_stack.telemetry.log_reader import read_messages

    return [
        m.detail
        for topic, m in read_messages(path)
        if topic == topic_of(SourceHealth) and m.source == HEALTH_SOURCE
    ]


def test_a_replay_reruns_the_detection_and_does_not_replay_the_recorded_one(tmp_path, capsys):
    # The record is the recorded EKF's output: logged, and on a replay (which reruns the EKF on the
    # logged sensor messages) the new EKF's record alone, not the log's copy beside it.
    from sttw_stack.app.cli import main

    scenario = "friction-step"  # ships with the detection on (friction_change_sigma = 5)
    log, again = tmp_path / "step.mcap", tmp_path / "replay.mcap"
    assert main(["sim", "--scenario", str(scenario), "--duration", "1.3", "--log", str(log), "--json"]) == 0
    capsys.readouterr()
    assert main(["replay", str(log), "--log", str(again), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    recorded, replayed = _estimator_records(log), _estimator_records(again)
    assert len(recorded) == 1 and recorded[0].startswith("friction change detected at 2.0"), recorded
    assert replayed == recorded  # the same sensor messages, the same EKF: the same detection, once
    # the report says so: the log's detection and the replay's
    assert [c["detail"] for c in report["friction_changes"]["log"]] == recorded
    assert [c["detail"] for c in report["friction_changes"]["replay"]] == recorded
    # with the detection off, the replayed EKF finds none (the log's is still listed as the log's)
    assert main(["replay", str(log), "--set", "estimator.friction_change_sigma=0"]) == 0
    out = capsys.readouterr().out
    t_s = report["friction_changes"]["log"][0]["t_s"]
    assert f"  friction changes detected: log 1 ({t_s:.3f} s), replay 0\n" in out, out


def test_without_detection_the_same_step_is_followed_by_the_walk_only():
    # The control for the test above: the EKF's default (friction_change_sigma = 0; the shipped
    # friction-step turns it on) detects nothing and mu follows at the walk's pace (measured 0.303 at
    # 2.02 s, 0.281 at 2.1 s).
    outcome = _run("friction-step", duration_s=1.1, friction_change_sigma=0.0)  # to 2.18 s
    assert outcome.summary["estimator_health"]["friction_changes"] == []
    assert not [m for m in outcome.sink.messages(topic_of(SourceHealth)) if m.source == HEALTH_SOURCE]
    assert not [line for line in friction_lines(outcome.summary) if "detected" in line]  # no news, no line
    at = [e for e in outcome.sink.messages(Topics.ESTIMATE) if e.valid and 2.09e9 <= e.t_ns <= 2.11e9]
    assert at and all(e.friction_coefficient > 0.26 for e in at), [e.friction_coefficient for e in at]


def test_a_steady_drift_raises_no_friction_change():
    # False alarms: the steady drift on mu 0.3, detection on. Measured over 20 s (seed 0): the score's
    # largest |T| is 1.23 against the threshold 5 (its std 0.16: the filter is conservative on the
    # rates); 5 s here, through the start of the drift.
    outcome = _run("steady-drift", duration_s=5.0, friction_change_sigma=5.0)
    assert outcome.summary["survived"], outcome.summary["stop_reason"]
    assert outcome.summary["estimator_health"]["friction_changes"] == []
    assert outcome.summary["estimator_health"]["sensors"]["gyro"]["accepted"] > 1000


@pytest.mark.parametrize(
    "options, message",
    [
        (
            {"friction_change_sigma": -1.0},
            r"\[estimator\] friction_change_sigma: expected 0 \(no friction change "
            r"detection\) or a positive threshold, got -1.0",
        ),
        (
            {"friction_change_window_s": 0.0},
            r"\[estimator\] friction_change_window_s: expected a positive number",
        ),
        ({"friction_change_window_s": 2.0}, r"\[estimator\] friction_change_window_s: expected at most 1 s"),
        (
            {"friction_change_holdoff_s": -0.5},
            r"\[estimator\] friction_change_holdoff_s: expected a positive number",
        ),
        (
            {"friction_change_max_std": 0.0},
            r"\[estimator\] friction_change_max_std: expected a positive number",
        ),
        (
            {"friction_change_quiet_nis": -1.0},
            r"\[estimator\] friction_change_quiet_nis: expected 0 \(no quiet test\) "
            r"or a positive mean NIS, got -1.0",
        ),
        (
            {"friction_change_quiet_s": 0.0},
            r"\[estimator\] friction_change_quiet_s: expected a positive number",
        ),
        # what a file can hold beside a number, and a typo
        (
            {"friction_change_sigma": float("nan")},
            r"\[estimator\] friction_change_sigma: expected a finite number, got nan",
        ),
        (
            {"friction_change_max_std": float("inf")},
            r"\[estimator\] friction_change_max_std: expected a finite number, got inf",
        ),
        (
            {"friction_change_sigma": True},
            r"\[estimator\] friction_change_sigma: expected a number, got True",
        ),
        ({"friction_change_sigma": "5"}, r"\[estimator\] friction_change_sigma: expected a number, got '5'"),
        (
            {"friction_change_sigmaa": 5.0},
            r"\[estimator\] friction_change_sigmaa: unknown key \(did you mean "
            r"friction_change_sigma\?\)$",
        ),
        (
            {"friction_change_window": 0.02},
            r"\[estimator\] friction_change_window: unknown key \(did you mean "
            r"friction_change_window_s\?\)$",
        ),
    ],
)
def test_the_friction_change_options_are_checked_by_name(options, message):
    with pytest.raises(ConfigError, match=message):
        table_from_mapping(EkfOptions, options, "estimator")
    assert EkfOptions().friction_change_sigma == 0.0  # off unless a run asks for it (docs/ekf.md)
    assert dataclasses.replace(EkfOptions(), friction_change_sigma=5.0).friction_change_window_s == 0.02
