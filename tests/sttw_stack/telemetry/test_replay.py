"""Replay: real logs of real runs replayed through the composition root, compared with the log."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sttw_stack.app.cli import main
from sttw_stack.app.config import RunConfig, load_config, parse_config, shipped_configs


def _sim_log(folder: Path, name: str, *extra: str) -> Path:
    path = folder / f"{name}.mcap"
    code = main(
        ["sim", "--scenario", "steady-drift", "--duration", "3", *extra, "--log", str(path), "--json"]
    )
    assert code == 0 and path.exists()
    return path


@pytest.fixture(scope="module")
def direct_log(tmp_path_factory) -> Path:
    """steady-drift, 3 s, the direct simulator (ideal encoders, IMU, attitude; truth estimator)."""
    return _sim_log(tmp_path_factory.mktemp("replay-direct"), "direct")


@pytest.fixture(scope="module")
def frames_log(tmp_path_factory) -> Path:
    """steady-drift, 3 s, through the virtual bike's CAN and MAVLink frames, sensor estimator (raw frames
    logged)."""
    return _sim_log(
        tmp_path_factory.mktemp("replay-frames"), "frames", "--io", "frames", "--estimator", "sensors"
    )


def _replay(capsys, *args: str) -> dict:
    code = main(["replay", *args, "--json"])
    out = capsys.readouterr().out
    assert code == 0, out
    return json.loads(out)


@pytest.mark.parametrize("name", shipped_configs() + ["<defaults>"])
def test_the_configuration_document_parses_back_into_the_same_configuration(name):
    config = RunConfig() if name == "<defaults>" else load_config(name)
    document = json.loads(json.dumps(config.to_document()))  # as the log stores it
    assert parse_config(document, config.source) == config


def test_replaying_a_direct_log_reproduces_every_command_bit_for_bit(direct_log, capsys, tmp_path):
    report = _replay(capsys, str(direct_log), "--plot", str(tmp_path / "replay.png"))
    assert report["commands_identical"] is True and report["first_different_command"] is None
    assert report["open_loop"] is True and "does not react" in report["note"]
    assert report["periods"] == 150 and report["messages_replayed"] == 150 * 6  # 3 axes, IMU, attitude, truth
    for topic in ("/estimate", "/reference", "/command", "/command/applied"):
        d = report["differences"][topic]
        assert d["count_log"] == d["count_replay"] == 150
        assert all(v["max"] == 0.0 for v in d["fields"].values()), topic
    assert (tmp_path / "replay.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_changed_weight_shows_in_the_commands_and_nowhere_upstream(direct_log, capsys):
    report = _replay(capsys, str(direct_log), "--set", "controller.r_diag=[0.2,0.05]")
    assert report["commands_identical"] is False and report["first_different_command"] == 0
    cmd = report["differences"]["/command"]["fields"]
    assert cmd["steer_rate_rad_s"]["max"] > 1e-3 and cmd["steer_rate_rad_s"]["rms"] > 0
    # Open loop: the recorded vehicle did not react, so the truth estimate is the log's ...
    assert all(v["max"] == 0.0 for v in report["differences"]["/estimate"]["fields"].values())
    # ... and what was applied is what the recorded vehicle was given.
    assert all(v["max"] == 0.0 for v in report["differences"]["/command/applied"]["fields"].values())


def test_a_frames_log_is_decoded_again_by_the_drivers_and_reproduced(frames_log, capsys, tmp_path):
    out = tmp_path / "replayed.mcap"
    report = _replay(capsys, str(frames_log), "--log", str(out))
    assert report["redecoded"] is True
    counters = report["io_counters"]
    assert counters["can_frames_redecoded"] > 900 and counters["mavlink_chunks_redecoded"] > 1400
    assert report["commands_identical"] is True
    # The drivers' new decoding equals the recorded one message for message (order included).
    from sttw_stack.telemetry.log_reader import read_messages

    sensors = ("/sensors/axis", "/sensors/imu", "/sensors/attitude", "/health", "/raw/can", "/raw/mavlink")
    logged = [(t, repr(m)) for t, m in read_messages(frames_log, sensors)]
    replayed = [(t, repr(m)) for t, m in read_messages(out, sensors)]
    assert len(logged) > 5000 and replayed == logged


def test_a_frames_log_with_the_ekf_replays_bit_for_bit(tmp_path, capsys):
    """The EKF through frames, replayed without changes: every command identical. Two things used to
    differ (from the first period, the roll by ~1e-5 rad): the replay's EKF modelled the
    accelerometer at the model's COM, not at the virtual bike's IMU site that FramesIO gave the
    recorded one (ReplayIO.imu_mount_m asks the logged back-end now), and the recorded EKF's
    tyre-sliding flag survived the reset after the pre-arm window, which a replay never has."""
    log = _sim_log(tmp_path, "ekf", "--io", "frames", "--estimator", "ekf")
    capsys.readouterr()
    report = _replay(capsys, str(log))
    assert report["commands_identical"] is True, report["first_different_command"]
    assert all(f["max"] == 0.0 for f in report["differences"]["/estimate"]["fields"].values())


def test_a_changed_driver_changes_the_replay(frames_log, monkeypatch):
    """Redecoding really runs the drivers: a decoder that drops every HIGHRES_IMU starves the estimator."""
    from drivers.mavlink import imu as mavlink_imu
    from sttw_stack.app.commands.replay import replay_report

    handlers = dict(mavlink_imu.IMU_HANDLERS)
    handlers["HIGHRES_IMU"] = lambda dec, m, t_ns: None
    monkeypatch.setattr(mavlink_imu, "IMU_HANDLERS", handlers)
    report, _ = replay_report(frames_log)
    assert report["commands_identical"] is False
    report, _ = replay_report(frames_log, {"io": {"redecode": False}})  # the logged decoding: unaffected
    assert report["commands_identical"] is True and report["redecoded"] is False


def test_bad_inputs_are_one_line_errors(direct_log, capsys, tmp_path):
    from sttw_stack.core.msgs import MotorCommand
    from sttw_stack.telemetry.mcap_sink import McapSink

    bare = tmp_path / "bare.mcap"
    with McapSink(bare) as sink:  # a log without the sttw/run metadata
        sink.write("/command", MotorCommand(0, 0.0, 0.0))
    cases = [
        ([str(tmp_path / "missing.mcap")], "log not found"),
        ([str(bare)], "holds no run configuration"),
        ([str(direct_log), "--set", "nope.key=1"], "unknown table [nope]"),
        ([str(direct_log), "--set", "controller.horizon=x"], "[controller] horizon: expected an integer"),
        ([str(direct_log), "--set", "controller.nokey=1"], "[controller] nokey: unknown key"),
        ([str(direct_log), "--set", "controller.dt_s=0.01"], "keeps the log's period"),
        ([str(direct_log), "--log", str(direct_log)], "must not overwrite"),
    ]
    for args, message in cases:
        assert main(["replay", *args]) == 2, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (args, err)
