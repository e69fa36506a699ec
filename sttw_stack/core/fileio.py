"""Writing output files whole or not at all."""

from __future__ import annotations

import contextlib
import os
import tempfile
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from sttw_stack.core.errors import UserError


def check_output_path(path: str | Path) -> Path:
    """``path`` as a Path whose folder exists; raises :class:`UserError` otherwise (before any work)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise UserError(f"{path}: output folder {folder} does not exist")
    if path.is_dir():
        raise UserError(f"{path}: is a folder, expected a file name")
    return path


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", **open_kwargs) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` in one step.

    On any exception the temporary file is removed and ``path`` is left as it was, so a
    reader never sees half a file.
    """
    path = check_output_path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    # mkstemp makes the file private (0600); give it the mode a plain open() would (umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with os.fdopen(fd, mode, **open_kwargs) as handle:
            yield handle
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def read_toml(path: str | Path, what: str, error: type[UserError] = UserError) -> dict:
    """The parsed TOML document at ``path``; ``error`` naming the file (as a ``what``) if it cannot be
    read."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror})") from None
    return parse_toml(text, str(path), error)


def parse_toml(text: str, source: str, error: type[UserError] = UserError) -> dict:
    """``text`` parsed as TOML; ``error`` naming ``source`` if it is not valid TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{source}: not valid TOML ({exc})") from None
