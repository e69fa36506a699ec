"""Real-time scheduling priority for a process that must keep its periods on the wall clock.

On a robot's computer the control loop shares the cores with everything else the operating
system runs. Under the default (fair) scheduler another busy process takes the core in slices
of milliseconds, and a 20 ms period that loses them is late; the drift MPC, which plans for
20 ms steps, turns late periods into a growing alternation of its commands (measured against
the virtual bike on this project's shared 2-core machine: 4 of 4 runs fell with the EKF at load
2-3; with SCHED_FIFO 10 for both processes, 2 of 2 held at load 3.6, period jitter p99 0.2 ms).
Flight stacks do the same: PX4 on Linux runs its work queues with SCHED_FIFO priorities.

SCHED_FIFO needs the right to raise a priority (root, or CAP_SYS_NICE:
``sudo setcap cap_sys_nice+ep $(readlink -f .venv/bin/python)``); without it the process runs
on as it is and says so. A SCHED_FIFO process that never sleeps would starve the rest; the
loop sleeps every period, and Linux keeps 5 % of each second for the others in any case
(``/proc/sys/kernel/sched_rt_runtime_us``).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

#: The highest SCHED_FIFO priority a user may ask for (Linux's range is 1-99).
MAX_PRIORITY = 99


def check_priority(priority: int, name: str = "realtime_priority") -> int:
    """``priority`` if it is 0 (off) or a SCHED_FIFO priority 1-99; ValueError naming ``name`` otherwise."""
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(
            f"{name}: expected 0 (the normal scheduler) or a real-time priority 1-{MAX_PRIORITY}, "
            f"got {priority!r}"
        )
    return priority


def set_realtime_priority(priority: int) -> str:
    """Run this process under SCHED_FIFO at ``priority`` (0: leave it as it is).

    Returns what the process runs under now, one line for a summary or a log: "normal",
    "SCHED_FIFO 10", or "normal (SCHED_FIFO 10 refused: ...)" when the system did not allow it.
    """
    check_priority(priority)
    if priority == 0:
        return "normal"
    if not hasattr(os, "sched_setscheduler"):  # not Linux: the standard library has no such call
        return f"normal (SCHED_FIFO {priority}: not available on this system)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return f"normal (SCHED_FIFO {priority} refused: {exc.strerror}; needs root or CAP_SYS_NICE)"
    return f"SCHED_FIFO {priority}"


def set_normal_priority() -> None:
    """Back to the normal scheduler (after the loop: plotting and writing need no priority)."""
    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@contextlib.contextmanager
def realtime_priority(priority: int) -> Iterator[str]:
    """:func:`set_realtime_priority` inside, the normal scheduler after; yields what it runs under."""
    state = set_realtime_priority(priority)
    try:
        yield state
    finally:
        if state.startswith("SCHED_FIFO"):
            set_normal_priority()
