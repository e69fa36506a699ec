"""atomic_write: whole files or nothing, with ordinary permissions."""

import os
import stat

import pytest

from sttw_stack.core.errors import UserError
from sttw_stack.core.fileio import atomic_write


def test_failed_write_leaves_nothing_and_keeps_the_old_file(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as handle:
            handle.write("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]


def test_written_file_has_the_umask_mode(tmp_path):
    with atomic_write(tmp_path / "a.txt") as handle:
        handle.write("x")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o666 & ~umask


def test_missing_folder_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        with atomic_write(tmp_path / "nope" / "a.txt"):
            pass
