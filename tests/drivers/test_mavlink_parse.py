"""The decoder's parse of a chunk is pymavlink's ``parse_buffer`` without its last, empty call
(:meth:`drivers.mavlink.imu.MavlinkDecoder._parse`): the same frames, byte counters and parser
state on valid, partial, corrupted and random chunks, fed as datagrams and as a byte stream."""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink.imu import MavlinkDecoder


def _frames(rng: random.Random) -> list[bytes]:
    m = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for i in range(40):
        msg = (
            m.highres_imu_encode(i, *[rng.uniform(-5, 5) for _ in range(12)], 0.0, 0x3F, 0)
            if i % 3
            else m.attitude_encode(i, *[rng.uniform(-1, 1) for _ in range(6)])
        )
        out.append(bytes(msg.pack(m)))
    return out


def _chunks(rng: random.Random) -> list[bytes]:
    """Whole frames, several frames at once, a frame cut short, a flipped byte, random bytes."""
    frames, out = _frames(rng), []
    for i, frame in enumerate(frames):
        kind = i % 5
        if kind == 0:
            out.append(frame)
        elif kind == 1:
            out.append(frame + frames[(i + 1) % len(frames)])
        elif kind == 2:
            out.append(frame[: rng.randrange(1, len(frame))])
        elif kind == 3:
            j = rng.randrange(len(frame))
            out.append(frame[:j] + bytes([frame[j] ^ 0x5A]) + frame[j + 1 :])
        else:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60))))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_the_parse_is_pymavlinks_parse_buffer(seed: int) -> None:
    rng = random.Random(seed)
    chunks = _chunks(rng)
    ours = MavlinkDecoder()
    reference = mavlink2.MAVLink(None)
    reference.robust_parsing = True
    for chunk in chunks:
        got = ours._parse(chunk)
        want = reference.parse_buffer(chunk) or []
        assert [m.get_type() for m in got] == [m.get_type() for m in want]
        assert [m.get_msgbuf() for m in got] == [m.get_msgbuf() for m in want]
        assert (ours.mav.buf_len(), ours.mav.expected_length, ours.mav.total_bytes_received) == (
            reference.buf_len(),
            reference.expected_length,
            reference.total_bytes_received,
        )
        assert (ours.mav.total_packets_received, ours.mav.total_receive_errors) == (
            reference.total_packets_received,
            reference.total_receive_errors,
        )
