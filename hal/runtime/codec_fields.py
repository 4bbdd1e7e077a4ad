"""The declarations of the wire codec (:mod:`hal.runtime.codec`): the field kinds and their
limits, :class:`Field` and :func:`wire` (a message field and its kind declared once), and the
errors of decoding (:class:`DecodeError` and its subclasses, each naming what is wrong)."""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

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
#: the wire's length and count prefixes
U16 = struct.Struct("<H")
U32 = struct.Struct("<I")
#: struct format letter of each fixed-size kind
FORMAT = {"u64": "Q", "i64": "q", "f64": "d", "bool": "B"}
#: [bytes] the size of each fixed-size kind
FIXED_SIZES = {kind: struct.calcsize("<" + letter) for kind, letter in FORMAT.items()}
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
        if self.kind in FIXED_SIZES:
            return FIXED_SIZES[self.kind]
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


def check_names(values: Sequence[str], allowed: Sequence[str], what: str) -> None:
    """Helper for ``validate()``: raise ValueError unless every value is in ``allowed``."""
    for v in values:
        if v not in allowed:
            raise ValueError(f"{what} {v!r} is not one of {tuple(allowed)}")


def utf8_length(text: str) -> int:
    """[bytes] the UTF-8 length of ``text`` (its length when ASCII, without encoding it)."""
    return len(text) if text.isascii() else len(text.encode("utf-8", "surrogatepass"))


def clip_utf8(text: str, max_bytes: int) -> str:
    """``text`` if its UTF-8 is at most ``max_bytes`` long, else its longest start that is,
    :data:`CLIP_MARK` included (a ``clip=True`` field of a message built locally)."""
    if utf8_length(text) <= max_bytes:
        return text
    room = max_bytes - len(CLIP_MARK.encode())
    return text.encode("utf-8", "surrogatepass")[: max(room, 0)].decode("utf-8", "ignore") + CLIP_MARK
