"""What every emulated CAN arm shares: its end of the bus, its clock (stepped or real
time), the physics loop over a joint model, and fault injection on its outgoing frames."""

from __future__ import annotations

import abc
import collections
import logging
import threading
import time
from collections.abc import Callable

import can
import numpy as np

log = logging.getLogger(__name__)

CLOCKS = ("stepped", "realtime")
#: SocketCAN error class "bus-off" (linux/can/error.h CAN_ERR_BUSOFF), in an error frame's id
CAN_ERR_BUSOFF = 0x40
#: the 29-bit id of the extended-frame spoof: its low 11 bits are the feedback COB-ID
SPOOF_EXTENDED_BASE = 0x1ABCD000
#: faults of the outgoing feedback an emulated arm can inject (see :meth:`EmulatedCanArm.inject`)
FEEDBACK_FAULTS = ("drop", "freeze", "spoof", "fd")
#: the real-time thread drops lag beyond this [s] instead of racing to catch up
MAX_REALTIME_LAG = 0.25
#: the real-time clock, behind: physics steps of up to this many ``physics_dt`` at once
MAX_CATCH_UP_STEPS = 5
#: the real-time clock, behind by more than this [s]: the emulator itself was not scheduled
#: (a loaded machine), and the frames of that interval may still wait in its reader's queue;
#: the supervision clock (:attr:`EmulatedCanArm.supervision_time`) counts only this much of it
STALL_TOLERANCE = 0.02


class LatenessLog:
    """How late a deadline was met, sample by sample [s] (a SYNC handled after its stamp at
    the bus, the physics thread behind the wall clock): :meth:`take` summarises the samples
    since the last call and starts afresh.  Thread-safe (one thread adds, another takes);
    at most ``size`` samples are kept between two takes (the newest)."""

    def __init__(self, size: int = 100_000) -> None:
        self._samples: collections.deque[float] = collections.deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, late: float) -> None:
        """One deadline met ``late`` [s] after it was due (negative: early)."""
        with self._lock:
            self._samples.append(late)

    def take(self) -> dict | None:
        """``{"n", "median", "p99", "max"}`` [s] of the samples since the last take (None: none)."""
        with self._lock:
            samples, self._samples = self._samples, collections.deque(maxlen=self._samples.maxlen)
        if not samples:
            return None
        a = np.sort(np.fromiter(samples, dtype=float, count=len(samples)))
        return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a[-1])}


def format_lateness(name: str, summary: dict | None) -> str:
    """``"<name> late [ms] median 0.4 p99 3.1 max 5.2 (n 100)"`` ("" for no samples)."""
    if summary is None:
        return ""
    return (f"{name} late [ms] median {summary['median'] * 1e3:.1f} p99 {summary['p99'] * 1e3:.1f} "
            f"max {summary['max'] * 1e3:.1f} (n {summary['n']})")


class _Listener(can.Listener):
    def __init__(self, emulator: EmulatedCanArm) -> None:
        self.emulator = emulator
        self._raised = False

    def on_message_received(self, msg: can.Message) -> None:
        if not self._raised:  # the bus reader's own thread (the notifier's): its priority, once
            self._raised = True
            self.emulator.raise_priority("bus reader")
        if msg.is_error_frame or msg.is_remote_frame:
            return
        try:
            self.emulator.on_frame(msg)
        except Exception:  # a bad frame must not kill the emulator's reader
            log.exception("emulator: frame 0x%03X not handled", msg.arbitration_id)

    def on_error(self, exc: Exception) -> None:
        """The bus reader failed (the bus is gone, e.g. its `vservo can-bus` server died):
        one warning line instead of the reader thread's traceback on the program's output,
        and the reader stops (python-can would otherwise retry the dead bus at once, for
        ever).  The drives go on without frames, and their supervision times out."""
        log.warning("emulator: the bus reader stopped: %s: %s", type(exc).__name__, exc)
        notifier = self.emulator.network.notifier
        if notifier is not None:
            notifier.stop(timeout=0)  # from the reader thread itself: no join

    def stop(self) -> None:
        pass


class EmulatedCanArm(abc.ABC):
    """Base of the emulated arms.

    ``bus``: the emulator's own python-can bus (shut down by :meth:`close`); ``joints``: a
    :class:`~sim.can_emulator.joints.JointModel`; ``clock``: "stepped" (physics advances
    by ``period`` [s] per cycle trigger, and by :meth:`advance`) or "realtime" (a thread
    follows the wall clock); ``physics_dt`` [s]: physics sub-step.
    ``priority``: the scheduling priority the bus reader and the physics thread give
    themselves (:func:`hal.can.clock.raise_thread_priority`: "auto", "fifo", "nice", "none"),
    what they got in :attr:`priorities`: an emulator in a process of its own stands in for
    hardware, which does not wait for the CPU on a loaded machine.
    ``drop_filter(arbitration_id) -> bool``: drop that outgoing frame (fault injection);
    :meth:`set_feedback_fault`: a joint's feedback dropped, frozen (the last frame repeated),
    or doubled by an extended-id spoof or a 12-byte FD frame on its id.
    The bus reader is a ``canopen`` network's notifier (subclasses may add nodes to it).
    """

    def __init__(self, bus: can.BusABC, joints, clock: str = "stepped", period: float = 0.004, physics_dt: float = 0.002,
                 priority: str = "none") -> None:
        import canopen

        from hal.can.clock import PRIORITY_POLICIES

        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        if priority not in PRIORITY_POLICIES:
            raise ValueError(f"priority must be one of {PRIORITY_POLICIES}, got {priority!r}")
        if not (period > 0 and physics_dt > 0):
            raise ValueError("period and physics_dt must be > 0 s")
        self.bus = bus
        self.joints = joints
        self.n = joints.n
        self.clock = clock
        self.period = float(period)
        self.physics_dt = float(physics_dt)
        self.time = 0.0
        self.priority = priority
        #: thread ("bus reader", "physics") -> the priority it got (see :meth:`raise_priority`)
        self.priorities: dict[str, str] = {}
        #: real-time clock: how late the physics thread woke (and got the lock) after each wait [s]
        self.physics_lag = LatenessLog()
        #: [s] of ``time`` the emulator was stalled (not scheduled), beyond STALL_TOLERANCE each
        self.stalled_time = 0.0
        self.lock = threading.RLock()
        self.drop_filter: Callable[[int], bool] | None = None
        self.frames_out = 0
        self.frames_dropped = 0
        self.send_errors = 0
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.05  # [s] reader wake-up: fast shutdown
        self.network.listeners.append(_Listener(self))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._started = False
        #: per fault kind of FEEDBACK_FAULTS, the joints it applies to
        self.feedback_faults: dict[str, set[int]] = {kind: set() for kind in FEEDBACK_FAULTS}
        self._last_feedback_frame: dict[int, bytes] = {}

    # ------------------------------------------------------------------ to implement
    @abc.abstractmethod
    def on_frame(self, msg: can.Message) -> None:
        """A frame from the bus (called in the reader thread)."""

    @abc.abstractmethod
    def physics_step(self, h: float) -> None:
        """Advance drives + joints by ``h`` [s] (lock held); update ``self.time``."""

    def boot(self) -> None:
        """Called by start() with the lock held, once connected."""

    def raise_priority(self, thread: str) -> None:
        """The calling thread (``thread`` names it) takes :attr:`priority`; what it got goes to
        :attr:`priorities` (and the log, once per thread)."""
        if self.priority == "none":
            return
        from hal.can.clock import raise_thread_priority

        got = self.priorities[thread] = raise_thread_priority(self.priority)
        (log.warning if got.startswith("unchanged") else log.info)("emulator %s thread: %s", thread, got)

    # ------------------------------------------------------------------ life
    def start(self):
        """Connect, boot, and with the real-time clock start the physics thread."""
        self.network.connect()
        with self.lock:
            self.boot()
        self._started = True
        if self.clock == "realtime":
            self._t0 = time.monotonic() - self.time
            self._stop.clear()
            self._thread = threading.Thread(target=self._realtime_loop, name=f"{type(self).__name__}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the physics thread and disconnect (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._started:
            self._started = False
            try:
                self.network.disconnect()
            except Exception as exc:  # the bus is gone already (e.g. the can-bus server died)
                log.info("emulator disconnect: %s", exc)
                can.BusABC.shutdown(self.bus)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ bus
    def send(self, arbitration_id: int, data: bytes) -> None:
        """Send one (11-bit) frame unless ``drop_filter`` drops it."""
        if self.drop_filter is not None and self.drop_filter(arbitration_id):
            self.frames_dropped += 1
            return
        self.send_frame(can.Message(arbitration_id=arbitration_id, is_extended_id=False, data=data))

    def send_error_frame(self, bus_off: bool = False) -> None:
        """Put an error frame on the bus: what a CAN controller reports on a bus error, or
        with ``bus_off`` the SocketCAN error class CAN_ERR_BUSOFF (the controller went bus-off)."""
        self.send_frame(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF if bus_off else 0,
                                    data=bytes(8) if bus_off else b""))

    def send_frame(self, msg: can.Message) -> None:
        """Send a frame as built (also fault injection: extended, FD, malformed frames).

        Straight to the bus under the network's send lock, not through canopen's
        ``Network.send_message``: that one re-raises the exception that ended the bus
        reader (e.g. ``WebsocketClosed`` when the `vservo can-bus` server dies) at every
        send, which would kill the real-time physics thread, and with it the drives'
        supervision (RPDO deadline, heartbeat, SYNC loss), exactly when the bus is gone.
        A failed send is counted; the drives go on and time out.
        """
        try:
            with self.network.send_lock:
                self.bus.send(msg)
            self.frames_out += 1
        except (can.CanError, OSError) as exc:  # the bus is gone
            self.send_errors += 1
            if self.send_errors == 1:
                log.warning("emulator send failed: %s", exc)

    # ------------------------------------------------------------------ feedback faults
    def feedback_axes(self, arbitration_id: int) -> tuple[int, ...]:
        """The joints whose position feedback frame ``arbitration_id`` carries (none: not one)."""
        return ()

    def set_feedback_fault(self, kind: str, axis: int, on: bool = True) -> None:
        """Joint ``axis``'s feedback: ``"drop"`` (not sent), ``"freeze"`` (its last frame
        repeated: the old position), ``"spoof"`` (each frame followed by an extended-id
        frame whose low 11 bits are its id, position 0), ``"fd"`` (each frame followed by
        a 12-byte CAN FD frame on its id, position 0); ``on=False`` ends it."""
        if kind not in self.feedback_faults:
            raise ValueError(f"feedback fault must be one of {FEEDBACK_FAULTS}, got {kind!r}")
        if not 0 <= axis < self.n:
            raise ValueError(f"joint index must be 0..{self.n - 1}, got {axis}")
        with self.lock:
            (self.feedback_faults[kind].add if on else self.feedback_faults[kind].discard)(axis)

    def send_feedback_frame(self, arbitration_id: int, data: bytes) -> None:
        """Send a position feedback frame through the injected feedback faults."""
        axes = set(self.feedback_axes(arbitration_id))
        faults = self.feedback_faults
        if axes & faults["drop"]:
            self.frames_dropped += 1
            return
        if axes & faults["freeze"]:
            data = self._last_feedback_frame.setdefault(arbitration_id, data)
        else:
            self._last_feedback_frame[arbitration_id] = data
        self.send(arbitration_id, data)
        if axes & faults["spoof"]:
            self.send_frame(can.Message(arbitration_id=SPOOF_EXTENDED_BASE | arbitration_id, is_extended_id=True,
                                        data=bytes(len(data))))
        if axes & faults["fd"]:
            self.send_frame(can.Message(arbitration_id=arbitration_id, is_extended_id=False, is_fd=True,
                                        data=bytes(12)))

    # ------------------------------------------------------------------ time
    def advance(self, duration: float) -> None:
        """Stepped clock: let ``duration`` [s] pass without any cycle trigger from a
        master (physics, heartbeats, supervision), e.g. after the driver died."""
        if self.clock != "stepped":
            raise RuntimeError("advance() is for the stepped clock; the real-time thread advances by itself")
        with self.lock:
            self.advance_locked(duration)

    def advance_locked(self, duration: float) -> None:
        steps = max(1, int(round(duration / self.physics_dt)))
        h = duration / steps
        for _ in range(steps):
            self.physics_step(h)

    def catch_up_locked(self) -> None:
        """Real-time clock: advance the physics to the wall clock now (lock held), so that
        what is sampled (e.g. at a SYNC) is the joints' state of this instant, however late
        the physics thread was scheduled (a real drive's encoder is always current)."""
        lag = (time.monotonic() - self._t0) - self.time
        if lag > MAX_REALTIME_LAG:
            self._t0 += lag - self.physics_dt
            lag = self.physics_dt
        if lag > STALL_TOLERANCE:
            self.stalled_time += lag - STALL_TOLERANCE
        dt = self.physics_dt
        while lag >= dt * 0.5:
            # behind by several steps (a busy machine): fewer, longer steps of whole dt (the
            # joint model sub-steps its physics), so that a late emulator catches up at once
            # instead of holding the lock for the drives' bookkeeping of every 2 ms
            h = dt * max(1, min(MAX_CATCH_UP_STEPS, int(lag / dt + 1e-9)))
            self.physics_step(h)
            lag -= h

    @property
    def supervision_time(self) -> float:
        """The clock of the drives' supervision deadlines [s]: ``time`` less the intervals the
        emulator itself was stalled (beyond STALL_TOLERANCE), so that a drive that was not
        scheduled does not declare its master lost before reading the frames that wait for
        it.  It follows the wall clock whenever the emulator runs, with or without frames
        (the bus or the master dead): the real-time thread checks the deadlines. Stepped:
        ``time`` itself (deterministic)."""
        return self.time - self.stalled_time

    def _realtime_loop(self) -> None:
        """The physics thread: wakes every half ``physics_dt`` (a blocking wait, also at
        SCHED_FIFO) and brings the physics to the wall clock; how late it woke (and got the
        lock) after each wait goes to :attr:`physics_lag`."""
        self.raise_priority("physics")
        wait, monotonic, nap = self._stop.wait, time.monotonic, self.physics_dt / 2
        while True:
            asleep = monotonic()
            if wait(nap):
                return
            with self.lock:
                self.physics_lag.add(monotonic() - asleep - nap)
                self.catch_up_locked()

    # ------------------------------------------------------------------ inspection
    def positions(self) -> np.ndarray:
        with self.lock:
            return self.joints.positions()

    def velocities(self) -> np.ndarray:
        with self.lock:
            return self.joints.velocities()
