"""Warnings about what outside senders did (refused requests, dropped messages), written off
the control loop: :class:`ThrottledLog`; and :func:`short_id`, the way they name a sender.

A sender chooses its id and how often it sends: the log must not let it choose the size
of the log nor stall the loop that reports it. So a line is rate-limited per sender, cut
to a bounded length, and written by a thread of its own from a bounded queue: the loop only
decides (a dictionary look-up) and queues.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

#: [characters] an id longer than this is shown by its start and its length (:func:`short_id`)
SHORT_ID_CHARS = 32


def short_id(sender: str) -> str:
    """``sender`` if at most :data:`SHORT_ID_CHARS` characters long, else its first ones and
    its length: ``"abcd…(70 chars)"`` (never a whole long id in a log line)."""
    if len(sender) <= SHORT_ID_CHARS:
        return sender
    return f"{sender[:SHORT_ID_CHARS]}…({len(sender)} chars)"


class ThrottledLog:
    """Warnings about senders, at most one line per sender every ``period`` [s].

    :meth:`add` (called by the loop) drops a line of a sender already logged less than
    ``period`` ago, counting it; the next line of that sender says how many were
    suppressed. A line is cut to ``max_chars`` characters. Lines are queued (at most
    ``queue_len``; a full queue drops the line, counted in :attr:`lost`) and written by a
    daemon thread to ``logger``, so the caller never waits for the log's file.

    At most ``max_senders`` senders are remembered; senders beyond share one entry (one line
    every ``period`` for all of them together), so a flood of fresh ids gets one line a period.
    """

    #: the entry of the senders beyond ``max_senders``
    OTHERS = "(other senders)"

    def __init__(self, logger: logging.Logger, period: float = 1.0, *, max_chars: int = 400, queue_len: int = 256, max_senders: int = 1024, clock: Callable[[], float] = time.monotonic) -> None:
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period!r}")
        self.logger = logger
        self.period = period
        self.max_chars = max_chars
        self.max_senders = max_senders
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._queue: queue.Queue[str | None] = queue.Queue(maxsize=queue_len)
        #: lines lost to a full queue
        self.lost = 0
        self._thread = threading.Thread(target=self._write, name="throttled-log", daemon=True)
        self._thread.start()

    def add(self, sender: str, text: str) -> bool:
        """Queue ``text`` about ``sender`` unless the sender had a line less than
        ``period`` ago; returns whether it was queued."""
        now = self._clock()
        key = sender if sender in self._last or len(self._last) < self.max_senders else self._forget_silent(now, sender)
        last = self._last.get(key)
        if last is not None and now - last < self.period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return False
        self._last[key] = now
        more = self._suppressed.pop(key, 0)
        line = text if len(text) <= self.max_chars else f"{text[: self.max_chars]}… ({len(text)} chars)"
        if key == self.OTHERS:
            line = f"{line} [one line a period for all senders beyond {self.max_senders}]"
        if more:
            line = f"{line} (and {more} more in the last {self.period:g} s)"
        try:
            self._queue.put_nowait(line)
        except queue.Full:
            self.lost += 1
            return False
        return True

    def _forget_silent(self, now: float, sender: str) -> str:
        """The entry of a sender not remembered yet, the table full: the table forgets the
        senders silent for ``10 * period``; ``sender`` if that made room, else :attr:`OTHERS`."""
        self._last = {k: t for k, t in self._last.items() if now - t < 10 * self.period or k == self.OTHERS}
        self._suppressed = {k: n for k, n in self._suppressed.items() if k in self._last}
        return sender if len(self._last) < self.max_senders else self.OTHERS

    def _write(self) -> None:
        while True:
            line = self._queue.get()
            if line is None:
                return
            self.logger.warning("%s", line)

    def flush(self, timeout: float = 1.0) -> None:
        """Wait (at most ``timeout`` [s]) until the queued lines are written, then stop the
        writer thread (lines added afterwards are lost)."""
        try:
            self._queue.put(None, timeout=timeout)
        except queue.Full:
            return
        self._thread.join(timeout)
