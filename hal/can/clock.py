"""Clocks of the CAN driver and the emulated arm.

``MonotonicClock``: wall time (``time.monotonic``) for a real bus.  ``SteppedClock``: time
that advances by exactly one period per cycle (per SYNC), so that a driver and an emulated
arm stepped together are deterministic whatever the machine load: supervision deadlines
(heartbeats, RPDO deadline, command watchdog) are then counted in cycles.  And the thread
switch interval of a process whose real-time arm is open (:func:`acquire_switch_interval`),
and the scheduling priority of a thread that stands in for hardware (:func:`raise_thread_priority`).
"""

from __future__ import annotations

import os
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


#: SCHED_FIFO priority (1..99) of the threads that stand in for hardware (an emulated arm's
#: bus reader and physics): above every ordinary thread (and CPU burners), far below the
#: kernel's own threads (50)
HARDWARE_FIFO_PRIORITY = 10
#: the niceness asked for when SCHED_FIFO is not permitted (a weight about 3x the default's)
HARDWARE_NICENESS = -5
#: the ways :func:`raise_thread_priority` may be asked to raise a thread
PRIORITY_POLICIES = ("auto", "fifo", "nice", "none")


def raise_thread_priority(policy: str = "auto", fifo_priority: int = HARDWARE_FIFO_PRIORITY, niceness: int = HARDWARE_NICENESS) -> str:
    """Raise the scheduling priority of the calling thread (only it: on Linux both calls act on
    one thread, and the threads it starts later inherit it), for a thread that stands in for
    hardware and must keep its deadline on a loaded machine; returns what it got, as text.

    ``policy``: "fifo" (SCHED_FIFO ``fifo_priority``: it runs whenever it is ready, before
    every ordinary thread; needs root or CAP_SYS_NICE), "nice" (niceness ``niceness``, a
    larger share of the CPU among ordinary threads; lowering it needs the same), "auto"
    (fifo, else nice, else unchanged) or "none".  A thread raised to SCHED_FIFO must block
    between its bursts of work (a wait, a socket read): it would otherwise hold its core.
    Never raises: a refused change is reported in the text ("unchanged: ...")."""
    if policy not in PRIORITY_POLICIES:
        raise ValueError(f"priority policy must be one of {PRIORITY_POLICIES}, got {policy!r}")
    if policy == "none":
        return "unchanged (asked for none)"
    tid = threading.get_native_id()
    refusals = []
    if policy in ("auto", "fifo"):
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(fifo_priority))
            return f"SCHED_FIFO {fifo_priority}"
        except (AttributeError, OSError) as exc:  # not Linux, or not permitted
            refusals.append(f"SCHED_FIFO: {exc}")
    if policy in ("auto", "nice"):
        try:
            os.setpriority(os.PRIO_PROCESS, tid, niceness)
            return f"nice {niceness}"
        except (AttributeError, OSError) as exc:
            refusals.append(f"nice {niceness}: {exc}")
    return "unchanged: " + "; ".join(refusals)
