"""Bounded messages (issue 26): every field of variable size declares its maximum, every
decoding path refuses a value over it, a payload over the type's largest encoding is
refused before it is read, diagnostic texts are clipped when built, and docs/deploying.md
lists the maxima the code declares."""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from controller.messages import ControllerStatus
from hal.messages import MAX_JOINTS, ArmRequest, HalStatus, ImageMsg, JointStateMsg, JointVelocityCommand
from hal.runtime.codec import (
    CLIP_MARK,
    MAX_BYTES,
    MAX_ID_BYTES,
    MAX_TEXT_BYTES,
    InvalidField,
    Message,
    OversizeMessage,
    clip_utf8,
    decode,
    register,
    registered_schemas,
    wire,
)
from hal.runtime.health import NodeHealth
from vision.messages import MAX_DOTS, FeatureSetMsg

DOCS = Path(__file__).resolve().parents[1] / "docs" / "deploying.md"


def test_every_field_of_variable_size_declares_its_bound():
    for schema, cls in registered_schemas().items():
        for f in cls.FIELDS:
            variable = f.kind in ("str", "json", "bytes", "str[]") or (f.shape is not None and any(type(a) is not int for a in f.shape))
            assert (f.max_len is not None) == variable, (schema, f)
        assert cls.LAYOUT.max_size == len(cls.LAYOUT.header) + sum(f.max_size for f in cls.FIELDS)
    ids = [(cls, f) for cls in registered_schemas().values() for f in cls.FIELDS if f.name in ("controller_id", "session_id")]
    assert len(ids) >= 4 and all(f.max_len == MAX_ID_BYTES == 64 for _cls, f in ids)


@pytest.mark.parametrize(
    "declaration, complaint",
    [
        (lambda: wire("str"), "declares its bound"),
        (lambda: wire("f64[]", (None, 2)), "declares its bound"),
        (lambda: wire("f64[]", (6, 6), max_len=4), "not of"),
        (lambda: wire("str[]", max_len=8), "max_items"),
        (lambda: wire("bytes", max_len=MAX_BYTES + 1), "wire format"),
        (lambda: wire("json", max_len=64, clip=True), "clip"),
        (lambda: wire("f64[]", (None, None), max_len=1 << 11), "MAX_ARRAY_ELEMENTS"),
    ],
)
def test_register_refuses_a_field_without_a_bound_or_with_a_wrong_one(declaration, complaint):
    @dataclass(frozen=True)
    class Unbounded(Message):
        SCHEMA: ClassVar[str] = "vservo.test.Unbounded"
        VERSION: ClassVar[int] = 1
        seq: int = wire("u64")
        value: object = declaration()

    with pytest.raises(TypeError, match=complaint):
        register(Unbounded)


def _set_u32_before(payload: bytes, content: bytes, length: int, grow: int) -> bytes:
    """``payload`` with the text ``content`` (after its u32 length) made ``grow`` bytes longer."""
    old = struct.pack("<I", length) + content
    assert payload.count(old) == 1
    return payload.replace(old, struct.pack("<I", length + grow) + content + content[:1] * grow)


def _refused_by_every_path(payload: bytes, cls, field: str):
    """The decoder refuses ``payload``, naming ``field``, with and without the expected type."""
    with pytest.raises(InvalidField, match=field) as typed:
        decode(payload, cls)
    with pytest.raises(InvalidField, match=field) as untyped:
        decode(payload)
    assert str(typed.value) == str(untyped.value) and "over the bound" in str(typed.value)


def test_a_text_one_byte_over_its_bound_is_refused_on_every_path_even_in_a_payload_under_the_largest():
    ok = HalStatus(1, 0.0, "armed", "active", "c" * 64, "", 0, 1)
    assert decode(ok.encode(), HalStatus).controller_id == "c" * 64
    long_id = _set_u32_before(ok.encode(), b"c" * 64, 64, 1)
    assert len(long_id) < HalStatus.LAYOUT.max_size  # not refused for its size: for its field's bound
    _refused_by_every_path(long_id, HalStatus, "controller_id")
    with pytest.raises(InvalidField, match="controller_id"):
        HalStatus(1, 0.0, "armed", "active", "c" * 65, "", 0, 1)  # nor built locally


def test_an_array_axis_over_its_bound_is_refused_on_every_path():
    n = MAX_JOINTS
    ok = JointStateMsg(1, 0.0, np.zeros(n), np.zeros(n))
    assert decode(ok.encode(), JointStateMsg).positions.shape == (n,)
    with pytest.raises(InvalidField, match="positions"):
        JointStateMsg(1, 0.0, np.zeros(n + 1), np.zeros(n + 1))
    fs = FeatureSetMsg(1, 0.0, 1, 0.0, True, "", np.zeros(6), np.eye(6), np.zeros((MAX_DOTS, 2)), np.ones(MAX_DOTS))
    big = fs.encode()
    # uv of MAX_DOTS + 1 rows and depths of as many: each axis over its bound, the payload within the largest
    grown = big.replace(struct.pack("<BII", 2, MAX_DOTS, 2), struct.pack("<BII", 2, MAX_DOTS + 1, 2) + bytes(16)).replace(
        struct.pack("<BI", 1, MAX_DOTS) + np.ones(MAX_DOTS).tobytes(), struct.pack("<BI", 1, MAX_DOTS + 1) + np.ones(MAX_DOTS + 1).tobytes()
    )
    assert len(grown) == len(big) + 24 < FeatureSetMsg.LAYOUT.max_size  # room left by an empty lost_reason
    _refused_by_every_path(grown, FeatureSetMsg, "uv")
    cmd = JointVelocityCommand(1, 0.0, "c", np.zeros(8)).encode()
    wide = cmd.replace(struct.pack("<BI", 1, 8) + bytes(64), struct.pack("<BI", 1, MAX_JOINTS + 1) + bytes(8 * (MAX_JOINTS + 1)))
    assert len(wide) < JointVelocityCommand.LAYOUT.max_size  # a short id leaves room: the axis's bound refuses it
    _refused_by_every_path(wide, JointVelocityCommand, "velocities")


def test_a_list_over_its_items_or_an_item_over_its_length_is_refused():
    def status(stack):
        k = len(stack)
        return ControllerStatus(1, 0.0, "c", "running", "", tuple(stack), np.zeros(k), np.zeros(k), np.zeros(k), 0.0, 0.0, 0)

    assert decode(status(["t" * 64] * 64).encode(), ControllerStatus).stack[0] == "t" * 64
    with pytest.raises(InvalidField, match="items over the bound"):
        status(["t"] * 65)
    with pytest.raises(InvalidField, match="an item of 65 bytes"):
        status(["t" * 65])
    payload = status(["abc"]).encode()
    longer = payload.replace(struct.pack("<HH", 1, 3) + b"abc", struct.pack("<HH", 1, 65) + b"a" * 65)
    _refused_by_every_path(longer, ControllerStatus, "stack")


def test_a_payload_over_the_types_largest_is_refused_before_it_is_read():
    huge = ArmRequest(1, 0.0, "c" * 64).encode().replace(b"c" * 64, b"c" * (10 << 20))
    for reader in (lambda p: decode(p, ArmRequest), decode):
        with pytest.raises(OversizeMessage) as exc:
            reader(huge)
        assert exc.value.max_size == ArmRequest.LAYOUT.max_size and exc.value.size == len(huge)
        assert len(str(exc.value)) < 200  # its length, never its content


def test_a_diagnostic_text_is_clipped_when_built_and_refused_when_received():
    reason = "é" * 2000  # 4000 bytes of UTF-8
    status = HalStatus(1, 0.0, "stopping", "active", "c", reason, 0, 1, last_stop="x" * 5000)
    assert len(status.stop_reason.encode()) <= MAX_TEXT_BYTES and status.stop_reason.endswith(CLIP_MARK)
    assert status.stop_reason.startswith("é" * 500) and status.last_stop.startswith("x" * 1000)
    assert decode(status.encode(), HalStatus) == status
    health = NodeHealth(1, 0.0, "hal", "zid", "running", 1.0, 1.0, 0, 0, "e" * 10_000, 1.0)
    assert len(health.last_error) <= MAX_TEXT_BYTES
    ok = HalStatus(1, 0.0, "stopping", "active", "c", "r" * MAX_TEXT_BYTES, 0, 1)
    assert ok.stop_reason == "r" * MAX_TEXT_BYTES  # at the bound: kept whole
    _refused_by_every_path(_set_u32_before(ok.encode(), b"r" * MAX_TEXT_BYTES, MAX_TEXT_BYTES, 1), HalStatus, "stop_reason")
    assert clip_utf8("abc", 3) == "abc" and clip_utf8("abcd", 3) == CLIP_MARK and len(clip_utf8("€" * 10, 10).encode()) <= 10


def test_an_image_is_bounded_by_max_bytes():
    field = next(f for f in ImageMsg.FIELDS if f.name == "data")
    assert field.max_len == MAX_BYTES and ImageMsg.LAYOUT.max_size > MAX_BYTES


def test_the_docs_list_the_maxima_the_code_declares():
    """docs/deploying.md's table of the largest payload of each message type."""
    text = DOCS.read_text()
    rows = dict(re.findall(r"^\s*\| `(vservo\.[\w.]+)` \| ([\d,]+) \|", text, re.MULTILINE))
    assert {s: int(n.replace(",", "")) for s, n in rows.items()} == {s: c.LAYOUT.max_size for s, c in registered_schemas().items()}
    for claim in (f"ids ≤ {MAX_ID_BYTES} bytes", f"≤ {MAX_TEXT_BYTES} bytes", f"≤ {MAX_JOINTS} joints", f"≤ {MAX_DOTS} dots"):
        assert claim in text, claim
