"""The fast path of the wire codec (:mod:`hal.runtime.codec`): a message of numbers, texts and
float64 arrays (no ``bytes``, no ``str[]``) built and read whole, through one precompiled
``struct.Struct`` per *signature* (the shape of each array, then the UTF-8 length [bytes] of
each text, each in field order).

The figure it moves is the Zenoh hop (``vservo bench zenoh``, ``ratios.hop_over_bare``,
target 1.5): a hop's codec work runs after milliseconds of sleep, on cold caches, where
every Python and numpy call counts (docs/benchmarks.md, "Figures (issue 25)").  It is plain
Python, no generated code: a :class:`Plan` is data (the struct, the places of the prefixes,
arrays, texts and numbers, the masks of the finiteness test), read by two short functions,
the plan's ``take`` (its data bound as closure variables) and the class's ``__init__``
(:func:`plan_init`, which writes by the plan's ``writing``).  Their loops run over a few small tuples with
the interpreter's core operations only (indexing, ``type(x) is``, tuple and dict stores): on
cold caches a call of a less used C function (``map``, ``zip``, ``operator.itemgetter``,
``dict.update``) costs more than the whole loop it would replace.

A plan only accelerates.  Whatever it does not take (another signature, a value of another
type, a number not finite, an array not C-contiguous, a value to refuse) goes to the
field-by-field engine, which checks everything and names what is wrong; a valid message
comes out the same either way (the tests hold both paths to it).
"""

from __future__ import annotations

import inspect
import json
import math
import struct
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from hal.runtime.codec_fields import FIXED_SIZES, FORMAT, U32

if TYPE_CHECKING:
    from hal.runtime.codec_layout import Layout
    from hal.runtime.codec_registry import Message

#: most plans a layout keeps (signatures seen): a cache, made again on first use
MAX_PLANS = 16
#: arrays over this many elements are read by the field-by-field engine (numpy's finiteness
#: test beats the bit test there)
MAX_PLANNED_ELEMENTS = 256
#: the instance attribute holding a message's payload, written once (see :meth:`Layout.prepare`)
PAYLOAD = "_payload"
_F8 = np.dtype("<f8")
#: the Python type of each plannable kind's value, as a message is built (numpy arrays for f64[])
_ARG_TYPES = {"u64": int, "i64": int, "f64": float, "bool": bool, "str": str, "json": str, "f64[]": np.ndarray}
_new = object.__new__
_from_bytes = int.from_bytes
_ndarray = np.ndarray


def plannable(fields: Sequence) -> bool:
    """Whether a message of ``fields`` can be built and read by plans (numbers, texts, arrays)."""
    return all(f.kind in _ARG_TYPES for f in fields)


def nonfinite_masks(offsets: Sequence[int]) -> tuple[int, int, int]:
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


class Plan:
    """One signature of a message type: every field at a fixed place of a payload of
    :attr:`size` bytes.

    Reading (:attr:`take`): one ``unpack_from`` of the numbers, the prefixes (lengths, ranks,
    dimensions) and the texts, the arrays' data skipped; the prefixes compared with the
    signature's; bool bytes 0 or 1; every number of a finite field finite by one test of the
    payload's bits (:func:`nonfinite_masks`); then the message without ``__init__``, its
    arrays read-only ``np.ndarray`` views of the payload, and its ``validate()``.  Writing
    (:attr:`write`): the header, the packed runs of numbers, the prefixes and the texts' and
    arrays' bytes joined into the payload in one call, the same bit test, the arrays made
    views of the payload."""

    def __init__(self, layout: Layout, signature: tuple) -> None:
        fields = layout.cls.FIELDS
        fmt: list[str] = []
        # the payload's parts in order: bytes (the header, a prefix) where they are the
        # signature's, None where ``write`` puts a run of numbers, a text or an array
        template: list[bytes | None] = [layout.header]
        runs: list[tuple] = []  # (part index, first field, end field, packer) of each run of numbers
        array_parts: list[tuple[int, int]] = []  # (part index, field index) of each array
        text_parts: list[tuple[int, int]] = []  # (part index, index among the texts) of each text
        arrays: list[tuple[str, tuple[int, ...], int]] = []  # (name, shape, offset [bytes])
        texts: list[tuple[str, int, bool]] = []  # (name, index in the unpacked tuple, is JSON)
        prefixes: list[tuple[int, int]] = []  # (index in the unpacked tuple, value) of each prefix
        scalars: list[tuple[str, int]] = []  # (name, index in the unpacked tuple) of each number
        bools: list[tuple[str, int]] = []  # the same of each bool
        finite: list[int] = []  # [bytes] offsets of the numbers that must be finite
        run_start: int | None = None
        index, offset = 0, len(layout.header)
        size_of = dict(zip(layout.variable, signature))

        def end_run(end: int) -> None:
            nonlocal run_start
            if run_start is not None:
                packer = struct.Struct("<" + "".join(FORMAT[f.kind] for f in fields[run_start:end])).pack
                runs.append((len(template), run_start, end, packer))
                template.append(None)
                run_start = None

        for i, f in enumerate(fields):
            if f.kind in FORMAT:
                fmt.append(FORMAT[f.kind])
                run_start = i if run_start is None else run_start
                (bools if f.kind == "bool" else scalars).append((f.name, index))
                if f.kind == "f64" and f.finite:
                    finite.append(offset)
                index += 1
                offset += FIXED_SIZES[f.kind]
                continue
            end_run(i)
            if f.kind == "f64[]":
                shape = tuple(size_of[i])
                size = math.prod(shape)
                head = struct.Struct("<B" + "I" * len(shape))
                template.append(head.pack(len(shape), *shape))
                fmt.append(f"B{'I' * len(shape)}{8 * size}x")
                prefixes += zip(range(index, index + 1 + len(shape)), (len(shape), *shape))
                index += 1 + len(shape)
                offset += head.size
                array_parts.append((len(template), i))
                arrays.append((f.name, shape, offset))
                if f.finite:
                    finite += range(offset, offset + 8 * size, 8)
                offset += 8 * size
            else:  # str, json
                length = size_of[i]
                template.append(U32.pack(length))
                fmt.append(f"I{length}s")
                prefixes.append((index, length))
                texts.append((f.name, index + 1, f.kind == "json"))
                text_parts.append((len(template), len(text_parts)))
                index += 2
                offset += 4 + length
            template.append(None)
        end_run(len(fields))
        #: [bytes] the payload length of this signature
        self.size = offset
        masks = nonfinite_masks(finite) if finite else None
        #: ``take(buf)``: the message of a payload of this signature, or None
        self.take = _reader(layout.cls, struct.Struct("<" + "".join(fmt)).unpack_from, len(layout.header),
                            tuple(prefixes), tuple(scalars), tuple(bools), tuple(arrays), tuple(texts), masks)
        #: what :func:`plan_init` writes a payload of this signature with: the parts' template,
        #: the runs of numbers, the places of the arrays and texts, the arrays' (name, shape,
        #: offset), the masks of the finiteness test (all zero when no number must be finite)
        self.writing = (template, tuple(runs), tuple(array_parts), tuple(text_parts), tuple(arrays), *(masks or (0, 0, 0)))


def _reader(cls, unpack_from, header_size, prefixes, scalars, bools, arrays, texts, masks) -> Callable[[bytes], Any]:
    """A plan's ``take``, its data bound as closure variables (read like locals)."""
    exponents, carries, signs = masks or (0, 0, 0)
    test_bits = masks is not None

    def take(buf: bytes) -> Message | None:
        """The message of payload ``buf`` (of the plan's size, after the header of its
        type), or None when it is not one of this signature with valid values (the
        field-by-field engine then decides).  ``ValueError`` from the message's
        ``validate()`` or from invalid UTF-8 or JSON propagates."""
        v = unpack_from(buf, header_size)
        for i, want in prefixes:
            if v[i] != want:
                return None
        if test_bits and ((_from_bytes(buf, "little") & exponents) + carries) & signs:
            return None
        msg = _new(cls)
        d = msg.__dict__
        for name, i in scalars:
            d[name] = v[i]
        for name, i in bools:
            if v[i] > 1:
                return None
            d[name] = v[i] == 1
        for name, shape, offset in arrays:
            d[name] = _ndarray(shape, _F8, buf, offset)
        for name, i, is_json in texts:
            d[name] = _json_text(v[i]) if is_json else v[i].decode()
        msg.validate()
        return msg

    return take


def _json_text(raw: bytes) -> str:
    """The text of a ``json`` field: UTF-8 that parses as JSON (``ValueError`` otherwise)."""
    text = raw.decode()
    json.loads(text)
    return text


def plan_init(layout: Layout, dataclass_init: Callable[..., None]) -> Callable[..., None]:
    """The ``__init__`` of a plannable message class (:attr:`Layout.plannable`) whose
    dataclass ``__init__`` takes its fields in order.

    Called with every field in order (how the programs build their messages), it stores
    them, then writes the payload by the plan of their signature (:class:`Plan`): the
    header, the packed runs of numbers, the prefixes and the texts' and arrays' bytes joined
    in one call; every number of a finite field finite by one test of the payload's bits;
    the arrays made read-only views of the payload, which is kept; ``validate()``.  Values
    not all of the types a plan takes (exact ``int``, ``float``, ``bool``, ``str``, float64
    ``np.ndarray`` of the declared rank), a signature without a plan
    (:meth:`Layout.plan_for`), an integer out of range, an array not C-contiguous or a
    number not finite go to :meth:`Layout.prepare_checked`, which checks every field and
    says what is wrong.  Any other call (keywords, defaults left out) goes to the dataclass's
    ``__init__``, whose ``__post_init__`` (:meth:`Layout.prepare`) calls this one with the
    fields in order.

    One function, no call per step: on the cold caches a message is built on, each Python
    call and each less used C function costs microseconds."""
    fields = layout.cls.FIELDS
    names, count, by_key, plan_for, prepare_checked = layout.names, len(layout.names), layout.write_by_key, layout.plan_for, layout.prepare_checked
    typed = tuple(zip(range(count), layout.arg_types))
    arrays = tuple((i, len(f.shape)) for i, f in enumerate(fields) if f.kind == "f64[]")
    texts = tuple(i for i, f in enumerate(fields) if f.kind in ("str", "json"))
    join = b"".join

    def __init__(self, *args, **kwargs) -> None:
        if kwargs or len(args) != count:
            dataclass_init(self, *args, **kwargs)
            return
        d = self.__dict__
        k = 0
        for name in names:
            d[name] = args[k]
            k += 1
        for i, kind_type in typed:
            if type(args[i]) is not kind_type:
                prepare_checked(self)
                return
        key: tuple = ()
        for i, ndim in arrays:
            a = args[i]
            if a.dtype is not _F8 or a.ndim != ndim:
                prepare_checked(self)
                return
            key += (len(a),) if ndim == 1 else (a.shape,)
        raws: tuple = ()
        for i in texts:
            raw = args[i].encode()
            raws += (raw,)
            key += (len(raw),)
        writing = by_key.get(key) or remember(key)
        if writing is None:
            prepare_checked(self)
            return
        template, runs, array_parts, text_parts, views, exponents, carries, signs = writing
        parts = template.copy()
        try:
            for at, start, end, pack in runs:
                parts[at] = pack(*args[start:end])
            for at, i in array_parts:
                parts[at] = args[i]
            for at, k in text_parts:
                parts[at] = raws[k]
            payload = join(parts)
        except (struct.error, TypeError):  # an integer out of range; an array not C-contiguous
            payload = None
        if payload is None or ((_from_bytes(payload, "little") & exponents) + carries) & signs:
            prepare_checked(self)
            return
        for name, shape, offset in views:
            d[name] = _ndarray(shape, _F8, payload, offset)
        d[PAYLOAD] = payload
        self.validate()

    def remember(key: tuple) -> tuple | None:
        """The :attr:`Plan.writing` of ``key`` (each array's length, or shape when not 1-D,
        then each text's UTF-8 length), remembered for it (at most :data:`MAX_PLANS` keys);
        None when the signature has no plan (:meth:`Layout.plan_for`)."""
        signature = tuple((size,) if type(size) is int and k < len(arrays) else size for k, size in enumerate(key))
        plan = plan_for(signature)
        if plan is None:
            return None
        if len(by_key) < MAX_PLANS:
            by_key[key] = plan.writing
        return plan.writing

    __init__.__qualname__ = f"{layout.cls.__qualname__}.__init__"
    __init__.__doc__ = dataclass_init.__doc__
    __init__.__signature__ = inspect.signature(dataclass_init)  # type: ignore[attr-defined]
    return __init__


def arg_types(fields: Sequence) -> tuple[type, ...]:
    """The exact Python type of each of ``fields``' values that :func:`plan_init` takes."""
    return tuple(_ARG_TYPES[f.kind] for f in fields)


def signature_of(layout: Layout, values: Sequence[Any]) -> tuple:
    """The signature of valid field ``values``: the shape of each array, then the UTF-8
    length [bytes] of each text, each in field order (:attr:`Layout.variable`)."""
    return tuple(values[i].shape if type(values[i]) is np.ndarray else len(values[i].encode()) for i in layout.variable)
