"""``sttw sim``: xml writes compilable files, bad input is one line + exit 2, no subcommand -> help."""

from __future__ import annotations

from pathlib import Path

import mujoco

from sttw_stack.cli import main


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
