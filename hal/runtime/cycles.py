"""When the cycles of a fixed-rate loop run, with early cycles on a fresh input.

A control loop runs at a fixed rate (the smoother's acceleration bounds are per period), but
the command that follows a new input (a feature set) should not wait up to a period for the
next tick.  :class:`CycleGrid` keeps a grid of ticks one period P apart; each cycle *stands
for* one tick, so the average rate stays exactly 1/P:

- at a tick, the cycle of that tick runs (unless an early cycle already stood for it);
- when a fresh input arrives within one period before the next tick, that tick's cycle may
  run early, at once, but never sooner than ``min_gap`` periods after the previous cycle
  (:meth:`early_delay` says how long to wait); an input that arrives when the next tick's
  cycle already ran early waits for the tick after it (never more than one tick ahead).

So the intervals between cycles stay between ``min_gap`` P and 2 P.  The default gap, 0.1 P
(1 ms at 100 Hz), keeps a frame that arrives just after a tick from waiting long (a wait of
up to 0.3 P, the old gap, showed in the tail of ``vservo bench latency``); two commands
that close are no jolt for the arm, since an arm backend ramps its velocity towards each
target at no more than a_max (:mod:`hal.arm.interface`).  The grid
is transport-free and clock-injected (tests drive it with a fake clock);
:meth:`hal.runtime.node.NodeRuntime.spin` runs it, and
:meth:`hal.runtime.node.NodeRuntime.request_cycle` is what an input's listener calls.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class CycleGrid:
    """The tick grid of a loop of period ``period`` [s] (see the module docstring).

    ``next_tick`` [s]: the tick the next cycle stands for, on the caller's clock;
    ``last_cycle`` [s]: when the previous cycle ran; ``late_cycles``: cycles that ran more than
    half a period after their tick; ``early_cycles``: cycles that ran before their tick."""

    period: float
    next_tick: float
    min_gap: float = 0.1
    last_cycle: float = -float("inf")
    late_cycles: int = 0
    early_cycles: int = 0

    def __post_init__(self) -> None:
        if not self.period > 0:
            raise ValueError(f"cycle period must be > 0 s, got {self.period!r}")
        if not 0.0 <= self.min_gap < 1.0:
            raise ValueError(f"min_gap must be in [0, 1) periods, got {self.min_gap!r}")

    @classmethod
    def starting(cls, now: float, period: float, min_gap: float = 0.1) -> CycleGrid:
        """A grid whose first tick is one period after ``now`` [s]."""
        return cls(period, now + period, min_gap)

    def due_in(self, now: float) -> float:
        """[s] until the next tick (≤ 0: its cycle is due)."""
        return self.next_tick - now

    def early_delay(self, now: float) -> float | None:
        """A fresh input arrived at ``now`` [s]: how long [s] to wait before the next tick's
        cycle may run early (0.0: at once), or None when that cycle already ran early (the
        input waits for the tick after it, never more than one tick ahead)."""
        if self.next_tick - now > self.period:
            return None
        earliest = self.last_cycle + self.min_gap * self.period
        return max(0.0, min(earliest, self.next_tick) - now)

    def ran(self, now: float) -> None:
        """A cycle ran at ``now`` [s]: it stood for the next tick."""
        if now - self.next_tick > 0.5 * self.period:
            self.late_cycles += 1
        elif now < self.next_tick:
            self.early_cycles += 1
        self.last_cycle = now
        self.next_tick += self.period
        if self.next_tick < now - self.period:  # far behind: no burst to catch up
            self.next_tick = now + self.period
