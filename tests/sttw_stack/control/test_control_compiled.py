"""sttw_stack.model.compiled: compiled == uncompiled, the disk cache, the no-compiler fallback."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from sttw_stack.model import compiled
from sttw_stack.model.drift import drift_functions, param_vector


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("STTW_CACHE_DIR", str(tmp_path))
    return tmp_path


def _inputs():
    x = np.array([-0.26, 0.31, 0.1, 1.5, -17.8])
    u = np.array([0.2, -23.6])
    return x, u, param_vector()


@pytest.mark.skipif(compiled.compiler() is None, reason="no C compiler")
def test_compiled_function_equals_uncompiled_and_is_cached(cache):
    fn = drift_functions().xdot
    before = dataclass_copy(compiled.STATS)
    fast = compiled.compiled_function(fn)
    assert compiled.STATS.compiles == before.compiles + 1
    np.testing.assert_allclose(
        np.asarray(fast(*_inputs())), np.asarray(fn(*_inputs())), rtol=1e-12, atol=1e-12
    )
    again = compiled.compiled_function(fn)
    assert compiled.STATS.compiles == before.compiles + 1  # no second gcc run
    assert compiled.STATS.hits == before.hits + 1
    np.testing.assert_allclose(
        np.asarray(again(*_inputs())), np.asarray(fn(*_inputs())), rtol=1e-12, atol=1e-12
    )
    libraries = list(cache.glob("*.so"))
    assert len(libraries) == 1 and not list(cache.glob(".*"))  # no temporary left behind


@pytest.mark.skipif(compiled.compiler() is None, reason="no C compiler")
def test_a_different_problem_or_flags_get_a_different_library(cache):
    fn = drift_functions().xdot
    compiled.compiled_function(fn)
    compiled.compiled_function(fn, flags=("-O0",))
    assert len(list(cache.glob("*.so"))) == 2


def test_without_a_compiler_the_uncompiled_function_is_returned(cache, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-sttw")
    fn = drift_functions().xdot
    uncompiled = compiled.STATS.uncompiled
    assert compiled.compiled_function(fn) is fn
    assert compiled.STATS.uncompiled == uncompiled + 1
    x = ca.SX.sym("x")
    solver, was_compiled = compiled.compiled_nlpsol(
        "t",
        "sqpmethod",
        {"x": x, "f": (x - 1) ** 2},
        {
            "print_time": False,
            "qpsol": "qrqp",
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False},
        },
    )
    assert not was_compiled
    assert float(solver(x0=0)["x"]) == pytest.approx(1.0)


def test_compiler_failure_is_reported(cache, monkeypatch):
    monkeypatch.setenv("CC", "false")  # exists, always fails
    with pytest.raises(compiled.CompileError):
        compiled.compile_source("broken", "int f(void) { return 0; }\n")


def dataclass_copy(stats):
    return compiled.BuildStats(stats.compiles, stats.hits, stats.uncompiled, list(stats.libraries))


def test_casadi_jit_scratch_files_stay_out_of_the_working_directory(tmp_path, monkeypatch):
    """CasADi's shell-compiler jit writes jit_tmp*.c etc.; they must not land in the user's folder."""
    import casadi as ca

    from sttw_stack.model.compiled import keep_casadi_scratch_in_cache

    monkeypatch.chdir(tmp_path / ".")
    monkeypatch.setenv("STTW_CACHE_DIR", str(tmp_path / "cache"))
    before = ca.GlobalOptions.getTempWorkDir()
    try:
        scratch = keep_casadi_scratch_in_cache()
        x = ca.SX.sym("x")
        # jit_cleanup off keeps the scratch files (as a killed compile would), so we see where they went
        f = ca.Function(
            "scratch_probe",
            [x],
            [ca.sin(x) * x],
            {"jit": True, "compiler": "shell", "jit_cleanup": False, "jit_options": {"flags": ["-O0"]}},
        )
        assert float(f(0.5)) == pytest.approx(np.sin(0.5) * 0.5)
        assert [p.name for p in tmp_path.iterdir()] == ["cache"]
        assert any(p.name.startswith("jit_tmp") for p in scratch.iterdir())
    finally:
        ca.GlobalOptions.setTempWorkDir(before)
