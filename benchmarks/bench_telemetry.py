"""Telemetry cost per 20 ms control period, with every topic of a ``--io frames`` run.

Run: PYTHONPATH=. python -m pytest benchmarks/bench_telemetry.py --benchmark-enable -s

The messages are those of a real run (steady-drift, virtual bike behind its frames, sensor
estimator, 1 s: ~46 messages a period, raw CAN frames and MAVLink bytes included), split
into periods at each ``/command/applied`` and replayed period by period with their times
shifted so message time keeps running (the MCAP sink's 0.25 s flushes happen as in a run).
Measured:

- MCAP: one period written to an :class:`McapSink` (JSON and protobuf encodings, zstd chunks,
  the flushes amortised), the write rate in messages per second and the file size; the
  encoding alone per message;
- Rerun, the loop's share: one period's ``write`` calls (they only queue);
- Rerun, the worker's share: sending 1 s of buffered messages (``send_columns`` per
  series), divided by the 50 periods it holds; without and with the 3D scene (the bike's
  poses and path, as a run's sink draws them).

Goal: the loop's share of all sinks within 10 % of the period (2 ms).
"""

from __future__ import annotations

import dataclasses
import itertools

import pytest

from sttw_stack.telemetry.mcap_sink import McapSink
from sttw_stack.telemetry.rerun_sink import RerunSink

PERIOD_S = 0.02
GOAL_S = 0.1 * PERIOD_S
#: Copies of the recorded second, one after another in message time.
CYCLES = 10
_MEDIANS: dict[str, float] = {}


@pytest.fixture(scope="module")
def periods() -> list[list[tuple[str, object]]]:
    """The run's messages in control periods, CYCLES seconds of them, times shifted per copy."""
    from sim_bridge.experiments.scenarios import run_scenario

    records = run_scenario("steady-drift", io="frames", estimator="sensors", duration_s=1).sink.records
    one: list[list[tuple[str, object]]] = [[]]
    for topic, msg in records:
        one[-1].append((topic, msg))
        if topic == "/command/applied":
            one.append([])
    one = [p for p in one if p]
    span_ns = max(m.t_ns for _, m in records) + int(PERIOD_S * 1e9)
    return [
        [(t, dataclasses.replace(m, t_ns=m.t_ns + k * span_ns)) for t, m in p]
        for k in range(CYCLES)
        for p in one
    ]


def _report(benchmark, name: str, per_period: float | None = None) -> float | None:
    stats = getattr(benchmark, "stats", None)
    if stats is None:  # --benchmark-disable
        return None
    median = stats.stats.median if per_period is None else per_period
    _MEDIANS[name] = median
    print(f"\n{name}: median {median * 1e6:.0f} us per 20 ms period ({median / PERIOD_S * 100:.2f} % of it)")
    return median


@pytest.mark.parametrize("variant", ["json", "protobuf", "protobuf+foxglove"])
def test_mcap_sink_one_period(benchmark, periods, tmp_path, variant) -> None:
    """``protobuf+foxglove`` is a run's default: protobuf plus the /tf and /log views."""
    encoding = variant.split("+")[0]
    if encoding == "protobuf":
        pytest.importorskip("google.protobuf")
    if "foxglove" in variant:
        pytest.importorskip("foxglove_schemas_protobuf")
    feed = iter(periods)  # one pass: message time only moves forward
    path = tmp_path / f"bench.{variant}.mcap"
    with McapSink(path, encoding=encoding, foxglove="foxglove" in variant) as sink:

        def write() -> None:
            for topic, msg in next(feed):
                sink.write(topic, msg)

        benchmark.pedantic(write, rounds=len(periods), iterations=1)
    name = "MCAP sink, one period" + ("" if variant == "json" else f" ({variant})")
    median = _report(benchmark, name)
    if median is not None:
        per_period = sum(len(p) for p in periods) / len(periods)
        print(
            f"MCAP {variant} write rate: {per_period / median:,.0f} messages/s ({per_period:.1f} messages a "
            f"period, {median / per_period * 1e6:.1f} us a message); {CYCLES} s file: "
            f"{path.stat().st_size / 1e3:.0f} kB"
        )


@pytest.mark.parametrize("encoding", ["json", "protobuf"])
def test_mcap_encode_one_message(benchmark, periods, encoding) -> None:
    """The encoding alone (no writer): every message of one second, per message."""
    if encoding == "protobuf":
        pytest.importorskip("google.protobuf")
    from sttw_stack.telemetry import mcap_sink

    second = [m for p in periods[: len(periods) // CYCLES] for _, m in p]
    if encoding == "protobuf":
        from sttw_stack.telemetry import protobuf_codec

        encoders = {type(m): protobuf_codec.encoder(type(m)) for m in second}
    else:
        encoders = {type(m): mcap_sink._json_encode for m in second}

    def encode() -> None:
        for m in second:
            encoders[type(m)](m)

    benchmark(encode)
    stats = getattr(benchmark, "stats", None)
    if stats is not None:
        print(
            f"\n{encoding} encode: {stats.stats.median / len(second) * 1e6:.2f} us a message "
            f"({len(second)} messages, mean payload "
            f"{sum(len(encoders[type(m)](m)) for m in second) / len(second):.0f} B uncompressed)"
        )


def test_rerun_sink_loop_share(benchmark, periods, tmp_path) -> None:
    sink = RerunSink(tmp_path / "bench.rrd")
    feed = itertools.cycle(periods)
    try:

        def write() -> None:
            for topic, msg in next(feed):
                sink.write(topic, msg)

        benchmark(write)
    finally:
        sink.close()
    _report(benchmark, "Rerun sink, loop thread (queue), one period")


@pytest.mark.parametrize("scene", [False, True], ids=["series", "series+3d"])
def test_rerun_sink_worker_share(benchmark, periods, tmp_path, scene: bool) -> None:
    from sttw_stack.core.params import DEFAULT_PARAMS

    # This test does the sending; "series+3d" adds the 3D bike and its path (the run's sink has them).
    sink = RerunSink(
        tmp_path / "bench-worker.rrd", send_interval_s=3600.0, vehicle=DEFAULT_PARAMS if scene else None
    )
    second = len(periods) // CYCLES
    feed = itertools.cycle(range(CYCLES))

    def fill() -> None:
        k = next(feed)
        for period in periods[k * second : (k + 1) * second]:
            for topic, msg in period:
                sink.write(topic, msg)

    try:
        benchmark.pedantic(sink.send_pending, setup=fill, rounds=CYCLES, iterations=1)
    finally:
        sink.close()
    stats = getattr(benchmark, "stats", None)
    median = _report(
        benchmark,
        f"Rerun sink, worker thread (send_columns{', 3D scene' if scene else ''}), per period",
        None if stats is None else stats.stats.median / second,
    )
    loop = _MEDIANS.get("MCAP sink, one period", 0.0) + _MEDIANS.get(
        "Rerun sink, loop thread (queue), one period", 0.0
    )
    if median is not None and loop:
        print(
            f"loop thread, both sinks: {loop * 1e6:.0f} us per period ({loop / PERIOD_S * 100:.2f} %; goal "
            f"<= {GOAL_S / PERIOD_S * 100:.0f} %)"
        )
