"""The checked reader of the wire codec (:mod:`hal.runtime.codec`): :func:`decode` turns a
payload into its message or raises the :class:`~hal.runtime.codec_fields.DecodeError` that
names what is wrong (the header, the schema, its version, the field and the reason), never
anything else.

The header is found among the registered layouts by its bytes (one dictionary look-up);
when it is not one of them it is read field by field (:func:`peek_schema`) to say why: not a
vservo message, another codec version, an unknown schema (after loading the message modules
of the entry points), another version of the schema.  The fields are then read by the
message's :class:`~hal.runtime.codec_layout.Layout` (checked as it reads, the same checks as
a message built locally), nothing may trail, and the message is built with its
``validate()``.
"""

from __future__ import annotations

from typing import TypeVar

from hal.runtime.codec_fields import (
    CODEC_VERSION,
    MAGIC,
    DecodeError,
    InvalidField,
    OversizeMessage,
    TruncatedMessage,
    UnknownSchema,
    UnsupportedVersion,
    WrongMessageType,
)
from hal.runtime.codec_fields import U16
from hal.runtime.codec_layout import Layout
from hal.runtime.codec_plans import PAYLOAD, signature_of
from hal.runtime.codec_registry import LAYOUTS, REGISTRY, Message, load_message_modules, message_modules_loaded

M = TypeVar("M", bound=Message)


def _read_header(buf: bytes) -> tuple[str, int, int]:
    """(schema name, schema version, offset of the first field) of ``buf``'s header, read
    field by field: :class:`DecodeError` saying what is wrong with it."""

    def need(end: int, field: str, schema: str | None = None) -> None:
        if end > len(buf):
            raise TruncatedMessage(schema, field, end - len(buf))

    need(2, "magic")
    if buf[:2] != MAGIC:
        raise UnknownSchema("not a vservo message (bad magic)")
    need(3, "codec version")
    codec = buf[2]
    if codec != CODEC_VERSION:
        raise UnsupportedVersion("vservo codec", codec, CODEC_VERSION)
    need(4, "schema length")
    end = 4 + buf[3]
    need(end, "schema")
    try:
        name = buf[4:end].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidField(None, "schema", f"invalid UTF-8: {exc.reason}") from None
    need(end + 2, "schema version", name)
    return name, U16.unpack_from(buf, end)[0], end + 2


def peek_schema(payload: bytes | bytearray | memoryview) -> tuple[str, int]:
    """(schema name, version) of a payload, checking only the header."""
    name, version, _ = _read_header(bytes(payload))
    return name, version


def _layout_of(buf: bytes, expected: type[Message] | None) -> Layout:
    """The layout of the message ``buf`` holds (of type ``expected`` when given)."""
    layout = LAYOUTS.get(buf[: 6 + buf[3]]) if len(buf) > 3 else None
    if layout is not None and (expected is None or layout.cls is expected):
        return layout
    name, version, _ = _read_header(buf)
    cls = REGISTRY.get(name)
    if cls is None and not message_modules_loaded():
        load_message_modules()
        cls = REGISTRY.get(name)
    if cls is None:
        raise UnknownSchema(f"unknown schema {name!r}", name)
    if expected is not None and cls is not expected:
        raise WrongMessageType(name, expected.SCHEMA)
    if version != cls.VERSION:
        raise UnsupportedVersion(name, version, cls.VERSION)
    return cls.LAYOUT


def decode(payload: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M:
    """Parse ``payload`` into its message dataclass; raise :class:`DecodeError` if it is not
    exactly a valid message (of type ``expected`` when given).  A payload longer than the
    type's largest (its ``LAYOUT.max_size``) is refused before it is read
    (:class:`OversizeMessage`: when ``expected`` is given, before it is even copied).

    Arrays of the message are read-only views of the payload (``bytes``; any other buffer
    is copied once into one)."""
    if expected is not None:
        layout = expected.LAYOUT
        if len(payload) > layout.max_size:
            raise OversizeMessage(expected.SCHEMA, len(payload), layout.max_size)
    buf = payload if type(payload) is bytes else bytes(payload)
    if expected is None or layout.cls is not expected or not buf.startswith(layout.header):
        layout = _layout_of(buf, expected)
        if len(buf) > layout.max_size:
            raise OversizeMessage(layout.schema, len(buf), layout.max_size)
    take = layout.take_by_size.get(len(buf))
    if take is not None:
        try:
            msg = take(buf)
        except ValueError:  # invalid UTF-8 or JSON, or refused by validate(): named below
            msg = None
        if msg is not None:
            msg.__dict__[PAYLOAD] = buf
            return msg  # type: ignore[return-value]
    values, end = layout.read(buf, len(layout.header))
    if end != len(buf):
        raise DecodeError(f"{len(buf) - end} trailing byte(s) after the last field", layout.cls.SCHEMA)
    msg = layout.build(values)
    if layout.plannable:  # the next payload of this signature is read by its plan
        layout.plan_for(signature_of(layout, values))
    msg.__dict__[PAYLOAD] = buf  # encode() gives it back as it came (a relay, a recorder)
    return msg  # type: ignore[return-value]
