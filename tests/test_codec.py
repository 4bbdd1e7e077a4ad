"""The one codec of vservo messages: round trips, and strict decoding of bad payloads
(random bytes, truncated, wrong version, NaN/inf, wrong shapes) — never a crash, always
a DecodeError, and a consumer that counts and drops."""

import dataclasses
import json
import inspect
import struct
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.messages import ControllerStatus
from hal.messages import (
    ArmRequest,
    DotPixelsMsg,
    HalStatus,
    ImageMsg,
    JointStateMsg,
    JointVelocityCommand,
)
from hal.runtime.codec import (
    DecodeError,
    InvalidField,
    Message,
    TruncatedMessage,
    OversizeMessage,
    UnknownSchema,
    UnsupportedVersion,
    WrongMessageType,
    decode,
    encode,
    register,
    registered_schemas,
    wire,
)
from hal.runtime.health import NodeHealth
from hal.runtime.inbox import DropCounters, Inbox
from vision.messages import FeatureSetMsg

rng = np.random.default_rng(7)


def examples():
    """One valid instance of every message type."""
    img = rng.integers(0, 255, size=(12, 16, 3), dtype=np.uint8)
    return [
        JointStateMsg(3, 1.5, rng.normal(size=6), rng.normal(size=6)),
        HalStatus(1, 2.0, "armed", "active", "abc", "", 2, 1),
        ImageMsg.from_array(4, 3.0, img),
        ImageMsg.from_array(5, 3.0, img, "png"),
        DotPixelsMsg(6, 4.0, 640, 480, True, rng.uniform(0, 480, size=(4, 2))),
        NodeHealth(7, 5.0, "hal", "zid", "running", 99.0, 100.0, 0, 3, "", 12.0),
        JointVelocityCommand(8, 6.0, "ctl", rng.normal(size=6) * 0.1, 5.5),
        ArmRequest(9, 7.0, "ctl"),
        ControllerStatus(
            10, 8.0, "ctl", "running", "", ("cog", "alpha"), np.array([0.1, 0.2]), np.zeros(2), np.ones(2), 0.3, 0.05, 1,
            '[{"index": 0, "t": 0.0, "kind": "push", "task": "cog", "reason": "start"}]',
        ),
        FeatureSetMsg(11, 9.0, 4, 3.0, True, "", rng.normal(size=6), rng.normal(size=(6, 6)), rng.normal(size=(4, 2)), np.full(4, 0.5)),
        FeatureSetMsg(12, 9.0, 5, 3.1, False, "target lost: 3 dots", np.zeros(6), np.zeros((6, 6)), np.zeros((0, 2)), np.zeros(0)),
    ]


def _equal(a, b):
    assert type(a) is type(b)
    for f in a.FIELDS:
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y, f.name


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.SCHEMA)
def test_round_trip(msg):
    out = decode(encode(msg))
    _equal(msg, out)
    _equal(msg, decode(encode(msg), type(msg)))


def test_every_registered_schema_has_an_example():
    assert {m.SCHEMA for m in examples()} == set(registered_schemas())


def test_fields_are_declared_once_with_wire_and_register_refuses_others():
    for cls in registered_schemas().values():
        assert [f.name for f in cls.FIELDS] == [f.name for f in dataclasses.fields(cls)]

    @dataclass(frozen=True)
    class NoWire(Message):
        SCHEMA: ClassVar[str] = "vservo.test.NoWire"
        VERSION: ClassVar[int] = 1
        seq: int = wire("u64")
        stamp: float

    with pytest.raises(TypeError, match=r"NoWire\.stamp"):
        register(NoWire)

    @dataclass(frozen=True)
    class BadKind(Message):
        SCHEMA: ClassVar[str] = "vservo.test.BadKind"
        VERSION: ClassVar[int] = 1
        seq: int = wire("u65")

    with pytest.raises(TypeError, match=r"BadKind\.seq"):
        register(BadKind)
    assert "vservo.test.NoWire" not in registered_schemas() and "vservo.test.BadKind" not in registered_schemas()


def test_image_pixels_survive_raw_and_png_and_jpeg_keeps_size():
    img = rng.integers(0, 255, size=(24, 32, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode(ImageMsg.from_array(0, 0.0, img).encode()).to_array(), img)
    np.testing.assert_array_equal(decode(ImageMsg.from_array(0, 0.0, img, "png").encode()).to_array(), img)
    assert decode(ImageMsg.from_array(0, 0.0, img, "jpeg").encode()).to_array().shape == img.shape


def test_messages_are_frozen_including_arrays():
    m = JointStateMsg(0, 0.0, np.zeros(6), np.zeros(6))
    with pytest.raises(ValueError):
        m.positions[0] = 1.0
    with pytest.raises(AttributeError):
        m.seq = 3  # type: ignore[misc]


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.SCHEMA)
def test_every_truncation_raises_decode_error(msg):
    data = encode(msg)
    for cut in range(len(data)):
        with pytest.raises(DecodeError):
            decode(data[:cut])
    with pytest.raises(TruncatedMessage) as exc:
        decode(data[:-1])
    assert exc.value.needed == 1 and exc.value.field == msg.FIELDS[-1].name


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.SCHEMA)
def test_trailing_bytes_are_refused(msg):
    with pytest.raises(DecodeError, match="trailing"):
        decode(encode(msg) + b"\0")


def _version_offset(data: bytes) -> int:
    return 4 + data[3]


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.SCHEMA)
def test_wrong_version_is_refused(msg):
    data = bytearray(encode(msg))
    off = _version_offset(data)
    data[off : off + 2] = struct.pack("<H", msg.VERSION + 1)
    with pytest.raises(UnsupportedVersion) as exc:
        decode(bytes(data))
    assert exc.value.version == msg.VERSION + 1 and exc.value.supported == msg.VERSION


def test_wrong_codec_version_and_magic_and_schema():
    data = bytearray(encode(examples()[0]))
    bad = bytearray(data)
    bad[2] = 99
    with pytest.raises(UnsupportedVersion):
        decode(bytes(bad))
    with pytest.raises(UnknownSchema):
        decode(b"XX" + bytes(data[2:]))
    renamed = bytes(data).replace(b"vservo.hal.JointState", b"vservo.hal.JointStatf")
    with pytest.raises(UnknownSchema):
        decode(renamed)
    with pytest.raises(WrongMessageType):
        decode(ArmRequest(1, 0.0, "ctl").encode(), JointVelocityCommand)
    with pytest.raises(OversizeMessage):  # over the largest ArmRequest: refused before reading it
        decode(bytes(data), ArmRequest)


def _replace_doubles(data: bytes, old: float, new: float) -> bytes:
    return data.replace(struct.pack("<d", old), struct.pack("<d", new))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_refused(bad):
    marker = 1234.5678
    cmd = JointVelocityCommand(1, 1.0, "ctl", np.array([0.1, marker, 0.0, 0, 0, 0]))
    with pytest.raises(InvalidField, match="velocities"):
        decode(_replace_doubles(encode(cmd), marker, bad))
    fs = examples()[9]
    L = np.array(fs.L)
    L[2, 3] = marker
    fs2 = FeatureSetMsg(fs.seq, fs.stamp, fs.image_seq, fs.image_stamp, True, "", fs.s, L, fs.uv, fs.depths)
    with pytest.raises(InvalidField, match="'L'"):
        decode(_replace_doubles(encode(fs2), marker, bad))
    st_msg = JointStateMsg(1, marker, np.zeros(6), np.zeros(6))
    with pytest.raises(InvalidField, match="stamp"):
        decode(_replace_doubles(encode(st_msg), marker, bad))


def test_non_finite_values_cannot_be_built_either():
    with pytest.raises(ValueError):
        JointVelocityCommand(1, 1.0, "ctl", np.array([np.nan] * 6))


def test_wrong_shapes_are_refused():
    with pytest.raises(InvalidField, match="dimension 'n'"):
        JointStateMsg(1, 0.0, np.zeros(6), np.zeros(5))
    with pytest.raises(InvalidField, match="shape"):
        FeatureSetMsg(1, 0.0, 1, 0.0, True, "", np.zeros(5), np.zeros((6, 6)), np.zeros((4, 2)), np.ones(4))
    # A payload whose L is announced 6x5 (with the bytes to match) is refused on decode.
    fs = examples()[9]
    data = encode(fs)
    good = struct.pack("<BII", 2, 6, 6)
    i = data.index(good)
    L_bytes = np.asarray(fs.L, "<f8").tobytes()
    bad = data[:i] + struct.pack("<BII", 2, 6, 5) + L_bytes[: 8 * 30] + data[i + 9 + len(L_bytes) :]
    with pytest.raises(InvalidField, match="'L'"):
        decode(bad)


def test_invalid_enumerations_and_inconsistent_fields_are_refused():
    with pytest.raises(ValueError):
        HalStatus(1, 2.0, "flying", "active", "", "", 0, 0)
    with pytest.raises(ValueError):
        ImageMsg(1, 0.0, 4, 4, 3, "raw", b"\0" * 10)
    with pytest.raises(ValueError):
        FeatureSetMsg(1, 0.0, 1, 0.0, False, "", np.zeros(6), np.zeros((6, 6)), np.zeros((0, 2)), np.zeros(0))
    data = encode(HalStatus(1, 2.0, "armed", "active", "", "", 0, 0))
    with pytest.raises(InvalidField):
        decode(data.replace(b"armed", b"xrmed"))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=400))
def test_random_bytes_never_crash(data):
    try:
        decode(data)
    except DecodeError:
        pass


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.data())
def test_mutated_valid_messages_decode_or_raise_decode_error(data):
    msg = data.draw(st.sampled_from(examples()))
    raw = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    try:
        out = decode(bytes(raw))
    except DecodeError:
        return
    for f in out.FIELDS:  # whatever decodes satisfies the declared shapes and finiteness
        v = getattr(out, f.name)
        if isinstance(v, np.ndarray) and f.finite:
            assert np.isfinite(v).all()


def test_inbox_counts_and_drops_bad_payloads():
    drops = DropCounters()
    box = Inbox(JointVelocityCommand, drops)
    good = JointVelocityCommand(1, 0.0, "ctl", np.zeros(6))
    assert box.offer(b"garbage") is None
    assert box.offer(encode(good)[:-3]) is None
    assert box.offer(encode(ArmRequest(1, 0.0, "ctl"))) is None
    data = bytearray(encode(good))
    off = _version_offset(data)
    data[off : off + 2] = struct.pack("<H", 9)
    assert box.offer(bytes(data)) is None
    assert box.latest()[0] is None and box.received == 0
    assert drops.by_reason == {"decode": 3, "version": 1} and drops.total == 4
    assert "version 9" in drops.last_error
    assert box.offer(encode(good)) is not None
    assert box.latest()[0].seq == 1 and box.received == 1 and len(box.drain()) == 1 and box.drain() == []


# -- the compiled fast path (Layout) against the checked reader ---------------------------
from hal.runtime.codec import _decode_checked, _nonfinite_bits, all_finite


def _same_outcome(payload: bytes):
    """decode (fast path first) and the checked reader agree: the same message, or the
    same error class and text."""
    try:
        fast = decode(payload)
    except DecodeError as exc:
        with pytest.raises(type(exc)) as checked:
            _decode_checked(payload)
        assert str(checked.value) == str(exc)
        return None
    _equal(fast, _decode_checked(payload))
    return fast


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.SCHEMA)
def test_fast_path_decodes_what_the_checked_reader_decodes(msg):
    out = _same_outcome(encode(msg))
    _equal(msg, out)
    assert encode(out) == encode(msg)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.data())
def test_fast_path_and_checked_reader_agree_on_mutated_payloads(data):
    raw = bytearray(encode(data.draw(st.sampled_from(examples()))))
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    _same_outcome(bytes(raw[:cut]))
    _same_outcome(bytes(raw))


def test_decoded_arrays_are_read_only_views_of_a_bytes_payload_and_copies_of_others():
    msg = examples()[9]  # a feature set: four arrays
    data = encode(msg)
    out = decode(data)
    for name in ("s", "L", "uv", "depths"):
        a = getattr(out, name)
        assert not a.flags.writeable and np.shares_memory(a, np.frombuffer(data, np.uint8))
    mutable = bytearray(data)
    out = decode(mutable)
    mutable[-8:] = struct.pack("<d", 99.0)  # the last depth, after decoding
    np.testing.assert_array_equal(out.depths, msg.depths)


def test_fortran_ordered_and_integer_arrays_and_numpy_scalars_are_encoded_by_value():
    L = np.asfortranarray(rng.normal(size=(6, 6)))
    fs = FeatureSetMsg(np.uint64(1), np.float64(2.0), 3, 4.0, np.bool_(True), "", np.arange(6), L, np.ones((4, 2), np.float32), np.full(4, 2))
    out = decode(encode(fs))
    np.testing.assert_array_equal(out.L, L)
    np.testing.assert_array_equal(out.s, np.arange(6.0))
    assert out.valid is True and out.seq == 1


def test_all_finite_is_exact_even_when_the_sum_overflows():
    assert all_finite(np.full(6, 1e308)) and all_finite(np.zeros(0)) and all_finite(np.ones(10_000))
    for bad in (np.nan, np.inf, -np.inf):
        for size in (1, 36, 10_000):
            a = np.ones(size)
            a[size // 2] = bad
            assert not all_finite(a)
    assert not all_finite(np.array([np.inf, -np.inf]))


def test_consecutive_fixed_fields_share_one_struct():
    segments = HalStatus.LAYOUT.segments
    assert [type(s).__name__ for s in segments] == ["_FixedRun", "_Text", "_Text", "_Text", "_Text", "_FixedRun", "_Text", "_FixedRun", "_Text", "_FixedRun"]
    assert segments[0].struct.format == "<Qd"
    assert JointStateMsg.LAYOUT.header == b"VS\x01" + bytes([len(JointStateMsg.SCHEMA)]) + JointStateMsg.SCHEMA.encode() + b"\x01\x00"


def _joint_state_payload(positions, velocities) -> bytes:
    """A joint-state payload written by hand (any shapes and values, even ones the message
    refuses)."""
    parts = [JointStateMsg.LAYOUT.header, struct.pack("<Qd", 7, 1.5)]
    for a in (np.asarray(positions, float), np.asarray(velocities, float)):
        parts += [struct.pack("<BI", 1, a.size), a.tobytes()]
    return b"".join(parts)


def test_a_payload_length_once_decoded_is_read_whole_and_still_checked():
    good = JointStateMsg(7, 1.5, np.arange(6.0), -np.arange(6.0))
    assert _joint_state_payload(good.positions, good.velocities) == encode(good)
    _equal(decode(encode(good)), good)
    plan = JointStateMsg.LAYOUT.plans_by_length[len(encode(good))]
    assert plan is JointStateMsg.LAYOUT.plans[((6,), (6,))] and plan.size == len(encode(good))
    assert plan.source.count("unpack_from") == 1  # every number in one unpack
    _equal(plan.take(encode(good)), good)
    _equal(_same_outcome(encode(good)), good)  # through the plan
    huge_payload = _joint_state_payload(np.full(6, 1e308), np.full(6, -np.finfo(float).max))  # finite, whatever their sum
    huge = plan.take(huge_payload)  # the finiteness test reads the bits: exact
    assert huge is not None and huge.positions[0] == 1e308 and huge.velocities[0] == -np.finfo(float).max
    _equal(_same_outcome(huge_payload), huge)
    subnormal_payload = _joint_state_payload(np.full(6, 5e-324), np.full(6, -0.0))
    _equal(plan.take(subnormal_payload), _decode_checked(subnormal_payload))
    for positions, velocities in (
        (np.r_[np.nan, np.ones(5)], np.ones(6)),
        (np.ones(6), np.r_[np.ones(5), -np.inf]),
        (np.ones(6), np.r_[np.ones(5), np.inf]),
        (np.r_[np.ones(3), -np.nan, np.ones(2)], np.ones(6)),
        (np.ones(5), np.ones(7)),  # the same length, dimension "n" disagrees
        (np.ones(0), np.ones(12)),
    ):
        payload = _joint_state_payload(positions, velocities)
        assert len(payload) == len(encode(good))
        assert plan.take(payload) is None
        assert _same_outcome(payload) is None
    assert JointStateMsg.LAYOUT.plans_by_length[len(encode(good))] is plan
    assert not ImageMsg.LAYOUT.plannable and not ControllerStatus.LAYOUT.plannable  # bytes, str[]: segment by segment
    assert HalStatus.LAYOUT.plannable and JointVelocityCommand.LAYOUT.plannable


# -- the generated build (Layout.init) and plan reader (_Plan.take) against the generic ones


def _plannable_examples():
    return [m for m in examples() if type(m).LAYOUT.plannable]


def _built_generically(cls, values):
    """A message of ``values`` (in field order) made by the generic ``__post_init__``
    (:meth:`Layout.prepare`) instead of the generated ``__init__``."""
    msg = object.__new__(cls)
    msg.__dict__.update(zip(cls.LAYOUT.names, values))
    cls.LAYOUT.prepare(msg)
    return msg


def _random_values(cls, draw_rng):
    """Valid field values of ``cls`` (plannable) of random sizes, texts and numbers."""
    dims, values = {}, []
    for f in cls.FIELDS:
        if f.kind == "u64":
            values.append(int(draw_rng.integers(0, 2**63)) * 2 + int(draw_rng.integers(0, 2)))
        elif f.kind == "i64":
            values.append(int(draw_rng.integers(-(2**62), 2**62)))
        elif f.kind == "f64":
            values.append(float(draw_rng.normal() * 10.0 ** draw_rng.integers(-3, 6)))
        elif f.kind == "bool":
            values.append(bool(draw_rng.integers(0, 2)))
        elif f.kind == "f64[]":
            shape = tuple(want if type(want) is int else dims.setdefault(want, int(draw_rng.integers(1, 9))) if want else int(draw_rng.integers(1, 9)) for want in f.shape)
            values.append(draw_rng.normal(size=shape) * 100.0)
        else:
            text = "".join(draw_rng.choice(list("abcé-Ω 0"), size=int(draw_rng.integers(1, 12))))
            values.append(json.dumps({"text": text}) if f.kind == "json" else text)
    return values


@pytest.mark.parametrize("msg", _plannable_examples(), ids=lambda m: m.SCHEMA)
def test_generated_build_writes_the_payload_of_the_generic_encoder(msg):
    cls = type(msg)
    cls.LAYOUT.clear_plans()  # a cache: room for the signatures of this test (at most _MAX_PLANS)
    r = np.random.default_rng(3)
    for trial in range(12):
        values = [getattr(msg, f.name) for f in cls.FIELDS] if trial == 0 else _random_values(cls, r)
        if trial == 0:
            values = [np.array(v) if isinstance(v, np.ndarray) else v for v in values]
        try:
            generic = _built_generically(cls, values)
        except ValueError:  # the message's own validate() refuses these random values
            with pytest.raises(ValueError):
                cls(*values)
            continue
        fast = cls(*values)
        assert fast._payload is not None and generic._payload is None  # built by the plan, kept
        _equal(fast, generic)
        assert encode(fast) == b"".join(cls.LAYOUT.encode_parts(generic)) == b"".join(cls.LAYOUT.encode_parts(fast))
        for f in cls.FIELDS:
            if f.kind == "f64[]":
                a = getattr(fast, f.name)
                assert a.dtype == np.float64 and not a.flags.writeable
                with pytest.raises(ValueError):
                    a.setflags(write=True)  # a view of the payload, which is bytes
        out = cls.LAYOUT.plans[cls.LAYOUT.signature(values)].take(encode(fast))  # the plan the build made
        assert out is not None and encode(out) == encode(fast)
        _equal(out, _decode_checked(encode(fast)))
        _equal(decode(encode(fast), cls), out)


def _error_of(make, *args):
    """(class, text) of the exception ``make(*args)`` raises, or None."""
    try:
        make(*args)
    except Exception as exc:  # noqa: BLE001 - the class and text are compared
        return type(exc), str(exc)
    return None


def test_generated_build_refuses_what_the_generic_one_refuses_with_the_same_errors():
    q = np.linspace(-1.0, 1.0, 6)
    bad = {
        JointStateMsg: [
            (1, 0.0, np.r_[np.nan, q[1:]], q), (1, 0.0, q, np.r_[q[:5], np.inf]), (1, np.inf, q, q), (1, np.nan, q, q),
            (1, 0.0, q, q[:5]), (1, 0.0, q.reshape(2, 3), q), (-1, 0.0, q, q), (2**64, 0.0, q, q), (True, 0.0, q, q),
            (1, "0", q, q), (1, 0.0, np.zeros(0), np.zeros(0)), (1, 0.0, np.array(["a"] * 6), q), (1, 0.0, None, q),
        ],
        JointVelocityCommand: [
            (1, 0.0, "", q, 0.0), (1, 0.0, "ctl", q, np.inf), (1, 0.0, 3, q, 0.0), (1, 0.0, "ctl", np.r_[q, np.nan], 0.0),
            (1, 0.0, "ctl", q.reshape(3, 2), 0.0),
        ],
        DotPixelsMsg: [(1, 0.0, 640, 480, True, np.zeros((4, 3))), (1, 0.0, 640, 480, 1, np.zeros((4, 2))), (1, 0.0, 640, -1, True, np.zeros((4, 2)))],
        HalStatus: [(1, 0.0, "flying", "active", "", "", 0, 0), (1, 0.0, "armed", "active", "", "", -3, 0)],
    }
    for cls, cases in bad.items():
        for values in cases:
            expected = _error_of(_built_generically, cls, list(values))
            assert expected is not None, (cls, values)
            assert _error_of(cls, *values) == expected, (cls, values)


def test_generated_build_falls_back_to_the_generic_checks_on_other_types_and_layouts():
    for msg in (
        JointStateMsg(np.uint64(1), 0, [0.0] * 6, np.arange(6)),  # numpy int, int stamp, a list, int elements
        JointStateMsg(1, 0.0, np.ones(6, np.float32), np.ones(6).astype(object)),
        JointStateMsg(1, 0.0, np.arange(12.0)[::2], np.ones(6)),  # not C-contiguous: copied by the generic build
        JointStateMsg(1, 0.0, np.ones(6), np.ones(6).astype(">f8")),  # big-endian
        DotPixelsMsg(1, 0.0, 4, 4, np.bool_(True), np.asfortranarray(np.ones((3, 2)))),
        DotPixelsMsg(1, 0.0, 4, 4, True, np.asfortranarray(np.arange(6.0).reshape(3, 2))),  # Fortran order
    ):
        assert msg._payload is None
        _equal(decode(encode(msg)), msg)
    np.testing.assert_array_equal(JointStateMsg(1, 0.0, np.arange(12.0)[::2], np.ones(6)).positions, np.arange(0.0, 12.0, 2.0))


def test_the_bit_test_of_finiteness_agrees_with_numpy_on_every_kind_of_float64():
    r = np.random.default_rng(5)
    special = np.array([0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, np.finfo(float).max, -np.finfo(float).max, np.inf, -np.inf, np.nan, -np.nan])
    nan_payloads = (np.uint64(0x7FF0000000000001) | r.integers(0, 2**51, size=8, dtype=np.uint64)).view(np.float64)  # quiet and signalling NaNs
    pool = np.concatenate([special, nan_payloads, r.integers(0, 2**64, size=200, dtype=np.uint64).view(np.float64)])
    for trial in range(300):
        numbers = r.choice(pool, size=int(r.integers(1, 9)))
        skip = int(r.integers(0, 6))  # numbers at any byte offset, other bytes around them
        payload = bytes(r.integers(0, 256, size=skip, dtype=np.uint8)) + b"".join(
            x.tobytes() + bytes(r.integers(0, 256, size=3, dtype=np.uint8)) for x in numbers
        )
        exponents, carries, signs = _nonfinite_bits([skip + 11 * k for k in range(len(numbers))])
        nonfinite = bool(((int.from_bytes(payload, "little") & exponents) + carries) & signs)
        assert nonfinite == (not np.isfinite(numbers).all()), (trial, numbers)
    assert _nonfinite_bits([]) == (0, 0, 0)


def test_generated_build_takes_huge_finite_numbers_and_refuses_every_non_finite_one():
    huge = np.r_[np.full(3, np.finfo(float).max), np.full(3, -1e308)]  # finite, whatever their sum
    msg = JointStateMsg(1, 1e308, huge, huge)
    assert msg._payload is not None  # the fast path: its finiteness test reads the bits, exact
    _equal(decode(encode(msg)), msg)
    _equal(msg, _built_generically(JointStateMsg, [1, 1e308, huge, huge]))
    for bad in (np.nan, -np.nan, np.inf, -np.inf):
        for i in range(6):
            values = np.ones(6)
            values[i] = bad
            with pytest.raises(InvalidField, match="velocities.*NaN or infinite"):
                JointVelocityCommand(1, 0.0, "ctl", values, 0.0)
        with pytest.raises(InvalidField, match="source_stamp.*not finite"):
            JointVelocityCommand(1, 0.0, "ctl", np.ones(6), bad)


def test_a_rebuilt_message_writes_a_new_payload():
    msg = JointVelocityCommand(1, 0.0, "ctl", np.zeros(6))
    other = dataclasses.replace(msg, controller_id="other", velocities=np.ones(6))
    assert decode(encode(other)).controller_id == "other" and decode(encode(msg)).controller_id == "ctl"
    np.testing.assert_array_equal(decode(encode(other)).velocities, np.ones(6))


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.data())
def test_what_a_plan_takes_the_checked_reader_reads_the_same(data):
    msg = data.draw(st.sampled_from(_plannable_examples()))
    raw = bytearray(encode(msg))
    plan = type(msg).LAYOUT.plans_by_length[len(raw)]
    for _ in range(data.draw(st.integers(1, 3))):
        raw[data.draw(st.integers(len(type(msg).LAYOUT.header), len(raw) - 1))] = data.draw(st.integers(0, 255))
    try:
        taken = plan.take(bytes(raw))
    except ValueError:  # invalid UTF-8 or JSON, or validate() refuses: as None, decode's fallback
        taken = None
    try:
        checked = _decode_checked(bytes(raw))
    except DecodeError:
        assert taken is None
        return
    if taken is not None:
        _equal(taken, checked)


def test_the_generated_init_takes_the_dataclass_parameters():
    for cls in registered_schemas().values():
        if not cls.LAYOUT.plannable:
            continue
        parameters = list(inspect.signature(cls).parameters.values())
        assert [p.name for p in parameters] == [f.name for f in dataclasses.fields(cls)]
        assert [p.default for p in parameters] == [inspect.Parameter.empty if f.default is dataclasses.MISSING else f.default for f in dataclasses.fields(cls)]
    cmd = JointVelocityCommand(velocities=np.ones(6), controller_id="ctl", stamp=2.0, seq=4)
    assert cmd._payload is not None and cmd.source_stamp == 0.0
    _equal(decode(encode(cmd)), JointVelocityCommand(4, 2.0, "ctl", [1.0] * 6, 0.0))
    with pytest.raises(TypeError):
        JointVelocityCommand(1, 2.0, "ctl")  # velocities missing, as with the dataclass __init__


def test_a_message_the_generator_cannot_take_keeps_the_dataclass_init_and_the_generic_checks():
    @dataclass(frozen=True, kw_only=True)
    class KeywordOnly(Message):
        SCHEMA: ClassVar[str] = "vservo.test.KeywordOnly"
        VERSION: ClassVar[int] = 1
        seq: int = wire("u64")
        values: np.ndarray = wire("f64[]", (None,), max_len=16)

    @dataclass(frozen=True)
    class NamedLikeTheGenerator(Message):
        SCHEMA: ClassVar[str] = "vservo.test.NamedLikeTheGenerator"
        VERSION: ClassVar[int] = 1
        plan: int = wire("u64")
        values: np.ndarray = wire("f64[]", (None,), max_len=16)

    try:
        for cls in (register(KeywordOnly), register(NamedLikeTheGenerator)):
            assert not cls.LAYOUT.plannable and cls.LAYOUT.init is None
            msg = cls(**{cls.FIELDS[0].name: 3, "values": np.arange(3.0)})
            assert msg._payload is None and not msg.values.flags.writeable
            _equal(decode(encode(msg), cls), msg)
            with pytest.raises(InvalidField, match="values"):
                cls(**{cls.FIELDS[0].name: 3, "values": np.array([np.nan])})
    finally:
        from hal.runtime import codec

        for cls in (KeywordOnly, NamedLikeTheGenerator):
            codec._REGISTRY.pop(cls.SCHEMA, None)
            codec._LAYOUTS.pop(cls.LAYOUT.header, None)
