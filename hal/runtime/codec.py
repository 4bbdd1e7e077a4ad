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

Speed: :func:`register` compiles each message class into a :class:`Layout` once (its
header bytes, runs of fixed-size fields packed with one precompiled ``struct.Struct``,
the checks of its arrays), so that encoding, decoding and building a message never
reflect over the dataclass fields or build a dict per message.  Decoding takes the fast
path of the layout (arrays are read-only ``np.frombuffer`` views of the payload, no copy)
and, on anything it does not accept, hands the payload to the checked reader
(:func:`_decode_checked`), which names the field and the reason: a bad payload costs
more, a good one less, and both sides agree on what is valid.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from operator import attrgetter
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
    """Mixin of every message dataclass: ``SCHEMA``, ``VERSION``, ``FIELDS`` and ``LAYOUT``
    (set by :func:`register` from the fields declared with :func:`wire`), and a
    ``validate()`` hook (called by :func:`decode` and by ``__post_init__``) raising
    ``ValueError`` on values the message does not allow."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]
    FIELDS: ClassVar[tuple[Field, ...]]
    LAYOUT: ClassVar[Layout]

    def validate(self) -> None:  # pragma: no cover - default: nothing more to check
        return None

    def __post_init__(self) -> None:
        self.LAYOUT.prepare(self)

    def encode(self) -> bytes:
        return encode(self)


_REGISTRY: dict[str, type[Message]] = {}
M = TypeVar("M", bound=Message)


def register(cls: type[M]) -> type[M]:
    """Class decorator (applied above ``@dataclass``): set ``cls.FIELDS`` from the fields
    declared with :func:`wire`, in dataclass field order, compile ``cls.LAYOUT`` (a
    :class:`Layout`), and make ``cls`` decodable by :func:`decode` under ``cls.SCHEMA``."""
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
    cls.LAYOUT = layout = Layout(cls)
    if other is not None:
        _LAYOUTS.pop(other.LAYOUT.header, None)
    _REGISTRY[cls.SCHEMA] = cls
    _LAYOUTS[layout.header] = layout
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
    """Shapes, agreement of named dimensions, finiteness, the types of scalars: the checks of
    a message built locally (decoding makes the same ones as it reads); compiled per class
    by :func:`_field_check`."""
    layout = msg.LAYOUT
    dims: dict[str, int] = {}
    for name, check in layout.checks:
        check(getattr(msg, name), dims)


def _field_check(schema: str, f: Field) -> Callable[[Any, dict[str, int]], None]:
    """The check of field ``f`` of message ``schema``: ``check(value, dims)`` raises
    :class:`InvalidField`; ``dims`` collects the named dimensions seen so far."""
    name, kind, finite = f.name, f.kind, f.finite
    if kind == "f64[]":
        assert f.shape is not None
        shape, ndim = f.shape, len(f.shape)
        axes = tuple(enumerate(shape))

        def check_array(value: np.ndarray, dims: dict[str, int]) -> None:
            if value.ndim != ndim:
                raise InvalidField(schema, name, f"rank {value.ndim}, expected {ndim} (shape {shape})")
            got_shape = value.shape
            for axis, want in axes:
                got = got_shape[axis]
                if want is None:
                    continue
                if type(want) is int:
                    if want != got:
                        raise InvalidField(schema, name, f"shape {got_shape}, expected {shape}")
                elif dims.setdefault(want, got) != got:
                    raise InvalidField(schema, name, f"dimension {want!r} (axis {axis}) is {got} here but {dims[want]} elsewhere")
            if finite and value.size and not all_finite(value):
                raise InvalidField(schema, name, "holds NaN or infinite values")

        return check_array
    if kind == "f64":

        def check_float(value: Any, _dims: dict[str, int]) -> None:
            if type(value) is not float and (not isinstance(value, (int, float)) or isinstance(value, bool)):
                raise InvalidField(schema, name, f"expected a float, got {type(value).__name__}")
            if finite and not math.isfinite(value):
                raise InvalidField(schema, name, f"not finite: {value!r}")

        return check_float
    if kind in ("u64", "i64"):
        lo, hi = (0, 2**64 - 1) if kind == "u64" else (-(2**63), 2**63 - 1)

        def check_int(value: Any, _dims: dict[str, int]) -> None:
            if type(value) is not int and (not isinstance(value, (int, np.integer)) or isinstance(value, bool)):
                raise InvalidField(schema, name, f"expected an int, got {type(value).__name__}")
            if not lo <= value <= hi:
                raise InvalidField(schema, name, f"{value} outside [{lo}, {hi}]")

        return check_int
    expected_types: tuple[type, ...] = {"bool": (bool, np.bool_), "str": (str,), "json": (str,), "bytes": (bytes, bytearray, memoryview), "str[]": (tuple,)}[kind]
    what = {"bool": "a bool", "str": "a str", "json": "a str", "bytes": "bytes", "str[]": "a tuple"}[kind]

    def check_type(value: Any, _dims: dict[str, int]) -> None:
        if not isinstance(value, expected_types):
            raise InvalidField(schema, name, f"expected {what}, got {type(value).__name__}")

    return check_type


_U8 = struct.Struct("<B")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_FIXED = {"u64": struct.Struct("<Q"), "i64": struct.Struct("<q"), "f64": struct.Struct("<d"), "bool": _U8}
#: struct format letter of each fixed-size kind
_FORMAT = {"u64": "Q", "i64": "q", "f64": "d", "bool": "B"}
#: float64 arrays are written as they are in memory on a little-endian host
_LITTLE_ENDIAN = sys.byteorder == "little"

#: compiled layouts by their header bytes (magic, codec version, schema, schema version)
_LAYOUTS: dict[bytes, Layout] = {}

#: arrays up to this many elements are checked by :func:`all_finite` in Python floats
_SUM_CHECK_UP_TO = 256


def all_finite(a: np.ndarray) -> bool:
    """True when every element of the float64 array ``a`` is finite.

    Small arrays (up to :data:`_SUM_CHECK_UP_TO` elements) by the sum of their elements as
    Python floats: it is NaN or infinite as soon as one element is, and only an overflow
    makes it infinite otherwise (then the elements are checked one by one).  Three times
    cheaper than ``np.isfinite(a).all()`` on the few-element arrays of messages, and
    without numpy's floating-point warnings."""
    if a.size <= _SUM_CHECK_UP_TO and math.isfinite(sum(a.tolist() if a.ndim == 1 else a.ravel().tolist())):
        return True
    return bool(np.isfinite(a).all())


#: ``struct.Struct`` of n little-endian doubles, by n (small arrays, see :func:`_doubles_finite`)
_DOUBLES: dict[int, struct.Struct] = {}


def _doubles_finite(buf: bytes, start: int, size: int) -> bool:
    """Whether the ``size`` doubles at ``buf[start:]`` are all finite (as :func:`all_finite`,
    read straight from the payload without making an array first); raises ``struct.error``
    when the payload is too short."""
    if size > _SUM_CHECK_UP_TO:
        return bool(np.isfinite(np.frombuffer(buf, "<f8", size, start)).all())
    doubles = _DOUBLES.get(size)
    if doubles is None:
        doubles = _DOUBLES[size] = struct.Struct(f"<{size}d")
    values = doubles.unpack_from(buf, start)
    return math.isfinite(sum(values)) or bool(np.isfinite(values).all())


class _Refused(Exception):
    """Raised inside the fast decoder for anything it does not accept; the payload then goes
    to the checked reader, which says exactly what is wrong (never seen outside this module)."""


#: what makes the fast decoder hand a payload to the checked reader
_NOT_FAST = (_Refused, struct.error, ValueError, IndexError)


class _FixedRun:
    """Consecutive fixed-size fields (u64, i64, f64, bool) packed with one ``struct.Struct``."""

    def __init__(self, fields: Sequence[Field]) -> None:
        self.struct = struct.Struct("<" + "".join(_FORMAT[f.kind] for f in fields))
        names = [f.name for f in fields]
        get = attrgetter(*names)
        self.get = get if len(names) > 1 else (lambda msg: (get(msg),))
        self.finite = tuple(i for i, f in enumerate(fields) if f.kind == "f64" and f.finite)
        self.bools = tuple(i for i, f in enumerate(fields) if f.kind == "bool")

    def put(self, msg: Message, parts: list) -> None:
        parts.append(self.struct.pack(*self.get(msg)))

    def take(self, buf: bytes, pos: int, values: list) -> int:
        v = self.struct.unpack_from(buf, pos)
        for i in self.finite:
            if not math.isfinite(v[i]):
                raise _Refused
        if self.bools:
            v = list(v)
            for i in self.bools:
                if v[i] > 1:
                    raise _Refused
                v[i] = v[i] == 1
        values.extend(v)
        return pos + self.struct.size


class _Segment:
    """One variable-size field: ``put`` appends its encoded parts, ``take`` reads it."""

    def __init__(self, field: Field) -> None:
        self.get = attrgetter(field.name)


class _Text(_Segment):
    """A ``str`` or ``json`` field: u32 length + UTF-8."""

    def __init__(self, field: Field) -> None:
        super().__init__(field)
        self.json = field.kind == "json"

    def put(self, msg: Message, parts: list) -> None:
        raw = self.get(msg).encode()
        parts.append(_U32.pack(len(raw)))
        parts.append(raw)

    def take(self, buf: bytes, pos: int, values: list) -> int:
        start = pos + 4
        end = start + _U32.unpack_from(buf, pos)[0]
        if end > len(buf):
            raise _Refused
        text = buf[start:end].decode()
        if self.json:
            json.loads(text)
        values.append(text)
        return end


class _Bytes(_Segment):
    """A ``bytes`` field: u32 length + the bytes (decoded as ``bytes``, one copy)."""

    def put(self, msg: Message, parts: list) -> None:
        raw = self.get(msg)
        if type(raw) is not bytes:
            raw = bytes(raw)
        parts.append(_U32.pack(len(raw)))
        parts.append(raw)

    def take(self, buf: bytes, pos: int, values: list) -> int:
        start = pos + 4
        n = _U32.unpack_from(buf, pos)[0]
        end = start + n
        if n > MAX_BYTES or end > len(buf):
            raise _Refused
        values.append(buf[start:end])
        return end


class _StrList(_Segment):
    """A ``str[]`` field: u16 count + (u16 length + UTF-8) each."""

    def put(self, msg: Message, parts: list) -> None:
        items = self.get(msg)
        parts.append(_U16.pack(len(items)))
        for s in items:
            raw = s.encode()
            parts.append(_U16.pack(len(raw)))
            parts.append(raw)

    def take(self, buf: bytes, pos: int, values: list) -> int:
        count = _U16.unpack_from(buf, pos)[0]
        pos += 2
        items = []
        for _ in range(count):
            start = pos + 2
            end = start + _U16.unpack_from(buf, pos)[0]
            if end > len(buf):
                raise _Refused
            items.append(buf[start:end].decode())
            pos = end
        values.append(tuple(items))
        return pos


class _Array(_Segment):
    """An ``f64[]`` field: u8 rank + u32 per dimension (one precompiled ``struct.Struct``)
    + float64 data, decoded as a read-only ``np.frombuffer`` view of the payload."""

    def __init__(self, field: Field) -> None:
        assert field.shape is not None
        super().__init__(field)
        self.ndim = len(field.shape)
        self.head = struct.Struct("<B" + "I" * self.ndim)
        self.fixed_axes = tuple((axis, want) for axis, want in enumerate(field.shape) if isinstance(want, int))
        self.finite = field.finite

    def put(self, msg: Message, parts: list) -> None:
        a = self.get(msg)  # C-contiguous float64: made so by Layout.prepare or by decoding
        if not _LITTLE_ENDIAN:
            a = a.astype("<f8")
        parts.append(self.head.pack(self.ndim, *a.shape))
        parts.append(a.data)

    def take(self, buf: bytes, pos: int, values: list) -> int:
        head = self.head.unpack_from(buf, pos)
        if head[0] != self.ndim:
            raise _Refused
        shape = head[1:]
        for axis, want in self.fixed_axes:
            if shape[axis] != want:
                raise _Refused
        size = shape[0] if self.ndim == 1 else math.prod(shape)
        if size > MAX_ARRAY_ELEMENTS:
            raise _Refused
        start = pos + self.head.size
        if self.finite and size and not _doubles_finite(buf, start, size):
            raise _Refused
        a = np.frombuffer(buf, "<f8", size, start)  # ValueError when the payload is short
        if self.ndim != 1:
            a = a.reshape(shape)
        values.append(a)
        return start + 8 * size


#: most :class:`_WholePlan` kept per message type (payload lengths seen)
_MAX_PLANS = 16


class _WholePlan:
    """Every number of one payload length of a message made of numbers only (see
    ``Layout.plannable``) read by one precompiled ``struct.Struct``: the fixed-size fields,
    the rank and dimensions of each array (compared with the plan's ``shapes``, those of the
    valid payload that made the plan) and the array elements (checked finite all at once,
    then given as read-only ``np.frombuffer`` views of the payload)."""

    def __init__(self, layout: Layout, shapes: list[tuple[int, ...]]) -> None:
        fmt = ["<"]
        #: per field, in field order: (index of its value in the unpacked tuple, None) for a
        #: fixed-size field; (byte offset in the payload, shape) for an array
        self.fields: list[tuple[int, tuple[int, ...] | None]] = []
        #: (first index, expected values) of each array's rank and dimensions
        self.heads: list[tuple[int, tuple[int, ...]]] = []
        index, offset = 0, len(layout.header)
        arrays = iter(shapes)
        for segment in layout.segments:
            if type(segment) is _FixedRun:
                n = len(segment.struct.format) - 1
                fmt.append(segment.struct.format[1:])
                self.fields.extend((index + k, None) for k in range(n))
                index += n
                offset += segment.struct.size
                continue
            shape = next(arrays)
            size = math.prod(shape)
            head = (len(shape), *shape)
            fmt.append(f"B{'I' * len(shape)}{size}d")
            self.heads.append((index, head))
            offset += 1 + 4 * len(shape)
            self.fields.append((offset, shape))
            index += len(head) + size
            offset += 8 * size
        self.struct = struct.Struct("".join(fmt))
        assert len(layout.header) + self.struct.size == offset

    def take(self, buf: bytes) -> list | None:
        """The field values of ``buf`` (of the plan's length), or None when its arrays have
        other shapes or a number is not finite (the field-by-field reader then decides)."""
        v = self.struct.unpack_from(buf, len(buf) - self.struct.size)
        for index, head in self.heads:
            if v[index : index + len(head)] != head:
                return None
        if not math.isfinite(sum(v)):
            return None
        values = []
        for where, shape in self.fields:
            if shape is None:
                values.append(v[where])
            elif len(shape) == 1:
                values.append(np.frombuffer(buf, "<f8", shape[0], where))
            else:
                values.append(np.frombuffer(buf, "<f8", math.prod(shape), where).reshape(shape))
        return values


_SEGMENTS = {"str": _Text, "json": _Text, "bytes": _Bytes, "str[]": _StrList, "f64[]": _Array}


class Layout:
    """The wire layout of one registered message class, compiled once by :func:`register`.

    ``header``: the payload's first bytes (magic, codec version, schema, schema version);
    ``segments``: the fields in order, consecutive fixed-size ones merged into one
    ``struct.Struct``.  :meth:`decode` is the fast path of :func:`decode`, :meth:`prepare`
    the ``__post_init__`` of every message (arrays stored as read-only float64 copies, the
    same checks as on decoding, then ``validate()``)."""

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        schema = cls.SCHEMA.encode()
        self.header = MAGIC + bytes((CODEC_VERSION, len(schema))) + schema + _U16.pack(cls.VERSION)
        self.names = tuple(f.name for f in cls.FIELDS)
        segments: list = []
        run: list[Field] = []
        for f in cls.FIELDS:
            if f.kind in _FIXED:
                run.append(f)
                continue
            if run:
                segments.append(_FixedRun(run))
                run = []
            segments.append(_SEGMENTS[f.kind](f))
        if run:
            segments.append(_FixedRun(run))
        self.segments = tuple(segments)
        self.arrays = tuple(f.name for f in cls.FIELDS if f.kind == "f64[]")
        self.array_indices = tuple(i for i, f in enumerate(cls.FIELDS) if f.kind == "f64[]")
        self.str_lists = tuple(f.name for f in cls.FIELDS if f.kind == "str[]")
        self.bools = tuple(f.name for f in cls.FIELDS if f.kind == "bool")
        self.checks = tuple((f.name, _field_check(cls.SCHEMA, f)) for f in cls.FIELDS)
        #: the message can carry bulk data (a ``bytes`` field: an image)
        self.bulk = any(f.kind == "bytes" for f in cls.FIELDS)
        # named dimensions: (index of the first field, axis) and the others that must agree
        groups: dict[str, list[tuple[int, int]]] = {}
        for i, f in enumerate(cls.FIELDS):
            for axis, want in enumerate(f.shape or ()):
                if isinstance(want, str):
                    groups.setdefault(want, []).append((i, axis))
        self.dim_groups = tuple((g[0], tuple(g[1:])) for g in groups.values() if len(g) > 1)
        #: build decoded messages without calling ``__init__`` (unless the class has its own
        #: ``__post_init__``): the fast path has made every check ``prepare`` would make
        self.direct = cls.__post_init__ is Message.__post_init__
        #: messages made only of finite numbers (fixed-size fields but bools, and finite
        #: float64 arrays) are read with one :class:`_WholePlan` per payload length
        self.plannable = any(type(g) is _Array for g in self.segments) and all(
            (type(g) is _FixedRun and not g.bools and len(g.finite) == g.struct.format.count("d"))
            or (type(g) is _Array and g.finite)
            for g in self.segments
        )
        #: :class:`_WholePlan` by payload length [bytes] (at most :data:`_MAX_PLANS`)
        self.plans: dict[int, _WholePlan] = {}

    def encode_parts(self, msg: Message) -> list:
        """The payload of ``msg`` as a list of bytes-like parts (their concatenation)."""
        parts: list = [self.header]
        for segment in self.segments:
            segment.put(msg, parts)
        return parts

    def decode(self, buf: bytes) -> Message:
        """The message of payload ``buf`` (which starts with :attr:`header`); raises one of
        :data:`_NOT_FAST` on anything not exactly valid (the checked reader then says why).

        A payload of a length already decoded is read by that length's :class:`_WholePlan`
        (one ``struct`` unpack for every number of the message) when its array shapes are
        those of the plan; any other goes field by field, and a valid one then makes the
        plan of its length."""
        plan = self.plans.get(len(buf))
        values = plan.take(buf) if plan is not None else None
        if values is None:
            values = self._take_segments(buf)
            if self.plannable and plan is None and len(self.plans) < _MAX_PLANS:
                self.plans[len(buf)] = _WholePlan(self, [values[i].shape for i in self.array_indices])
        return self._build(values)

    def _take_segments(self, buf: bytes) -> list:
        """The field values of ``buf``, read segment by segment, dimensions checked."""
        pos = len(self.header)
        values: list = []
        for segment in self.segments:
            pos = segment.take(buf, pos, values)
        if pos != len(buf):
            raise _Refused
        for (i0, axis0), others in self.dim_groups:
            n = values[i0].shape[axis0]
            for i, axis in others:
                if values[i].shape[axis] != n:
                    raise _Refused
        return values

    def _build(self, values: list) -> Message:
        """The message of checked field ``values`` (in field order), then ``validate()``."""
        if not self.direct:
            return self.cls(*values)
        msg = object.__new__(self.cls)
        msg.__dict__.update(zip(self.names, values))
        msg.validate()
        return msg

    def prepare(self, msg: Message) -> None:
        """``__post_init__`` of a message built locally: arrays as read-only float64 copies
        (a frozen message is really frozen), ``str[]`` as tuples, numpy bools as bools, then
        the checks of :func:`_check_values` and the message's ``validate()``."""
        setattr_ = object.__setattr__
        for name in self.arrays:
            a = np.array(getattr(msg, name), dtype=np.float64, order="C")
            a.setflags(write=False)
            setattr_(msg, name, a)
        for name in self.str_lists:
            setattr_(msg, name, tuple(str(s) for s in getattr(msg, name)))
        _check_values(msg)
        for name in self.bools:  # after the check: np.bool_ is accepted, struct packs bool
            value = getattr(msg, name)
            if type(value) is not bool:
                setattr_(msg, name, bool(value))
        msg.validate()


def encode(msg: Message) -> bytes:
    """Serialise ``msg`` (a registered message dataclass) to bytes."""
    return b"".join(msg.LAYOUT.encode_parts(msg))


def encode_parts(msg: Message) -> list:
    """The payload of ``msg`` as bytes-like parts, for a writer that copies them into a
    buffer of its own (a shared-memory segment) instead of joining them."""
    return msg.LAYOUT.encode_parts(msg)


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
    exactly a valid message (of type ``expected`` when given).

    Arrays of the message are read-only views of the payload (``bytes``; any other buffer
    is copied once into one)."""
    buf = payload if type(payload) is bytes else bytes(payload)
    if len(buf) > 3:
        layout = _LAYOUTS.get(buf[: 6 + buf[3]])
        if layout is not None:
            if expected is not None and layout.cls is not expected:
                raise WrongMessageType(layout.cls.SCHEMA, expected.SCHEMA)
            try:
                return layout.decode(buf)  # type: ignore[return-value]
            except _NOT_FAST:
                pass
    return _decode_checked(buf, expected)


def _decode_checked(payload: bytes, expected: type[M] | None = None) -> M:
    """The checked reader: :func:`decode` field by field, naming the field and the reason of
    the first thing wrong (:class:`DecodeError`); also loads the message modules of the
    entry points when the schema is not registered yet."""
    buf = memoryview(payload)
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
