"""What the CAN driver checks beyond the protocol's own fault reports: the motion it
measures against the motion it commands (following error, stalled feedback), and the
frames on the arm's ids that cannot be feedback (bad frames).

- **Following error** (CiA 402 0x6065 "following error window" / 0x6066 "following error
  time out" semantics, on the master's side): the driver integrates the velocity it
  commanded (over the measured time between cycles) into a position demand, started from
  the measured position when the drives are enabled; when |demand - measured| stays above
  ``window`` [rad] for ``timeout`` [s], the joint is not following: its feedback is frozen
  or wrong, or the joint is blocked.  The demand is kept within 2 windows of the
  measurement, so a lag that comes and goes never builds up.
- **Stalled feedback**: a joint whose feedback reports a velocity of more than
  ``STALL_UNITS`` position units per feedback period, and repeats the very same position
  ``stall_cycles`` times in a row: a drive that repeats an old frame.  (Neither CiA 402's TPDOs nor the PiPER's
  feedback carry a frame counter, so an unchanged value is what shows a stall.)
- **Bad frames**: :class:`BadFrameCounter`, more than ``limit`` frames that are not
  valid feedback (extended id, FD, remote, wrong DLC) on the arm's ids within ``window``.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from hal.arm.errors import ArmCommunicationError, ArmFault

#: a moving joint's feedback must change by more than this many position units per feedback
#: period for an unchanged value to count as stalled
STALL_UNITS = 10.0


class FollowingError(ArmFault):
    """Joint ``joint``: |commanded - measured position| = ``error`` [rad] above ``window``
    [rad] for ``duration`` [s] (>= the time-out)."""

    def __init__(self, joint: int, name: str, error: float, window: float, duration: float) -> None:
        self.error = float(error)
        self.window = float(window)
        self.duration = float(duration)
        super().__init__(
            f"following error of joint {name}: the commanded motion and the measured one differ by "
            f"{abs(error):.4f} rad (window {window:.4f} rad) for {duration * 1e3:.0f} ms: "
            "frozen or wrong feedback, or a blocked joint",
            joint,
        )


class StalledFeedback(ArmCommunicationError):
    """Joint ``joint`` reported the same ``position`` [rad] ``count`` times in a row while
    reporting a ``velocity`` [rad/s] that would have moved it."""

    def __init__(self, joint: int, name: str, position: float, count: int, velocity: float) -> None:
        self.position = float(position)
        self.count = int(count)
        self.velocity = float(velocity)
        super().__init__(
            f"stalled feedback from joint {name}: the same position {position:+.5f} rad {count} times in a row "
            f"while reporting {velocity:+.3f} rad/s (a drive repeating an old frame)",
            joint,
        )


class BadFrames(ArmCommunicationError):
    """``count`` bad frames on the arm's ids within ``window`` [s]; ``last``: the last one's
    reason (:class:`hal.can.protocol.BadFrame`)."""

    def __init__(self, count: int, window: float, last: str, joint: int | None) -> None:
        self.count = int(count)
        self.window = float(window)
        self.last = last
        super().__init__(f"{count} bad frames on the arm's ids within {window:g} s (last: {last})", joint)


@dataclass
class FollowingVerdict:
    kind: str  # "following error" | "stalled feedback"
    joint: int
    error: float = 0.0
    duration: float = 0.0
    count: int = 0
    velocity: float = 0.0


def _floats(values) -> list:
    """(n,) values as a list of Python numbers (at n = 6 a scalar loop is several times
    faster than numpy's per-call overhead, with the same IEEE operations)."""
    return values.tolist() if isinstance(values, np.ndarray) else list(values)


class FollowingMonitor:
    """See the module docstring. ``window`` (n,) [rad], ``timeout`` [s], ``resolution`` (n,)
    [rad per position unit; 0: no stall check], ``feedback_period`` [s], ``stall_cycles``.
    ``demand`` and ``error`` (n,) [rad]: the integrated command and its clipped difference
    to the measured position at the last update."""

    def __init__(self, n: int, window, timeout: float, resolution, feedback_period: float, stall_cycles: int = 3) -> None:
        self.n = int(n)
        self.window = np.broadcast_to(np.asarray(window, dtype=float), (self.n,)).copy()
        if not np.all(self.window > 0):
            raise ValueError(f"following window must be > 0 rad, got {self.window}")
        if not timeout >= 0:
            raise ValueError(f"following timeout must be >= 0 s, got {timeout}")
        if stall_cycles < 2:
            raise ValueError(f"stall_cycles must be >= 2, got {stall_cycles}")
        self.window.setflags(write=False)  # the loop below reads its copy
        self.timeout = float(timeout)
        resolution = np.broadcast_to(np.asarray(resolution, dtype=float), (self.n,))
        self.stall_speed = np.where(resolution > 0, STALL_UNITS * resolution / float(feedback_period), np.inf)
        self.stall_speed.setflags(write=False)
        self.stall_cycles = int(stall_cycles)
        self.active = False
        self._window = self.window.tolist()
        self._stall_speed = self.stall_speed.tolist()
        self._demand = [0.0] * self.n
        self._error = [0.0] * self.n
        self._t = 0.0
        self._v = [0.0] * self.n
        self._over_since: list[float | None] = [None] * self.n  # [s] since when |error| > window
        self._last_q = [0.0] * self.n
        self._same = [0] * self.n

    @property
    def demand(self) -> np.ndarray:
        return np.array(self._demand)

    @property
    def error(self) -> np.ndarray:
        return np.array(self._error)

    def stop(self) -> None:
        """Not following a command (drives disabled, stopping): re-anchor at the next update."""
        self.active = False

    def update(self, now: float, q: np.ndarray, v: np.ndarray, fresh: np.ndarray, v_cmd: np.ndarray) -> FollowingVerdict | None:
        """One cycle: ``q`` (n,) measured [rad], ``v`` (n,) measured [rad/s], ``fresh`` (n,)
        new feedback this cycle, ``v_cmd`` (n,) [rad/s] the velocity sent this cycle
        (applied until the next)."""
        q = _floats(q)
        if not self.active:
            self.active = True
            self._demand = q
            self._t = now
            self._v = _floats(v_cmd)
            self._over_since = [None] * self.n
            self._last_q = list(q)
            self._same = [0] * self.n
            return None
        v, fresh = _floats(v), _floats(fresh)
        dt = now - self._t
        demand, error, v_prev, over_since = self._demand, self._error, self._v, self._over_since
        last_q, same, stall_speed = self._last_q, self._same, self._stall_speed
        late_after = self.timeout - 1e-9
        stall_count = self.stall_cycles - 1
        verdict = None
        stalled = None
        for i, w in enumerate(self._window):
            qi = q[i]
            e = min(max(demand[i] + v_prev[i] * dt - qi, -2.0 * w), 2.0 * w)  # kept within 2 windows
            demand[i] = qi + e
            error[i] = e
            if abs(e) > w:
                since = over_since[i]
                if since is None:
                    since = over_since[i] = now
                if verdict is None and now - since >= late_after:
                    verdict = FollowingVerdict("following error", i, error=e, duration=now - since)
            else:
                over_since[i] = None
            if fresh[i]:
                same[i] = same[i] + 1 if qi == last_q[i] and abs(v[i]) >= stall_speed[i] else 0
                last_q[i] = qi
            if stalled is None and same[i] >= stall_count:
                stalled = i
        if verdict is None and stalled is not None:
            verdict = FollowingVerdict("stalled feedback", stalled, count=same[stalled] + 1, velocity=v[stalled])
        self._t = now
        self._v = _floats(v_cmd)
        return verdict


class BadFrameCounter:
    """More than ``limit`` bad frames within ``window`` [s] is a fault."""

    def __init__(self, limit: int, window: float) -> None:
        if limit < 0 or not window > 0:
            raise ValueError(f"bad_frame_limit must be >= 0 and bad_frame_window > 0 s, got {limit}, {window}")
        self.limit = int(limit)
        self.window = float(window)
        self._times: collections.deque[float] = collections.deque()

    def add(self, now: float) -> int:
        """Count one at ``now`` [s]; the number within the window."""
        times = self._times
        times.append(now)
        while times and times[0] < now - self.window:
            times.popleft()
        return len(times)

    def over(self, count: int) -> bool:
        return count > self.limit

    def clear(self) -> None:
        self._times.clear()


#: Supervision deadlines for a bus whose frames cross other processes on a shared machine
#: (``vservo can-bus``, python-can-remote): a frame there takes 0.3-3 ms and a process may
#: not run for tens of ms, which the hardware defaults (3 cycles, 80 ms heartbeat, 50 ms
#: RPDO deadline, 20 ms following time-out) would take for dead drives.  CanArm keyword
#: arguments; "protocol_options" per protocol.  Detection takes longer, by these figures.
RELAXED_SUPERVISION: dict = {
    "stale_limit": 10,
    "following_timeout": 0.1,
    "protocol_options": {
        "cia402": {"heartbeat_timeout": 0.25, "rpdo_deadline": 0.25},
        "piper": {"status_timeout": 0.25},
    },
}


def relaxed_supervision(protocol: str, options: dict | None = None) -> dict:
    """CanArm keyword arguments: ``options`` over :data:`RELAXED_SUPERVISION` for ``protocol``
    (explicit options win, also inside ``protocol_options``)."""
    out = {k: v for k, v in RELAXED_SUPERVISION.items() if k != "protocol_options"}
    proto = dict(RELAXED_SUPERVISION["protocol_options"].get(protocol, {}))
    options = dict(options or {})
    proto.update(options.pop("protocol_options", {}) or {})
    out.update(options)
    out["protocol_options"] = proto
    return out
