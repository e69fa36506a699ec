"""The figure-8 of drifts, closed loop: the shipped figure-eight scenario in-process on the truth, cut to
one figure-8 lap (from rest, the drift on circle A, the direct switch into its mirror on circle B, out,
stopped). The full three laps, through frames with the EKF and motion capture, are in
docs/drift_circle.md with their commands."""

from __future__ import annotations

from dataclasses import replace

import pytest

from sim_bridge.experiments.scenarios import scenario_config
from sttw_stack.app.cli import main
from sttw_stack.app.commands.run import print_summary
from sttw_stack.app.run import run
from sttw_stack.app.run_plots import plot_run

#: The issue's bar: each circle's centre within 0.25 m RMS (after settling).
CENTRE_RMS_M = 0.25


@pytest.mark.slow
def test_one_figure_eight_lap_holds_both_circles_and_stops_upright(tmp_path, capsys):
    config = scenario_config("figure-eight")
    config = config.replace(
        controller=replace(config.controller, figure_eight_laps=1, figure_eight_circle_laps=1.5)
    )
    outcome = run(config, confirm_arm=lambda: True)
    s = outcome.summary
    assert s["survived"], s["stop_reason"]
    assert s["stopped"] and "switch" in s["phases"]
    eight = s["figure_eight"]
    assert eight["laps"] == 1 and [v["circle"] for v in eight["visits"]] == ["A", "B"]
    path = s["path"]
    assert path["laps"] == 1 and path["measured_on"] == "truth"
    for circle in path["circles"]:
        assert circle["visits"] == 1 and circle["settle_s"] is not None
        assert circle["centre_error_rms_m"] < CENTRE_RMS_M
    assert path["centre_error_rms_m"] == max(c["centre_error_rms_m"] for c in path["circles"])
    # what a person reads and sees: the summary's lines, the figure with both circles from above
    print_summary(s)
    out = capsys.readouterr().out
    assert "figure-8: 1 laps" in out and "circle B" in out
    plot_run(outcome, tmp_path / "eight.png")
    assert (tmp_path / "eight.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_bad_figure_eight_key_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "eight.toml"
    bad.write_text(
        '[controller]\nname = "figure-eight"\nfigure_eight_laps = 0\n[targets]\ncentre_m = [1, 1]\n'
    )
    assert main(["sim", "--scenario", str(bad), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "figure_eight_laps: expected a whole number of laps >= 1" in err and "\n" not in err


@pytest.mark.slow
def test_three_figure_eight_laps_on_the_papers_tiles_through_frames_with_gnss_hold_seed_2():
    """The run that did not hold with the MPC's default yaw-rate weight (50): the shipped file on the
    paper's tiles, through frames with the EKF and RTK GNSS, seed 2, fell in its second switch (the front
    tyre off the ground at 27.16 s). With the file's weight 10 it holds the issue's bar: 3 laps, each
    circle's centre within 0.25 m RMS, stopped upright (measured 0.141 / 0.071 m; all 20 runs of the
    table in docs/drift_circle.md). About 30 s on one core."""
    config = scenario_config("figure-eight", seed=2, io="frames", estimator="ekf", position="gnss")
    config = config.replace(io=replace(config.io, options={**config.io.options, "floor": "tiles"}))
    assert config.controller_mpc.q_diag[3] == 10.0  # the file's yaw-rate weight
    s = run(config, confirm_arm=lambda: True).summary
    assert s["survived"], s["stop_reason"]
    assert s["stopped"] and s["figure_eight"]["laps"] == 3
    assert s["path"]["position_source"] == "gnss"
    for circle in s["path"]["circles"]:
        assert circle["visits"] == 3 and circle["centre_error_rms_m"] < CENTRE_RMS_M, circle
