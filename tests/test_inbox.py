"""The inboxes of a program, in one process with a fake clock (issue 26): the owner's slot
pinned against a flood of fresh ids, the budgets of each sender and of the strangers of a
key, and the refusal of a payload over its type's largest encoding before it is decoded."""

from __future__ import annotations

import numpy as np
import pytest

import hal.runtime.inbox as inbox_module
from hal.messages import ArmRequest, JointVelocityCommand
from hal.runtime.inbox import Budget, DropCounters, Inbox, SenderInbox


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def command(cid: str, seq: int = 1, v: float = 0.1) -> bytes:
    return JointVelocityCommand(seq, 0.0, cid, np.full(6, v)).encode()


def _sender_box(clock, **kw):
    return SenderInbox(JointVelocityCommand, DropCounters(), lambda m: m.controller_id, clock=clock, **kw)


def _adaptive_flood(box, clock, rounds: int, pin: bool):
    """The probe's flood: the owner sends at 100 Hz and each of its commands is answered
    with 64 fresh ids; the HAL drains every 10 ms. Returns the cycles whose drain had the
    owner's command, of ``rounds``."""
    fresh = 0
    with_owner = 0
    for k in range(rounds):
        if pin:
            box.pin("owner")
        box.offer(command("owner", k + 1))
        for _ in range(64):
            fresh += 1
            box.offer(command(f"stranger-{fresh}", 1, 0.9))
        clock.t += 0.01
        got = box.drain()
        with_owner += "owner" in got and got["owner"][1].seq == k + 1
    return with_owner


def test_the_pinned_owner_keeps_its_slot_under_the_adaptive_flood_of_fresh_ids():
    clock = FakeClock()
    box = _sender_box(clock)
    rounds = 500  # 5 s at 100 Hz: 32,000 strangers' commands
    assert _adaptive_flood(box, clock, rounds, pin=True) == rounds
    by_reason = box.drops.by_reason
    assert by_reason["rate_key"] > 0 and by_reason["rate_sender"] == 0, by_reason  # the strangers over their budget, never the owner


def test_without_the_pin_the_same_flood_evicts_the_owner():
    """What the pin prevents: a table of senders that strangers fill (the probe's finding,
    4,851 evictions and 4 stops in 15 s)."""
    clock = FakeClock()
    box = _sender_box(clock, strangers_budget=Budget(rate=1e9, burst=1e9))  # budgets aside: the table alone
    assert _adaptive_flood(box, clock, 100, pin=False) == 0
    assert box.drops.by_reason["evicted"] >= 100


def test_strangers_evict_among_themselves_the_one_silent_the_longest():
    clock = FakeClock()
    box = _sender_box(clock, max_senders=3)
    box.pin("owner")
    box.offer(command("owner"))
    for name in ("a", "b", "c"):
        box.offer(command(name))
        clock.t += 0.001
    box.offer(command("a", 2))  # a heard again: b is now the silent longest
    box.offer(command("d"))
    got = box.drain()
    assert set(got) == {"owner", "a", "c", "d"} and got["a"][2] == 2
    assert box.drops.by_reason["evicted"] == 1
    box.pin("e")  # a new owner: the old one becomes a stranger and evicts the silent longest among them
    box.offer(command("owner", 5))
    box.offer(command("e", 1))
    assert set(box.drain()) == {"owner", "e"} and box.pinned == "e"


def test_each_sender_within_its_budget_and_the_others_unaffected():
    clock = FakeClock()
    budget = Budget(rate=100.0, burst=10.0)
    box = _sender_box(clock, sender_budget=budget, strangers_budget=Budget(rate=1e6, burst=1e6))
    box.pin("owner")
    accepted = 0
    for i in range(2000):  # 1 s at 2 kHz: 20 times its budget
        accepted += box.offer(command("greedy", i)) is not None
        if i % 20 == 0:
            assert box.offer(command("owner", i)) is not None  # 100 Hz: within its budget
            assert box.offer(command("polite", i)) is not None
        clock.t += 0.0005
    assert budget.burst + 100 * 1.0 - 2 <= accepted <= budget.burst + 100 * 1.0 + 1, accepted
    assert box.drops.by_reason["rate_sender"] == 2000 - accepted
    got = box.drain()
    assert got["owner"][2] == 100 and got["polite"][2] == 100


def test_the_owner_is_held_to_its_own_budget_too():
    clock = FakeClock()
    box = _sender_box(clock, sender_budget=Budget(rate=10.0, burst=5.0))
    box.pin("owner")
    assert sum(box.offer(command("owner", i)) is not None for i in range(50)) == 5
    assert box.drops.by_reason["rate_sender"] == 45


def test_the_strangers_over_their_budget_are_dropped_before_decoding(monkeypatch):
    clock = FakeClock()
    box = _sender_box(clock, strangers_budget=Budget(rate=100.0, burst=20.0))
    box.pin("owner")
    decoded = []
    real = inbox_module.decode_counted

    def counting(payload, message_type, drops):
        decoded.append(payload)
        return real(payload, message_type, drops)

    monkeypatch.setattr(inbox_module, "decode_counted", counting)
    for i in range(1000):
        box.offer(command(f"fresh-{i}"))
    assert len(decoded) == 20  # the budget's burst; then each is dropped on the spent budget, undecoded
    assert box.drops.by_reason["rate_key"] == 1000 - 20
    assert box.offer(command("owner", 7)) is not None  # holds the owner's id: decoded, accepted
    forged = JointVelocityCommand(1, 0.0, "stranger", np.zeros(6), 0.0).encode().replace(b"stranger", b"owner\x00\x00\x00")
    n = len(decoded)
    assert box.offer(forged) is None  # another id that holds the owner's: decoded, then dropped on the strangers' budget
    got = box.drain()
    assert len(decoded) == n + 1 and "owner" in got and len(got) == 1 + 20 and box.drops.by_reason["rate_key"] == 1000 - 20 + 1


def test_a_payload_over_its_types_largest_is_refused_before_decoding(monkeypatch):
    monkeypatch.setattr(inbox_module, "decode_counted", lambda *a: pytest.fail("decoded"))
    huge_id = ArmRequest(1, 0.0, "c" * 64).encode().replace(b"c" * 64, b"c" * (10 << 20))
    drops = DropCounters()
    boxes = [SenderInbox(ArmRequest, drops, lambda m: m.controller_id), Inbox(ArmRequest, drops)]
    for box in boxes:
        assert box.max_size == ArmRequest.LAYOUT.max_size < 200
        assert box.offer(huge_id) is None
        assert box.refuse_oversize(len(huge_id)) and not box.refuse_oversize(box.max_size)
    assert drops.by_reason == {"oversize": 4}
    assert len(drops.last_error) < 200 and "10485" in drops.last_error  # its length, never its content

