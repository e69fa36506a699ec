"""Bad bytes never crash the MAVLink decoder: hypothesis feeds well over 100 000 random,
truncated and corrupted chunks mixed with valid frames (packed by pymavlink's own encoder).

Each bad chunk is counted (bad frame, or ignored for an id the dialect does not know), and
the messages decoded from the valid frames are exactly those of the valid frames: nothing
else changes. Runs derandomized, so every run feeds the same bytes (no flaky seeds)."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink.imu import GYRO_ACCEL_UPDATED, MavlinkDecoder
from sttw_stack.core.msgs import AttitudeSample, ImuSample, SourceHealth

T_NS = 777
BLOB = 96


def build_chunk(b: bytes) -> tuple[str, bytes, object | None]:
    """One datagram from 96 hypothesis bytes: ("valid", frame, expected message or None when
    its values are not finite) or a bad one ("random" | "truncated" | "flipped").

    Everything is derived from one binary draw: hypothesis' cost per draw, not the decoder,
    would otherwise bound how many chunks fit in the time budget. Frames are packed by
    pymavlink's own encoder; a "poison" byte puts NaN or +-inf into a random field.
    """
    kind = ("valid", "random", "truncated", "flipped")[b[0] % 4]
    if kind == "random":
        return kind, b[1 : 2 + b[1] % (BLOB - 2)], None
    sys_id = 1 + b[1] % 254
    m = mavlink2.MAVLink(None, srcSystem=sys_id, srcComponent=1)
    m.seq = b[2]
    msg = b[3] % 3
    v = list(struct.unpack("<13f", b[12:64]))
    if b[64] < 96:
        v[b[65] % (13 if msg == 0 else 6)] = (math.nan, math.inf, -math.inf)[b[66] % 3]
    if msg == 0:
        t_us = int.from_bytes(b[4:12], "little")
        frame = m.highres_imu_encode(t_us, *v, GYRO_ACCEL_UPDATED, 0).pack(m)  # acc, gyro, 7 unused
        acc, gyr = v[0:3], v[3:6]
        expected = (
            ImuSample(T_NS, t_us * 1000, sys_id, *gyr, *acc) if all(map(math.isfinite, acc + gyr)) else None
        )
    elif msg == 1:
        t_ms = int.from_bytes(b[4:8], "little")
        frame = m.attitude_encode(t_ms, *v[:6]).pack(m)
        expected = (
            AttitudeSample(T_NS, t_ms * 1_000_000, sys_id, *v[:6]) if all(map(math.isfinite, v[:6])) else None
        )
    else:
        status = b[67] % 9
        frame = m.heartbeat_encode(b[68] % 40, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, status).pack(m)
        expected = SourceHealth(T_NS, "imu", status in (3, 4), status, 0, "")
    if kind == "valid":
        return kind, frame, expected
    if kind == "truncated":
        return kind, frame[: 1 + int.from_bytes(b[69:71], "little") % (len(frame) - 1)], None
    data = bytearray(frame)
    for i in {p % len(data) for p in b[71 : 71 + 1 + b[74] % 3]}:  # 1-3 distinct bytes
        data[i] ^= b[75] or 0xFF  # a nonzero XOR: the byte always changes
    return kind, bytes(data), None


def chunks() -> st.SearchStrategy:
    return st.binary(min_size=BLOB, max_size=BLOB).map(build_chunk)


def same(a: object, b: object) -> bool:
    # SourceHealth.detail is free text: compare everything else.
    if isinstance(a, SourceHealth) and isinstance(b, SourceHealth):
        return (a.t_ns, a.source, a.ok, a.state) == (b.t_ns, b.source, b.ok, b.state)
    return a == b


FED = {"chunks": 0}
SETTINGS = settings(
    max_examples=1700,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.large_base_example],
)


@SETTINGS
@given(st.lists(chunks(), min_size=58, max_size=64))
def _datagrams(stream: list) -> None:
    dec = MavlinkDecoder()
    emitted, expected = [], []
    for kind, data, exp in stream:
        before = (dec.frames_decoded, dec.bad_frames, dec.ignored)
        out = dec.feed(data, T_NS, datagram=True)
        FED["chunks"] += 1
        emitted += out
        decoded, bad, ignored = (
            dec.frames_decoded - before[0],
            dec.bad_frames - before[1],
            dec.ignored - before[2],
        )
        if kind == "valid":
            if exp is None:  # a non-finite value: bad, nothing emitted
                assert (decoded, bad, ignored, out) == (0, 1, 0, [])
            else:
                assert (decoded, bad, ignored) == (1, 0, 0) and len(out) == 1
                expected.append(exp)
        else:
            assert out == [] and bad + ignored >= 1 and decoded == 0, (kind, data.hex())
    assert len(emitted) == len(expected) and all(map(same, emitted, expected))
    assert dec.mav.buf_len() == 0  # nothing left over between datagrams


@settings(SETTINGS, max_examples=300)
@given(st.lists(chunks(), min_size=10, max_size=30), st.lists(st.integers(0, 4000), max_size=12))
def _byte_stream(stream: list, cuts: list) -> None:
    """A byte stream (serial): the same chunks glued, then cut at random points."""
    data = b"".join(d for _, d, _ in stream)
    bounds = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    dec = MavlinkDecoder()
    emitted = []
    for a, b in zip(bounds, bounds[1:]):
        emitted += dec.feed(data[a:b], T_NS)
        FED["chunks"] += 1
    expected = [exp for kind, _, exp in stream if kind == "valid" and exp is not None]
    # A corruption may swallow the frame after it; what is emitted is the valid frames'
    # messages, in order, and nothing else.
    it = iter(expected)
    assert all(any(same(e, x) for x in it) for e in emitted)
    if all(kind == "valid" for kind, _, _ in stream):
        assert len(emitted) == len(expected)


@pytest.mark.slow  # 100 000 chunks: ~28 s serially (measured), too long for the fast suite
def test_fuzz_decoder_over_100k_chunks() -> None:
    FED["chunks"] = 0
    _datagrams()
    assert FED["chunks"] >= 100_000, FED  # datagrams alone
    _byte_stream()
