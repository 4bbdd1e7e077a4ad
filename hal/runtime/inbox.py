"""Received messages of a program: :class:`Inbox` (the latest of one type on one key, and a
queue), :class:`SenderInbox` (the latest per sender) and :class:`DropCounters` (the payloads
that failed to decode, by reason); :mod:`hal.runtime.node` subscribes them to their keys."""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

from hal.runtime.codec import DecodeError, Message, UnsupportedVersion, decode

M = TypeVar("M", bound=Message)


class DropCounters:
    """Counts of input messages dropped, by reason (``decode``, ``version``, ``refused``...)."""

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


def decode_counted(payload: bytes | bytearray | memoryview, message_type: type[M], drops: DropCounters) -> M | None:
    """``payload`` decoded as ``message_type``, or None with the failure counted in ``drops``
    ("version": a version this code does not read; "decode": anything else wrong)."""
    try:
        return decode(payload, message_type)
    except UnsupportedVersion as exc:
        drops.count("version", str(exc))
    except DecodeError as exc:
        drops.count("decode", str(exc))
    return None


class Inbox(Generic[M]):
    """Received messages of one type on one key: the latest (with its receive time on the
    monotonic clock [s]) and a bounded queue of all of them.

    :meth:`offer` is what the Zenoh subscriber calls with each payload; it decodes it and
    counts a bad one in ``drops`` instead of raising.
    """

    def __init__(self, message_type: type[M], drops: DropCounters, queue_len: int = 64, clock: Callable[[], float] = time.monotonic) -> None:
        self.message_type = message_type
        self.drops = drops
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: M | None = None
        self._latest_rx = -float("inf")
        self._queue: collections.deque[tuple[float, M]] = collections.deque(maxlen=queue_len)
        self.received = 0
        self.listeners: list[Callable[[M, float], None]] = []

    def offer(self, payload: bytes | bytearray | memoryview) -> M | None:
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


class SenderInbox(Generic[M]):
    """The latest message of each sender on one key, and how many came from each.

    ``sender(msg)`` names the sender (e.g. a command's ``controller_id``). Each sender has
    one slot, so a flood from one sender never pushes another's message out: a queue
    shared by every sender is what let a flood crowd the owner's commands out. At most
    ``max_senders`` slots are kept; when a new sender comes and every slot is taken, the
    slot silent the longest is reused (counted in ``drops`` as ``evicted``).
    """

    def __init__(self, message_type: type[M], drops: DropCounters, sender: Callable[[M], str], max_senders: int = 64, clock: Callable[[], float] = time.monotonic) -> None:
        if max_senders < 1:
            raise ValueError(f"max_senders must be >= 1, got {max_senders}")
        self.message_type = message_type
        self.drops = drops
        self.sender = sender
        self.max_senders = max_senders
        self._clock = clock
        self._lock = threading.Lock()
        self._slots: dict[str, tuple[float, M, int]] = {}
        self.received = 0

    def offer(self, payload: bytes | bytearray | memoryview) -> M | None:
        msg = decode_counted(payload, self.message_type, self.drops)
        if msg is None:
            return None
        rx = self._clock()
        who = self.sender(msg)
        with self._lock:
            slot = self._slots.pop(who, None)
            if slot is None and len(self._slots) >= self.max_senders:
                oldest = min(self._slots, key=lambda k: self._slots[k][0])
                del self._slots[oldest]
                self.drops.count("evicted")
            self._slots[who] = (rx, msg, (slot[2] if slot else 0) + 1)
            self.received += 1
        return msg

    def drain(self) -> dict[str, tuple[float, M, int]]:
        """sender -> (receive time [s, monotonic], latest message, messages since the last
        drain), for every sender heard from since the last call."""
        with self._lock:
            out, self._slots = self._slots, {}
            return out
