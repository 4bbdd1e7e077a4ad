"""The layouts of the wire codec (:mod:`hal.runtime.codec`): how each message class's fields
are written and read, and what a valid value of each is.

:func:`hal.runtime.codec_registry.register` compiles a :class:`Layout` per message class
once: its header bytes, its fields as *steps* (consecutive fixed-size fields merged into
one precompiled ``struct.Struct``; a text, a byte string, a list of texts or a float64 array
each one step), and one check per field (:func:`field_check`: the type of a scalar, an
integer's range, an array's rank, its shape and named dimensions, the finiteness of the
numbers).  The same checks serve a message built locally (:meth:`Layout.prepare`, its
``__post_init__``) and one decoded (:meth:`Layout.read`, then :meth:`Layout.build`), so both
agree on what is valid by construction.  Reading is checked as it goes: a step that runs
past the payload's end raises :class:`~hal.runtime.codec_fields.TruncatedMessage` naming the
field, a bool byte other than 0 or 1, invalid UTF-8 or JSON, a rank or size over the limits
or a text, list or axis over its declared bound
:class:`~hal.runtime.codec_fields.InvalidField` with the reason.

This field-by-field engine is the codec's portable path and its checked one: every message
it writes or reads is checked whole and each refusal names the field.  Messages of numbers,
texts and float64 arrays also have a fast path, the plans of :mod:`hal.runtime.codec_plans`
(one ``struct.Struct`` per signature), which this layout keeps (:meth:`Layout.plan_for`) and
which hand it whatever they do not take.
"""

from __future__ import annotations

import itertools
import json
import math
import struct
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from hal.runtime.codec_fields import (
    CODEC_VERSION,
    MAGIC,
    MAX_ARRAY_ELEMENTS,
    MAX_ARRAY_NDIM,
    FIXED_SIZES,
    FORMAT,
    Field,
    InvalidField,
    U16,
    U32,
    TruncatedMessage,
    clip_utf8,
    utf8_length,
)

from hal.runtime.codec_plans import (
    MAX_PLANNED_ELEMENTS,
    MAX_PLANS,
    PAYLOAD,
    Plan,
    arg_types,
    plannable,
)

if TYPE_CHECKING:
    from hal.runtime.codec_registry import Message

#: float64 arrays are written as they are in memory on a little-endian host
_LITTLE_ENDIAN = sys.byteorder == "little"
#: [lo, hi] of the integer kinds (the values their 8 bytes hold)
_INT_RANGES = {"u64": (0, 2**64 - 1), "i64": (-(2**63), 2**63 - 1)}
#: arrays up to this many elements are checked by :func:`all_finite` in Python floats
_SUM_CHECK_UP_TO = 256
_F8 = np.dtype("<f8")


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


def field_check(schema: str, f: Field) -> Callable[[Any, dict[str, int]], None]:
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
    bound, max_items = f.max_len, f.max_items

    def check_bounded(value: Any, dims: dict[str, int]) -> None:
        check_type(value, dims)
        if kind == "str[]":
            if len(value) > max_items:  # type: ignore[operator]
                raise InvalidField(schema, name, f"{len(value)} items over the bound of {max_items}")
            longest = max(map(utf8_length, value), default=0)
            if longest > bound:  # type: ignore[operator]
                raise InvalidField(schema, name, f"an item of {longest} bytes over the bound of {bound}")
            return
        length = utf8_length(value) if kind != "bytes" else value.nbytes if isinstance(value, memoryview) else len(value)
        if length > bound:  # type: ignore[operator]
            raise InvalidField(schema, name, f"{length} bytes over the bound of {bound}")

    return check_bounded


#: the steps of a layout (see :class:`Layout`): a run of fixed-size fields, a text (``str`` or
#: ``json``), a byte string, a list of texts, a float64 array
RUN, TEXT, BYTES, STRS, ARRAY = range(5)


def _text(schema: str, field: str, raw: bytes) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidField(schema, field, f"invalid UTF-8: {exc.reason}") from None


def _run_step(fields: Sequence[Field], checks: Sequence[Callable]) -> tuple:
    """The step of consecutive fixed-size ``fields``: (RUN, struct, names, each field's end
    [bytes] within the run, their checks, the indices of the bools, of the finite f64)."""
    st = struct.Struct("<" + "".join(FORMAT[f.kind] for f in fields))
    ends = tuple(itertools.accumulate(FIXED_SIZES[f.kind] for f in fields))
    bools = tuple(i for i, f in enumerate(fields) if f.kind == "bool")
    finite = tuple(i for i, f in enumerate(fields) if f.kind == "f64" and f.finite)
    return (RUN, st, tuple(f.name for f in fields), ends, tuple(checks), bools, finite)


class Layout:
    """The wire layout of one registered message class, compiled once by ``register``: the
    engine that writes a message (:meth:`prepare`, its ``__post_init__``) and reads one
    (:meth:`read`, then :meth:`build`) field by field, and the plans of the class's
    signatures (:meth:`plan_for`, when it is :attr:`plannable`).  ``direct``: the class has
    no ``__post_init__`` of its own (a decoded message is then built without ``__init__``).

    ``header``: the payload's first bytes (magic, codec version, schema, schema version);
    ``steps``: the fields in order, consecutive fixed-size ones merged into one
    ``struct.Struct`` (a RUN), each other field one step (TEXT, BYTES, STRS, ARRAY);
    ``checks``: one per field (:func:`field_check`), the same for a message built and one
    read.  Both directions go through the steps in one loop each, every field checked."""

    def __init__(self, cls: type[Message], *, direct: bool) -> None:
        self.cls = cls
        self.schema = cls.SCHEMA
        schema = cls.SCHEMA.encode()
        self.header = MAGIC + bytes((CODEC_VERSION, len(schema))) + schema + U16.pack(cls.VERSION)
        self.names = tuple(f.name for f in cls.FIELDS)
        self.checks = tuple(field_check(cls.SCHEMA, f) for f in cls.FIELDS)
        steps: list[tuple] = []
        run: list[int] = []

        def end_run() -> None:
            if run:
                steps.append(_run_step([cls.FIELDS[i] for i in run], [self.checks[i] for i in run]))
                run.clear()

        for i, f in enumerate(cls.FIELDS):
            if f.kind in FORMAT:
                run.append(i)
                continue
            end_run()
            check = self.checks[i]
            if f.kind in ("str", "json"):
                steps.append((TEXT, f.name, f.kind == "json", f.max_len, check))
            elif f.kind == "bytes":
                steps.append((BYTES, f.name, f.max_len, check))
            elif f.kind == "str[]":
                steps.append((STRS, f.name, f.max_items, f.max_len, check))
            else:
                assert f.shape is not None
                head = struct.Struct("<B" + "I" * len(f.shape))
                steps.append((ARRAY, f.name, len(f.shape), head, check))
        end_run()
        self.steps = tuple(steps)
        #: (name, bound [bytes]) of the ``clip=True`` texts, cut to it by :meth:`prepare`
        self.clipped = tuple((f.name, f.max_len) for f in cls.FIELDS if f.clip)
        #: [bytes] the largest payload of the type, its fields' bounds all reached: a longer
        #: one is refused before it is read (:class:`~hal.runtime.codec_fields.OversizeMessage`)
        self.max_size = len(self.header) + sum(f.max_size for f in cls.FIELDS)
        #: the message can carry bulk data (a ``bytes`` field: an image)
        self.bulk = any(f.kind == "bytes" for f in cls.FIELDS)
        #: build decoded messages without calling ``__init__`` (unless the class has its own
        #: ``__post_init__``): :meth:`read` has made every check ``prepare`` would make
        self.direct = direct
        #: messages of numbers, texts and float64 arrays (no ``bytes``, no ``str[]``, no
        #: ``__post_init__`` of their own) are built and read by one
        #: :class:`~hal.runtime.codec_plans.Plan` per signature (see :meth:`plan_for`)
        self.plannable = self.direct and _LITTLE_ENDIAN and plannable(cls.FIELDS)
        #: the type of each field's value a plan takes, in field order
        self.arg_types = arg_types(cls.FIELDS) if self.plannable else ()
        #: index of each field of variable size: the arrays, then the texts, each in field
        #: order (the order of a signature's sizes, see :meth:`plan_for`)
        self.variable = tuple(i for i, f in enumerate(cls.FIELDS) if f.kind == "f64[]") + tuple(
            i for i, f in enumerate(cls.FIELDS) if f.kind in ("str", "json"))
        #: plans by signature (at most :data:`MAX_PLANS`); their readers by payload length
        #: [bytes], their writing data by the key of :func:`~hal.runtime.codec_plans.plan_init`
        self.plans: dict[tuple, Plan] = {}
        self.take_by_size: dict[int, Callable] = {}
        self.write_by_key: dict[tuple, tuple] = {}
        #: the class's ``__init__`` by the plans (:func:`~hal.runtime.codec_plans.plan_init`),
        #: when :func:`~hal.runtime.codec_registry.register` installed it
        self.init_by_plan: Callable[..., None] | None = None

    # -- plans -----------------------------------------------------------------------------
    def plan_for(self, signature: tuple) -> Plan | None:
        """The plan of ``signature`` (the shape of each array, then the UTF-8 length [bytes]
        of each text, see :attr:`variable`), made on first use; None when the class is not
        plannable, the sizes are not those the fields declare (fixed axes, named dimensions
        that agree, the bounds), an array is over :data:`MAX_PLANNED_ELEMENTS` elements, or
        :data:`MAX_PLANS` are made already."""
        plan = self.plans.get(signature)
        if plan is not None or not self.plannable or len(self.plans) >= MAX_PLANS or not self._declared(signature):
            return plan
        plan = self.plans[signature] = Plan(self, signature)
        self.take_by_size.setdefault(plan.size, plan.take)
        return plan

    def clear_plans(self) -> None:
        """Forget every plan made (they are a cache: made again on first use)."""
        self.plans.clear()
        self.take_by_size.clear()
        self.write_by_key.clear()

    def _declared(self, signature: tuple) -> bool:
        """Whether the sizes of ``signature`` are those the fields declare and within
        their bounds."""
        dims: dict[str, int] = {}
        for i, size in zip(self.variable, signature):
            field = self.cls.FIELDS[i]
            declared = field.shape
            if declared is None:
                if type(size) is not int or field.over(size):
                    return False
                continue
            if type(size) is not tuple or len(size) != len(declared) or math.prod(size) > MAX_PLANNED_ELEMENTS:
                return False
            for want, got in zip(declared, size):
                if (type(want) is int and want != got) or (type(want) is str and dims.setdefault(want, got) != got):
                    return False
                if type(want) is not int and field.over(got):
                    return False
        return True

    # -- writing ---------------------------------------------------------------------------
    def prepare(self, msg: Message) -> None:
        """``__post_init__`` of a message built locally: by the plan of its signature when
        one takes it (the class's ``__init__``, :func:`~hal.runtime.codec_plans.plan_init`),
        else every field checked (:meth:`write`),
        the payload written once and kept (:data:`PAYLOAD`, what ``encode`` returns), its
        arrays read-only views of it (a frozen message is really frozen: it shares no memory
        with the caller), then the message's ``validate()``.  A ``clip=True`` text longer
        than its bound is cut to it first (:func:`~hal.runtime.codec_fields.clip_utf8`)."""
        if self.init_by_plan is not None:
            d = msg.__dict__
            self.init_by_plan(msg, *[d[name] for name in self.names])
        else:
            self.prepare_checked(msg)

    def prepare_checked(self, msg: Message) -> None:
        """:meth:`prepare` field by field, every field checked (:meth:`write`): the
        payload, its arrays' views, ``validate()``; :class:`InvalidField` naming a value the
        field does not allow."""
        d = msg.__dict__
        for name, bound in self.clipped:
            if type(d[name]) is str:
                d[name] = clip_utf8(d[name], bound)
        parts, arrays = self.write(msg)
        try:
            payload = b"".join(parts)
        except TypeError:  # an array not C-contiguous (join takes contiguous memory only)
            for name, _shape, _offset in arrays:
                d[name] = np.ascontiguousarray(d[name])
            parts, arrays = self.write(msg)
            payload = b"".join(parts)
        for name, shape, offset in arrays:
            d[name] = np.ndarray(shape, _F8, payload, offset)
        d[PAYLOAD] = payload
        msg.validate()

    def write(self, msg: Message) -> tuple[list, list]:
        """(the payload of ``msg`` as bytes-like parts, (name, shape, offset) of each array's
        data in it), every field checked on the way: :class:`InvalidField` for a value the
        field does not allow; ``str[]`` made tuples, numpy bools bools, arrays float64 (stored
        so on ``msg``)."""
        d = msg.__dict__
        parts: list = [self.header]
        offset = len(self.header)
        arrays: list = []
        dims: dict[str, int] = {}
        for step in self.steps:
            op = step[0]
            if op == RUN:
                _, st, names, _ends, checks, bools, _finite = step
                values = [d[name] for name in names]
                for check, value in zip(checks, values):
                    check(value, dims)
                for i in bools:
                    values[i] = d[names[i]] = bool(values[i])
                raw = st.pack(*values)
                parts.append(raw)
                offset += len(raw)
            elif op == ARRAY:
                _, name, ndim, head, check = step
                a = d[name]
                if type(a) is not np.ndarray or a.dtype is not _F8:
                    a = d[name] = np.ascontiguousarray(a, dtype=_F8)
                check(a, dims)
                if not _LITTLE_ENDIAN:
                    a = a.astype("<f8")
                shape = a.shape
                raw = head.pack(ndim, *shape)
                offset += len(raw)
                arrays.append((name, shape, offset))
                parts += (raw, a.data)
                offset += 8 * a.size
            else:
                name, check = step[1], step[-1]
                if op == STRS:
                    d[name] = tuple(str(s) for s in d[name])
                value = d[name]
                check(value, dims)
                if op == TEXT:
                    raw = value.encode()
                    parts += (U32.pack(len(raw)), raw)
                    offset += 4 + len(raw)
                elif op == BYTES:
                    raw = value if type(value) is bytes else bytes(value)
                    parts += (U32.pack(len(raw)), raw)
                    offset += 4 + len(raw)
                else:
                    parts.append(U16.pack(len(value)))
                    offset += 2
                    for text in value:
                        raw = text.encode()
                        parts += (U16.pack(len(raw)), raw)
                        offset += 2 + len(raw)
        return parts, arrays

    def encode_parts(self, msg: Message) -> list:
        """The payload of ``msg`` as a list of bytes-like parts (their concatenation)."""
        payload = msg.__dict__.get(PAYLOAD)
        return [payload] if payload is not None else self.write(msg)[0]

    # -- reading ---------------------------------------------------------------------------
    def read(self, buf: bytes, pos: int) -> tuple[list, int]:
        """(the field values of ``buf`` from byte ``pos`` (after the header) in field order,
        the byte after the last field), read and checked: :class:`TruncatedMessage` or
        :class:`InvalidField` on anything not exactly valid."""
        schema, n = self.schema, len(buf)
        values: list = []
        dims: dict[str, int] = {}
        for step in self.steps:
            op = step[0]
            if op == RUN:
                _, st, names, ends, checks, bools, finite = step
                end = pos + st.size
                if end > n:
                    for name, field_end in zip(names, ends):
                        if pos + field_end > n:
                            raise TruncatedMessage(schema, name, pos + field_end - n)
                v = st.unpack_from(buf, pos)
                if bools:
                    v = list(v)
                    for i in bools:
                        if v[i] > 1:
                            raise InvalidField(schema, names[i], f"bool byte is {v[i]}")
                        v[i] = v[i] == 1
                for i in finite:
                    checks[i](v[i], dims)
                values.extend(v)
                pos = end
            elif op == ARRAY:
                _, name, ndim, head, check = step
                if pos + head.size <= n and buf[pos] == ndim:
                    shape = head.unpack_from(buf, pos)[1:]
                else:  # another rank (refused by the field's check, once read) or a short payload
                    if pos + 1 > n:
                        raise TruncatedMessage(schema, name, pos + 1 - n)
                    rank = buf[pos]
                    if rank > MAX_ARRAY_NDIM:
                        raise InvalidField(schema, name, f"rank {rank} over the limit of {MAX_ARRAY_NDIM}")
                    if pos + 1 + 4 * rank > n:
                        raise TruncatedMessage(schema, name, pos + 1 + 4 * rank - n)
                    shape = struct.unpack_from(f"<{rank}I", buf, pos + 1)
                size = shape[0] if len(shape) == 1 else math.prod(shape)
                if size > MAX_ARRAY_ELEMENTS:
                    raise InvalidField(schema, name, f"{size} elements over the limit of {MAX_ARRAY_ELEMENTS}")
                start = pos + 1 + 4 * len(shape)
                pos = start + 8 * size
                if pos > n:
                    raise TruncatedMessage(schema, name, pos - n)
                a = np.ndarray(shape, _F8, buf, start)
                check(a, dims)
                values.append(a)
            else:
                name = step[1]
                if op == STRS:
                    _, _, max_items, max_len, _check = step
                    if pos + 2 > n:
                        raise TruncatedMessage(schema, name, pos + 2 - n)
                    count = U16.unpack_from(buf, pos)[0]
                    if count > max_items:
                        raise InvalidField(schema, name, f"{count} items over the bound of {max_items}")
                    pos += 2
                    items = []
                    for _ in range(count):
                        if pos + 2 > n:
                            raise TruncatedMessage(schema, name, pos + 2 - n)
                        length = U16.unpack_from(buf, pos)[0]
                        if length > max_len:
                            raise InvalidField(schema, name, f"an item of {length} bytes over the bound of {max_len}")
                        end = pos + 2 + length
                        if end > n:
                            raise TruncatedMessage(schema, name, end - n)
                        items.append(_text(schema, name, buf[pos + 2 : end]))
                        pos = end
                    values.append(tuple(items))
                    continue
                if pos + 4 > n:
                    raise TruncatedMessage(schema, name, pos + 4 - n)
                length = U32.unpack_from(buf, pos)[0]
                if length > step[-2]:
                    raise InvalidField(schema, name, f"{length} bytes over the bound of {step[-2]}")
                end = pos + 4 + length
                if end > n:
                    raise TruncatedMessage(schema, name, end - n)
                raw = buf[pos + 4 : end]
                pos = end
                if op == BYTES:
                    values.append(raw)
                    continue
                text = _text(schema, name, raw)
                if step[2]:  # json
                    try:
                        json.loads(text)
                    except ValueError as exc:
                        raise InvalidField(schema, name, f"invalid JSON: {exc}") from None
                values.append(text)
        return values, pos

    def build(self, values: list) -> Message:
        """The message of read and checked field ``values`` (in field order), then its
        ``validate()``; a value it refuses raises :class:`InvalidField` (field ``*``)."""
        try:
            if not self.direct:
                return self.cls(*values)
            msg = object.__new__(self.cls)
            msg.__dict__.update(zip(self.names, values))
            msg.validate()
            return msg
        except InvalidField:
            raise
        except (ValueError, TypeError) as exc:
            raise InvalidField(self.cls.SCHEMA, "*", str(exc)) from None
