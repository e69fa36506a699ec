"""What the loop's wait for the next period costs in CPU: ``WallClock.sleep_until`` over 20 ms periods.

The wait sleeps to just short of the period's end and spins the rest (``_SPIN_S``), so that a
late wake-up does not lengthen the period. Under SCHED_FIFO (``[run] realtime_priority``, how the
wall-clock runs go) the sleep wakes on time and the whole spin is spent; under the normal
scheduler on a loaded machine the sleep overshoots and little is spun. Prints, per scheduler, the
thread's CPU time per period and the wake-up's lateness (p50 / max). SCHED_FIFO needs the
privilege (root or CAP_SYS_NICE); without it that line says so. Run:

    python benchmarks/period_wait.py [--periods 100]
"""

from __future__ import annotations

import argparse
import os
import time

from sttw_stack.core.clock import WallClock

PERIOD_NS = 20_000_000
WORK_S = 0.003  # a period's work before the wait


def measure(periods: int) -> tuple[float, float, float]:
    """(CPU us per period, lateness p50 us, lateness max us) of ``periods`` waits."""
    clock = WallClock()
    t_ns = clock.now_ns()
    cpu = time.thread_time_ns()
    late = []
    for _ in range(periods):
        t_ns += PERIOD_NS
        time.sleep(WORK_S)  # stands for the period's work (sleeping: no CPU of its own)
        clock.sleep_until(t_ns)
        late.append(clock.now_ns() - t_ns)
    late.sort()
    return (time.thread_time_ns() - cpu) / periods / 1e3, late[len(late) // 2] / 1e3, late[-1] / 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--periods", type=int, default=100)
    args = parser.parse_args()
    cpu, p50, worst = measure(args.periods)
    print(f"normal scheduler: {cpu:.0f} us CPU per period, late p50 {p50:.0f} us, max {worst:.0f} us")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (PermissionError, OSError, AttributeError) as exc:
        print(f"SCHED_FIFO: not available here ({exc})")
        return 0
    cpu, p50, worst = measure(args.periods)
    print(f"SCHED_FIFO 10:    {cpu:.0f} us CPU per period, late p50 {p50:.0f} us, max {worst:.0f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
