"""Received messages of a program: :class:`Inbox` (the latest of one type on one key, and a
queue), :class:`SenderInbox` (the latest per sender, the owner's slot pinned, each sender and
the strangers together within a :class:`Budget`) and :class:`DropCounters` (the payloads
dropped, by reason); :mod:`hal.runtime.node` subscribes them to their keys.

Every inbox refuses a payload longer than its message type's largest encoding
(``LAYOUT.max_size``, from the bounds its fields declare, see :mod:`hal.runtime.codec`)
before decoding it: :meth:`Inbox.refuse_oversize` (the Zenoh callback calls it on the
payload's length alone, before copying the payload out of Zenoh)."""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

from dataclasses import dataclass

from hal.runtime.codec import DecodeError, Message, OversizeMessage, UnsupportedVersion, decode

M = TypeVar("M", bound=Message)


class DropCounters:
    """Counts of input messages dropped, by reason: ``oversize`` (longer than its type's
    largest encoding: not read), ``decode`` (not a valid message of the type), ``version``
    (a version this code does not read), ``wildcard`` (published on a key expression with
    wildcards), ``evicted`` (a stranger's message pushed out of a full table of senders),
    ``rate_sender`` (its sender over its :class:`Budget`), ``rate_key`` (the strangers of a
    key over theirs)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.by_reason: dict[str, int] = collections.Counter()
        self.last_error = ""

    def count(self, reason: str, error: str = "") -> None:
        with self._lock:
            self.by_reason[reason] += 1
            if error:
                self.last_error = error

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.by_reason.values())

    def snapshot(self) -> dict[str, int]:
        """reason -> count, of the reasons counted so far."""
        with self._lock:
            return dict(self.by_reason)


def decode_counted(payload: bytes | bytearray | memoryview, message_type: type[M] | None, drops: DropCounters) -> M | None:
    """``payload`` decoded as ``message_type`` (None: any registered message), or None with
    the failure counted in ``drops`` ("oversize": longer than the type's largest encoding,
    not read; "version": a version this code does not read; "decode": anything else wrong)."""
    try:
        return decode(payload, message_type)
    except OversizeMessage as exc:
        drops.count("oversize", str(exc))
    except UnsupportedVersion as exc:
        drops.count("version", str(exc))
    except DecodeError as exc:
        drops.count("decode", str(exc))
    return None


class _BoundedInbox(Generic[M]):
    """What every inbox shares: its message type, its drop counters, and the refusal of a
    payload over the type's largest encoding."""

    def __init__(self, message_type: type[M], drops: DropCounters, clock: Callable[[], float]) -> None:
        self.message_type = message_type
        self.drops = drops
        self._clock = clock
        self._lock = threading.Lock()
        self.received = 0
        #: [bytes] the longest payload read (see :meth:`refuse_oversize`)
        self.max_size = message_type.LAYOUT.max_size
        self._oversize_text = f"{message_type.SCHEMA}: payload of %d bytes over the largest of this type ({self.max_size} bytes)"

    def refuse_oversize(self, size: int) -> bool:
        """Whether a payload of ``size`` [bytes] is over :attr:`max_size` (then counted as
        ``oversize``, never to be read)."""
        if size <= self.max_size:
            return False
        self.drops.count("oversize", self._oversize_text % size)
        return True


class Inbox(_BoundedInbox[M]):
    """Received messages of one type on one key: the latest (with its receive time on the
    monotonic clock [s]) and a bounded queue of all of them.

    :meth:`offer` is what the Zenoh subscriber calls with each payload; it decodes it and
    counts a bad one in ``drops`` instead of raising.
    """

    def __init__(self, message_type: type[M], drops: DropCounters, queue_len: int = 64, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(message_type, drops, clock)
        self._latest: M | None = None
        self._latest_rx = -float("inf")
        self._queue: collections.deque[tuple[float, M]] = collections.deque(maxlen=queue_len)
        self.listeners: list[Callable[[M, float], None]] = []

    def offer(self, payload: bytes | bytearray | memoryview) -> M | None:
        if self.refuse_oversize(len(payload)):
            return None
        msg = decode_counted(payload, self.message_type, self.drops)
        if msg is None:
            return None
        rx = self._clock()
        with self._lock:
            self._latest = msg
            self._latest_rx = rx
            self._queue.append((rx, msg))
            self.received += 1
        for listener in self.listeners:
            listener(msg, rx)
        return msg

    def latest(self) -> tuple[M | None, float]:
        """(latest message or None, its receive time [s, monotonic])."""
        with self._lock:
            return self._latest, self._latest_rx

    def drain(self) -> list[tuple[float, M]]:
        """All messages queued since the last call, oldest first, as (receive time, message)."""
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
            return out


@dataclass(frozen=True)
class Budget:
    """A rate limit: ``rate`` [messages/s] on average, ``burst`` [messages] at once (a token
    bucket of ``burst`` tokens refilled at ``rate``)."""

    rate: float
    burst: float

    def __post_init__(self) -> None:
        if not (self.rate > 0 and self.burst >= 1):
            raise ValueError(f"a budget needs rate > 0 and burst >= 1, got {self}")


class TokenBucket:
    """The state of one :class:`Budget`: ``take(now)`` spends a message of it if it has one
    (times [s] on one monotonic clock)."""

    __slots__ = ("budget", "tokens", "stamp")

    def __init__(self, budget: Budget, now: float) -> None:
        self.budget = budget
        self.tokens = float(budget.burst)
        self.stamp = now

    def _refill(self, now: float) -> None:
        if now > self.stamp:
            self.tokens = min(self.budget.burst, self.tokens + (now - self.stamp) * self.budget.rate)
            self.stamp = now

    def take(self, now: float) -> bool:
        """Spend one message if the budget has one; whether it had."""
        self._refill(now)
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True

    def spent(self, now: float) -> bool:
        """Whether the budget has no message left now (nothing spent)."""
        self._refill(now)
        return self.tokens < 1.0


class _Sender:
    """One sender of a :class:`SenderInbox`: its budget and its message since the last drain."""

    __slots__ = ("bucket", "pending")

    def __init__(self, budget: Budget, now: float) -> None:
        self.bucket = TokenBucket(budget, now)
        self.pending: tuple[float, Message, int] | None = None


#: a sender's budget by default [messages/s, messages]: ten times a controller's default rate
SENDER_BUDGET = Budget(rate=1000.0, burst=100.0)
#: the budget of the strangers of one key together, by default [messages/s, messages]
STRANGERS_BUDGET = Budget(rate=2000.0, burst=200.0)


class SenderInbox(_BoundedInbox[M]):
    """The latest message of each sender on one key, and how many came from each.

    ``sender(msg)`` names the sender (e.g. a command's ``controller_id``). Each sender has
    one slot, so a flood from one sender never pushes another's message out. One sender
    can be *pinned* (:meth:`pin`: the HAL pins the arm's owner): its slot is never evicted
    and never counts against the others. The *strangers* (every other sender) share
    ``max_senders`` slots: when a new one comes and they are all taken, the stranger silent
    the longest is forgotten (its message since the last drain, if any, counted as
    ``evicted``). So no table a stranger can fill evicts the owner.

    Budgets (:class:`Budget`): each sender, the pinned one included, at most
    ``sender_budget`` (over it: dropped, counted as ``rate_sender``); the strangers
    together at most ``strangers_budget`` (``rate_key``), so that a flood of fresh ids
    is dropped early: once that budget is spent, a payload that does not hold the pinned
    sender's id is dropped before it is decoded.
    """

    def __init__(
        self,
        message_type: type[M],
        drops: DropCounters,
        sender: Callable[[M], str],
        max_senders: int = 64,
        clock: Callable[[], float] = time.monotonic,
        *,
        sender_budget: Budget = SENDER_BUDGET,
        strangers_budget: Budget = STRANGERS_BUDGET,
    ) -> None:
        if max_senders < 1:
            raise ValueError(f"max_senders must be >= 1, got {max_senders}")
        super().__init__(message_type, drops, clock)
        self.sender = sender
        self.max_senders = max_senders
        self.sender_budget = sender_budget
        self._strangers: collections.OrderedDict[str, _Sender] = collections.OrderedDict()  # the silent longest first
        self._strangers_bucket = TokenBucket(strangers_budget, clock())
        self._pinned: str | None = None
        self._pinned_utf8 = b""
        self._pinned_slot: _Sender | None = None
        self._pending: dict[str, _Sender] = {}
        self._rate_texts = {
            "rate_sender": f"{message_type.SCHEMA}: a sender over its budget of {sender_budget.rate:g} messages/s",
            "rate_key": f"{message_type.SCHEMA}: the other senders over their budget of {strangers_budget.rate:g} messages/s",
        }

    @property
    def pinned(self) -> str | None:
        return self._pinned

    def pin(self, sender: str | None) -> None:
        """Keep ``sender``'s slot whatever the strangers do (None or "": no one); the sender
        pinned before becomes a stranger."""
        sender = sender or None
        if sender == self._pinned:
            return
        with self._lock:
            old, old_slot = self._pinned, self._pinned_slot
            slot = self._strangers.pop(sender, None) if sender is not None else None
            if sender is not None and slot is None:
                slot = _Sender(self.sender_budget, self._clock())
            self._pinned, self._pinned_slot = sender, slot
            self._pinned_utf8 = sender.encode() if sender is not None else b""
            if old is not None and old_slot is not None:
                self._admit_stranger(old, old_slot)

    def _admit_stranger(self, who: str, slot: _Sender) -> None:
        """Give stranger ``who`` a slot (the lock held), forgetting the one silent the longest
        when they are all taken."""
        if len(self._strangers) >= self.max_senders:
            gone, _slot = self._strangers.popitem(last=False)
            if self._pending.pop(gone, None) is not None:
                self.drops.count("evicted")
        self._strangers[who] = slot
        if slot.pending is not None:
            self._pending[who] = slot

    def _drop(self, reason: str) -> None:
        self.drops.count(reason, self._rate_texts[reason])

    def offer(self, payload: bytes | bytearray | memoryview) -> M | None:
        if self.refuse_oversize(len(payload)):
            return None
        with self._lock:
            spent = self._strangers_bucket.spent(self._clock())
        if spent and not (self._pinned_utf8 and self._pinned_utf8 in payload):  # no message of the pinned sender
            self._drop("rate_key")
            return None
        msg = decode_counted(payload, self.message_type, self.drops)
        if msg is None:
            return None
        rx = self._clock()
        who = self.sender(msg)
        with self._lock:
            if who == self._pinned:
                slot = self._pinned_slot
                assert slot is not None
            else:
                if not self._strangers_bucket.take(rx):
                    self._drop("rate_key")
                    return None
                slot = self._strangers.get(who)
                if slot is None:
                    slot = _Sender(self.sender_budget, rx)
                    self._admit_stranger(who, slot)
                else:
                    self._strangers.move_to_end(who)
            if not slot.bucket.take(rx):
                self._drop("rate_sender")
                return None
            slot.pending = (rx, msg, (slot.pending[2] if slot.pending else 0) + 1)
            self._pending[who] = slot
            self.received += 1
        return msg

    def drain(self) -> dict[str, tuple[float, M, int]]:
        """sender -> (receive time [s, monotonic], latest message, messages since the last
        drain), for every sender heard from since the last call."""
        with self._lock:
            out = {}
            for who, slot in self._pending.items():
                out[who] = slot.pending
                slot.pending = None
            self._pending = {}
            return out  # type: ignore[return-value]
