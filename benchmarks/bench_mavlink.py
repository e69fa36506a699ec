"""MAVLink IMU cost per control period (20 ms): 10 HIGHRES_IMU (500 Hz) + 2 ATTITUDE (100 Hz).

Run: ``pytest benchmarks/bench_mavlink.py --benchmark-enable``. Budget: decode + encode of
a period (with the CAN side, <= 0.3 ms in all); this file measures the MAVLink share:

- decode: MavlinkDecoder.feed of one period's bytes, as one chunk (serial-like) and as 12
  datagrams (UDP: one frame each), unsigned and signed;
- encode: the emulated flight controller's period (10 samples with noise, 12 frames packed).

Medians are printed per period and stored in ``extra_info``.
"""

from __future__ import annotations

import pytest

from drivers.mavlink.imu import MavlinkDecoder
from sim_bridge.bike.flight_controller import EmulatedFlightController
from sttw_stack.core.msgs import AttitudeSample, ImuSample

PERIOD_NS = 20_000_000
STEP_NS = 2_000_000
KEY = bytes(range(32))
IMU = ImuSample(0, 0, 0, 0.1, -0.2, 1.0, 0.3, 2.0, -9.7)
ATT = AttitudeSample(0, 0, 0, 0.3, 0.0, 1.2, 0.1, 0.0, 1.0)


def period_frames(signing_key: bytes | None) -> list[bytes]:
    """The frames of one 20 ms period (heartbeat excluded), one bytes object per frame."""
    fc = EmulatedFlightController(
        seed=1, signing_key=signing_key, signing_timestamp=1000, boot_time_ns=-10 * PERIOD_NS
    )
    fc.sample(0, IMU, ATT)
    fc.outgoing()  # the first heartbeat and the latency's first step
    frames = []
    for t in range(STEP_NS, PERIOD_NS + STEP_NS, STEP_NS):
        fc.sample(t, IMU, ATT)
        data = fc.outgoing()
        while data:  # split into frames: MAVLink 2 length byte + 12 (+13 signed)
            n = data[1] + 12 + (13 if data[2] & 1 else 0)
            frames.append(data[:n])
            data = data[n:]
    return frames


def _report(benchmark, what: str) -> None:
    stats = getattr(benchmark, "stats", None)
    if stats is not None:  # None under --benchmark-disable
        median_ms = stats.stats.median * 1e3
        benchmark.extra_info["median_ms_per_period"] = median_ms
        print(f"\n{what}: median {median_ms:.3f} ms per 20 ms period")


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
@pytest.mark.parametrize("framing", ["chunk", "datagrams"])
def test_decode_period(benchmark, signed: bool, framing: str) -> None:
    frames = period_frames(KEY if signed else None)
    assert len(frames) == 12
    chunk = b"".join(frames)
    clock = {"t": 0}

    dec = MavlinkDecoder()
    if signed:
        dec.setup_signing(KEY, initial_timestamp=1000)

    def decode():
        # The same bytes every round: forget the streams' last signing timestamps, or the
        # receiver would (rightly) reject the rounds after the first as replays.
        dec.mav.signing.stream_timestamps.clear()
        clock["t"] += PERIOD_NS
        if framing == "chunk":
            out = dec.feed(chunk, clock["t"])
        else:
            out = [m for f in frames for m in dec.feed(f, clock["t"], datagram=True)]
        return out, dec

    out, dec = benchmark(decode)
    assert len(out) == 12 and dec.bad_frames == 0
    _report(benchmark, f"decode {framing} {'signed' if signed else 'unsigned'}")


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_encode_period(benchmark, signed: bool) -> None:
    fc = EmulatedFlightController(seed=1, signing_key=KEY if signed else None, signing_timestamp=1000)
    clock = {"t": 0}

    def encode() -> int:
        n = 0
        for _ in range(PERIOD_NS // STEP_NS):
            fc.sample(clock["t"], IMU, ATT)
            n += len(fc.outgoing())
            clock["t"] += STEP_NS
        return n

    assert benchmark(encode) > 0
    _report(benchmark, f"encode {'signed' if signed else 'unsigned'}")
