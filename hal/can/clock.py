"""Clocks of the CAN driver and the emulated arm.

``MonotonicClock``: wall time (``time.monotonic``) for a real bus.  ``SteppedClock``: time
that advances by exactly one period per cycle (per SYNC), so that a driver and an emulated
arm stepped together are deterministic whatever the machine load: supervision deadlines
(heartbeats, RPDO deadline, command watchdog) are then counted in cycles.
"""

from __future__ import annotations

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
