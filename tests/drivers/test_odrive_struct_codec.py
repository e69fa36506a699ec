"""The ODrive codec's struct fast path (built from the DBC) against cantools on the same DBC.

drivers/odrive/cansimple.py codes the byte-aligned CAN Simple messages (encoder estimates, setpoints,
limits, Iq, bus voltage, ...) with a ``struct`` derived from the DBC instead of cantools, for
speed. A user relies on the wire staying what the DBC says: every payload must be the bytes
cantools makes, every decoded signal the value cantools reads, for any input, and an input
struct refuses must be cantools' to accept or refuse.
"""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.odrive import cansimple as odrive
from drivers.odrive.cansimple import Cmd, _layouts

FAST = sorted(cmd for cmd, layout in _layouts().items() if layout.packer is not None)

#: any double: float32-representable or not, beyond float32's range, NaN, inf, -0.0, subnormal
doubles = st.one_of(
    st.floats(),
    st.floats(width=32),
    st.sampled_from([0.0, -0.0, 3.4028235e38, 3.4028236e38, 1e39, -1e39, 1e-46, math.inf, -math.inf]),
)
ints = st.one_of(st.integers(-(2**33), 2**33), st.integers(-40_000, 40_000), st.booleans())


def _bits(value):
    """A decoded value as a comparable key: floats by their IEEE bits (NaN by its class), ints as is."""
    if isinstance(value, float):
        return ("nan",) if math.isnan(value) else ("f", struct.pack("<d", value))
    return ("i", int(value), type(value).__name__)


def test_the_fast_path_covers_the_per_period_messages() -> None:
    """What every control period sends: encoder estimates (6 a period) and both setpoints."""
    assert {Cmd.GET_ENCODER_ESTIMATES, Cmd.SET_INPUT_POS, Cmd.SET_INPUT_VEL} <= set(FAST)
    assert _layouts()[Cmd.HEARTBEAT].packer is None  # 1-bit flags: cantools codes it


@pytest.mark.parametrize("cmd", FAST, ids=[Cmd(c).name for c in FAST])
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_encode_equals_cantools(cmd: int, data) -> None:
    layout = _layouts()[cmd]
    message = layout.cantools_message
    scaling = layout.identity and data.draw(st.booleans())
    values = {sig.name: data.draw(doubles if sig.is_float else ints) for sig in message.signals}
    try:
        expected = bytes(message.encode(values, scaling=scaling))
    except Exception as exc:  # noqa: BLE001 -- the fast path must refuse the same inputs
        with pytest.raises(type(exc)):
            odrive._encode(3, Cmd(cmd), values, scaling=scaling)
        return
    frame = odrive._encode(3, Cmd(cmd), values, scaling=scaling)
    assert bytes(frame.data) == expected
    assert frame.arbitration_id == 3 << 5 | cmd and not frame.is_extended_id


@pytest.mark.parametrize("cmd", FAST, ids=[Cmd(c).name for c in FAST])
@settings(max_examples=150, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8))
def test_decode_equals_cantools(cmd: int, payload: bytes) -> None:
    layout = _layouts()[cmd]
    message = layout.cantools_message
    for scaling in (True, False) if layout.identity else (False,):
        expected = message.decode(payload, decode_choices=False, scaling=scaling)
        fast = dict(zip(layout.names, layout.packer.unpack(payload)))
        assert fast.keys() == expected.keys()
        assert {k: _bits(v) for k, v in fast.items()} == {k: _bits(v) for k, v in expected.items()}


def test_decode_through_the_public_api_still_refuses_non_finite_floats() -> None:
    frame = odrive.encode_encoder_estimates(2, 1.5, -2.5)
    assert odrive.decode(frame) == odrive.EncoderEstimates(2, 1.5, -2.5)
    nan = odrive.encode_encoder_estimates(2, math.nan, 0.0)
    assert isinstance(odrive.decode(nan), odrive.BadFrame)
