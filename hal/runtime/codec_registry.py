"""The registry of the wire codec (:mod:`hal.runtime.codec`): :class:`Message`, the mixin of
every message dataclass, and :func:`register`, which derives a class's fields from its
:func:`~hal.runtime.codec_fields.wire` declarations, compiles its
:class:`~hal.runtime.codec_layout.Layout` and makes it decodable under its schema name; the
message modules of the installed packages, loaded through their entry points."""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable
from typing import ClassVar, TypeVar

from hal.runtime.codec_fields import WIRE_METADATA, Field, wire
from hal.runtime.codec_layout import Layout
from hal.runtime.codec_plans import PAYLOAD, plan_init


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
        """The payload of this message (see :func:`hal.runtime.codec.encode`): the one written
        when it was built or read."""
        payload = self.__dict__.get(PAYLOAD)
        return payload if payload is not None else b"".join(self.LAYOUT.encode_parts(self))


@dataclasses.dataclass(frozen=True)
class StampedMessage(Message):
    """The first two fields of every vservo message: ``seq``, the publisher's count of the
    messages of this type it made, and ``stamp`` [s since the epoch], when it made this one
    (a message type derives from this class and declares its own fields after them)."""

    seq: int = wire("u64")
    stamp: float = wire("f64")


#: message classes by schema name
REGISTRY: dict[str, type[Message]] = {}
#: their layouts by header bytes (magic, codec version, schema, schema version)
LAYOUTS: dict[bytes, Layout] = {}
M = TypeVar("M", bound=Message)


def register(cls: type[M]) -> type[M]:
    """Class decorator (applied above ``@dataclass``): set ``cls.FIELDS`` from the fields
    declared with :func:`wire`, in dataclass field order, compile ``cls.LAYOUT`` (a
    :class:`~hal.runtime.codec_layout.Layout`), and make ``cls`` decodable by
    :func:`hal.runtime.codec.decode` under ``cls.SCHEMA``."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls.__name__} must be a dataclass (put @register above @dataclass)")
    if "FIELDS" in vars(cls):
        raise TypeError(f"{cls.__name__}: FIELDS is derived from the fields declared with wire(); do not set it")
    other = REGISTRY.get(cls.SCHEMA)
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
    cls.LAYOUT = layout = Layout(cls, direct=cls.__post_init__ is Message.__post_init__)
    if layout.direct and [(p.name, p.kind) for p in list(inspect.signature(cls.__init__).parameters.values())[1:]] == [
            (f.name, inspect.Parameter.POSITIONAL_OR_KEYWORD) for f in cls.FIELDS]:
        if layout.plannable:
            cls.__init__ = layout.init_by_plan = plan_init(layout, cls.__init__)  # type: ignore[method-assign]
        else:
            cls.__init__ = _positional_init(cls, layout)  # type: ignore[method-assign]
    if other is not None:
        LAYOUTS.pop(other.LAYOUT.header, None)
    REGISTRY[cls.SCHEMA] = cls
    LAYOUTS[layout.header] = layout
    return cls


def _positional_init(cls: type[Message], layout: Layout) -> Callable[..., None]:
    """The ``__init__`` of ``cls``: every field given in order (how the programs build their
    messages) stored at once, then :meth:`Layout.prepare`; any other call (keywords, defaults
    left out) by the dataclass's own ``__init__`` (whose ``__post_init__`` prepares too).
    The frozen dataclass's ``__init__`` stores each field by a call of ``object.__setattr__``,
    which costs microseconds per field on the cold caches a message is built on."""
    dataclass_init = cls.__init__
    names, count, prepare_checked = layout.names, len(layout.names), layout.prepare_checked

    def __init__(self, *args, **kwargs) -> None:
        if len(args) == count and not kwargs:
            self.__dict__.update(zip(names, args))
            prepare_checked(self)
        else:
            dataclass_init(self, *args, **kwargs)

    __init__.__qualname__ = f"{cls.__qualname__}.__init__"
    __init__.__signature__ = inspect.signature(dataclass_init)  # type: ignore[attr-defined]
    __init__.__doc__ = dataclass_init.__doc__
    return __init__


#: Entry-point group through which packages declare their message modules
#: (``name = "package.messages"``).  The runtime names no message module itself: each
#: package owns its messages, which register themselves with :func:`register` on import.
MESSAGE_ENTRY_POINT_GROUP = "vservo.messages"
_loaded = False


def message_modules_loaded() -> bool:
    """Whether :func:`load_message_modules` has run."""
    return _loaded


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
    return dict(REGISTRY)
