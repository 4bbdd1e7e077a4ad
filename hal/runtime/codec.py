"""The one wire codec of vservo messages: a small binary header, then the fields in order.

Every message type is a frozen dataclass (owned by the program that publishes it) that
declares ``SCHEMA`` (a dotted name), ``VERSION`` (an int, bumped on any layout change) and
its fields once each, with their wire kind: ``seq: int = wire("u64")``.  :func:`register`
derives ``FIELDS`` (a tuple of :class:`Field`, in dataclass field order) from them.
vservo's message types derive from :class:`StampedMessage`, whose ``seq`` and ``stamp``
come first in each.
:func:`encode` and :func:`decode` turn a message into bytes and back without pickle: a
decoder never executes anything the sender chose.

Layout (little endian), and the bound every field of variable size declares::

    b"VS"  u8 codec version  u8 len(schema)  schema (UTF-8)  u16 schema version
    then each field in FIELDS order:                                bound (declared with the field)
      u64 / i64 / f64 / bool(u8)         fixed size                 -
      str, json                          u32 length + UTF-8         max_len [bytes of UTF-8]
      bytes                              u32 length + bytes         max_len [bytes] (<= MAX_BYTES)
      str[]                              u16 count + (u16 length    max_items; max_len [bytes] each
                                         + UTF-8) each
      f64[]                              u8 ndim + u32 per dim +    max_len: each axis the shape
                                         float64 data (C order)     does not fix (an int) [elements]

Every field of variable size declares its bound once, with the field
(``controller_id: str = wire("str", max_len=64)``); :func:`register` refuses a field
without one.  So every message type has a largest payload, ``LAYOUT.max_size`` [bytes]
(:attr:`Layout.max_size`), and a payload over it is refused before anything of it is read
(:class:`OversizeMessage`; the inboxes refuse it on its length alone, before copying it).
A ``str`` field declared with ``clip=True`` (a diagnostic text: a stop reason, an error) is
cut to its bound when a message is built locally (ending with "…"); decoding refuses a
text over its bound like any other.

Decoding is strict: unknown schema, other version, truncated or trailing bytes,
wrong array rank or shape, a text, byte string, list or axis over its declared bound,
non-finite floats (unless the field allows them),
invalid UTF-8 or JSON, or a value the message's own ``__post_init__`` refuses all
raise a subclass of :class:`DecodeError`.  Consumers catch that one class, count the
message as dropped and carry on (see :class:`hal.runtime.inbox.DropCounters`).

The codec is one engine and its fast path in five modules, one concern each: the declarations and the errors
(:mod:`hal.runtime.codec_fields`), the registry of message classes
(:mod:`hal.runtime.codec_registry`), the layouts that write and read each class's fields
field by field and check their values (:mod:`hal.runtime.codec_layout`: the same checks for
a message built locally and one decoded), the checked reader that finds a payload's layout
and names what is wrong with its header (:mod:`hal.runtime.codec_reader`), and the fast path
of messages of numbers, texts and arrays (:mod:`hal.runtime.codec_plans`).  This module is
their one entry point.  No code is generated (no ``exec``).

Speed: :func:`register` compiles each message class into a
:class:`~hal.runtime.codec_layout.Layout` once (its header bytes, runs of fixed-size fields
packed with one precompiled ``struct.Struct``, one check per field), so that encoding,
decoding and building a message never reflect over the dataclass fields.  A message keeps
the payload written when it was built (its arrays read-only views of it) or the one it was
read from, and :meth:`Message.encode` returns it.  The fast path, for the figure of the
Zenoh hop (``vservo bench zenoh``, ``ratios.hop_over_bare`` ≤ 1.5): per signature (text
lengths, array shapes) a :class:`~hal.runtime.codec_plans.Plan` places every field at a
fixed offset; the class's ``__init__`` (:func:`~hal.runtime.codec_plans.plan_init`) and the
plan's ``take`` check the values in one function each, join or unpack the payload in one
call and test the finiteness of every number at once on the payload's bits.  Until issue 25
these two functions were generated per signature with ``exec``; the plain functions that
replace them cost the same within this host's noise (docs/benchmarks.md, "Figures (issue
25)").
"""

from __future__ import annotations

from hal.runtime.codec_fields import (
    CLIP_MARK,
    CODEC_VERSION,
    KINDS,
    MAGIC,
    MAX_ARRAY_ELEMENTS,
    MAX_ARRAY_NDIM,
    MAX_BYTES,
    MAX_ID_BYTES,
    MAX_NAME_BYTES,
    MAX_TEXT_BYTES,
    WIRE_METADATA,
    DecodeError,
    Field,
    InvalidField,
    OversizeMessage,
    TruncatedMessage,
    UnknownSchema,
    UnsupportedVersion,
    WrongMessageType,
    check_names,
    clip_utf8,
    wire,
)
from hal.runtime.codec_layout import PAYLOAD, Layout, all_finite
from hal.runtime.codec_reader import decode, peek_schema
from hal.runtime.codec_registry import (
    MESSAGE_ENTRY_POINT_GROUP,
    Message,
    StampedMessage,
    load_message_modules,
    register,
    registered_schemas,
)

__all__ = [
    "CLIP_MARK", "CODEC_VERSION", "KINDS", "MAGIC", "MAX_ARRAY_ELEMENTS", "MAX_ARRAY_NDIM", "MAX_BYTES", "MAX_ID_BYTES",
    "MAX_NAME_BYTES", "MAX_TEXT_BYTES", "MESSAGE_ENTRY_POINT_GROUP", "WIRE_METADATA", "DecodeError", "Field",
    "InvalidField", "Layout", "Message", "OversizeMessage", "StampedMessage", "TruncatedMessage", "UnknownSchema",
    "UnsupportedVersion", "WrongMessageType", "all_finite", "check_names", "clip_utf8", "decode", "encode", "encode_parts",
    "load_message_modules", "peek_schema", "register", "registered_schemas", "wire",
]


def encode(msg: Message) -> bytes:
    """Serialise ``msg`` (a registered message dataclass) to bytes."""
    return msg.encode()


def encode_parts(msg: Message) -> list:
    """The payload of ``msg`` as bytes-like parts (the header, the packed numbers, each text
    and each array's memory), for a writer that copies them into a buffer of its own (a
    shared-memory segment) instead of joining them."""
    payload = msg.__dict__.get(PAYLOAD)
    return [payload] if payload is not None else msg.LAYOUT.encode_parts(msg)
