"""Protobuf encoding of the registered messages, derived at runtime from their field types (no protoc).

Each message type ``cls`` gets a proto3 message ``sttw.<ClassName>`` (the MCAP schema name the
reader maps back to ``cls``) in its own file ``sttw/<ClassName>.proto``, one field per
dataclass field, numbered 1, 2, ... in declaration order:

========================  ================
python field type         protobuf field
========================  ================
``int``                   ``int64``
``float``                 ``double`` (NaN and infinities as they are)
``bool``                  ``bool``
``str``                   ``string``
``bytes``                 ``bytes``
``tuple[float, ...]``     ``repeated double`` (packed)
========================  ================

The MCAP schema (encoding ``protobuf``) is the serialized ``FileDescriptorSet`` of that one
file, as mcap's and Foxglove's protobuf readers and Rerun's importer expect. Decoding uses the
schema stored *in the log* (so a log stays readable by the descriptor it was written with) and
checks that its fields are the registered type's.

Needs the ``protobuf`` package, imported here only: ``import sttw_stack`` works without it.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache, lru_cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from sttw_stack.core.msgs import defaulted_fields, field_types

#: The protobuf package of every message (schema names are ``sttw.<ClassName>``).
PACKAGE = "sttw"

_FDP = descriptor_pb2.FieldDescriptorProto
#: Python field type -> (protobuf field type, label).
PROTO_TYPES: dict[Any, tuple[int, int]] = {
    int: (_FDP.TYPE_INT64, _FDP.LABEL_OPTIONAL),
    float: (_FDP.TYPE_DOUBLE, _FDP.LABEL_OPTIONAL),
    bool: (_FDP.TYPE_BOOL, _FDP.LABEL_OPTIONAL),
    str: (_FDP.TYPE_STRING, _FDP.LABEL_OPTIONAL),
    bytes: (_FDP.TYPE_BYTES, _FDP.LABEL_OPTIONAL),
    tuple[float, ...]: (_FDP.TYPE_DOUBLE, _FDP.LABEL_REPEATED),
}


def file_descriptor(cls: type) -> descriptor_pb2.FileDescriptorProto:
    """The ``.proto`` file (as a descriptor) of message type ``cls``."""
    file = descriptor_pb2.FileDescriptorProto(
        name=f"{PACKAGE}/{cls.__name__}.proto", package=PACKAGE, syntax="proto3"
    )
    message = file.message_type.add(name=cls.__name__)
    for number, (name, kind) in enumerate(field_types(cls), start=1):
        proto_type, label = PROTO_TYPES[kind]
        message.field.add(name=name, number=number, type=proto_type, label=label)
    return file


@cache
def schema_data(cls: type) -> bytes:
    """The MCAP schema data of ``cls``: a serialized ``FileDescriptorSet`` holding its one file."""
    return descriptor_pb2.FileDescriptorSet(file=[file_descriptor(cls)]).SerializeToString()


def _message_class(data: bytes, name: str) -> type:
    """The generated protobuf class ``name`` of a serialized ``FileDescriptorSet`` (a pool of its own)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


@cache
def encoder(cls: type) -> Callable[[Any], bytes]:
    """A function turning a ``cls`` message into its protobuf bytes."""
    pb_class = _message_class(schema_data(cls), f"{PACKAGE}.{cls.__name__}")
    names = tuple(name for name, _ in field_types(cls))

    def encode(msg: Any) -> bytes:
        return pb_class(**{name: getattr(msg, name) for name in names}).SerializeToString()

    return encode


def _repeated(field: Any) -> bool:
    # protobuf 7 dropped FieldDescriptor.label in favour of is_repeated; older releases have only label.
    repeated = getattr(field, "is_repeated", None)
    return bool(repeated) if repeated is not None else field.label == _FDP.LABEL_REPEATED


@lru_cache(maxsize=256)
def decoder(cls: type, data: bytes, schema_name: str) -> Callable[[bytes], Any]:
    """A function turning protobuf bytes written with schema ``data`` into a ``cls`` message.

    Raises ValueError when the logged schema's fields are not ``cls``'s (names, order and kinds).
    A log written before fields with a default were added to ``cls`` (its schema: the leading
    fields) reads them as their defaults.
    """
    try:
        pb_class = _message_class(data, schema_name)
    except Exception as exc:  # noqa: BLE001 - a corrupt or foreign descriptor, whatever protobuf raises
        raise ValueError(f"schema {schema_name!r}: not a usable protobuf descriptor ({exc})") from None
    logged = [(f.name, f.type, _repeated(f)) for f in pb_class.DESCRIPTOR.fields]
    expected = [
        (name, PROTO_TYPES[kind][0], PROTO_TYPES[kind][1] == _FDP.LABEL_REPEATED)
        for name, kind in field_types(cls)
    ]
    added = {name for name, _, _ in expected[len(logged) :]}
    if logged != expected[: len(logged)] or not added <= defaulted_fields(cls):
        raise ValueError(
            f"schema {schema_name!r}: its fields {[f[0] for f in logged]} are not those of "
            f"{cls.__name__} in this version {[f[0] for f in expected]}"
        )
    kinds = field_types(cls)[: len(logged)]

    def decode(payload: bytes) -> Any:
        pb = pb_class.FromString(payload)
        return cls(
            **{
                name: tuple(getattr(pb, name)) if kind == tuple[float, ...] else getattr(pb, name)
                for name, kind in kinds
            }
        )

    return decode
