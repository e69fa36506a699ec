"""Bounded-memory statistics (sttw_stack.core.running_stats) and the loop's garbage-collector discipline."""

from __future__ import annotations

import gc
import math

import numpy as np
import pytest

from sttw_stack.core.running_stats import HeadTailLog, LogHistogram, RmsAccumulator, TimeWindow


def test_log_histogram_quantiles_are_within_its_resolution_of_the_exact_ones():
    rng = np.random.default_rng(0)
    values = rng.lognormal(mean=math.log(2e-3), sigma=0.6, size=20_000)  # solve times around 2 ms
    h = LogHistogram(resolution=0.01)
    for v in values:
        h.add(float(v))
    for q in (1, 50, 90, 99, 99.9):
        exact = float(np.percentile(values, q))
        assert h.quantile(q) == pytest.approx(exact, rel=0.011), q
    assert h.quantile(0) == values.min() and h.quantile(100) == values.max()
    assert h.max == values.max() and h.count == values.size
    assert h.mean == pytest.approx(values.mean())


def test_log_histogram_edges_nan_and_empty():
    h = LogHistogram(low=1e-6, high=1.0)
    assert math.isnan(h.quantile(50)) and math.isnan(h.mean)
    for v in (0.0, -1.0, 5.0, math.nan):  # below the range, negative, above it; NaN is ignored
        h.add(v)
    assert h.count == 3 and h.min == -1.0 and h.max == 5.0
    assert h.quantile(99) == 5.0  # clipped to the exact maximum, not the last bin's centre
    with pytest.raises(ValueError, match="low < high"):
        LogHistogram(low=1.0, high=1.0)


def test_rms_accumulator_skips_non_finite_pairs():
    acc = RmsAccumulator()
    for value, ref in ((1.1, 1.0), (0.9, 1.0), (math.nan, 1.0), (1.0, math.inf)):
        acc.add(value, ref)
    assert acc.count == 2
    assert acc.rms == pytest.approx(0.1) and acc.rms_pct == pytest.approx(10.0)


class _Msg:
    def __init__(self, t_ns: int) -> None:
        self.t_ns = t_ns


def test_time_window_keeps_the_last_span_whatever_the_rate():
    window = TimeWindow(1.0)
    for k in range(1000):  # 10 s at 100 Hz
        window.append(_Msg(k * 10_000_000))
    times = [m.t_ns for m in window]
    assert times[-1] - times[0] == 1_000_000_000 and len(window) == 101  # the newest and 1 s before it
    everything = TimeWindow(None)
    for k in range(1000):
        everything.append(_Msg(k))
    assert len(everything) == 1000


def test_head_tail_log_keeps_the_start_and_the_end():
    log = HeadTailLog(head=3, tail=2)
    for k in range(10):
        log.append(k)
    assert log.items() == [0, 1, 2, 8, 9] and log.dropped == 5 and len(log) == 5


def test_collector_outside_the_loop_turns_automatic_collection_off_and_back_on():
    from sttw_stack.loop.control_loop import collect_young_garbage, collector_outside_the_loop

    seen: list[tuple[int, int]] = []  # (generation, objects collected) of every collection

    def watch(phase: str, info: dict) -> None:
        if phase == "stop":
            seen.append((info["generation"], info["collected"]))

    assert gc.isenabled()
    with collector_outside_the_loop():
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        gc.callbacks.append(watch)
        try:
            for _ in range(2000):  # cyclic garbage: only a collection frees it
                cycle: list = []
                cycle.append(cycle)
            del cycle
            assert not seen  # no automatic collection, however much was allocated
            collect_young_garbage()
        finally:
            gc.callbacks.remove(watch)
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert (
        len(seen) == 1 and seen[0][0] <= 1 and seen[0][1] >= 2000
    )  # young generations only, on the loop's call


def test_the_loops_collection_keeps_the_young_generation_to_a_period_under_a_bounded_record():
    # A run's record (the last 30 s of the loop's topics) frees an old message for every new one, so
    # gc.get_count()'s allocations-minus-deallocations stays under CPython's threshold while the young
    # generation's list grows: the loop collects every period, not on that count.
    from collections import deque
    from dataclasses import dataclass

    from sttw_stack.loop.control_loop import collect_young_garbage, collector_outside_the_loop

    @dataclass
    class Message:
        t_ns: int
        value: float

    record: deque = deque()
    young = []
    with collector_outside_the_loop():
        for period in range(3000):  # 60 s at 50 Hz, 40 messages a period, 30 s kept
            for k in range(40):
                record.append(("/topic", Message(period, float(k))))
            while len(record) > 1500 * 40:
                record.popleft()
            collect_young_garbage()
            young.append(len(gc.get_objects(0)))
    assert max(young[1500:]) < 200, max(young)  # one period's objects at most, never the record's


def test_log_histogram_answers_exactly_when_a_bin_holds_one_value():
    h = LogHistogram()
    for _ in range(300):
        h.add(0.020)  # a lock-step period: always exactly 20 ms
    for late in (0.031, 0.045):
        h.add(late)
    assert h.quantile(50) == 0.020 and h.quantile(99.5) == 0.031
