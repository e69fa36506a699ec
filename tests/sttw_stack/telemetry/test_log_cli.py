"""``sttw log info`` / ``sttw log recover`` and the telemetry flags of ``sttw sim --scenario``."""

from __future__ import annotations

import json

import pytest

from sttw_stack.app.cli import main


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_info_describes_a_run_log(logged_run, capsys):
    code, out, _ = _run(capsys, "log", "info", str(logged_run.mcap))
    assert code == 0
    assert out.startswith(f"{logged_run.mcap}: complete\n")
    assert "run steady-drift from steady-drift" in out
    assert any(line.split()[:2] == ["/estimate", "50"] and "50.0 Hz" in line for line in out.splitlines())
    code, out, _ = _run(capsys, "log", "info", "--json", str(logged_run.mcap))
    info = json.loads(out)
    topics = {t["topic"]: t for t in info["topics"]}
    views = (
        topics["/tf"]["count"] + topics["/log"]["count"]
    )  # Foxglove's well-known views beside the messages
    assert info["complete"] and info["message_count"] == len(logged_run.outcome.sink.records) + views
    assert topics["/command"]["count"] == 50 and topics["/command"]["rate_hz"] == pytest.approx(50.0)
    assert info["run"]["config"]["io"]["name"] == "frames"


def test_info_and_recover_on_a_truncated_log(logged_run, tmp_path, capsys):
    data = logged_run.mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    code, out, _ = _run(capsys, "log", "info", str(cut))
    assert code == 0 and "TRUNCATED" in out.splitlines()[0]
    code, out, _ = _run(capsys, "log", "recover", str(cut), "--out", str(tmp_path / "fixed.mcap"))
    assert code == 0 and out.startswith(f"wrote {tmp_path / 'fixed.mcap'}: ")
    code, out, _ = _run(capsys, "log", "info", "--json", str(tmp_path / "fixed.mcap"))
    fixed = json.loads(out)
    assert fixed["complete"] and 0 < fixed["message_count"] < len(logged_run.outcome.sink.records)
    assert fixed["run"]["name"] == "steady-drift"  # the metadata survived the cut


@pytest.mark.parametrize("case", ["missing", "not-mcap", "folder", "out-folder-missing", "out-is-source"])
def test_bad_inputs_exit_2_with_one_line(case, logged_run, tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_text("hello\n")
    argv = {
        "missing": ["log", "info", str(tmp_path / "nope.mcap")],
        "not-mcap": ["log", "info", str(junk)],
        "folder": ["log", "recover", str(tmp_path)],
        "out-folder-missing": [
            "log",
            "recover",
            str(logged_run.mcap),
            "--out",
            str(tmp_path / "no" / "x.mcap"),
        ],
        "out-is-source": ["log", "recover", str(logged_run.mcap), "--out", str(logged_run.mcap)],
    }[case]
    code, out, err = _run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("sttw: error: ")


@pytest.mark.parametrize("flag", ["--log", "--rerun"])
def test_a_run_with_an_output_in_a_missing_folder_is_refused_before_it_starts(
    flag, tmp_path, capsys, monkeypatch
):
    import sttw_stack.app.run

    def no_run(*args, **kwargs):
        raise AssertionError("the run started")

    monkeypatch.setattr(sttw_stack.app.run, "run", no_run)
    code, _, err = _run(
        capsys,
        "sim",
        "--scenario",
        "steady-drift",
        "--duration",
        "1",
        flag,
        str(tmp_path / "missing" / "out.file"),
    )
    assert code == 2 and err.count("\n") == 1 and "does not exist" in err


def test_plot_from_the_log_alone_is_the_scenario_figure(logged_run, tmp_path, capsys):
    """`sttw log plot` rebuilds the run (messages, configuration, schedule, summary) from the log and
    draws the very figure a direct plot of the run draws: same pixels."""
    import matplotlib.image

    from sttw_stack.app.commands.log import outcome_from_log
    from sttw_stack.app.run_plots import plot_run

    direct, logged = tmp_path / "direct.png", tmp_path / "logged.png"
    plot_run(logged_run.outcome, direct)
    code, out, _ = _run(capsys, "log", "plot", str(logged_run.mcap), "--out", str(logged))
    assert code == 0 and out.startswith(f"wrote {logged}: steady-drift, ")
    a, b = matplotlib.image.imread(direct), matplotlib.image.imread(logged)
    assert a.shape == b.shape and (a == b).all()
    rebuilt = outcome_from_log(logged_run.mcap)
    for key in ("survived", "stop_reason", "seed", "mpc", "controller_mu", "steady_state"):
        assert rebuilt.summary[key] == logged_run.outcome.summary[key], key


@pytest.mark.parametrize("case", ["missing", "no-metadata", "out-folder-missing"])
def test_plot_bad_inputs_exit_2_with_one_line(case, logged_run, tmp_path, capsys):
    from sttw_stack.core.msgs import LoopEvent
    from sttw_stack.telemetry.mcap_sink import McapSink

    bare = tmp_path / "bare.mcap"
    with McapSink(bare) as sink:  # a log without the sttw/run metadata
        sink.write("/loop/event", LoopEvent(0, "stop", "duration reached"))
    argv = {
        "missing": ["log", "plot", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "x.png")],
        "no-metadata": ["log", "plot", str(bare), "--out", str(tmp_path / "x.png")],
        "out-folder-missing": ["log", "plot", str(logged_run.mcap), "--out", str(tmp_path / "no" / "x.png")],
    }[case]
    code, out, err = _run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("sttw: error: ")
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    "edit",
    [
        (
            "friction_change_sigma = 5.0",
            "friction_change_sigma = -1.0",
            "[estimator] friction_change_sigma: expected 0",
        ),
        (
            "friction_change_sigma = 5.0",
            "friction_change_sigmaa = 5.0",
            "[estimator] friction_change_sigmaa: unknown key",
        ),
        ("mu_after = 0.2", "mu_afterr = 0.2", "[io] mu_afterr"),
    ],
)
@pytest.mark.parametrize("existing", [False, True])
def test_a_refused_io_or_estimator_key_writes_no_log_and_keeps_an_earlier_one(
    edit, existing, tmp_path, capsys
):
    """[io] and [estimator] keys are checked by their back-end and estimator, not by the file's parser:
    they must still be refused before --log / --rerun open a file (an empty MCAP left behind, or the
    user's earlier log at that path replaced by one, was the bug)."""
    from sttw_stack.app.config import shipped_config_text

    old, new, expected = edit
    text = shipped_config_text("friction-step")
    assert old in text
    config = tmp_path / "mine.toml"
    config.write_text(text.replace(old, new))
    log, rrd = tmp_path / "run.mcap", tmp_path / "run.rrd"
    if existing:
        log.write_bytes(b"an earlier log")
        rrd.write_bytes(b"an earlier recording")
    code, out, err = _run(
        capsys, "sim", "--scenario", str(config), "--duration", "0.2", "--log", str(log), "--rerun", str(rrd)
    )
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"sttw: error: {config}: ") and expected in err, err
    if existing:
        assert log.read_bytes() == b"an earlier log" and rrd.read_bytes() == b"an earlier recording"
    else:
        assert not log.exists() and not rrd.exists()


def test_the_run_figure_marks_each_friction_change_the_estimator_detected(logged_run, tmp_path, monkeypatch):
    """A detection (the EKF's /health record) is a vertical line on every panel at its time, named with
    its jump in the last panel's legend; a record of another source with the same words is not one."""
    import matplotlib.pyplot as plt

    from estimators.ekf.filter import HEALTH_SOURCE, FrictionChange
    from sttw_stack.app.commands.log import outcome_from_log
    from sttw_stack.app.run_plots import plot_run
    from sttw_stack.core.msgs import SourceHealth, topic_of

    outcome = outcome_from_log(logged_run.mcap)
    truths = outcome.sink.messages("/sim/truth")
    t_ns = truths[len(truths) // 2].t_ns
    change = FrictionChange(t_ns, 0.303, 0.0055, 0.197, 0.022, -5.0)
    outcome.sink.write(
        topic_of(SourceHealth), SourceHealth(t_ns, HEALTH_SOURCE, True, detail=change.describe())
    )
    outcome.sink.write(
        topic_of(SourceHealth), SourceHealth(truths[-1].t_ns, "axis/steer", True, detail=change.describe())
    )
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)  # keep the figure to look at it
    plot_run(outcome, tmp_path / "fig.png")
    (fig,) = figures
    panels = [ax for ax in fig.axes if ax.get_xlabel() == "time (s)" or ax.get_ylabel()]

    def vertical_lines_at(ax):
        return sorted(
            float(line.get_xdata()[0])
            for line in ax.get_lines()
            if len(line.get_xdata()) == 2 and line.get_xdata()[0] == line.get_xdata()[1]
        )

    assert len(panels) >= 5
    for ax in panels:
        assert vertical_lines_at(ax) == [pytest.approx(t_ns / 1e9)], ax.get_ylabel()
    legend = [text.get_text() for text in panels[-1].get_legend().get_texts()]
    assert f"friction change detected at {t_ns / 1e9:.3f} s: mu 0.303 -> 0.197" in legend
    assert (tmp_path / "fig.png").stat().st_size > 0
