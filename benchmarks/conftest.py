"""Benchmark helpers: medians per point, and their ratios printed at the end of the run."""

from __future__ import annotations

import pytest

#: name -> median seconds per point, filled by the benchmarks of this run.
_MEDIANS: dict[str, float] = {}


@pytest.fixture
def record_median():
    """record(name, benchmark, points): keep a finished benchmark's median per point."""

    def record(name: str, benchmark, points: int) -> None:
        stats = getattr(benchmark, "stats", None)
        if stats is not None:  # None under --benchmark-disable
            _MEDIANS[name] = stats.stats.median / points

    return record


def pytest_terminal_summary(terminalreporter) -> None:
    if "ndesa_scalar" not in _MEDIANS:
        return
    ndesa_s = _MEDIANS["ndesa_scalar"]
    terminalreporter.section("median time per solve or per point, and NDESA's scalar solve over it")
    for name, seconds in _MEDIANS.items():
        terminalreporter.write_line(f"{name:28s} {seconds * 1e9:12.1f} ns   ratio {ndesa_s / seconds:10.0f}")
