"""Compile CasADi-generated C code to shared libraries once, and cache them on disk.

CasADi's in-process ``jit`` recompiles in every process (about 25 s for the drift MPC).
Here the C source is generated, hashed, and compiled with gcc only if the cache holds no
library for that hash; later processes (and later builds in the same process) load the
cached ``.so`` directly.

Cache location: ``$STTW_CACHE_DIR`` if set, else ``~/.cache/sttw``. Cache key: sha256 of
the generated C source, the compiler command and flags, the compiler's version line and
the CasADi version, so any change to the problem, the toolchain or CasADi gives a new
library and never a stale one. Libraries are written to a temporary file in the cache
directory and moved into place with :func:`os.replace` (atomic on POSIX), so two processes
building the same key at once both end up loading a complete library.

When no C compiler is available, the helpers return the uncompiled (CasADi virtual
machine) object and log one warning: slower, but numerically the same.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)

#: Flags always passed (a loadable shared library).
LIBRARY_FLAGS: tuple[str, ...] = ("-fPIC", "-shared")
#: Default optimisation flags: quick to compile. The MPC asks for more (MPCConfig.cflags).
DEFAULT_FLAGS: tuple[str, ...] = ("-O1",)


def cache_dir() -> Path:
    """The library cache directory (``$STTW_CACHE_DIR`` or ``~/.cache/sttw``), created on demand."""
    env = os.environ.get("STTW_CACHE_DIR")
    path = Path(env) if env else Path.home() / ".cache" / "sttw"
    path.mkdir(parents=True, exist_ok=True)
    return path


def keep_casadi_scratch_in_cache() -> Path:
    """Make CasADi's own jit (``"jit": True`` with the shell compiler, e.g. fatrop's) write its
    temporary C, object and library files under the cache instead of the current directory.

    CasADi's default scratch directory is ``./``: a user running the MPC from a project folder
    would find ``jit_tmp*.c`` and ``tmp_casadi_compiler_shell*`` there, left behind for good
    if the process is killed mid-compile. Process-wide setting; returns the directory.
    """
    scratch = cache_dir() / "casadi-scratch"
    scratch.mkdir(parents=True, exist_ok=True)
    ca.GlobalOptions.setTempWorkDir(f"{scratch}{os.sep}")
    return scratch


@dataclass
class BuildStats:
    """Counters of this process's cache activity (what tests assert on, never timings)."""

    compiles: int = 0  # libraries compiled by gcc
    hits: int = 0  # libraries found in the cache
    uncompiled: int = 0  # builds that fell back to the uncompiled object (no compiler)
    libraries: list[Path] = field(default_factory=list)


#: Process-wide counters.
STATS = BuildStats()


def compiler() -> str | None:
    """The C compiler command (``$CC`` or ``gcc``), or None when it is not installed."""
    cc = os.environ.get("CC", "gcc")
    return cc if shutil.which(cc) else None


@lru_cache(maxsize=4)
def _compiler_version(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out.splitlines()[0] if out else "unknown"


@lru_cache(maxsize=1)
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{platform.machine()} {line.split(':', 1)[1].strip()}"
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}"


def library_key(source: str, cc: str, flags: tuple[str, ...]) -> str:
    """The cache key (hex sha256) of ``source`` compiled by ``cc`` with ``flags``."""
    h = hashlib.sha256()
    # The CPU model is part of the key: -march=native code must never load on another CPU
    # (a cache directory shared between machines).
    for part in (source, cc, _compiler_version(cc), " ".join(flags), ca.__version__, _cpu_model()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


class CompileError(RuntimeError):
    """gcc failed on generated code (a bug or a broken toolchain, not a user mistake)."""


def compile_source(name: str, source: str, flags: tuple[str, ...] = DEFAULT_FLAGS) -> Path | None:
    """The path of a shared library built from C ``source``, compiling only on a cache miss.

    ``name`` is a readable prefix of the file name. Returns None when no compiler is
    installed (the caller falls back to uncompiled code). Raises :class:`CompileError`
    when the compiler fails.
    """
    cc = compiler()
    if cc is None:
        return None
    key = library_key(source, cc, flags)
    directory = cache_dir()
    target = directory / f"{name}_{key[:24]}.so"
    if target.exists():
        STATS.hits += 1
        STATS.libraries.append(target)
        return target
    with tempfile.TemporaryDirectory(dir=directory, prefix=f".{name}_") as tmp:
        c_file = Path(tmp) / f"{name}.c"
        c_file.write_text(source)
        so_tmp = Path(tmp) / f"{name}.so"
        cmd = [cc, *flags, *LIBRARY_FLAGS, str(c_file), "-o", str(so_tmp), "-lm"]
        log.info("compiling %s (%d kB of C) into %s", name, len(source) // 1024, target)
        result = subprocess.run(cmd, capture_output=True, text=True)
        if result.returncode != 0:
            raise CompileError(f"{' '.join(cmd)} failed: {result.stderr.strip()[:2000]}")
        # Same directory, so os.replace is an atomic rename: a concurrent reader sees either
        # no library or the whole library.
        os.replace(so_tmp, target)
    STATS.compiles += 1
    STATS.libraries.append(target)
    return target


def _generated_source(generate: Callable[[str], Any], name: str) -> str:
    """Run a CasADi code generator writing ``<name>.c`` in a temporary directory; return the text."""
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # CasADi writes generated files relative to the working directory
        try:
            generate(f"{name}.c")
        finally:
            os.chdir(cwd)
        return (Path(tmp) / f"{name}.c").read_text()


_warned_no_compiler = False


def _warn_uncompiled(what: str) -> None:
    global _warned_no_compiler
    STATS.uncompiled += 1
    if not _warned_no_compiler:
        log.warning(
            "no C compiler (%s) found: %s runs uncompiled (slower)", os.environ.get("CC", "gcc"), what
        )
        _warned_no_compiler = True


def compiled_function(fn: ca.Function, flags: tuple[str, ...] = DEFAULT_FLAGS) -> ca.Function:
    """``fn`` compiled to native code (cached), loaded with :func:`casadi.external`.

    Same name, inputs and outputs as ``fn``; the uncompiled ``fn`` itself when no compiler
    is available.
    """
    source = _generated_source(lambda fname: fn.generate(fname, {"with_header": False}), fn.name())
    path = compile_source(fn.name(), source, flags)
    if path is None:
        _warn_uncompiled(fn.name())
        return fn
    return ca.external(fn.name(), str(path))


def compiled_nlpsol(
    name: str,
    plugin: str,
    nlp: dict[str, Any],
    opts: dict[str, Any],
    flags: tuple[str, ...] = DEFAULT_FLAGS,
) -> tuple[ca.Function, bool]:
    """An nlpsol whose problem functions (objective, constraints and derivatives) are compiled.

    The solver is first built symbolically, its dependencies are generated as C
    (``generate_dependencies``: exactly the functions this plugin evaluates), compiled and
    cached, and the solver is rebuilt from the library. Returns ``(solver, compiled)``;
    ``compiled`` is False (and the symbolic solver is returned) when no compiler exists.
    Works for plugins that evaluate the problem only through its functions (sqpmethod,
    ipopt); plugins that inspect the expression graph (fatrop's structure detection) need
    the symbolic problem and CasADi's own ``jit`` instead.
    """
    symbolic = ca.nlpsol(name, plugin, nlp, opts)
    if compiler() is None:
        _warn_uncompiled(name)
        return symbolic, False
    source = _generated_source(symbolic.generate_dependencies, f"{name}_nlp")
    path = compile_source(f"{name}_nlp", source, flags)
    assert path is not None
    return ca.nlpsol(name, plugin, str(path), opts), True


@dataclass
class BoundFunction:
    """A one-input, one-output CasADi Function bound to two numpy arrays through a
    :class:`casadi.FunctionBuffer`: write :attr:`arg`, call :meth:`eval`, read :attr:`res`
    (no per-call conversions: a few us against ~100 us through the Python interface)."""

    fn: ca.Function
    arg: np.ndarray = field(init=False)
    res: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.arg = np.zeros(self.fn.size1_in(0))
        self.res = np.zeros(self.fn.size1_out(0))
        self._buffer, self.eval = self.fn.buffer()
        self._buffer.set_arg(0, memoryview(self.arg))
        self._buffer.set_res(0, memoryview(self.res))
