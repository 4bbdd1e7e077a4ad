"""The codec's fast path (hal/runtime/codec_plans.py) against its field-by-field engine
(hal/runtime/codec_layout.py): the same payloads written, the same messages read, the same
refusals with the same errors, on every plannable message type and random values."""

import dataclasses
import inspect
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.messages import DotPixelsMsg, HalStatus, ImageMsg, JointStateMsg, JointVelocityCommand
from hal.runtime.codec import DecodeError, InvalidField, decode, encode, registered_schemas
from hal.runtime.codec_plans import MAX_PLANS, nonfinite_masks
from controller.messages import ControllerStatus
from test_codec import _equal, _error_of, _joint_state_payload, examples


def _plannable_examples():
    return [m for m in examples() if type(m).LAYOUT.plannable]


def _built_checked(cls, values):
    """A message of ``values`` (in field order) written field by field
    (:meth:`Layout.prepare_checked`), not by a plan."""
    defaults = [f.default for f in dataclasses.fields(cls)][len(values):]  # the fields left out
    msg = object.__new__(cls)
    msg.__dict__.update(zip(cls.LAYOUT.names, [*values, *defaults]))
    cls.LAYOUT.prepare_checked(msg)
    return msg


def _read_checked(payload: bytes):
    """The message of ``payload`` read field by field (:meth:`Layout.read`), not by a plan."""
    layout = decode(payload).LAYOUT  # a valid payload: its layout
    values, end = layout.read(payload, len(layout.header))
    assert end == len(payload)
    return layout.build(values)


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
def test_a_plan_writes_and_reads_the_payload_of_the_field_by_field_engine(msg):
    cls = type(msg)
    cls.LAYOUT.clear_plans()  # a cache: room for the signatures of this test (at most MAX_PLANS)
    r = np.random.default_rng(3)
    for trial in range(12):
        values = [np.array(getattr(msg, f.name)) if f.kind == "f64[]" else getattr(msg, f.name) for f in cls.FIELDS] if trial == 0 else _random_values(cls, r)
        try:
            checked = _built_checked(cls, values)
        except ValueError:  # the message's own validate() refuses these random values
            with pytest.raises(ValueError):
                cls(*values)
            continue
        planned = cls(*values)
        signature = tuple(values[i].shape if isinstance(values[i], np.ndarray) else len(values[i].encode()) for i in cls.LAYOUT.variable)
        assert signature in cls.LAYOUT.plans  # written by the plan of its signature
        _equal(planned, checked)
        assert encode(planned) == encode(checked) == b"".join(cls.LAYOUT.write(checked)[0])
        for f in cls.FIELDS:
            if f.kind == "f64[]":
                a = getattr(planned, f.name)
                assert a.dtype == np.float64 and not a.flags.writeable
                with pytest.raises(ValueError):
                    a.setflags(write=True)  # a view of the payload, which is bytes
        taken = cls.LAYOUT.plans[signature].take(encode(planned))
        assert taken is not None and encode(taken) == encode(planned)
        _equal(taken, _read_checked(encode(planned)))
        _equal(decode(encode(planned), cls), taken)


def test_a_plan_refuses_what_the_field_by_field_engine_refuses_with_the_same_errors():
    q = np.linspace(-1.0, 1.0, 6)
    bad = {
        JointStateMsg: [
            (1, 0.0, np.r_[np.nan, q[1:]], q), (1, 0.0, q, np.r_[q[:5], np.inf]), (1, np.inf, q, q), (1, np.nan, q, q),
            (1, 0.0, q, q[:5]), (1, 0.0, q.reshape(2, 3), q), (-1, 0.0, q, q), (2**64, 0.0, q, q), (True, 0.0, q, q),
            (1, "0", q, q), (1, 0.0, np.zeros(0), np.zeros(0)), (1, 0.0, np.array(["a"] * 6), q), (1, 0.0, None, q),
            (1, 0.0, np.zeros(65), np.zeros(65)),  # over the bound of the joints
        ],
        JointVelocityCommand: [
            (1, 0.0, "", q, 0.0), (1, 0.0, "ctl", q, np.inf), (1, 0.0, 3, q, 0.0), (1, 0.0, "ctl", np.r_[q, np.nan], 0.0),
            (1, 0.0, "ctl", q.reshape(3, 2), 0.0), (1, 0.0, "c" * 65, q, 0.0),
        ],
        DotPixelsMsg: [(1, 0.0, 640, 480, True, np.zeros((4, 3))), (1, 0.0, 640, 480, 1, np.zeros((4, 2))), (1, 0.0, 640, -1, True, np.zeros((4, 2)))],
        HalStatus: [(1, 0.0, "flying", "active", "", "", 0, 0), (1, 0.0, "armed", "active", "", "", -3, 0)],
    }
    for cls, cases in bad.items():
        for values in cases:
            expected = _error_of(_built_checked, cls, list(values))
            assert expected is not None, (cls, values)
            assert _error_of(cls, *values) == expected, (cls, values)


def test_values_a_plan_does_not_take_are_written_field_by_field_by_value():
    for msg in (
        JointStateMsg(np.uint64(1), 0, [0.0] * 6, np.arange(6)),  # numpy int, int stamp, a list, int elements
        JointStateMsg(1, 0.0, np.ones(6, np.float32), np.ones(6).astype(object)),
        JointStateMsg(1, 0.0, np.arange(12.0)[::2], np.ones(6)),  # not C-contiguous: copied
        JointStateMsg(1, 0.0, np.ones(6), np.ones(6).astype(">f8")),  # big-endian
        DotPixelsMsg(1, 0.0, 4, 4, np.bool_(True), np.asfortranarray(np.ones((3, 2)))),
        DotPixelsMsg(1, 0.0, 4, 4, True, np.asfortranarray(np.arange(6.0).reshape(3, 2))),  # Fortran order
    ):
        values = [getattr(msg, f.name) for f in type(msg).FIELDS]
        assert encode(msg) == encode(_built_checked(type(msg), values))
        _equal(decode(encode(msg)), msg)
    huge = np.r_[np.full(3, np.finfo(float).max), np.full(3, -1e308)]  # finite, whatever their sum
    msg = JointStateMsg(1, 1e308, huge, huge)  # by the plan: its finiteness test reads the bits, exact
    _equal(msg, _built_checked(JointStateMsg, [1, 1e308, huge, huge]))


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
        exponents, carries, signs = nonfinite_masks([skip + 11 * k for k in range(len(numbers))])
        nonfinite = bool(((int.from_bytes(payload, "little") & exponents) + carries) & signs)
        assert nonfinite == (not np.isfinite(numbers).all()), (trial, numbers)
    assert nonfinite_masks([]) == (0, 0, 0)


def test_a_payload_length_once_decoded_is_read_whole_and_still_checked():
    JointStateMsg.LAYOUT.clear_plans()
    good = JointStateMsg(7, 1.5, np.arange(6.0), -np.arange(6.0))
    assert _joint_state_payload(good.positions, good.velocities) == encode(good)
    take = JointStateMsg.LAYOUT.take_by_size[len(encode(good))]
    assert take is JointStateMsg.LAYOUT.plans[((6,), (6,))].take
    _equal(take(encode(good)), good)
    _equal(decode(encode(good)), good)
    huge_payload = _joint_state_payload(np.full(6, 1e308), np.full(6, -np.finfo(float).max))
    huge = take(huge_payload)
    assert huge is not None and huge.positions[0] == 1e308 and huge.velocities[0] == -np.finfo(float).max
    subnormal_payload = _joint_state_payload(np.full(6, 5e-324), np.full(6, -0.0))
    _equal(take(subnormal_payload), _read_checked(subnormal_payload))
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
        assert take(payload) is None
        with pytest.raises(InvalidField):  # the field-by-field engine names what is wrong
            decode(payload)
    assert not ImageMsg.LAYOUT.plannable and not ControllerStatus.LAYOUT.plannable  # bytes, str[]: field by field
    assert HalStatus.LAYOUT.plannable and JointVelocityCommand.LAYOUT.plannable


def test_plans_are_a_bounded_cache():
    JointStateMsg.LAYOUT.clear_plans()
    try:
        for n in range(1, 40):
            _equal(decode(encode(JointStateMsg(1, 0.0, np.ones(n), np.ones(n)))), JointStateMsg(1, 0.0, np.ones(n), np.ones(n)))
        assert len(JointStateMsg.LAYOUT.plans) == MAX_PLANS and len(JointStateMsg.LAYOUT.write_by_key) <= MAX_PLANS
    finally:
        JointStateMsg.LAYOUT.clear_plans()  # the tests after this one get the plans of their own signatures


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.data())
def test_what_a_plan_takes_the_field_by_field_engine_reads_the_same(data):
    msg = data.draw(st.sampled_from(_plannable_examples()))
    layout = type(msg).LAYOUT
    raw = bytearray(encode(msg))
    decode(bytes(raw))  # makes the plan of its signature
    take = layout.take_by_size[len(raw)]
    for _ in range(data.draw(st.integers(1, 3))):
        raw[data.draw(st.integers(len(layout.header), len(raw) - 1))] = data.draw(st.integers(0, 255))
    try:
        taken = take(bytes(raw))
    except ValueError:  # invalid UTF-8 or JSON, or validate() refuses: None for decode, which reads it field by field
        taken = None
    try:
        values, end = layout.read(bytes(raw), len(layout.header))
        checked = layout.build(values) if end == len(raw) else None
    except DecodeError:
        checked = None
    if checked is None:
        assert taken is None
    elif taken is not None:
        _equal(taken, checked)


def test_the_plans_init_takes_the_dataclass_parameters():
    for cls in registered_schemas().values():
        if not cls.LAYOUT.plannable:
            continue
        parameters = list(inspect.signature(cls).parameters.values())
        assert [p.name for p in parameters] == [f.name for f in dataclasses.fields(cls)]
        assert [p.default for p in parameters] == [inspect.Parameter.empty if f.default is dataclasses.MISSING else f.default for f in dataclasses.fields(cls)]
    cmd = JointVelocityCommand(velocities=np.ones(6), controller_id="ctl", stamp=2.0, seq=4)
    assert cmd.source_stamp == 0.0 and encode(cmd) == encode(JointVelocityCommand(4, 2.0, "ctl", np.ones(6), 0.0))
    _equal(decode(encode(cmd)), JointVelocityCommand(4, 2.0, "ctl", [1.0] * 6, 0.0))
    with pytest.raises(TypeError):
        JointVelocityCommand(1, 2.0, "ctl")  # velocities missing, as with the dataclass __init__
