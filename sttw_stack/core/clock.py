"""Clocks: the loop's only source of time, injected so sim and replay are deterministic.

Nothing in the control loop reads the wall clock for its own timing. A :class:`Clock`
gives integer nanoseconds; hardware uses :class:`WallClock`, lock-step simulation and
replay use the I/O source's own time (a :class:`ManualClock` advanced by the source).
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """A source of integer-nanosecond time."""

    def now_ns(self) -> int:
        """Current time, integer nanoseconds since the clock's epoch."""
        ...

    def sleep_until(self, t_ns: int) -> None:
        """Return once ``now_ns() >= t_ns`` (a no-op for clocks that do not run on their own)."""
        ...


#: The last part of a wall-clock wait that is spun rather than slept (s). Every wait spends it in
#: CPU when the sleep wakes on time (SCHED_FIFO, how a robot runs: 40 us late typically, 240 us at
#: p99, benchmarks/period_wait.py), so it is short: 0.4 ms cost 0.43 ms of CPU a period (a ninth of
#: the stack's), 0.1 ms leaves a period starting at most ~0.15 ms late at p99 (under 1 % of 20 ms).
_SPIN_S = 0.0001


class WallClock:
    """Monotonic wall time (hardware); the epoch is the clock's creation."""

    def __init__(self) -> None:
        self._origin = time.monotonic_ns()

    def now_ns(self) -> int:
        return time.monotonic_ns() - self._origin

    def from_system_time_s(self, timestamp_s: float, offset_ns: int | None = None) -> int:
        """A system (CLOCK_REALTIME) timestamp in seconds, e.g. the kernel's receive time of a CAN
        frame (python-can's ``msg.timestamp``), on this clock (ns).

        ``offset_ns``: :meth:`system_offset_ns` taken once for a batch of stamps (it costs two
        clock reads); by default it is taken now. The mapping is exact up to the system clock's
        own slewing (NTP) between the stamp and the call: microseconds.
        """
        offset = self.system_offset_ns() if offset_ns is None else offset_ns
        return int(round(timestamp_s * 1e9)) - offset

    def system_offset_ns(self) -> int:
        """System time minus this clock's time, now (ns): :meth:`from_system_time_s`'s offset."""
        return time.time_ns() - time.monotonic_ns() + self._origin

    def sleep_until(self, t_ns: int) -> None:
        # time.sleep overshoots by ~0.1-0.3 ms on a loaded machine, which would make every
        # period long: sleep to just short of the target, then wait out the rest.
        delay = (t_ns - self.now_ns()) / 1e9
        if delay > _SPIN_S:
            time.sleep(delay - _SPIN_S)
        while self.now_ns() < t_ns:
            pass


class ManualClock:
    """Time that moves only when told to (lock-step simulation, replay, tests)."""

    def __init__(self, t_ns: int = 0) -> None:
        self._t_ns = int(t_ns)

    def now_ns(self) -> int:
        return self._t_ns

    def set(self, t_ns: int) -> None:
        """Move to ``t_ns``; time never runs backwards."""
        if t_ns < self._t_ns:
            raise ValueError(f"t_ns: clock cannot run backwards ({t_ns} < {self._t_ns})")
        self._t_ns = int(t_ns)

    def sleep_until(self, t_ns: int) -> None:  # lock-step: the source advances time, not the loop
        return None
