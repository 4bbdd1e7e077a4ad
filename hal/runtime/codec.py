"""The one wire codec of vservo messages: a small binary header, then the fields in order.

Every message type is a frozen dataclass (owned by the program that publishes it) that
declares ``SCHEMA`` (a dotted name), ``VERSION`` (an int, bumped on any layout change) and
its fields once each, with their wire kind: ``seq: int = wire("u64")``.  :func:`register`
derives ``FIELDS`` (a tuple of :class:`Field`, in dataclass field order) from them.
:func:`encode` and :func:`decode` turn a message into bytes and back without pickle: a
decoder never executes anything the sender chose.

Layout (little endian)::

    b"VS"  u8 codec version  u8 len(schema)  schema (UTF-8)  u16 schema version
    then each field in FIELDS order:
      u64 / i64 / f64 / bool(u8)         fixed size
      str, json, bytes                   u32 length + bytes
      str[]                              u16 count + (u16 length + UTF-8) each
      f64[]                              u8 ndim + u32 per dim + float64 data (C order)

Decoding is strict: unknown schema, other version, truncated or trailing bytes,
wrong array rank or shape, non-finite floats (unless the field allows them),
invalid UTF-8 or JSON, or a value the message's own ``__post_init__`` refuses all
raise a subclass of :class:`DecodeError`.  Consumers catch that one class, count the
message as dropped and carry on (see :class:`hal.runtime.node.DropCounters`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from hal.runtime.errors import RuntimeFault

MAGIC = b"VS"
CODEC_VERSION = 1
#: Largest array accepted by the decoder (elements): a 4K RGB frame is 25 M bytes but
#: arrays here are feature vectors and matrices, a few hundred elements at most.
MAX_ARRAY_ELEMENTS = 1 << 20
MAX_ARRAY_NDIM = 4
#: Largest byte string (images) [bytes].
MAX_BYTES = 64 << 20

KINDS = ("u64", "i64", "f64", "bool", "str", "json", "bytes", "str[]", "f64[]")


class DecodeError(RuntimeFault):
    """A payload that is not a valid vservo message; ``schema`` names the type when known."""

    def __init__(self, reason: str, schema: str | None = None) -> None:
        self.reason = reason
        self.schema = schema
        super().__init__(f"{schema or 'message'}: {reason}")


class TruncatedMessage(DecodeError):
    """The payload ended before field ``field`` was complete (``needed`` more bytes)."""

    def __init__(self, schema: str | None, field: str, needed: int) -> None:
        self.field = field
        self.needed = needed
        super().__init__(f"truncated in field {field!r} ({needed} more byte(s) needed)", schema)


class UnknownSchema(DecodeError):
    """No message type is registered under ``name``; or the header is not a vservo one."""


class UnsupportedVersion(DecodeError):
    """Schema ``schema`` at version ``version``; this build reads only ``supported``."""

    def __init__(self, schema: str, version: int, supported: int) -> None:
        self.version = version
        self.supported = supported
        super().__init__(f"version {version} not supported (this build reads version {supported})", schema)


class InvalidField(DecodeError, ValueError):
    """Field ``field`` holds a value the message does not allow (``reason`` says why).

    Also a ``ValueError``: building such a message locally fails the same way."""

    def __init__(self, schema: str | None, field: str, reason: str) -> None:
        self.field = field
        super().__init__(f"field {field!r}: {reason}", schema)


class WrongMessageType(DecodeError):
    """A valid message of schema ``schema`` where ``expected`` was wanted."""

    def __init__(self, schema: str, expected: str) -> None:
        self.expected = expected
        super().__init__(f"expected a {expected} message", schema)


@dataclass(frozen=True)
class Field:
    """One field of a message.

    :param name: attribute name on the dataclass.
    :param kind: one of :data:`KINDS`.
    :param shape: for ``f64[]``: the expected shape; each entry an int (exact), ``None``
        (any length) or a str naming a dimension that must agree across the message's
        fields (e.g. ``"n"`` joints).
    :param finite: for ``f64`` / ``f64[]``: refuse NaN and infinities (the default).
    """

    name: str
    kind: str
    shape: tuple[int | str | None, ...] | None = None
    finite: bool = True

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown field kind {self.kind!r}; known: {KINDS}")
        if (self.kind == "f64[]") != (self.shape is not None):
            raise ValueError(f"field {self.name!r}: shape is given for f64[] fields and only them")


#: Key of the dataclass field metadata holding a field's wire declaration (see :func:`wire`).
WIRE_METADATA = "vservo.wire"


def wire(
    kind: str,
    shape: Sequence[int | str | None] | None = None,
    *,
    finite: bool = True,
    default: Any = dataclasses.MISSING,
) -> Any:
    """Declare a message dataclass field and its wire layout in one go::

        seq: int = wire("u64")
        positions: np.ndarray = wire("f64[]", ("n",))
        source_stamp: float = wire("f64", default=0.0)

    ``kind``, ``shape`` and ``finite`` are those of :class:`Field` (checked by
    :func:`register`, which builds the class's ``FIELDS`` from them); ``default`` is the
    dataclass default, if any."""
    spec = {"kind": kind, "shape": None if shape is None else tuple(shape), "finite": finite}
    return dataclasses.field(default=default, metadata={WIRE_METADATA: spec})


class Message:
    """Mixin of every message dataclass: ``SCHEMA``, ``VERSION``, ``FIELDS`` (set by
    :func:`register` from the fields declared with :func:`wire`), and a
    ``validate()`` hook (called by :func:`decode` and by ``__post_init__``) raising
    ``ValueError`` on values the message does not allow."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]
    FIELDS: ClassVar[tuple[Field, ...]]

    def validate(self) -> None:  # pragma: no cover - default: nothing more to check
        return None

    def __post_init__(self) -> None:
        # Arrays: stored as read-only float64 copies so that a frozen message is really frozen.
        for f in self.FIELDS:
            value = getattr(self, f.name)
            if f.kind == "f64[]":
                a = np.array(value, dtype=np.float64, copy=True)
                a.setflags(write=False)
                object.__setattr__(self, f.name, a)
            elif f.kind == "str[]":
                object.__setattr__(self, f.name, tuple(str(s) for s in value))
        _check_values(self)
        self.validate()

    def encode(self) -> bytes:
        return encode(self)


_REGISTRY: dict[str, type[Message]] = {}
M = TypeVar("M", bound=Message)


def register(cls: type[M]) -> type[M]:
    """Class decorator (applied above ``@dataclass``): set ``cls.FIELDS`` from the fields
    declared with :func:`wire`, in dataclass field order, and make ``cls`` decodable by
    :func:`decode` under ``cls.SCHEMA``."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls.__name__} must be a dataclass (put @register above @dataclass)")
    if "FIELDS" in vars(cls):
        raise TypeError(f"{cls.__name__}: FIELDS is derived from the fields declared with wire(); do not set it")
    other = _REGISTRY.get(cls.SCHEMA)
    if other is not None and other.__qualname__ != cls.__qualname__:
        raise ValueError(f"schema {cls.SCHEMA!r} already registered by {other.__qualname__}")
    if len(cls.SCHEMA.encode()) > 255:
        raise ValueError("schema name longer than 255 bytes")
    fields: list[Field] = []
    for f in dataclasses.fields(cls):
        spec = f.metadata.get(WIRE_METADATA)
        if spec is None:
            raise TypeError(
                f"{cls.__name__}.{f.name}: message field without a wire kind; declare it as {f.name}: ... = wire(kind)"
            )
        try:
            fields.append(Field(f.name, **spec))
        except ValueError as exc:
            raise TypeError(f"{cls.__name__}.{f.name}: {exc}") from None
    cls.FIELDS = tuple(fields)
    _REGISTRY[cls.SCHEMA] = cls
    return cls


#: Entry-point group through which packages declare their message modules
#: (``name = "package.messages"``).  The runtime names no message module itself: each
#: package owns its messages, which register themselves with :func:`register` on import.
MESSAGE_ENTRY_POINT_GROUP = "vservo.messages"
_loaded = False


def load_message_modules() -> None:
    """Import every module declared in the ``vservo.messages`` entry-point group, so that
    a generic reader (status, recorder) can decode every installed package's messages."""
    global _loaded
    if not _loaded:
        from importlib.metadata import entry_points

        for ep in entry_points(group=MESSAGE_ENTRY_POINT_GROUP):
            ep.load()
        _loaded = True


def registered_schemas() -> dict[str, type[Message]]:
    """Schema name -> message class, for every message module declared in the entry points."""
    load_message_modules()
    return dict(_REGISTRY)


def _check_values(msg: Message) -> None:
    """Shapes, agreement of named dimensions, finiteness: same checks on both sides."""
    dims: dict[str, int] = {}
    for f in msg.FIELDS:
        value = getattr(msg, f.name)
        if f.kind == "f64[]":
            assert f.shape is not None
            if value.ndim != len(f.shape):
                raise InvalidField(msg.SCHEMA, f.name, f"rank {value.ndim}, expected {len(f.shape)} (shape {f.shape})")
            for axis, (want, got) in enumerate(zip(f.shape, value.shape)):
                if isinstance(want, int) and want != got:
                    raise InvalidField(msg.SCHEMA, f.name, f"shape {value.shape}, expected {f.shape}")
                if isinstance(want, str):
                    if dims.setdefault(want, got) != got:
                        raise InvalidField(
                            msg.SCHEMA, f.name, f"dimension {want!r} (axis {axis}) is {got} here but {dims[want]} elsewhere"
                        )
            if f.finite and value.size and not np.isfinite(value).all():
                raise InvalidField(msg.SCHEMA, f.name, "holds NaN or infinite values")
        elif f.kind == "f64":
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise InvalidField(msg.SCHEMA, f.name, f"expected a float, got {type(value).__name__}")
            if f.finite and not math.isfinite(value):
                raise InvalidField(msg.SCHEMA, f.name, f"not finite: {value!r}")
        elif f.kind in ("u64", "i64"):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                raise InvalidField(msg.SCHEMA, f.name, f"expected an int, got {type(value).__name__}")
            lo, hi = (0, 2**64 - 1) if f.kind == "u64" else (-(2**63), 2**63 - 1)
            if not lo <= value <= hi:
                raise InvalidField(msg.SCHEMA, f.name, f"{value} outside [{lo}, {hi}]")
        elif f.kind == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise InvalidField(msg.SCHEMA, f.name, f"expected a bool, got {type(value).__name__}")
        elif f.kind in ("str", "json"):
            if not isinstance(value, str):
                raise InvalidField(msg.SCHEMA, f.name, f"expected a str, got {type(value).__name__}")
        elif f.kind == "bytes":
            if not isinstance(value, (bytes, bytearray, memoryview)):
                raise InvalidField(msg.SCHEMA, f.name, f"expected bytes, got {type(value).__name__}")


_U8 = struct.Struct("<B")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_FIXED = {"u64": struct.Struct("<Q"), "i64": struct.Struct("<q"), "f64": struct.Struct("<d"), "bool": _U8}


def encode(msg: Message) -> bytes:
    """Serialise ``msg`` (a registered message dataclass) to bytes."""
    schema = msg.SCHEMA.encode()
    parts: list[bytes] = [MAGIC, _U8.pack(CODEC_VERSION), _U8.pack(len(schema)), schema, _U16.pack(msg.VERSION)]
    for f in msg.FIELDS:
        value = getattr(msg, f.name)
        kind = f.kind
        if kind in _FIXED:
            parts.append(_FIXED[kind].pack(int(value) if kind != "f64" else float(value)))
        elif kind in ("str", "json", "bytes"):
            raw = value.encode() if kind != "bytes" else bytes(value)
            parts.append(_U32.pack(len(raw)))
            parts.append(raw)
        elif kind == "str[]":
            parts.append(_U16.pack(len(value)))
            for s in value:
                raw = s.encode()
                parts.append(_U16.pack(len(raw)))
                parts.append(raw)
        else:  # f64[]
            a = np.ascontiguousarray(value, dtype="<f8")
            parts.append(_U8.pack(a.ndim))
            parts.extend(_U32.pack(d) for d in a.shape)
            parts.append(a.tobytes())
    return b"".join(parts)


class _Reader:
    __slots__ = ("buf", "pos", "schema")

    def __init__(self, buf: memoryview, schema: str | None = None) -> None:
        self.buf = buf
        self.pos = 0
        self.schema = schema

    def take(self, n: int, field: str) -> memoryview:
        end = self.pos + n
        if end > len(self.buf):
            raise TruncatedMessage(self.schema, field, end - len(self.buf))
        out = self.buf[self.pos : end]
        self.pos = end
        return out

    def unpack(self, st: struct.Struct, field: str) -> Any:
        return st.unpack(self.take(st.size, field))[0]

    def text(self, n: int, field: str) -> str:
        try:
            return bytes(self.take(n, field)).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidField(self.schema, field, f"invalid UTF-8: {exc.reason}") from None


def _read_header(r: _Reader) -> tuple[str, int]:
    """Read magic, codec version, schema name and schema version; the reader then points
    at the first field."""
    if bytes(r.take(2, "magic")) != MAGIC:
        raise UnknownSchema("not a vservo message (bad magic)")
    codec = r.unpack(_U8, "codec version")
    if codec != CODEC_VERSION:
        raise UnsupportedVersion("vservo codec", codec, CODEC_VERSION)
    name = r.text(r.unpack(_U8, "schema length"), "schema")
    r.schema = name
    return name, r.unpack(_U16, "schema version")


def peek_schema(payload: bytes | bytearray | memoryview) -> tuple[str, int]:
    """(schema name, version) of a payload, checking only the header."""
    return _read_header(_Reader(memoryview(payload)))


def decode(payload: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M:
    """Parse ``payload`` into its message dataclass; raise :class:`DecodeError` if it is not
    exactly a valid message (of type ``expected`` when given)."""
    buf = memoryview(payload).cast("B") if not isinstance(payload, memoryview) else payload.cast("B")
    r = _Reader(buf)
    name, version = _read_header(r)
    cls = _REGISTRY.get(name)
    if cls is None and not _loaded:
        load_message_modules()
        cls = _REGISTRY.get(name)
    if cls is None:
        raise UnknownSchema(f"unknown schema {name!r}", name)
    if expected is not None and cls is not expected:
        raise WrongMessageType(name, expected.SCHEMA)
    if version != cls.VERSION:
        raise UnsupportedVersion(name, version, cls.VERSION)
    values: dict[str, Any] = {}
    for f in cls.FIELDS:
        kind = f.kind
        if kind in _FIXED:
            v = r.unpack(_FIXED[kind], f.name)
            if kind == "bool":
                if v > 1:
                    raise InvalidField(name, f.name, f"bool byte is {v}")
                v = bool(v)
            values[f.name] = v
        elif kind in ("str", "json"):
            n = r.unpack(_U32, f.name)
            values[f.name] = r.text(n, f.name)
            if kind == "json":
                try:
                    json.loads(values[f.name])
                except ValueError as exc:
                    raise InvalidField(name, f.name, f"invalid JSON: {exc}") from None
        elif kind == "bytes":
            n = r.unpack(_U32, f.name)
            if n > MAX_BYTES:
                raise InvalidField(name, f.name, f"{n} bytes is over the limit of {MAX_BYTES}")
            values[f.name] = bytes(r.take(n, f.name))
        elif kind == "str[]":
            count = r.unpack(_U16, f.name)
            values[f.name] = tuple(r.text(r.unpack(_U16, f.name), f.name) for _ in range(count))
        else:  # f64[]
            ndim = r.unpack(_U8, f.name)
            if ndim > MAX_ARRAY_NDIM:
                raise InvalidField(name, f.name, f"rank {ndim} over the limit of {MAX_ARRAY_NDIM}")
            shape = tuple(r.unpack(_U32, f.name) for _ in range(ndim))
            size = math.prod(shape)
            if size > MAX_ARRAY_ELEMENTS:
                raise InvalidField(name, f.name, f"{size} elements over the limit of {MAX_ARRAY_ELEMENTS}")
            raw = r.take(8 * size, f.name)
            values[f.name] = np.frombuffer(raw, dtype="<f8").reshape(shape)
    if r.pos != len(buf):
        raise DecodeError(f"{len(buf) - r.pos} trailing byte(s) after the last field", name)
    try:
        return cls(**values)  # type: ignore[return-value]
    except DecodeError:
        raise
    except (ValueError, TypeError) as exc:
        raise InvalidField(name, "*", str(exc)) from None


def check_names(values: Sequence[str], allowed: Sequence[str], what: str) -> None:
    """Helper for ``validate()``: raise ValueError unless every value is in ``allowed``."""
    for v in values:
        if v not in allowed:
            raise ValueError(f"{what} {v!r} is not one of {tuple(allowed)}")
