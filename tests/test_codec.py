"""The one codec of vservo messages: round trips, and strict decoding of bad payloads
(random bytes, truncated, wrong version, NaN/inf, wrong shapes) — never a crash, always
a DecodeError, and a consumer that counts and drops."""

import dataclasses
import json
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


# -- the layouts: one engine writes, reads and checks -------------------------------------
from hal.runtime.codec import all_finite


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.SCHEMA)
def test_truncation_names_the_field_it_ends_in(msg):
    """Every cut of a valid payload names the field (or header part) the payload ends in."""
    data = encode(msg)
    names = {f.name for f in type(msg).FIELDS} | {"magic", "codec version", "schema length", "schema", "schema version"}
    for cut in range(len(data)):
        with pytest.raises(TruncatedMessage) as err:
            decode(data[:cut])
        assert err.value.field in names and err.value.needed > 0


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
    from hal.runtime.codec_layout import RUN, TEXT

    steps = HalStatus.LAYOUT.steps
    assert [step[0] for step in steps] == [RUN, TEXT, TEXT, TEXT, TEXT, RUN, TEXT, RUN, TEXT, RUN]
    assert steps[0][1].format == "<Qd"
    assert JointStateMsg.LAYOUT.header == b"VS\x01" + bytes([len(JointStateMsg.SCHEMA)]) + JointStateMsg.SCHEMA.encode() + b"\x01\x00"


def _joint_state_payload(positions, velocities, seq=7, stamp=1.5) -> bytes:
    """A joint-state payload written by hand (any shapes and values, even ones the message
    refuses)."""
    parts = [JointStateMsg.LAYOUT.header, struct.pack("<Qd", seq, stamp)]
    for a in (np.asarray(positions, float), np.asarray(velocities, float)):
        parts += [struct.pack("<B" + "I" * a.ndim, a.ndim, *a.shape), a.tobytes()]
    return b"".join(parts)


def _error_of(make, *args):
    """(class, text) of the exception ``make(*args)`` raises, or None."""
    try:
        make(*args)
    except Exception as exc:  # noqa: BLE001 - the class and text are compared
        return type(exc), str(exc)
    return None


def test_decoding_refuses_what_building_refuses_with_the_same_error():
    """The field checks are one: a payload written by hand with values the message refuses
    raises, on decoding, the InvalidField that building the message with them raises."""
    q = np.linspace(-1.0, 1.0, 6)
    huge = np.r_[np.full(3, np.finfo(float).max), np.full(3, -1e308)]  # finite, whatever their sum
    _equal(decode(_joint_state_payload(huge, huge)), JointStateMsg(7, 1.5, huge, huge))
    for positions, velocities, stamp in (
        (np.r_[np.nan, q[1:]], q, 1.5), (q, np.r_[q[:5], np.inf], 1.5), (q, np.r_[q[:5], -np.inf], 1.5),
        (q, q, np.inf), (q, q, np.nan), (q, q[:5], 1.5), (q.reshape(2, 3), q, 1.5), (np.zeros(0), np.zeros(12), 1.5),
    ):
        built = _error_of(JointStateMsg, 7, stamp, positions, velocities)
        assert built is not None and built[0] is InvalidField, (positions, velocities, stamp)
        assert _error_of(decode, _joint_state_payload(positions, velocities, stamp=stamp)) == built
    for bad in (np.nan, -np.nan, np.inf, -np.inf):
        with pytest.raises(InvalidField, match="source_stamp.*not finite"):
            JointVelocityCommand(1, 0.0, "ctl", np.ones(6), bad)
    with pytest.raises(InvalidField, match="bool byte is 2"):
        decode(_with_bool_byte(2))


def _with_bool_byte(value: int) -> bytes:
    """A valid dot-pixels payload whose ``visible`` byte is ``value``."""
    shown, hidden = (encode(DotPixelsMsg(6, 4.0, 640, 480, visible, np.ones((4, 2)))) for visible in (True, False))
    (at,) = [i for i, (a, b) in enumerate(zip(shown, hidden)) if a != b]  # the one byte that differs
    data = bytearray(shown)
    data[at] = value
    return bytes(data)


def test_a_rebuilt_message_writes_a_new_payload():
    msg = JointVelocityCommand(1, 0.0, "ctl", np.zeros(6))
    other = dataclasses.replace(msg, controller_id="other", velocities=np.ones(6))
    assert decode(encode(other)).controller_id == "other" and decode(encode(msg)).controller_id == "ctl"
    np.testing.assert_array_equal(decode(encode(other)).velocities, np.ones(6))


def test_keyword_only_messages_and_any_field_names_are_encoded_and_decoded():
    @dataclass(frozen=True, kw_only=True)
    class KeywordOnly(Message):
        SCHEMA: ClassVar[str] = "vservo.test.KeywordOnly"
        VERSION: ClassVar[int] = 1
        seq: int = wire("u64")
        values: np.ndarray = wire("f64[]", (None,), max_len=16)

    @dataclass(frozen=True)
    class NamedLikeInternals(Message):
        SCHEMA: ClassVar[str] = "vservo.test.NamedLikeInternals"
        VERSION: ClassVar[int] = 1
        plan: int = wire("u64")
        values: np.ndarray = wire("f64[]", (None,), max_len=16)

    from hal.runtime import codec_registry

    try:
        for cls in (register(KeywordOnly), register(NamedLikeInternals)):
            msg = cls(**{cls.FIELDS[0].name: 3, "values": np.arange(3.0)})
            assert not msg.values.flags.writeable
            _equal(decode(encode(msg), cls), msg)
            with pytest.raises(InvalidField, match="values"):
                cls(**{cls.FIELDS[0].name: 3, "values": np.array([np.nan])})
    finally:
        for cls in (KeywordOnly, NamedLikeInternals):
            codec_registry.REGISTRY.pop(cls.SCHEMA, None)
            codec_registry.LAYOUTS.pop(cls.LAYOUT.header, None)
