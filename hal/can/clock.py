"""Clocks of the CAN driver and the emulated arm.

``MonotonicClock``: wall time (``time.monotonic``) for a real bus.  ``SteppedClock``: time
that advances by exactly one period per cycle (per SYNC), so that a driver and an emulated
arm stepped together are deterministic whatever the machine load: supervision deadlines
(heartbeats, RPDO deadline, command watchdog) are then counted in cycles.  And the thread
switch interval of a process whose real-time arm is open (:func:`acquire_switch_interval`).
"""

from __future__ import annotations

import sys
import threading
import time


class MonotonicClock:
    stepped = False
    #: [s] ``time.monotonic`` itself (called per frame: no Python frame around it)
    now = staticmethod(time.monotonic)

    def tick(self, dt: float) -> None:
        """Wall time advances by itself."""


class SteppedClock:
    stepped = True

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        """[s]"""
        return self._t

    def tick(self, dt: float) -> None:
        """Advance by ``dt`` [s]."""
        self._t += float(dt)


#: [s] a thread switch interval short enough for a real-time cycle (CPython's default: 5 ms)
REALTIME_SWITCH_INTERVAL = 0.0005

_switch_lock = threading.Lock()
_switch_users: list[float] = []  # the interval each open arm asked for
_switch_saved: list[float] = []  # the process's own, restored when the last arm closes


def acquire_switch_interval(interval: float) -> None:
    """Lower the process's thread switch interval to ``interval`` [s] (the smallest that an open
    arm asks for wins) while the arm is open; the process's own is kept for
    :func:`release_switch_interval`."""
    with _switch_lock:
        if not _switch_users:
            _switch_saved[:] = [sys.getswitchinterval()]
        _switch_users.append(interval)
        sys.setswitchinterval(min(_switch_saved[0], *_switch_users))


def release_switch_interval(interval: float) -> None:
    """An arm that asked for ``interval`` closed: the smallest of the others', or the process's
    own when none is left."""
    with _switch_lock:
        if interval in _switch_users:
            _switch_users.remove(interval)
        if _switch_saved:
            sys.setswitchinterval(min(_switch_saved[0], *_switch_users) if _switch_users else _switch_saved[0])
        if not _switch_users:
            _switch_saved.clear()
