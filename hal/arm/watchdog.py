"""The command watchdog shared by the arm backends (:mod:`sim.mujoco_arm`, :mod:`hal.can.driver`).

A velocity command is fresh for ``timeout`` [s] after it was written; past that the
backend's drive gets a zero target (it brakes at a_max on its own ramp). Each expiry of
a moving command is counted once in ``counters["watchdog"]`` and logged once; a new
fresh command re-arms it.
"""

from __future__ import annotations

import logging

import numpy as np


class CommandWatchdog:
    """Freshness of the last command of one backend.

    ``timeout`` [s]: how long a command stays fresh (the arm's ``command_timeout``);
    ``counters``: the dict whose ``"watchdog"`` entry counts the expiries (the arm's
    ``counters.extra``); ``logger`` and ``name``: where and under what name an expiry is
    logged (``"<name>: no command for ... s, braking (watchdog)"``); ``tolerance`` [s]:
    added to ``timeout`` in the freshness test (a clock that advances in float steps).
    Not thread-safe: the backend calls it under its own lock.
    """

    def __init__(
        self,
        timeout: float,
        counters: dict,
        *,
        logger: logging.Logger,
        name: str,
        tolerance: float = 0.0,
    ) -> None:
        self.timeout = float(timeout)
        self.tolerance = float(tolerance)
        self.counters = counters
        self.logger = logger
        self.name = name
        #: [s, the backend's clock] when the last command was written (-inf: none yet)
        self.last_write_time = -np.inf
        #: the last command expired and was reported (until a fresh one comes)
        self.tripped = False
        counters.setdefault("watchdog", 0)

    def feed(self, now: float) -> None:
        """A command was written at ``now`` [s]."""
        self.last_write_time = now

    def forget(self) -> None:
        """No command since: the next :meth:`command` brakes (as before any write)."""
        self.last_write_time = -np.inf

    def fresh(self, now: float) -> bool:
        """Is the last command still within ``timeout`` at ``now`` [s]?"""
        return now - self.last_write_time <= self.timeout + self.tolerance

    def command(self, now: float, target: np.ndarray) -> np.ndarray:
        """The target to servo to at ``now`` [s]: ``target`` (the last command) while
        fresh, else zeros (counted and logged once per expiry of a non-zero command)."""
        if self.fresh(now):
            self.tripped = False
            return target
        if not self.tripped and np.any(target != 0.0):
            self.counters["watchdog"] += 1
            self.logger.info("%s: no command for %.3f s, braking (watchdog)", self.name, self.timeout)
        self.tripped = True
        return np.zeros(len(target))
