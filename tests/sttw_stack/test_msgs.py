"""The message registry: one topic per type, schemas from the fields, lossless round trips."""

import json
import math
import typing

import pytest

from sttw_stack.core import msgs
from sttw_stack.core.msgs import REGISTRY, from_dict, message_type, schema, to_dict, topic_of


def _sample(cls, k: int = 1):
    """A message of type ``cls`` with a distinct, non-trivial value in every field."""
    values = {}
    for i, (name, kind) in enumerate(msgs.field_types(cls)):
        if kind is int:
            values[name] = 1_700_000_000_000_000_000 + i * k if name.endswith("_ns") else 3 * i + k
        elif kind is float:
            values[name] = [math.nan, math.inf, -math.inf, -0.25 * i * k, 1e-300][i % 5]
        elif kind is bool:
            values[name] = bool(i % 2)
        elif kind is str:
            values[name] = f"{name} ü {k}"
        elif kind is bytes:
            values[name] = bytes(range(i, i + 8))
        else:
            values[name] = (1.5, math.nan, -2.0)
    return cls(**values)


def _same(a, b) -> bool:
    for name, kind in msgs.field_types(type(a)):
        x, y = getattr(a, name), getattr(b, name)
        if kind is float and math.isnan(x):
            if not math.isnan(y):
                return False
        elif kind == tuple[float, ...]:
            if len(x) != len(y) or any(
                not (u == v or (math.isnan(u) and math.isnan(v))) for u, v in zip(x, y)
            ):
                return False
        elif x != y or type(x) is not type(y):
            return False
    return True


@pytest.mark.parametrize("topic", sorted(REGISTRY))
def test_every_registered_message_round_trips_through_json(topic):
    cls = message_type(topic)
    msg = _sample(cls)
    assert topic_of(msg) == topic and topic_of(cls) == topic
    text = json.dumps(to_dict(msg), allow_nan=False)  # strict JSON: no bare NaN
    back = from_dict(cls, json.loads(text))
    assert type(back) is cls and _same(msg, back)


@pytest.mark.parametrize("topic", sorted(REGISTRY))
def test_schema_lists_every_field_with_t_ns_first(topic):
    cls = message_type(topic)
    s = schema(cls)
    names = [f for f, _ in msgs.field_types(cls)]
    assert names[0] == "t_ns" and s["required"] == names and list(s["properties"]) == names
    assert s["properties"]["t_ns"] == {"type": "integer"}


def test_one_topic_per_type_and_one_type_per_topic():
    assert len(set(REGISTRY.values())) == len(REGISTRY)


def test_decoding_refuses_data_that_does_not_fit():
    cmd = msgs.MotorCommand(5, 0.1, -2.0)
    data = to_dict(cmd)
    with pytest.raises(ValueError, match="t_ns"):
        from_dict(msgs.MotorCommand, {**data, "t_ns": "5"})
    with pytest.raises(ValueError, match="unknown"):
        from_dict(msgs.MotorCommand, {**data, "extra": 1})


def test_a_logged_message_without_a_field_added_since_reads_it_as_its_default():
    """Logs written before PhaseState had ``rear_tyre_rolls`` still decode (as False); a missing field
    without a default is still refused by name."""
    data = {"t_ns": 5, "phase": "drift", "phase_time_s": 1.0, "speed_m_s": 1.5}
    assert from_dict(msgs.PhaseState, data) == msgs.PhaseState(5, "drift", 1.0, 1.5, rear_tyre_rolls=False)
    assert from_dict(msgs.PhaseState, {**data, "rear_tyre_rolls": True}).rear_tyre_rolls is True
    del data["speed_m_s"]
    with pytest.raises(ValueError, match=r"missing \['speed_m_s'\]"):
        from_dict(msgs.PhaseState, data)


def test_unregistered_types_are_named():
    with pytest.raises(KeyError, match="SensorFrame"):
        topic_of(msgs.SensorFrame(0))
    with pytest.raises(KeyError, match="/nope"):
        message_type("/nope")


def test_the_state_vector_is_spelled_once():
    est = msgs.StateEstimate.from_x(3, [0.1, 0.2, 0.3, 0.4, -5.0])
    truth = msgs.GroundTruth(3, 0.1, 0.2, 0.3, 0.4, -5.0, -6.0)
    assert list(est.x) == list(truth.state) == [0.1, 0.2, 0.3, 0.4, -5.0]
    assert truth.estimate().x.tolist() == est.x.tolist()
    assert typing.get_type_hints(msgs.StateEstimate)["covariance"] == tuple[float, ...]
