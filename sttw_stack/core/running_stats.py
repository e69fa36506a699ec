"""Statistics kept in bounded memory however long a run lasts: quantiles, means, a rolling window.

A run on a robot may last an hour: what its summary reports (solve-time percentiles, RMS
errors, the loop's period statistics) is accumulated here as it goes, never as a list of
every sample (docs/results.md, "Memory").
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any, Generic, TypeVar

import numpy as np

T = TypeVar("T")


class LogHistogram:
    """Quantiles of positive values (durations, periods) to a stated relative resolution, in fixed memory.

    Values are counted in logarithmic bins of width ``resolution`` (relative) between ``low``
    and ``high``; values outside land in the end bins, and zero or negative values in the
    lowest. :meth:`quantile` answers within one bin: the bin's geometric centre, so at most
    ``resolution / 2`` relative error for values inside the range, and exact when the bin's
    values are all one (each bin keeps its smallest and largest); the exact minimum and
    maximum are kept besides. Memory: ``log(high / low) / log1p(resolution)`` counters
    (2 090 bins for the defaults, 1 us to 100 s at 1 %: 50 kB with their extremes).
    """

    def __init__(self, low: float = 1e-6, high: float = 100.0, resolution: float = 0.01) -> None:
        if not (0 < low < high and resolution > 0):
            raise ValueError(
                f"LogHistogram: expected 0 < low < high and resolution > 0, got {low!r}, {high!r}, "
                f"{resolution!r}"
            )
        self.low = low
        self._log_low = math.log(low)
        self._log_step = math.log1p(resolution)
        # bin 0: at or below low; the last bin: at or above high; between them the logarithmic bins
        self._inner = int(math.ceil(math.log(high / low) / self._log_step))
        self._bins = np.zeros(self._inner + 2, dtype=np.int64)
        # each bin's smallest and largest value: a bin of equal values (a lock-step period, always
        # exactly 20 ms) answers exactly
        self._bin_min = np.full(self._inner + 2, math.inf)
        self._bin_max = np.full(self._inner + 2, -math.inf)
        self.count = 0
        self.min = math.inf
        self.max = -math.inf
        self.total = 0.0

    def add(self, value: float) -> None:
        """Count ``value`` (NaN is ignored)."""
        if value != value:  # NaN
            return
        self.count += 1
        self.total += value
        if value < self.min:
            self.min = value
        if value > self.max:
            self.max = value
        index = (
            0
            if value <= self.low
            else min(1 + int((math.log(value) - self._log_low) / self._log_step), self._inner + 1)
        )
        self._bins[index] += 1
        if value < self._bin_min[index]:
            self._bin_min[index] = value
        if value > self._bin_max[index]:
            self._bin_max[index] = value

    def quantile(self, q: float) -> float:
        """The ``q``-th percentile (0-100) of the values counted; NaN before the first."""
        if self.count == 0:
            return math.nan
        if q <= 0:
            return self.min
        if q >= 100:
            return self.max
        rank = q / 100.0 * self.count
        index = int(np.searchsorted(np.cumsum(self._bins), rank, side="left"))
        if index == 0:
            return self.min  # below the range: the smallest value seen is the best answer there is
        if index > self._inner:
            return self.max
        centre = math.exp(self._log_low + (index - 0.5) * self._log_step)
        return min(max(centre, float(self._bin_min[index])), float(self._bin_max[index]))

    @property
    def mean(self) -> float:
        """The mean of the values counted (NaN before the first)."""
        return self.total / self.count if self.count else math.nan


class RmsAccumulator:
    """RMS of a stream of values, and of the stream's errors relative to a reference's RMS (%)."""

    def __init__(self) -> None:
        self.count = 0
        self.sum_sq_error = 0.0
        self.sum_sq_reference = 0.0

    def add(self, value: float, reference: float) -> None:
        """Count ``value - reference`` where both are finite."""
        if math.isfinite(value) and math.isfinite(reference):
            self.count += 1
            self.sum_sq_error += (value - reference) ** 2
            self.sum_sq_reference += reference**2

    @property
    def rms(self) -> float:
        """RMS of the errors (NaN before the first)."""
        return math.sqrt(self.sum_sq_error / self.count) if self.count else math.nan

    @property
    def rms_pct(self) -> float:
        """RMS of the errors relative to the reference's RMS, % (NaN before the first or for a zero
        reference)."""
        if not self.count or not self.sum_sq_reference > 0:
            return math.nan
        return 100.0 * math.sqrt(self.sum_sq_error / self.sum_sq_reference)


class TimeWindow(Generic[T]):
    """The items of the last ``span_s`` seconds (by ``time_ns(item)``, newest included), oldest first.

    Items are appended in time order; an item older than the newest minus ``span_s`` is
    dropped (so the window holds at most ``span_s`` of them, at whatever rate they come).
    ``span_s = None`` keeps everything.
    """

    def __init__(self, span_s: float | None, time_ns: Callable[[T], int] = lambda item: item.t_ns) -> None:
        self._span_ns = None if span_s is None else int(round(span_s * 1e9))
        self._time_ns = time_ns
        self._items: deque[T] = deque()

    def append(self, item: T) -> None:
        items = self._items
        items.append(item)
        if self._span_ns is not None:
            oldest = self._time_ns(item) - self._span_ns
            while self._time_ns(items[0]) < oldest:
                items.popleft()

    def clear(self) -> None:
        self._items.clear()

    def __iter__(self) -> Iterator[T]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __bool__(self) -> bool:
        return bool(self._items)

    def __getitem__(self, index: int) -> T:
        return self._items[index]


class HeadTailLog(Generic[T]):
    """The first ``head`` and the last ``tail`` items of a stream, and how many were left out between.

    For records that are usually few (a run's events) but could come every period (a late
    solve on a loaded computer): the start and the end of the story stay, memory stays bounded.
    """

    def __init__(self, head: int = 500, tail: int = 500) -> None:
        self._head: list[T] = []
        self._head_max = head
        self._tail: deque[T] = deque(maxlen=tail)
        self.dropped = 0

    def append(self, item: T) -> None:
        if len(self._head) < self._head_max:
            self._head.append(item)
            return
        if len(self._tail) == self._tail.maxlen:
            self.dropped += 1
        self._tail.append(item)

    def items(self) -> list[T]:
        """The kept items, oldest first."""
        return [*self._head, *self._tail]

    def __iter__(self) -> Iterator[Any]:
        return iter(self.items())

    def __len__(self) -> int:
        return len(self._head) + len(self._tail)
