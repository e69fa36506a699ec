"""``sttw run`` and ``sttw sim --scenario FILE.toml`` through the composition root; the CLI's own plumbing."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from sttw_stack.app.cli import main
from sttw_stack.app.config import shipped_config_text


def _short_copy(tmp_path: Path, name: str = "steady-drift", duration: float = 1.0) -> Path:
    text = shipped_config_text(name)
    path = tmp_path / f"{name}-short.toml"
    path.write_text(text.replace("duration_s = 15.0", f"duration_s = {duration}"))
    return path


def test_sttw_run_runs_a_file_and_prints_the_scenario_summary(tmp_path, capsys):
    path = _short_copy(tmp_path)
    assert main(["run", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["survived"] and summary["duration_s"] == pytest.approx(1.0)
    assert (
        summary["io"] == "sim" and summary["estimator"] == "truth" and summary["scenario"] == "steady-drift"
    )
    assert {"steady_state", "equilibrium_error_pct", "mpc", "realtime_factor", "mu_rear_mean"} <= set(summary)


def test_sim_scenario_takes_a_file_and_equals_sttw_run(tmp_path, capsys):
    path = _short_copy(tmp_path)
    assert main(["sim", "--scenario", str(path), "--json"]) == 0
    via_sim = json.loads(capsys.readouterr().out)
    assert main(["run", str(path), "--json"]) == 0
    via_run = json.loads(capsys.readouterr().out)
    assert via_sim["steady_state"] == via_run["steady_state"]  # deterministic: the same run


def test_sim_show_prints_a_configuration_that_runs(tmp_path, capsys):
    assert main(["sim", "show"]) == 0
    assert "transition" in capsys.readouterr().out.split()
    assert main(["sim", "show", "variable-friction"]) == 0
    text = capsys.readouterr().out
    assert 'floor = "tiles"' in text
    assert main(["sim", "show", "nope"]) == 2
    assert "no shipped configuration" in capsys.readouterr().err


@pytest.mark.parametrize(
    "body, key",
    [
        ("[controller]\nhorizon = 'x'\n", "[controller] horizon"),
        ("[io]\nfloor = 'ice'\n", "[io] floor"),
        ("[io]\nbackend = 'teleport'\n", "[io] backend 'teleport': unknown"),
        ("[estimator]\nname = 'oracle'\n", "[estimator] name 'oracle': unknown"),
        ("[estimator]\nspeed = 3\n", "[estimator] speed: unknown key"),
        ("[targets]\nsteer_deg = 5.0\nyaw_rate_rad_s = 0.4\n", "no drift equilibrium"),
    ],
)
def test_bad_run_configurations_exit_2_with_one_line(tmp_path, capsys, body, key):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    assert main(["run", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sttw: error:") and key in err and "\n" not in err and "Traceback" not in err


def test_params_reach_every_sim_subcommand_at_either_level(tmp_path, capsys):
    params = tmp_path / "big.toml"
    params.write_text("[vehicle]\nwheel_radius_m = 0.14\n")
    for args in (
        ["sim", "--params", str(params), "xml", "--out", str(tmp_path / "a")],
        ["sim", "xml", "--params", str(params), "--out", str(tmp_path / "b")],
    ):
        assert main(args) == 0
    for folder in ("a", "b"):
        assert "'wheel_radius_m': 0.14" in (tmp_path / folder / "robot.xml").read_text()
    from sttw_stack.app.cli import build_parser

    for sub in (["xml", "--out", "x"], ["render", "--out", "x.png"], ["fidelity"], ["compare-equilibria"]):
        for args in (["sim", "--params", "P", *sub], ["sim", *sub, "--params", "P"]):
            assert build_parser(args).parse_args(args).params == "P", args


def test_equilibrium_commands_do_not_import_mujoco():
    code = (
        "import sys; from sttw_stack.app.cli import main; "
        "code = main(['equilibrium', 'point', '--steer-deg', '-15', '--yaw-rate', '1.5', '--json']); "
        "assert 'mujoco' not in sys.modules, 'mujoco was imported'; sys.exit(code)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_a_real_error_inside_a_command_group_is_not_hidden_as_unavailable(monkeypatch):
    from sttw_stack.app import cli

    monkeypatch.setitem(
        cli.COMMAND_GROUPS, "broken", ("a broken group", "sttw_stack.no_such_module:register")
    )
    with pytest.raises(ModuleNotFoundError):
        cli.build_parser(["broken"])
    monkeypatch.setitem(
        cli.COMMAND_GROUPS, "optional", ("needs a package", "some_missing_vendor_pkg.cli:register")
    )
    parser = cli.build_parser(["optional"])
    assert "unavailable" in parser.format_help()


def test_faults_by_flag_reach_the_bike_and_its_log(capsys):
    code = main(
        [
            "sim",
            "--scenario",
            "steady-drift",
            "--io",
            "frames",
            "--estimator",
            "sensors",
            "--duration",
            "1.5",
            "--fault",
            "frame_loss_percent=20",
            "--fault",
            "gyro_bias_step_at_s=1.0",
            "--fault",
            "gyro_bias_step_rad_s=[0, 0, 0.01]",
            "--json",
        ]
    )
    s = json.loads(capsys.readouterr().out)
    assert code == 0 and s["survived"] and s["io"] == "frames"
    assert s["io_counters"]["bike_frames_dropped"] > 0
    log = "\n".join(s["sim_events"])
    assert "CAN frame loss 20 %" in log and "gyro bias step (0, 0, 0.01)" in log and "released" in log


def test_bad_fault_flags_are_one_line_errors(capsys):
    for args, key in (
        (["--io", "frames", "--fault", "frame_loss_percent=200"], "[io.faults] frame_loss_percent"),
        (["--fault", "silent_node=rear"], "add --io frames"),
        (["--io", "frames", "--fault", "nonsense"], "--fault: expected KEY=VALUE"),
    ):
        assert main(["sim", "--scenario", "steady-drift", "--duration", "0.5", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert key in err and "\n" not in err, err


def test_a_signed_mavlink_link_through_frames(tmp_path, capsys):
    """[io] mavlink_signing_key: the bike's flight controller signs, the stack verifies (and refuses
    unsigned)."""
    key = tmp_path / "link.key"
    key.write_text("ab" * 32)
    text = shipped_config_text("steady-drift").replace('backend = "sim"', 'backend = "frames"')
    text = text.replace('floor = "uniform"', f'floor = "uniform"\nmavlink_signing_key = "{key}"')
    text = text.replace('name = "truth"', 'name = "sensors"').replace("duration_s = 15.0", "duration_s = 1.0")
    path = tmp_path / "signed.toml"
    path.write_text(text)
    assert main(["run", str(path), "--arm", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["survived"] and s["io_counters"]["mavlink_frames_decoded"] > 500
    assert s["io_counters"]["mavlink_bad_frames"] == 0
    from sttw_stack.app.config import load_config
    from sttw_stack.app.run import run
    from sttw_stack.core.msgs import MavlinkBytes

    config = load_config(path)
    config = config.replace(
        telemetry=replace(config.telemetry, sinks=("memory",))
    )  # every message, raw bytes too
    outcome = run(config, confirm_arm=lambda: True)
    received = [
        m.data for _, m in outcome.sink.records if isinstance(m, MavlinkBytes) and m.direction == "rx"
    ]
    # MAVLink 2 frames start 0xFD, length, incompat_flags: bit 0 set means the frame is signed
    assert received and all(d[0] == 0xFD and d[2] & 0x01 for d in received)
