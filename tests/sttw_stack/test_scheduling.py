"""[run] realtime_priority: the control loop under SCHED_FIFO, and a clear word when the system refuses it."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from sttw_stack.app.config import ConfigError, load_config
from sttw_stack.loop.scheduling import check_priority, realtime_priority, set_realtime_priority

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="SCHED_FIFO is Linux's")


def test_priority_zero_leaves_the_scheduler_alone():
    before = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    assert set_realtime_priority(0) == "normal"
    if before is not None:
        assert os.sched_getscheduler(0) == before


@pytest.mark.parametrize("bad", [-1, 100, 1.5, True, "10"])
def test_a_bad_priority_is_refused_naming_the_key(bad):
    with pytest.raises(
        ValueError,
        match=r"realtime_priority: expected 0 \(the normal scheduler\) or a real-time priority 1-99",
    ):
        check_priority(bad)
    with pytest.raises(ConfigError, match="realtime_priority"):
        load_config("steady-drift").with_overrides(run__realtime_priority=bad)


@linux_only
@pytest.mark.skipif(os.geteuid() != 0, reason="raising a priority needs root here")
def test_inside_the_context_the_process_runs_sched_fifo_and_normal_after():
    with realtime_priority(10) as state:
        assert state == "SCHED_FIFO 10"
        assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 10
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@linux_only
@pytest.mark.skipif(os.geteuid() != 0, reason="dropping to an unprivileged user needs root")
def test_an_unprivileged_process_is_told_and_goes_on():
    """A real refusal: a child that gave up root asks for SCHED_FIFO and hears why not."""
    code = (
        "import os; from sttw_stack.loop.scheduling import set_realtime_priority; "
        "os.setgid(65534); os.setuid(65534); print(set_realtime_priority(10))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)),
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().startswith("normal (SCHED_FIFO 10 refused: ") and "CAP_SYS_NICE" in out.stdout


def test_the_wall_clock_configurations_ask_for_it_and_the_simulations_do_not():
    assert load_config("virtual-bike").run.realtime_priority == 10
    assert load_config("robot").run.realtime_priority == 10
    assert load_config("steady-drift").run.realtime_priority == 0
