"""``sttw equilibrium``: the JSON contract, the files it writes, and one-line errors."""

import csv
import json
import math
import subprocess
import sys

import pytest

from sttw_stack.app.cli import main
from sttw_stack.equilibrium import ndesa

EQ_KEYS = {
    "steer_rad",
    "roll_rad",
    "yaw_rate_rad_s",
    "front_wheel_rad_s",
    "rear_wheel_rad_s",
    "rear_slip_angle_rad",
    "converged",
    "residual",
    "solve_time_s",
    "eigenvalues",
}


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("method", ["ndesa", "adesa"])
def test_point_json_has_the_equilibrium_keys_and_values(capsys, method):
    code, out, err = run(
        capsys,
        "equilibrium",
        "point",
        "--steer-deg",
        "-15",
        "--yaw-rate",
        "1.5",
        "--method",
        method,
        "--json",
    )
    assert code == 0
    record = json.loads(out)
    assert EQ_KEYS <= set(record)
    assert record["converged"] is True and record["method"] == method
    assert record["steer_rad"] == pytest.approx(math.radians(-15.0), abs=1e-9)
    assert record["yaw_rate_rad_s"] == 1.5
    assert len(record["eigenvalues"]) == 4 and all(len(z) == 2 for z in record["eigenvalues"])
    if method == "ndesa":
        assert record["roll_rad"] == pytest.approx(ndesa(math.radians(-15.0), 1.5).roll_rad, rel=1e-12)
    assert record["solve_time_s"] > 0.0


def test_point_uses_the_params_file(capsys, tmp_path):
    f = tmp_path / "bike.toml"
    f.write_text("[vehicle]\nfriction_coefficient = 0.2\n")
    _, out, _ = run(capsys, "equilibrium", "point", "--steer-deg", "-10", "--yaw-rate", "1", "--json")
    _, out_file, _ = run(
        capsys, "equilibrium", "point", "--steer-deg", "-10", "--yaw-rate", "1", "--json", "--params", str(f)
    )
    assert json.loads(out_file)["front_wheel_rad_s"] != json.loads(out)["front_wheel_rad_s"]
    assert json.loads(out_file)["front_wheel_rad_s"] == pytest.approx(
        ndesa(math.radians(-10.0), 1.0, mu=0.2).front_wheel_rad_s, rel=1e-12
    )


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--steer-deg", "nan", "--yaw-rate", "1"], "--steer-deg"),
        (["--steer-deg", "ten", "--yaw-rate", "1"], "--steer-deg"),
        (["--steer-deg", "10", "--yaw-rate", "0"], "--yaw-rate"),
        (["--steer-deg", "90", "--yaw-rate", "1"], "--steer-deg"),
        (["--steer-deg", "5", "--yaw-rate", "0.4"], "no drift equilibrium"),
        (["--steer-deg", "5", "--yaw-rate", "1", "--method", "newton"], "--method"),
        (["--steer-deg", "5", "--yaw-rate", "1", "--params", "/no/such/file.toml"], "/no/such/file.toml"),
        (["--yaw-rate", "1"], "--steer-deg"),
    ],
)
def test_point_errors_are_one_line_with_exit_code_2(capsys, argv, needle):
    code, out, err = run(capsys, "equilibrium", "point", *argv)
    assert code == 2
    assert needle in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert out == ""


def test_console_script_reports_errors_without_traceback():
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sttw_stack.app.cli",
            "equilibrium",
            "point",
            "--steer-deg",
            "5",
            "--yaw-rate",
            "0",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("sttw: error: --yaw-rate") and "Traceback" not in proc.stderr


def test_curves_write_png_and_csv(capsys, tmp_path):
    png, table = tmp_path / "curves.png", tmp_path / "curves.csv"
    code, out, _ = run(
        capsys,
        "equilibrium",
        "curves",
        "--out",
        str(png),
        "--csv",
        str(table),
        "--yaw-min",
        "0.6",
        "--yaw-max",
        "1.6",
        "--yaw-step",
        "0.1",
    )
    assert code == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(table.open()))
    assert len(rows) == 2 * 3 * 11
    cs15 = [r for r in rows if r["branch"] == "counter-steer" and float(r["steer_deg"]) == 15.0]
    assert all(r["converged"] == "True" for r in cs15)
    # positive steer 15 deg has no drift below about 1.45 rad/s (the paper's Fig. 4 remark)
    ps15_low = [
        r
        for r in rows
        if r["branch"] == "positive-steer"
        and float(r["steer_deg"]) == 15.0
        and float(r["yaw_rate_rad_s"]) < 1.3
    ]
    assert ps15_low and all(r["converged"] == "False" for r in ps15_low)


def test_curves_refuse_a_missing_output_folder_and_write_nothing(capsys, tmp_path):
    code, _, err = run(capsys, "equilibrium", "curves", "--out", str(tmp_path / "no" / "c.png"))
    assert code == 2 and "does not exist" in err
    assert list(tmp_path.iterdir()) == []


def test_compare_json_reports_errors_and_timings(capsys, tmp_path):
    plot = tmp_path / "cmp.png"
    code, out, _ = run(
        capsys, "equilibrium", "compare", "--json", "--repeats", "1", "--yaw-count", "4", "--plot", str(plot)
    )
    assert code == 0 and plot.exists()
    summary = json.loads(out)
    assert summary["all_converged"]
    assert set(summary["error_pct_max"]) == {"roll", "front_wheel", "rear_wheel"}
    assert max(summary["error_pct_max"].values()) < 6.0
    assert summary["ndesa_solve_s"] > 0 and summary["adesa_batched_point_s"] > 0
    for key, ratio in (
        ("adesa_solve_s", "ratio_adesa"),
        ("adesa_batched_point_s", "ratio_adesa_batched"),
        ("adesa_batched_c_point_s", "ratio_adesa_batched_c"),
    ):  # every ADESA figure, its ratio
        assert summary[key] > 0 and summary[ratio] == pytest.approx(summary["ndesa_solve_s"] / summary[key])


def test_codegen_writes_the_c_files_and_says_so(capsys, tmp_path):
    out = tmp_path / "firmware" / "adesa"  # missing folders are created
    code, printed, err = run(capsys, "equilibrium", "codegen", "--out", str(out), "--with-ndesa-residual")
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["README.txt", "sttw_adesa.c", "sttw_adesa.h"]
    assert "sttw_ndesa_residual(" in (out / "sttw_adesa.h").read_text()
    for name in ("sttw_adesa.c", "sttw_adesa.h", "README.txt"):
        assert f"wrote {out / name}" in printed
    code, _, _ = run(capsys, "equilibrium", "codegen", "--out", str(tmp_path / "plain"))
    assert code == 0 and "sttw_ndesa_residual" not in (tmp_path / "plain" / "sttw_adesa.h").read_text()


@pytest.mark.parametrize("case", ["existing_file", "bad_params"])
def test_codegen_refuses_bad_input_in_one_line_and_writes_nothing(capsys, tmp_path, case):
    if case == "existing_file":
        target = tmp_path / "taken"
        target.write_text("keep")
        argv, needle = ["--out", str(target)], "is not a folder"
    else:
        target = tmp_path / "out"
        argv, needle = ["--out", str(target), "--params", str(tmp_path / "missing.toml")], "missing.toml"
    code, out, err = run(capsys, "equilibrium", "codegen", *argv)
    assert code == 2 and needle in err and err.count("\n") == 1 and out == ""
    assert (target.read_text() == "keep") if case == "existing_file" else not target.exists()
