"""CanArm: the arm interface over a CAN bus (backend name ``"can"``).

One cyclic exchange per period (``rate`` [Hz]), the same for every protocol:

1. the command: the last ``write()`` target while ACTIVE and fresh (else zero: the
   command watchdog, ``command_timeout``), ramped at a_max, clipped by the position guard
   (:meth:`hal.arm.interface.JointLimits.guard`, one-period look-ahead) with the last feedback;
2. ``protocol.encode`` -> raw python-can frames, sent (CiA 402: RPDOs, heartbeat, SYNC);
3. feedback collected until every joint answered or ``feedback_timeout``, each frame
   through ``protocol.decode`` (the ``canopen`` notifier is the only bus reader);
4. supervision, latched as a fault (FAULTED, quick stop of every drive, until ``reset()``):
   EMCY / drive fault / NMT state change reported by the protocol; a joint whose feedback
   was missing ``stale_limit`` cycles in a row (feedback periods, for an arm that
   streams its feedback at its own rate); a heartbeat older than the protocol's
   liveness timeout; an error frame, a failed send, bus-off; more than ``bad_frame_limit``
   frames on the arm's ids that cannot be feedback (extended id, FD, remote, wrong DLC)
   within ``bad_frame_window``; a following error (the measured motion no longer follows
   the commanded one for ``following_timeout``) or stalled feedback
   (:mod:`hal.can.supervision`).

``stop()`` and every fault send the drives a quick stop (they brake on their own ramp
0x6085 = a_max, even if the driver dies right after); a rejected command ramps the
target to zero and stays ACTIVE, like the other backends.  Nothing resumes motion by
itself: after a fault only ``reset()`` + ``activate()`` + a new ``write()`` move the arm.

Clocks: ``clock="realtime"``: a thread runs the cycles at ``rate`` on the wall clock
(with ``switch_interval`` [s] set, the process's thread switch interval is lowered while
the arm is open, so that no other Python thread holds the cycle off for CPython's default
5 ms, and restored on shutdown; by default the process is left alone);
``clock="stepped"``: cycles run only in :meth:`CanArm.advance`, the driver's clock
advances one period per cycle (deterministic against a stepped emulated arm).

The bus comes from python-can's configuration: ``interface``/``channel``/``bitrate`` here,
else its config file (``~/.canrc``, ``can.ini``) and ``CAN_INTERFACE``/``CAN_CHANNEL``/
``CAN_BITRATE`` environment variables; or pass an open ``bus``.
"""

from __future__ import annotations

import collections
import logging
import queue
import struct
import threading
import time
from collections.abc import Sequence
from typing import Any

import can
import numpy as np

from hal.arm.errors import ArmCommunicationError, ArmError, ArmFault
from hal.arm.watchdog import CommandWatchdog
from hal.arm.interface import ArmInterface, LifecycleState
from hal.arm.limits import JointLimits
from hal.can.bus import CanBusError, open_bus  # noqa: F401  (open_bus: re-exported)
from hal.can.clock import MonotonicClock, SteppedClock, acquire_switch_interval, release_switch_interval
from hal.can.protocol import READER_ERROR, BadFrame, CanLink, CanProtocol, CycleCommand, Intent, make_protocol
from hal.can.supervision import (  # noqa: F401  (relaxed_supervision: re-exported)
    BadFrameCounter,
    BadFrames,
    FollowingError,
    FollowingMonitor,
    StalledFeedback,
    relaxed_supervision,
)

log = logging.getLogger(__name__)

CLOCKS = ("realtime", "stepped")
#: SocketCAN error class "bus-off" in an error frame's id (linux/can/error.h CAN_ERR_BUSOFF)
CAN_ERR_BUSOFF = 0x40

class CanArm(ArmInterface):
    """An arm on a CAN bus.

    ``robot``: model name or :class:`hal.robot.RobotModel` (kinematics and limits);
    ``protocol``: registry name ("cia402", "piper") or a :class:`CanProtocol` instance,
    ``protocol_options``: its constructor arguments; bus: ``interface``, ``channel``,
    ``bitrate``, ``bus_options`` or an open ``bus`` (not closed by shutdown);
    ``rate`` [Hz]: cycle rate; ``stale_limit``: missing feedback cycles in a row that fault;
    ``feedback_timeout`` [s]: wait for a cycle's feedback (default 0.8 period realtime,
    0.25 s stepped); ``enable_timeout`` [s]: activate() waits this long for the drives;
    ``bad_frame_limit`` frames on the arm's ids that cannot be feedback are tolerated within
    ``bad_frame_window`` [s], one more faults; ``following_window`` [rad] (scalar or per
    joint; default the protocol's) and ``following_timeout`` [s]: the following-error check,
    ``stall_cycles``: identical feedbacks in a row of a moving joint that fault (see
    :mod:`hal.can.supervision`); ``switch_interval`` [s]: the thread switch interval while
    the real-time arm is open (None: unchanged; restored on shutdown).
    """

    backend_name = "can"

    def __init__(
        self,
        robot="ur5e",
        *,
        protocol: str | CanProtocol = "cia402",
        protocol_options: dict | None = None,
        interface: str | None = None,
        channel: Any = None,
        bitrate: int | None = None,
        bus: can.BusABC | None = None,
        bus_options: dict | None = None,
        rate: float = 250.0,
        clock: str = "realtime",
        command_timeout: float = 0.1,
        limits: JointLimits | None = None,
        stale_limit: int = 3,
        feedback_timeout: float | None = None,
        enable_timeout: float = 1.0,
        bad_frame_limit: int = 2,
        bad_frame_window: float = 1.0,
        following_window: float | Sequence[float] | None = None,
        following_timeout: float = 0.02,
        stall_cycles: int = 3,
        switch_interval: float | None = None,
    ) -> None:
        from hal.robot import RobotModel

        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        if not rate > 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate}")
        if stale_limit < 1:
            raise ValueError(f"stale_limit must be >= 1, got {stale_limit}")
        if switch_interval is not None and not 0 < switch_interval <= 0.1:
            raise ValueError(f"switch_interval must be in (0, 0.1] s or None, got {switch_interval}")
        model = RobotModel.load(robot) if isinstance(robot, str) else robot
        super().__init__(model, limits, command_timeout=command_timeout)
        if isinstance(protocol, str):
            protocol = make_protocol(protocol, n_joints=self.n, **(protocol_options or {}))
        elif protocol_options:
            raise ValueError("protocol_options only apply to a protocol given by name")
        if protocol.n != self.n:
            raise ValueError(f"protocol for {protocol.n} joints, robot has {self.n}")
        self.protocol = protocol
        self.period = 1.0 / float(rate)
        self.clock_mode = clock
        self._clock = SteppedClock() if clock == "stepped" else MonotonicClock()
        self.stale_limit = int(stale_limit)
        self.feedback_timeout = float(
            feedback_timeout if feedback_timeout is not None else (0.8 * self.period if clock == "realtime" else 0.25)
        )
        self.enable_timeout = float(enable_timeout)
        self._bus_args = dict(interface=interface, channel=channel, bitrate=bitrate, **(bus_options or {}))
        self._external_bus = bus
        self.link: CanLink | None = None
        self._data = threading.Lock()  # protects the fields below (never held while waiting)
        self._intent = Intent.HOLD
        self._target = np.zeros(self.n)
        self._setpoint = np.zeros(self.n)
        self._zeros = np.zeros(self.n)
        self._zeros.setflags(write=False)  # the set-point at rest, shared by every such cycle
        self._positions = np.zeros(self.n)
        self._velocities = np.zeros(self.n)
        self._stamp = 0.0
        self._stale = np.zeros(self.n, dtype=int)
        self._any_stale = False
        self._all_received = False
        self._pending_fault: ArmFault | None = None
        self._leftover = 0.0
        self._in_cycle = False
        self._thread: threading.Thread | None = None
        self._stop_thread = threading.Event()
        self.cycle_times: collections.deque[float] = collections.deque(maxlen=20000)  # work per cycle [s]
        self.cycle_starts: collections.deque[float] = collections.deque(maxlen=20000)  # monotonic [s]
        #: CPU time of the cycling thread per cycle [s] (time.thread_time: what other threads of
        #: the process, e.g. in-process emulated drives holding the interpreter, do not count)
        self.cycle_cpu_times: collections.deque[float] = collections.deque(maxlen=20000)
        #: wall time of the cycle's send [s] (``CanLink.send_many``: the bus's part of the work)
        self.cycle_send_times: collections.deque[float] = collections.deque(maxlen=20000)
        self.counters.extra.update(
            cycles=0, watchdog=0, stale_cycles=0, late_cycles=0, foreign_frames=0, bad_frames=0, error_frames=0, send_errors=0
        )
        self.bad_frames = BadFrameCounter(bad_frame_limit, bad_frame_window)
        self.last_bad_frame: BadFrame | None = None
        feedback_period = protocol.feedback_period or self.period
        self.following = FollowingMonitor(
            self.n,
            protocol.following_window if following_window is None else following_window,
            following_timeout,
            protocol.position_resolution,
            feedback_period,
            stall_cycles,
        )
        self.switch_interval = switch_interval
        self._switch_held = False
        self._sent_velocity = np.zeros(self.n)
        # the driver's clock advances in float periods: a command exactly command_timeout old is fresh
        self._watchdog = CommandWatchdog(
            self.command_timeout, self.counters.extra, logger=log, name="can arm", tolerance=1e-9
        )

    # ------------------------------------------------------------------ time
    def now(self) -> float:
        """The driver's clock [s] (stepped: cycles x period; realtime: time.monotonic())."""
        return self._clock.now()

    def advance(self, duration: float) -> int:
        """Stepped clock: run the cycles of ``duration`` [s] (fractions carry over);
        returns the number of cycles run."""
        if self.clock_mode != "stepped":
            raise ArmError(f"advance() needs clock='stepped' (this arm runs clock={self.clock_mode!r})")
        total = duration + self._leftover
        cycles = int(total / self.period + 1e-9)
        self._leftover = total - cycles * self.period
        with self._lock:
            if self.link is None:
                return 0
            for _ in range(cycles):
                self.cycle()
        return cycles

    # ------------------------------------------------------------------ the cycle
    def cycle(self) -> None:
        """One cyclic exchange (see the module docstring). Called by the real-time thread
        or by :meth:`advance`; never raises for bus problems (they latch a fault)."""
        link, protocol = self.link, self.protocol
        if link is None or self._in_cycle:
            return
        self._in_cycle = True
        t_work = time.perf_counter()
        cpu0 = time.thread_time()
        self.cycle_starts.append(time.monotonic())
        try:
            now = self._clock.now()
            command = self._next_command(now)
            self._sent_velocity = command.velocities
            frames = protocol.encode(command, now)
            protocol.cache.begin_cycle()
            t_send = time.perf_counter()
            try:
                link.send_many(frames)
            except (can.CanError, OSError) as exc:
                self.counters.extra["send_errors"] += 1
                self._latch(ArmCommunicationError(f"CAN send failed (bus error / bus-off?): {exc}"))
            t_sent = time.perf_counter()
            self._clock.tick(self.period)
            decode_time = self._collect(link, protocol)
            t_collected = time.perf_counter()
            self._supervise(self._clock.now())
            self.counters.extra["cycles"] += 1
            # work of this thread: command + encode + send, decoding, supervision (no waits)
            self.cycle_times.append((t_sent - t_work) + decode_time + (time.perf_counter() - t_collected))
            self.cycle_cpu_times.append(time.thread_time() - cpu0)
            self.cycle_send_times.append(t_sent - t_send)
        finally:
            self._in_cycle = False
        self._apply_pending_fault()

    def _next_command(self, now: float) -> CycleCommand:
        with self._data:
            intent = self._intent
            if intent is Intent.RUN:
                target = self._watchdog.command(now, self._target)
                # drives not following yet: start from rest
                setpoint = self._setpoint if self.protocol.enabled() else self._zeros
                # next_setpoint returns a new array: the command owns it, nobody writes to it
                self._setpoint = self.limits.next_setpoint(setpoint, target, self._positions, self.period)
            else:
                self._setpoint = self._zeros
            return CycleCommand(intent, self._setpoint, self.period)

    def _collect(self, link: CanLink, protocol: CanProtocol) -> float:
        """Feedback of this cycle (see the module docstring); returns the decoding time [s].

        Each wake-up takes every frame queued by then (one wait per burst of feedback,
        not per frame)."""
        monotonic = time.monotonic
        deadline = monotonic() + self.feedback_timeout
        clock = time.perf_counter
        busy = 0.0
        get = link.frames.get
        drain = link.drain
        handle = self._handle_frames
        # a streaming arm (feedback_period set) is not waited for on the real-time clock
        wait = protocol.feedback_period is None or self.clock_mode == "stepped"
        while wait and not protocol.feedback_complete():
            remaining = deadline - monotonic()
            if remaining <= 0:
                self.counters.extra["late_cycles"] += 1
                break
            try:
                msg = get(timeout=remaining)
            except queue.Empty:
                self.counters.extra["late_cycles"] += 1
                break
            t = clock()
            handle([msg, *drain()])
            busy += clock() - t
        t = clock()
        handle(drain())  # heartbeats, EMCY, stragglers
        cache = protocol.cache
        positions, velocities = cache.positions.copy(), cache.velocities.copy()
        with self._data:
            self._positions = positions
            self._velocities = velocities
            self._stamp = self._clock.now()
        return busy + clock() - t

    def _handle_frames(self, frames: list[can.Message]) -> None:
        """Received ``frames`` through ``protocol.decode`` (error frames, bad and foreign
        frames counted; each kind latches a fault past its limit)."""
        decode = self.protocol.decode
        now = self._clock.now
        counters = self.counters.extra
        for msg in frames:
            if msg.is_error_frame:
                self._error_frame(msg)
                continue
            try:
                if not decode(msg, now()):
                    counters["foreign_frames"] += 1
            except BadFrame as bad:
                self._bad_frame(bad)
            except (struct.error, IndexError, ValueError) as exc:
                # a malformed frame the protocol did not foresee: counted and dropped the same way
                self._bad_frame(BadFrame(msg.arbitration_id, f"undecodable: {exc}"))

    def _error_frame(self, msg: can.Message) -> None:
        """An error frame: the bus reader stopped, bus-off, or a bus error; each latches."""
        self.counters.extra["error_frames"] += 1
        errors = self.link._listener.errors if self.link is not None else []
        if errors and msg.channel == READER_ERROR:
            self._latch(ArmCommunicationError(f"the CAN bus reader stopped ({type(errors[-1]).__name__}: "
                                              f"{errors[-1]}): bus-off, or the bus is gone"))
        elif msg.arbitration_id & CAN_ERR_BUSOFF:
            self._latch(ArmCommunicationError("the CAN controller reports bus-off (error frame CAN_ERR_BUSOFF)"))
        else:
            self._latch(ArmCommunicationError("error frame on the CAN bus (bus error)"))

    def _bad_frame(self, bad: BadFrame) -> None:
        """Count a frame that cannot be feedback; past ``bad_frame_limit`` within the window, fault."""
        self.counters.extra["bad_frames"] += 1
        self.last_bad_frame = bad
        count = self.bad_frames.add(self._clock.now())
        if self.bad_frames.over(count):
            self._latch(BadFrames(count, self.bad_frames.window, str(bad), bad.joint))

    def _supervise(self, now: float) -> None:
        protocol = self.protocol
        cache = protocol.cache
        if cache.faults:
            for fault in cache.take_faults():
                self._latch(ArmFault(f"{fault.kind}: {fault.detail}", fault.joint))
        # every joint answered once (it stays so): the per-cycle checks apply
        self._all_received = self._all_received or bool(cache.received.all())
        if self._all_received:
            if cache.missing == 0:
                if self._any_stale:
                    self._stale[:] = 0
                    self._any_stale = False
            else:
                self._count_stale(cache.fresh)
            if self._intent is Intent.RUN and protocol.enabled():
                verdict = self.following.update(now, cache.positions, cache.velocities, cache.fresh, self._sent_velocity)
                if verdict is not None:
                    i = verdict.joint
                    if verdict.kind == "stalled feedback":
                        self._latch(StalledFeedback(i, self.joint_names[i], cache.positions[i], verdict.count, verdict.velocity))
                    else:
                        self._latch(FollowingError(i, self.joint_names[i], verdict.error,
                                                   self.following.window[i], verdict.duration))
            else:
                self.following.stop()
        timeout = protocol.liveness_timeout
        # (a NaN, no heartbeat yet, fails the test too)
        if protocol.supervises_liveness and not all(now - alive <= timeout for alive in cache.alive.tolist()):
            age = now - cache.alive
            i = int(np.flatnonzero(~(age <= timeout))[0])
            self._latch(
                ArmCommunicationError(
                    f"heartbeat of joint {self.joint_names[i]} lost ({age[i] * 1e3:.0f} ms old, "
                    f"timeout {timeout * 1e3:.0f} ms)",
                    i,
                )
            )
        try:
            state = self.link.bus.state if self.link else None
        except (NotImplementedError, AttributeError, can.CanError, OSError):
            state = None  # the interface cannot tell
        if state is can.BusState.ERROR:
            self._latch(ArmCommunicationError("CAN controller is bus-off"))

    def _count_stale(self, fresh: np.ndarray) -> None:
        """A cycle in which the joints not ``fresh`` did not answer; ``stale_limit`` in a row fault."""
        self._stale = np.where(fresh, 0, self._stale + 1)
        self._any_stale = True
        self.counters.extra["stale_cycles"] += int(np.count_nonzero(~fresh))
        over = np.flatnonzero(self._stale >= self._stale_cycles_limit())
        if over.size:
            i = int(over[0])
            self._latch(ArmCommunicationError(f"no feedback from joint {self.joint_names[i]} for {self._stale[i]} cycles", i))

    def _stale_cycles_limit(self) -> int:
        """``stale_limit`` feedback periods, in cycles (a streaming arm may feed back
        slower than the cycle rate)."""
        fp = self.protocol.feedback_period
        if fp is None or self.clock_mode == "stepped":
            return self.stale_limit
        return self.stale_limit * max(1, int(np.ceil(fp / self.period - 1e-9)))

    def _latch(self, fault: ArmFault) -> None:
        """Record a fault and quick-stop the drives from the next frames on; the lifecycle
        switches to FAULTED when the interface lock is free (at once in stepped mode)."""
        with self._data:
            self._intent = Intent.QUICK_STOP
            self._target = np.zeros(self.n)
            if self._pending_fault is None and self._state is not LifecycleState.FAULTED:
                self._pending_fault = fault

    def _apply_pending_fault(self) -> None:
        if self._pending_fault is None:
            return
        if not self._lock.acquire(blocking=self.clock_mode == "stepped"):
            return  # the interface lock is busy: retry after the next cycle
        try:
            with self._data:
                fault, self._pending_fault = self._pending_fault, None
            if fault is not None and self._state not in (LifecycleState.FAULTED, LifecycleState.FINALIZED):
                self._enter_fault_locked(fault)
        finally:
            self._lock.release()

    def _realtime_loop(self) -> None:
        t_next = time.monotonic()
        while not self._stop_thread.is_set():
            try:
                self.cycle()
            except Exception as exc:  # never let the loop die silently: latch and keep cycling
                log.exception("can arm cycle failed")
                self._latch(ArmFault(f"cycle failed: {exc!r}"))
            t_next += self.period
            delay = t_next - time.monotonic()
            if delay < -self.period:  # late by more than a cycle: resynchronise
                t_next = time.monotonic()
                delay = 0.0
            if delay > 0:
                time.sleep(delay)  # (cheaper than an Event wait; a stop is seen within a period)

    # ------------------------------------------------------------------ hooks
    def _open(self) -> None:
        bus = self._external_bus if self._external_bus is not None else open_bus(**self._bus_args)
        try:
            link = CanLink(bus)
        except Exception as exc:
            if self._external_bus is None:
                bus.shutdown()
            raise ArmCommunicationError(f"cannot start the CAN reader: {exc}") from exc
        try:
            self.protocol.configure(link, self.limits, self.period, self._clock if self._clock.stepped else None)
        except BaseException:
            self._shutdown_link(link)
            raise
        self.link = link
        cache = self.protocol.cache
        with self._data:
            self._positions = cache.positions.copy()
            self._velocities = cache.velocities.copy()
            self._stamp = self._clock.now()
            self._intent = Intent.HOLD
        if self.clock_mode == "realtime":
            if self.switch_interval is not None and not self._switch_held:
                # CPython lets a thread hold the GIL 5 ms by default: longer than a cycle
                acquire_switch_interval(self.switch_interval)
                self._switch_held = True
            self._stop_thread.clear()
            self._thread = threading.Thread(target=self._realtime_loop, name="can-arm-cycle", daemon=True)
            self._thread.start()

    def _enable(self) -> None:
        with self._data:
            self._intent = Intent.RUN
            self._target = np.zeros(self.n)
            self._setpoint = np.zeros(self.n)
            self._watchdog.feed(self._clock.now())
        self._wait_for(self.protocol.enabled, "drives did not reach operation enabled")

    def _wait_for(self, condition, what: str, min_cycles: int = 0) -> None:
        """Cycle (stepped) or wait (realtime) until ``condition()``, at least ``min_cycles``
        cycles, at most ``enable_timeout``; raise the fault latched meanwhile, if any."""
        if self.clock_mode == "stepped":
            for k in range(max(1, int(self.enable_timeout / self.period))):
                if k >= min_cycles and condition():
                    break
                self.cycle()
                if self._pending_fault is not None:
                    break
        else:
            deadline = time.monotonic() + self.enable_timeout
            time.sleep(min_cycles * self.period)
            while not condition() and time.monotonic() < deadline and self._pending_fault is None:
                time.sleep(self.period)
        with self._data:
            fault, self._pending_fault = self._pending_fault, None
        if fault is not None:
            raise fault
        if not condition():
            raise ArmFault(f"{what} within {self.enable_timeout} s (states: {', '.join(self.protocol.cache.states)})")

    def _read_state(self) -> tuple[np.ndarray, np.ndarray, float]:
        if self.link is None:
            raise ArmCommunicationError("the CAN link is closed")
        with self._data:
            return self._positions.copy(), self._velocities.copy(), self._stamp

    def _current_positions(self) -> np.ndarray:
        with self._data:
            return self._positions.copy()

    def _send_velocity(self, qdot: np.ndarray) -> None:
        with self._data:
            if self._pending_fault is not None:
                fault, self._pending_fault = self._pending_fault, None
            else:
                fault = None
            self._target = np.array(qdot, dtype=float)
            self._watchdog.feed(self._clock.now())
        if fault is not None:
            raise fault

    def _brake(self) -> None:
        with self._data:
            self._target = np.zeros(self.n)
            if self._state in (LifecycleState.FAULTED, LifecycleState.STOPPED):
                self._intent = Intent.QUICK_STOP
            # ACTIVE (a rejected command): ramp to zero at a_max, stay enabled

    def stop(self) -> None:
        """Quick stop of every drive (they brake at a_max on their own); ACTIVE -> STOPPED."""
        super().stop()
        if self._state in (LifecycleState.STOPPED, LifecycleState.FAULTED):
            with self._data:
                self._intent = Intent.QUICK_STOP
                self._target = np.zeros(self.n)

    def _clear_fault(self) -> None:
        with self._data:
            self._intent = Intent.FAULT_RESET
            self._pending_fault = None
            self._stale[:] = 0
            self._any_stale = False
            self.bad_frames.clear()
        self._wait_for(self.protocol.faults_cleared, "drive faults did not clear", min_cycles=3)
        with self._data:
            self._intent = Intent.HOLD

    def _close(self) -> None:
        self._stop_thread.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        link, self.link = self.link, None
        if link is not None:
            self.protocol.shutdown(link)
            self._shutdown_link(link)
        if self._switch_held:
            self._switch_held = False
            release_switch_interval(self.switch_interval)

    def _shutdown_link(self, link: CanLink) -> None:
        if self._external_bus is not None:
            if link.network.notifier is not None:
                link.network.notifier.stop()
        else:
            link.close()

    # ------------------------------------------------------------------ diagnostics
    def diagnostics(self) -> dict:
        """Counters and protocol states (plain data)."""
        cache = self.protocol.cache
        with self._data:
            return {
                "state": self._state.value,
                "intent": self._intent.value,
                "drive_states": list(cache.states),
                "stale": self._stale.tolist(),
                "following_error": self.following.error.tolist(),
                "last_bad_frame": str(self.last_bad_frame) if self.last_bad_frame else None,
                "frames_out": self.link.frames_out if self.link else 0,
                "frames_in": cache.frames_in,
                **self.counters.extra,
                **self.protocol.describe(),
            }
