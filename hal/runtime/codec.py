"""The one wire codec of vservo messages: a small binary header, then the fields in order.

Every message type is a frozen dataclass (owned by the program that publishes it) that
declares ``SCHEMA`` (a dotted name), ``VERSION`` (an int, bumped on any layout change) and
its fields once each, with their wire kind: ``seq: int = wire("u64")``.  :func:`register`
derives ``FIELDS`` (a tuple of :class:`Field`, in dataclass field order) from them.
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

Speed: :func:`register` compiles each message class into a :class:`Layout` once (its
header bytes, runs of fixed-size fields packed with one precompiled ``struct.Struct``,
the checks of its arrays), so that encoding, decoding and building a message never
reflect over the dataclass fields or build a dict per message.  A message of numbers,
texts and float64 arrays (no ``bytes``, no ``str[]``) goes further, because a hop's codec
work runs after milliseconds of sleep, on cold caches, where every Python and numpy call
counts: for each *signature* (text lengths, array shapes) a :class:`_Plan` places every
field at a fixed offset, and functions generated from the class's fields (its
``__init__``, see :func:`_init_source`, and the plan's ``take``; their names bound as
closure variables, see :func:`_compile`) check the values in straight-line code.  The
build joins the header, the packed numbers, the plan's prefixes and the arrays' memory as
it is (no Python float made of them); ``take`` reads the numbers and prefixes with one
``unpack_from``, the arrays' data skipped; both test the finiteness of every number at
once on the payload's bits (:func:`_nonfinite_bits`, exact).  A message built so keeps its
payload (its arrays are read-only ``np.ndarray`` views of it) and :meth:`Message.encode`
returns it.  Both fast paths only accelerate: on anything they do not accept, building
falls back to :meth:`Layout.prepare` and decoding to the segments, then to the checked
reader (:func:`_decode_checked`), which name the field and the reason: a bad message
costs more, a good one less, and every path agrees on what is valid (the tests hold them
to it).
"""

from __future__ import annotations

import dataclasses
import inspect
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
#: Bounds the message types share [bytes of UTF-8]: an id (a controller's is its Zenoh
#: session id, 32 hex digits), a name (a state, a mode, a program, a task), a diagnostic
#: text (a stop reason, an error: declared ``clip=True``).
MAX_ID_BYTES = 64
MAX_NAME_BYTES = 64
MAX_TEXT_BYTES = 1024

KINDS = ("u64", "i64", "f64", "bool", "str", "json", "bytes", "str[]", "f64[]")
#: the kinds of variable length besides ``f64[]`` (each declares ``max_len``)
_TEXT_KINDS = ("str", "json", "bytes", "str[]")
#: what ends a text cut to its bound (``clip=True`` fields, see :func:`clip_utf8`)
CLIP_MARK = "…"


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


class OversizeMessage(DecodeError):
    """A payload of ``size`` bytes, over the ``max_size`` [bytes] of message type ``schema``
    (the largest its declared bounds allow): refused before it is read."""

    def __init__(self, schema: str, size: int, max_size: int) -> None:
        self.size = size
        self.max_size = max_size
        super().__init__(f"payload of {size} bytes over the largest of this type ({max_size} bytes)", schema)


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
    :param max_len: the bound of a field of variable size (required for them, see the
        module docstring's table): ``str`` / ``json`` the UTF-8 length [bytes], ``bytes``
        the length [bytes], ``str[]`` each item's UTF-8 length [bytes], ``f64[]`` the length
        of each axis its shape does not fix [elements] (none when every axis is an int).
    :param max_items: for ``str[]``: the most items.
    :param clip: for ``str``: a message built locally cuts a longer text to ``max_len``
        (a diagnostic text) instead of refusing it; decoding refuses it all the same.
    """

    name: str
    kind: str
    shape: tuple[int | str | None, ...] | None = None
    finite: bool = True
    max_len: int | None = None
    max_items: int | None = None
    clip: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown field kind {self.kind!r}; known: {KINDS}")
        if (self.kind == "f64[]") != (self.shape is not None):
            raise ValueError(f"field {self.name!r}: shape is given for f64[] fields and only them")
        variable = self.kind in _TEXT_KINDS or (self.shape is not None and any(type(a) is not int for a in self.shape))
        if variable != (self.max_len is not None):
            what = "a field of variable size declares its bound, max_len=" if variable else "max_len is the bound of a field of variable size, not of"
            raise ValueError(f"field {self.name!r}: {what} ({self.kind}{'' if self.shape is None else f' of shape {self.shape}'})")
        if self.max_len is not None and not (type(self.max_len) is int and self.max_len >= 1):
            raise ValueError(f"field {self.name!r}: max_len must be a positive int, got {self.max_len!r}")
        if (self.kind == "str[]") != (self.max_items is not None) or (self.max_items is not None and not (type(self.max_items) is int and self.max_items >= 1)):
            raise ValueError(f"field {self.name!r}: a str[] field (and only one) declares max_items, a positive int")
        if self.clip and self.kind != "str":
            raise ValueError(f"field {self.name!r}: clip is for str fields")
        wire_max = {"bytes": MAX_BYTES, "str[]": 0xFFFF}.get(self.kind)
        if wire_max is not None and (self.max_len > wire_max or (self.max_items or 0) > 0xFFFF):
            raise ValueError(f"field {self.name!r}: a bound over what the wire format holds ({wire_max})")
        if self.shape is not None and self.max_elements > MAX_ARRAY_ELEMENTS:
            raise ValueError(f"field {self.name!r}: up to {self.max_elements} elements, over MAX_ARRAY_ELEMENTS ({MAX_ARRAY_ELEMENTS})")

    @property
    def max_elements(self) -> int:
        """``f64[]``: the most elements the field's shape and bound allow."""
        assert self.shape is not None
        return math.prod(a if type(a) is int else self.max_len for a in self.shape)  # type: ignore[misc]

    @property
    def max_size(self) -> int:
        """[bytes] the largest encoding of the field (module docstring's layout)."""
        if self.kind in _FORMAT:
            return _FIXED[self.kind].size
        if self.kind == "str[]":
            return 2 + self.max_items * (2 + self.max_len)  # type: ignore[operator]
        if self.kind == "f64[]":
            return 1 + 4 * len(self.shape) + 8 * self.max_elements  # type: ignore[arg-type]
        return 4 + self.max_len  # type: ignore[operator]

    def over(self, length: int) -> bool:
        """Whether ``length`` (a text's or byte string's, an item's, an axis's) is over
        :attr:`max_len`."""
        return length > self.max_len  # type: ignore[operator]


#: Key of the dataclass field metadata holding a field's wire declaration (see :func:`wire`).
WIRE_METADATA = "vservo.wire"


def wire(
    kind: str,
    shape: Sequence[int | str | None] | None = None,
    *,
    finite: bool = True,
    max_len: int | None = None,
    max_items: int | None = None,
    clip: bool = False,
    default: Any = dataclasses.MISSING,
) -> Any:
    """Declare a message dataclass field and its wire layout in one go::

        seq: int = wire("u64")
        controller_id: str = wire("str", max_len=64)
        positions: np.ndarray = wire("f64[]", ("n",), max_len=64)
        source_stamp: float = wire("f64", default=0.0)

    ``kind``, ``shape``, ``finite``, ``max_len``, ``max_items`` and ``clip`` are those of
    :class:`Field` (checked by :func:`register`, which builds the class's ``FIELDS`` from
    them); ``default`` is the dataclass default, if any."""
    spec = {"kind": kind, "shape": None if shape is None else tuple(shape), "finite": finite, "max_len": max_len, "max_items": max_items, "clip": clip}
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
    #: the payload of a message built by a :class:`_Plan` (by the generated ``__init__``:
    #: an instance attribute then, not a field), which :meth:`encode` returns as it is
    _payload: ClassVar[bytes | None] = None

    def validate(self) -> None:  # pragma: no cover - default: nothing more to check
        return None

    def __post_init__(self) -> None:
        self.LAYOUT.prepare(self)

    def encode(self) -> bytes:
        """The payload of this message (see :func:`encode`)."""
        payload = self._payload
        return payload if payload is not None else b"".join(self.LAYOUT.encode_parts(self))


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
    if layout.init is not None:
        cls.__init__ = layout.init  # type: ignore[method-assign]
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


#: [lo, hi] of the integer kinds (the values their 8 bytes hold)
_INT_RANGES = {"u64": (0, 2**64 - 1), "i64": (-(2**63), 2**63 - 1)}


def _field_check(schema: str, f: Field) -> Callable[[Any, dict[str, int]], None]:
    """The check of field ``f`` of message ``schema``: ``check(value, dims)`` raises
    :class:`InvalidField`; ``dims`` collects the named dimensions seen so far."""
    name, kind, finite = f.name, f.kind, f.finite
    if kind == "f64[]":
        assert f.shape is not None
        shape, ndim, max_len = f.shape, len(f.shape), f.max_len
        axes = tuple(enumerate(shape))

        def check_array(value: np.ndarray, dims: dict[str, int]) -> None:
            if value.ndim != ndim:
                raise InvalidField(schema, name, f"rank {value.ndim}, expected {ndim} (shape {shape})")
            got_shape = value.shape
            for axis, want in axes:
                got = got_shape[axis]
                if type(want) is not int and got > max_len:  # type: ignore[operator]
                    raise InvalidField(schema, name, f"axis {axis} of length {got} over the bound of {max_len}")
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
        lo, hi = _INT_RANGES[kind]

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

    if kind == "bool":
        return check_type
    bound = f.max_len

    def check_bounded(value: Any, dims: dict[str, int]) -> None:
        check_type(value, dims)
        if kind == "str[]":
            if len(value) > f.max_items:  # type: ignore[operator]
                raise InvalidField(schema, name, f"{len(value)} items over the bound of {f.max_items}")
            longest = max(map(_utf8_length, value), default=0)
            if longest > bound:  # type: ignore[operator]
                raise InvalidField(schema, name, f"an item of {longest} bytes over the bound of {bound}")
            return
        length = _utf8_length(value) if kind != "bytes" else len(value) if not isinstance(value, memoryview) else value.nbytes
        if length > bound:  # type: ignore[operator]
            raise InvalidField(schema, name, f"{length} bytes over the bound of {bound}")

    return check_bounded


def _utf8_length(text: str) -> int:
    """[bytes] the UTF-8 length of ``text`` (its length when ASCII, without encoding it)."""
    return len(text) if text.isascii() else len(text.encode("utf-8", "surrogatepass"))


def clip_utf8(text: str, max_bytes: int) -> str:
    """``text`` if its UTF-8 is at most ``max_bytes`` long, else its longest start that is,
    :data:`CLIP_MARK` included (a ``clip=True`` field of a message built locally)."""
    if _utf8_length(text) <= max_bytes:
        return text
    room = max_bytes - len(CLIP_MARK.encode())
    return text.encode("utf-8", "surrogatepass")[: max(room, 0)].decode("utf-8", "ignore") + CLIP_MARK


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
        self.max_len = field.max_len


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
        n = _U32.unpack_from(buf, pos)[0]
        end = start + n
        if n > self.max_len or end > len(buf):
            raise _Refused
        raw = buf[start:end]
        values.append(_json_text(raw) if self.json else raw.decode())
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
        if n > self.max_len or end > len(buf):
            raise _Refused
        values.append(buf[start:end])
        return end


class _StrList(_Segment):
    """A ``str[]`` field: u16 count + (u16 length + UTF-8) each."""

    def __init__(self, field: Field) -> None:
        super().__init__(field)
        self.max_items = field.max_items

    def put(self, msg: Message, parts: list) -> None:
        items = self.get(msg)
        parts.append(_U16.pack(len(items)))
        for s in items:
            raw = s.encode()
            parts.append(_U16.pack(len(raw)))
            parts.append(raw)

    def take(self, buf: bytes, pos: int, values: list) -> int:
        count = _U16.unpack_from(buf, pos)[0]
        if count > self.max_items:
            raise _Refused
        pos += 2
        items = []
        for _ in range(count):
            start = pos + 2
            n = _U16.unpack_from(buf, pos)[0]
            end = start + n
            if n > self.max_len or end > len(buf):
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
        #: the axes the shape does not fix, each at most ``max_len`` long
        self.bounded_axes = tuple(axis for axis, want in enumerate(field.shape) if not isinstance(want, int))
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
        for axis in self.bounded_axes:
            if shape[axis] > self.max_len:
                raise _Refused
        size = shape[0] if self.ndim == 1 else math.prod(shape)
        start = pos + self.head.size
        if self.finite and size and not _doubles_finite(buf, start, size):
            raise _Refused
        a = np.frombuffer(buf, "<f8", size, start)  # ValueError when the payload is short
        if self.ndim != 1:
            a = a.reshape(shape)
        values.append(a)
        return start + 8 * size


#: most :class:`_Plan` kept per message type (signatures seen)
_MAX_PLANS = 16
#: name of the instance attribute holding the payload of a message built by a :class:`_Plan`
#: (see :meth:`Message.encode`)
_PAYLOAD = "_payload"
_F8 = np.dtype(np.float64)


def _json_text(raw: bytes) -> str:
    """The text of a ``json`` field read by a :class:`_Plan`: UTF-8 that parses as JSON."""
    text = raw.decode()
    json.loads(text)
    return text


def _compile(source: str, name: str, bound: dict[str, Any]) -> Callable:
    """The function ``name`` defined by ``source`` (generated code), the names of ``bound``
    bound as closure variables: read like locals, not looked up in a globals dict (a
    generated function runs after milliseconds of sleep, on cold caches, where each lookup
    counts)."""
    indented = "\n".join(f"    {line}" for line in source.splitlines())
    factory = f"def make({', '.join(bound)}):\n{indented}\n    return {name}"
    namespace: dict[str, Any] = {}
    exec(factory, namespace)  # noqa: S102 - generated from a message class's own field declarations
    return namespace["make"](**bound)


def _nonfinite_bits(offsets: Sequence[int]) -> tuple[int, int, int]:
    """``(exponents, carries, signs)``: the masks that find a NaN or an infinity among the
    float64 numbers at byte ``offsets`` of a payload read as one little-endian integer
    ``x``: ``((x & exponents) + carries) & signs`` is zero exactly when all are finite.

    IEEE 754 binary64: a number is NaN or infinite exactly when its 11 exponent bits (52 to
    62) are all ones; adding one at bit 52 to the exponent alone carries into bit 63 (the
    sign, masked out) exactly then, and never further.  One exact test of every number at
    once, without making a Python float or a numpy array of them."""
    exponents = carries = signs = 0
    for offset in offsets:
        bit = 8 * offset
        exponents |= 0x7FF << (bit + 52)
        carries |= 1 << (bit + 52)
        signs |= 1 << (bit + 63)
    return exponents, carries, signs


class _Plan:
    """One *signature* of a message type: the UTF-8 length [bytes] of each text field and the
    shape of each array, in field order (see ``Layout.plannable``).  Every field then sits at
    a fixed place of a payload of :attr:`size` bytes: its numbers and prefixes are read by
    one precompiled ``struct.Struct``, its arrays are views of it, and whether every number
    of a finite field is finite is one exact test of its bits (:attr:`nonfinite_bits`, see
    :func:`_nonfinite_bits`).

    :attr:`take` is a function generated for the signature (as ``dataclasses`` generates
    ``__init__``): one ``unpack_from`` of the payload's numbers, texts and prefixes (the
    arrays' data skipped), then the checks of the field-by-field reader in straight-line
    code (the prefixes equal the plan's, bool bytes 0 or 1, every number of a finite field
    finite, UTF-8 and JSON valid), then the message without ``__init__`` (arrays as
    read-only ``np.ndarray`` views of the payload) and its ``validate()``.  ``take``
    returns None on anything else (another signature of the same length, a value to
    refuse) or raises ``ValueError`` (invalid UTF-8 or JSON, a value ``validate()``
    refuses): the field-by-field reader then decides.

    The generated ``__init__`` (see :func:`_init_source`) writes a payload of the plan by
    joining the packed numbers, :attr:`prefixes` and the texts' and arrays' bytes.
    """

    def __init__(self, layout: Layout, signature: tuple) -> None:
        fmt: list[str] = []
        #: [bytes] offset of each array's data in the payload, and its shape, in field order
        self.offsets: list[int] = []
        self.shapes: list[tuple[int, ...]] = []
        #: the length or dimension prefix of each text and array, in field order (constant
        #: for the signature)
        self.prefixes: list[bytes] = []
        refused: list[str] = []  # conditions on the unpacked tuple ``v`` that refuse a payload
        finite: list[int] = []  # [bytes] offsets of the numbers that must be finite
        finite_scalars: list[int] = []  # their indices in ``v``, for the f64 fields
        finite_arrays = False
        values: list[str] = []  # source of each field's decoded value
        index, offset = 0, len(layout.header)
        variable = iter(signature)
        for f in layout.cls.FIELDS:
            if f.kind in _FORMAT:
                fmt.append(_FORMAT[f.kind])
                value = f"v[{index}]"
                if f.kind == "bool":
                    refused.append(f"v[{index}] > 1")
                    value = f"v[{index}] == 1"
                elif f.kind == "f64" and f.finite:
                    finite.append(offset)
                    finite_scalars.append(index)
                index += 1
                offset += _FIXED[f.kind].size
            elif f.kind == "f64[]":
                shape = next(variable)
                size = math.prod(shape)
                prefix = struct.Struct(f"<B{'I' * len(shape)}")
                self.prefixes.append(prefix.pack(len(shape), *shape))
                fmt.append(f"B{'I' * len(shape)}{8 * size}x")
                refused += [f"v[{index + k}] != {want}" for k, want in enumerate((len(shape), *shape))]
                index += 1 + len(shape)
                offset += prefix.size
                self.offsets.append(offset)
                self.shapes.append(tuple(shape))
                value = f"ndarray({tuple(shape)}, F8, buf, {offset})"
                if f.finite:
                    finite += range(offset, offset + 8 * size, 8)
                    finite_arrays = True
                offset += 8 * size
            else:  # str, json
                length = next(variable)
                self.prefixes.append(_U32.pack(length))
                fmt.append(f"I{length}s")
                refused.append(f"v[{index}] != {length}")
                value = f"json_text(v[{index + 1}])" if f.kind == "json" else f"v[{index + 1}].decode()"
                index += 2
                offset += 4 + length
            values.append(f"d[{f.name!r}] = {value}")
        unpack = struct.Struct(f"<{''.join(fmt)}")
        #: [bytes] the payload length of this signature
        self.size = len(layout.header) + unpack.size
        assert self.size == offset
        #: the masks of :func:`_nonfinite_bits` for every number of the payload that must be
        #: finite (all zero when none must)
        self.nonfinite_bits = _nonfinite_bits(finite)
        lines = ["def take(buf):", f"    v = unpack_from(buf, {len(layout.header)})"]
        if refused:
            lines += [f"    if {' or '.join(refused)}:", "        return None"]
        if finite_arrays:
            lines += ['    if ((from_bytes(buf, "little") & EXPONENTS) + CARRIES) & SIGNS:', "        return None"]
        elif finite_scalars:  # a few numbers: each tested, not the whole payload's bits
            lines += [f"    if not ({' and '.join(f'isfinite(v[{i}])' for i in finite_scalars)}):", "        return None"]
        lines += [
            "    msg = new(cls)",
            "    d = msg.__dict__",
            f"    {'; '.join(values)}",
            "    msg.validate()",
            "    return msg",
        ]
        exponents, carries, signs = self.nonfinite_bits
        namespace = {
            "unpack_from": unpack.unpack_from, "isfinite": math.isfinite, "from_bytes": int.from_bytes, "EXPONENTS": exponents, "CARRIES": carries, "SIGNS": signs,
            "new": object.__new__, "cls": layout.cls, "ndarray": np.ndarray, "F8": _F8, "json_text": _json_text,
        }
        #: the source of :attr:`take` (for reading and for the tests)
        self.source = "\n".join(lines)
        self.take: Callable[[bytes], Message | None] = _compile(self.source, "take", namespace)


#: names the generated ``__init__`` uses itself (and ``n_``, ``s_``, ``r_`` + a field's
#: name, ``pack_`` + a number), builtins included: a message with a field of one of these
#: names keeps the dataclass ``__init__`` (and the generic checks)
_GENERATED_NAMES = frozenset(
    {"self", "d", "key", "plan", "payload", "prefixes", "offsets", "shapes", "exponents", "carries", "signs"}
    | {"ndarray", "F8", "from_bytes", "isfinite", "HEADER", "keyed", "plan_for_key", "prepare", "join"}
    | {"type", "int", "float", "bool", "str", "len", "TypeError"}
)


def _init_source(layout: Layout) -> tuple[str, dict[str, Callable[..., bytes]]]:
    """Source of the ``__init__`` of ``layout.cls`` (a plannable message type), generated from
    its fields, with the dataclass's parameters and defaults (``default_<name>``), and the
    ``pack_<i>`` it calls (the ``struct.Struct`` packers of the runs of numbers between the
    texts and arrays).

    It stores the fields, then, when every value already has its wire type (exact ``int``
    in range, ``float``, ``bool``, ``str``, float64 ``np.ndarray`` of the declared rank),
    takes the :class:`_Plan` of the values' sizes (whose shapes :meth:`Layout.plan_for`
    has checked) and writes the payload by joining the header, the packed numbers, the
    plan's :attr:`~_Plan.prefixes`, the texts' UTF-8 and the arrays' memory as it is
    (C-contiguous little-endian float64: no Python float is made of them).  When every
    number of a finite field is finite (one test of the payload's bits, see
    :func:`_nonfinite_bits`), it makes the arrays read-only views of the payload, keeps it
    for :meth:`Message.encode` and calls ``validate()``; on anything else (an array not
    C-contiguous, a number not finite), :meth:`Layout.prepare` (the generic
    ``__post_init__``, which raises the specific errors)."""
    fields = layout.cls.FIELDS
    accepted, prepared, key, arrays, parts = [], [], [], [], ["HEADER"]
    packers: dict[str, Callable[..., bytes]] = {}
    run_format: list[str] = []
    run_values: list[str] = []
    prefixes = 0

    def end_run() -> None:
        if run_format:
            name = f"pack_{len(packers)}"
            packers[name] = struct.Struct("<" + "".join(run_format)).pack
            parts.append(f"{name}({', '.join(run_values)})")
            run_format.clear()
            run_values.clear()

    for f in fields:
        x = f.name  # the parameter
        if f.kind in _FORMAT:
            if f.kind in ("u64", "i64"):
                lo, hi = _INT_RANGES[f.kind]
                accepted.append(f"type({x}) is int and {lo} <= {x} <= {hi}")
            else:
                accepted.append(f"type({x}) is {'float' if f.kind == 'f64' else 'bool'}")
            run_format.append(_FORMAT[f.kind])
            run_values.append(x)
            continue
        end_run()
        parts.append(f"prefixes[{prefixes}]")
        prefixes += 1
        if f.kind == "f64[]":
            assert f.shape is not None
            ndim = len(f.shape)
            accepted.append(f"type({x}) is ndarray and {x}.dtype is F8 and {x}.ndim == {ndim}")
            if ndim == 1:
                prepared.append(f"n_{x} = len({x})")
                key.append(f"n_{x}")
            else:
                prepared.append(f"s_{x} = {x}.shape")
                key.append(f"s_{x}")
            parts.append(x)
            arrays.append(f"d[{x!r}] = ndarray(shapes[{len(arrays)}], F8, payload, offsets[{len(arrays)}])")
        else:  # str, json
            accepted.append(f"type({x}) is str")
            prepared.append(f"r_{x} = {x}.encode()")
            key.append(f"len(r_{x})")
            parts.append(f"r_{x}")
    end_run()
    finite_arrays = any(f.finite and f.kind == "f64[]" for f in fields)
    if finite_arrays:  # every number of a finite field, by the payload's bits
        finite = ' and not ((from_bytes(payload, "little") & exponents) + carries) & signs'
    else:  # a few numbers: each tested, not the whole payload's bits
        finite = "".join(f" and isfinite({f.name})" for f in fields if f.finite and f.kind == "f64")
    defaults = {f.name: f.default for f in dataclasses.fields(layout.cls)}
    parameters = [f.name if defaults[f.name] is dataclasses.MISSING else f"{f.name}=default_{f.name}" for f in fields]
    lines = [
        f"def __init__(self, {', '.join(parameters)}):",
        "    d = self.__dict__",
        "    " + "; ".join(f"d[{f.name!r}] = {f.name}" for f in fields),
        f"    if {' and '.join(accepted)}:",
        *(f"        {line}" for line in prepared),
        f"        key = ({', '.join(key)}{',' if len(key) == 1 else ''})",
        "        plan = keyed.get(key) or plan_for_key(key)",
        "        if plan is not None:",
        *(["            prefixes = plan.prefixes"] if prefixes else []),
        "            try:",
        f"                payload = join(({', '.join(parts)}))",
        "            except TypeError:  # an array not C-contiguous: the generic build copies it",
        "                payload = None",
        *(["            exponents, carries, signs = plan.nonfinite_bits"] if finite_arrays else []),
        f"            if payload is not None{finite}:",
        *(["                offsets = plan.offsets", "                shapes = plan.shapes"] if arrays else []),
        *(f"                {line}" for line in arrays),
        f"                d[{_PAYLOAD!r}] = payload",
        "                self.validate()",
        "                return",
        "    prepare(self)",
    ]
    return "\n".join(lines), packers


_SEGMENTS = {"str": _Text, "json": _Text, "bytes": _Bytes, "str[]": _StrList, "f64[]": _Array}


class Layout:
    """The wire layout of one registered message class, compiled once by :func:`register`.

    ``header``: the payload's first bytes (magic, codec version, schema, schema version);
    ``segments``: the fields in order, consecutive fixed-size ones merged into one
    ``struct.Struct``.  :attr:`plans` (see :meth:`plan_for`) and :meth:`decode_segments`
    are the fast paths of :func:`decode`; :attr:`init` (generated, plannable classes) the
    ``__init__`` of the messages, :meth:`prepare` (the generic one) their ``__post_init__``
    (arrays stored as read-only float64 copies, the same checks as on decoding, then
    ``validate()``)."""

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
        self.str_lists = tuple(f.name for f in cls.FIELDS if f.kind == "str[]")
        self.bools = tuple(f.name for f in cls.FIELDS if f.kind == "bool")
        #: (name, bound [bytes]) of the ``clip=True`` texts, cut to it by :meth:`prepare`
        self.clipped = tuple((f.name, f.max_len) for f in cls.FIELDS if f.clip)
        #: [bytes] the largest payload of the type, its fields' bounds all reached: a longer
        #: one is refused before it is read (:class:`OversizeMessage`)
        self.max_size = len(self.header) + sum(f.max_size for f in cls.FIELDS)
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
        init_parameters = list(inspect.signature(cls.__init__).parameters.values())[1:]
        #: messages of numbers, texts and float64 arrays (no ``bytes``, no ``str[]``), whose
        #: dataclass ``__init__`` takes the fields in order (no keyword-only fields, no
        #: default factories, no init-only variables: see :func:`_init_source`), are built
        #: and read by one :class:`_Plan` per signature (see :meth:`plan_for`)
        self.plannable = (
            self.direct
            and [(p.name, p.kind) for p in init_parameters] == [(f.name, inspect.Parameter.POSITIONAL_OR_KEYWORD) for f in cls.FIELDS]
            and all(f.kind not in ("bytes", "str[]") for f in cls.FIELDS)
            and not _GENERATED_NAMES.intersection(self.names)
            and not {f"{prefix}_{name}" for prefix in "nsr" for name in self.names}.intersection(self.names)
            and not any(name.startswith("pack_") for name in self.names)
            and all(f.default_factory is dataclasses.MISSING for f in dataclasses.fields(cls))
            and _LITTLE_ENDIAN  # arrays are written and read as they are in memory
        )
        #: index of each field of variable size (text, array) in field order
        self.variable = tuple(i for i, f in enumerate(cls.FIELDS) if f.kind in ("str", "json", "f64[]"))
        #: :class:`_Plan` by signature and by payload length [bytes] (at most :data:`_MAX_PLANS`)
        self.plans: dict[tuple, _Plan] = {}
        self.plans_by_length: dict[int, _Plan] = {}
        #: :class:`_Plan` by the key of the generated ``__init__`` (see :meth:`plan_for_key`)
        self.plans_by_key: dict[tuple, _Plan] = {}
        #: the generated ``__init__`` of the class (see :func:`_init_source`), or None
        self.init: Callable[..., None] | None = None
        if self.plannable:
            #: its source (for reading and for the tests)
            self.init_source, packers = _init_source(self)
            bound = {
                "ndarray": np.ndarray, "F8": _F8, "from_bytes": int.from_bytes, "isfinite": math.isfinite, "join": b"".join,
                "HEADER": self.header, "keyed": self.plans_by_key, "plan_for_key": self.plan_for_key, "prepare": self.prepare,
                **packers, **{f"default_{f.name}": f.default for f in dataclasses.fields(cls)},
            }
            self.init = _compile(self.init_source, "__init__", bound)
            self.init.__qualname__ = f"{cls.__qualname__}.__init__"

    def plan_for(self, signature: tuple) -> _Plan | None:
        """The :class:`_Plan` of ``signature`` (per field of variable size: a text's UTF-8
        length [bytes], an array's shape), made on first use; None when the shapes are not
        those the fields declare (fixed sizes, named dimensions that agree), an array is
        over :data:`_SUM_CHECK_UP_TO` elements, or :data:`_MAX_PLANS` are made already."""
        plan = self.plans.get(signature)
        if plan is not None or len(self.plans) >= _MAX_PLANS or not self._declared(signature):
            return plan
        plan = self.plans[signature] = _Plan(self, signature)
        if len(self.plans_by_length) < _MAX_PLANS:
            self.plans_by_length.setdefault(plan.size, plan)
        return plan

    def plan_for_key(self, key: tuple) -> _Plan | None:
        """The :class:`_Plan` of the generated ``__init__``'s ``key`` (per field of variable
        size: a text's UTF-8 length [bytes], a 1-D array's length, another array's shape),
        as :meth:`plan_for` that of the signature; remembered for the key (at most
        :data:`_MAX_PLANS`)."""
        fields = self.cls.FIELDS
        signature = tuple((size,) if type(size) is int and fields[i].kind == "f64[]" else size for i, size in zip(self.variable, key))
        plan = self.plan_for(signature)
        if plan is not None and len(self.plans_by_key) < _MAX_PLANS:
            self.plans_by_key[key] = plan
        return plan

    def clear_plans(self) -> None:
        """Forget every :class:`_Plan` made (they are a cache: made again on first use)."""
        self.plans.clear()
        self.plans_by_length.clear()
        self.plans_by_key.clear()

    def _declared(self, signature: tuple) -> bool:
        """Whether the array shapes of ``signature`` are those the fields declare, and its
        texts and axes within their bounds."""
        dims: dict[str, int] = {}
        for i, size in zip(self.variable, signature):
            field = self.cls.FIELDS[i]
            declared = field.shape
            if declared is None:
                if field.over(size):
                    return False
                continue
            if len(size) != len(declared) or math.prod(size) > _SUM_CHECK_UP_TO:
                return False
            for want, got in zip(declared, size):
                if (type(want) is int and want != got) or (type(want) is str and dims.setdefault(want, got) != got):
                    return False
                if type(want) is not int and field.over(got):
                    return False
        return True

    def encode_parts(self, msg: Message) -> list:
        """The payload of ``msg`` as a list of bytes-like parts (their concatenation),
        written segment by segment."""
        parts: list = [self.header]
        for segment in self.segments:
            segment.put(msg, parts)
        return parts

    def decode_segments(self, buf: bytes) -> Message:
        """The message of payload ``buf`` (which starts with :attr:`header`) read segment by
        segment, for :func:`decode` when no :class:`_Plan` took it; raises one of
        :data:`_NOT_FAST` on anything not exactly valid (the checked reader then says why).
        A valid payload makes the plan of its signature (the next one of its length is
        then read whole)."""
        values = self._take_segments(buf)
        msg = self._build(values)
        if self.plannable:
            self.plan_for(self.signature(values))
        return msg

    def signature(self, values: Sequence) -> tuple:
        """The signature of valid field ``values`` (in field order): per field of variable
        size, a text's UTF-8 length [bytes] or an array's shape."""
        return tuple(values[i].shape if type(values[i]) is np.ndarray else len(values[i].encode()) for i in self.variable)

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
        """``__post_init__`` of a message built locally (the generic one, also the fallback of
        the generated :attr:`init`): arrays as read-only float64 copies
        (a frozen message is really frozen), ``str[]`` as tuples, numpy bools as bools, then
        the checks of :func:`_check_values` and the message's ``validate()``."""
        setattr_ = object.__setattr__
        for name in self.arrays:
            a = np.array(getattr(msg, name), dtype=np.float64, order="C")
            a.setflags(write=False)
            setattr_(msg, name, a)
        for name in self.str_lists:
            setattr_(msg, name, tuple(str(s) for s in getattr(msg, name)))
        for name, bound in self.clipped:
            value = getattr(msg, name)
            if type(value) is str:
                setattr_(msg, name, clip_utf8(value, bound))
        _check_values(msg)
        for name in self.bools:  # after the check: np.bool_ is accepted, struct packs bool
            value = getattr(msg, name)
            if type(value) is not bool:
                setattr_(msg, name, bool(value))
        msg.validate()


def encode(msg: Message) -> bytes:
    """Serialise ``msg`` (a registered message dataclass) to bytes: the payload its
    :class:`_Plan` wrote when it was built, else its segments joined."""
    return msg.encode()


def encode_parts(msg: Message) -> list:
    """The payload of ``msg`` as bytes-like parts, for a writer that copies them into a
    buffer of its own (a shared-memory segment) instead of joining them."""
    payload = msg._payload
    return [payload] if payload is not None else msg.LAYOUT.encode_parts(msg)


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
    if expected is not None and len(payload) > expected.LAYOUT.max_size:
        raise OversizeMessage(expected.SCHEMA, len(payload), expected.LAYOUT.max_size)
    buf = payload if type(payload) is bytes else bytes(payload)
    if expected is not None:
        layout = expected.LAYOUT
        if layout.cls is not expected or not buf.startswith(layout.header):  # another type or version
            layout = None
    else:
        layout = _LAYOUTS.get(buf[: 6 + buf[3]]) if len(buf) > 3 else None
    if layout is not None:
        try:  # refused by the plan: the generic reader, then the checked one (not the plan again)
            plan = layout.plans_by_length.get(len(buf))
            msg = plan.take(buf) if plan is not None else None
            return msg if msg is not None else layout.decode_segments(buf)  # type: ignore[return-value]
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
    if len(buf) > cls.LAYOUT.max_size:
        raise OversizeMessage(name, len(buf), cls.LAYOUT.max_size)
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
            if f.over(n):
                raise InvalidField(name, f.name, f"{n} bytes over the bound of {f.max_len}")
            values[f.name] = r.text(n, f.name)
            if kind == "json":
                try:
                    json.loads(values[f.name])
                except ValueError as exc:
                    raise InvalidField(name, f.name, f"invalid JSON: {exc}") from None
        elif kind == "bytes":
            n = r.unpack(_U32, f.name)
            if f.over(n):
                raise InvalidField(name, f.name, f"{n} bytes over the bound of {f.max_len}")
            values[f.name] = bytes(r.take(n, f.name))
        elif kind == "str[]":
            count = r.unpack(_U16, f.name)
            if count > f.max_items:  # type: ignore[operator]
                raise InvalidField(name, f.name, f"{count} items over the bound of {f.max_items}")
            items = []
            for _ in range(count):
                n = r.unpack(_U16, f.name)
                if f.over(n):
                    raise InvalidField(name, f.name, f"an item of {n} bytes over the bound of {f.max_len}")
                items.append(r.text(n, f.name))
            values[f.name] = tuple(items)
        else:  # f64[]
            ndim = r.unpack(_U8, f.name)
            if ndim > MAX_ARRAY_NDIM:
                raise InvalidField(name, f.name, f"rank {ndim} over the limit of {MAX_ARRAY_NDIM}")
            shape = tuple(r.unpack(_U32, f.name) for _ in range(ndim))
            for axis, (want, got) in enumerate(zip(f.shape, shape)):  # type: ignore[arg-type]
                if type(want) is not int and f.over(got):
                    raise InvalidField(name, f.name, f"axis {axis} of length {got} over the bound of {f.max_len}")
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
