"""``sttw sim``: xml writes compilable files, render writes a PNG, fidelity runs; bad input is one line + exit
2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import mujoco
import numpy as np
import pytest

from sttw_stack.app.cli import main


def test_sim_without_subcommand_prints_help(capsys) -> None:
    assert main(["sim"]) == 2
    assert "xml" in capsys.readouterr().err


def test_xml_writes_a_scene_that_compiles(tmp_path: Path) -> None:
    assert main(["sim", "xml", "--out", str(tmp_path), "--floor", "patch"]) == 0
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "patch_after") >= 0
    assert not list(tmp_path.glob("*.tmp"))


def test_xml_bad_mu_is_one_line(tmp_path: Path, capsys) -> None:
    assert main(["sim", "xml", "--out", str(tmp_path), "--mu", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("sttw: error:") and "\n" not in err
    assert not (tmp_path / "scene.xml").exists()


def _run_sttw(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    # A fresh interpreter: MuJoCo picks its GL back-end from MUJOCO_GL when first imported.
    code = "import sys; from sttw_stack.app.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run(
        [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=120
    )


def test_render_writes_a_png_of_the_requested_size(tmp_path: Path) -> None:
    out = tmp_path / "bike.png"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    result = _run_sttw(
        ["sim", "render", "--out", str(out), "--width", "320", "--height", "240", "--floor", "tiles"], env
    )
    if result.returncode == 2 and "offscreen rendering unavailable" in result.stderr:
        pytest.skip(f"no EGL offscreen context here: {result.stderr.strip()}")
    assert result.returncode == 0, result.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = matplotlib.image.imread(out)
    assert pixels.shape[:2] == (240, 320)
    # Robot, tiles and sky: far from a uniform picture.
    assert pixels[..., :3].std() > 0.05
    assert len(np.unique(pixels[..., :3].reshape(-1, 3), axis=0)) > 100
    assert not list(tmp_path.glob("*.png.tmp")) and len(list(tmp_path.iterdir())) == 1


def test_render_bad_size_is_one_line(tmp_path: Path, capsys) -> None:
    assert main(["sim", "render", "--out", str(tmp_path / "x.png"), "--width", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--width" in err and "\n" not in err


def test_fidelity_json_runs_for_one_model(capsys) -> None:
    assert (
        main(
            ["sim", "fidelity", "--json", "--samples", "2", "--rear-friction", "coulomb", "--window-ms", "10"]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert list(report) == ["coulomb"]
    rows = report["coulomb"]["equilibria"]
    assert len(rows) == 30 and all(r["converged"] for r in rows)
    # Normal forces carry the weight at the placed state (no sliding-contact excess).
    assert all(abs(r["probe"]["normal_instant"] - 1.0) < 0.02 for r in rows)
