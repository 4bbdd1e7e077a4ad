"""Pluggable CAN arm protocols: the base class, the cyclic command, the feedback cache and
the registry (name -> class, plus the entry-point group ``vservo.can_protocols``).

A protocol is the only piece of the CAN arm driver (:class:`hal.can.driver.CanArm`) that
knows frame layouts.  It has three parts, like a python-can interface has one hook:

- :meth:`CanProtocol.configure` — blocking bring-up, outside the cyclic loop (SDO
  configuration, NMT, mode frames...). Leaves the arm readable, not moving.
- :meth:`CanProtocol.encode` — pure: one cycle's :class:`CycleCommand` -> frames to send.
- :meth:`CanProtocol.decode` — one received frame -> updates the :class:`FeedbackCache`.

Everything that is safety (watchdog, stale counting, fault latching, limits) lives in the
driver and is the same for every protocol.
"""

from __future__ import annotations

import abc
import enum
import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import can
import numpy as np
from can.interfaces.virtual import VirtualBus

from hal.arm.errors import ArmError
from hal.arm.registry import Registry

ENTRY_POINT_GROUP = "vservo.can_protocols"
#: the channel of the error frame the link's listener queues when the bus reader fails
READER_ERROR = "vservo: bus reader error"


class UnknownProtocol(ArmError):
    """No CAN protocol registered under ``name``; ``known`` lists the registered ones."""

    def __init__(self, name: str, known) -> None:
        self.name = name
        self.known = tuple(known)
        super().__init__(f"unknown CAN protocol {name!r}; known: {', '.join(self.known) or 'none'}")


class BringUpError(ArmError):
    """The bring-up of the arm on the bus failed: ``step`` says which, ``node`` which drive."""

    def __init__(self, step: str, reason: str, node: int | None = None) -> None:
        self.step = step
        self.reason = reason
        self.node = node
        where = f" (node {node})" if node is not None else ""
        super().__init__(f"CAN bring-up failed at {step}{where}: {reason}")


class BadFrame(ValueError):
    """A frame on one of the arm's own ids that cannot be its feedback: ``reason`` (e.g.
    "extended id", "CAN FD", "remote frame", "DLC 5, expected 8"), ``arbitration_id``,
    ``joint`` (index, or None for the whole arm).  Raised by :meth:`CanProtocol.decode`;
    the driver counts it, drops the frame, and faults past ``bad_frame_limit``."""

    def __init__(self, arbitration_id: int, reason: str, joint: int | None = None) -> None:
        self.arbitration_id = arbitration_id
        self.reason = reason
        self.joint = joint
        where = "" if joint is None else f" (joint {joint})"
        super().__init__(f"bad frame 0x{arbitration_id:X}{where}: {reason}")


def frame_flaw(msg: can.Message, dlc: int | None) -> str | None:
    """Why ``msg`` cannot be an arm's classic 11-bit data frame of ``dlc`` bytes (None: it can)."""
    if msg.is_extended_id:
        return "extended (29-bit) id"
    if msg.is_fd:
        return f"CAN FD frame ({len(msg.data)} bytes)"
    if msg.is_remote_frame:
        return "remote frame"
    if dlc is not None and len(msg.data) != dlc:
        return f"DLC {len(msg.data)}, expected {dlc}"
    return None


class Intent(enum.Enum):
    """What the driver wants from the drives this cycle."""

    HOLD = "hold"  # communication up, drives not enabled (or disabled)
    RUN = "run"  # enabled, following the velocity targets
    QUICK_STOP = "quick stop"  # drives brake on their own quick-stop ramp
    FAULT_RESET = "fault reset"  # clear drive faults, then hold


class CycleCommand(NamedTuple):
    """One cycle's command: ``intent`` and joint velocity targets [rad/s or m/s] (n,)
    (already validated, limited and ramped by the driver), ``period`` [s] of the cycle.
    (Immutable; a named tuple is built several times faster than a frozen dataclass.)"""

    intent: Intent
    velocities: np.ndarray
    period: float


@dataclass(frozen=True)
class ProtocolFault:
    """A fault reported by the arm: ``kind`` ("emcy", "drive fault", "arm status", ...),
    ``joint`` index (None for the whole arm), ``code`` (EMCY / status code) and text."""

    kind: str
    joint: int | None
    detail: str
    code: int | None = None


@dataclass
class FeedbackCache:
    """What the decoders know about the arm, updated frame by frame.

    positions (n,) [rad or m], velocities (n,) [rad/s or m/s], ``fresh`` (n,): feedback
    received since :meth:`begin_cycle` (``missing``: how many joints not yet); ``stamp``
    (n,): driver-clock time [s] of the last feedback; ``alive`` (n,): time [s] of the last
    heartbeat / liveness frame (NaN: none yet); ``enabled`` (n,): the drive follows
    velocity targets; ``states`` (n,): protocol state names; ``faults``: pending fault
    events, taken by the driver with :meth:`take_faults`; ``frames_in``: frames decoded.

    Decoders mark a joint's feedback with :meth:`mark_fresh` (not by writing ``fresh``):
    it keeps ``missing`` up to date, which the driver's wait loop reads instead of reducing
    the arrays.
    """

    n: int
    positions: np.ndarray = None  # type: ignore[assignment]
    velocities: np.ndarray = None  # type: ignore[assignment]
    fresh: np.ndarray = None  # type: ignore[assignment]
    received: np.ndarray = None  # type: ignore[assignment]
    stamp: np.ndarray = None  # type: ignore[assignment]
    alive: np.ndarray = None  # type: ignore[assignment]
    enabled: np.ndarray = None  # type: ignore[assignment]
    states: list = None  # type: ignore[assignment]
    faults: list = field(default_factory=list)
    frames_in: int = 0
    missing: int = 0

    def __post_init__(self) -> None:
        n = self.n
        self.positions = np.zeros(n)
        self.velocities = np.zeros(n)
        self.fresh = np.zeros(n, dtype=bool)
        self.received = np.zeros(n, dtype=bool)  # ever received
        self.stamp = np.full(n, np.nan)
        self.alive = np.full(n, np.nan)
        self.enabled = np.zeros(n, dtype=bool)
        self.states = ["unknown"] * n
        self.missing = n

    def begin_cycle(self) -> None:
        self.fresh[:] = False
        self.missing = self.n

    def mark_fresh(self, joint: int, now: float) -> None:
        """Joint ``joint``'s feedback arrived at ``now`` [s, driver clock]."""
        if not self.fresh[joint]:
            self.fresh[joint] = True
            self.missing -= 1
        self.received[joint] = True
        self.stamp[joint] = now

    def take_faults(self) -> list[ProtocolFault]:
        out, self.faults = self.faults, []
        return out


def _virtual_receivers(bus) -> tuple[list[queue.Queue], object] | None:
    """(receiving queues, channel id) of a python-can VirtualBus whose send the fast path of
    :meth:`CanLink.send_many` may stand in for (open, its class's own send, no own messages,
    no preserved timestamps, receivers on plain unbounded ``queue.Queue``); None for any
    other bus."""
    if type(bus) is not VirtualBus or "send" in vars(bus) or bus.receive_own_messages or bus.preserve_timestamps or not bus._open:
        return None  # (a send replaced on the instance, e.g. a test's failing bus, is honoured)
    own = bus.queue
    queues = []
    for q in bus.channel:
        if q is not own:
            if type(q) is not queue.Queue or q.maxsize:
                return None  # a bounded receiver: python-can's own send reports a full queue
            queues.append(q)
    return queues, bus.channel_id


class CanLink:
    """The driver's end of the bus: a python-can bus, the ``canopen`` network around it
    (its notifier is the only reader of the bus) and a queue of received frames for the
    cyclic exchange.  Protocols use it during :meth:`CanProtocol.configure`."""

    def __init__(self, bus: can.BusABC) -> None:
        import canopen

        self.bus = bus
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.05  # [s] reader wake-up: fast shutdown
        self.frames: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._listener = _QueueListener(self.frames)
        self.network.listeners.append(self._listener)
        self.network.connect()
        self.send_lock = threading.Lock()
        self.frames_out = 0

    def send(self, arbitration_id: int, data: bytes) -> None:
        """Send one frame (raises can.CanError on a failed send)."""
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        with self.send_lock:
            self.bus.send(msg)
        self.frames_out += 1

    def send_many(self, frames) -> None:
        """Send ``frames`` ((arbitration id, data) each, in order) under one lock: a cycle's.

        On python-can's in-process ``virtual`` bus the frames are handed to the other
        buses of the channel directly, as :meth:`can.interfaces.virtual.VirtualBus.send`
        does (timestamp, channel, is_rx per receiver), but with a new Message per receiver
        instead of a deep copy, and the cycle's frames put in each receiver's queue at once
        (one lock and one wake-up per receiver, as ``queue.Queue.put`` does per frame: the
        frames of a cycle are back to back on a real bus too).  Every other bus gets
        ``bus.send`` per frame."""
        bus = self.bus
        if not isinstance(frames, list):
            frames = list(frames)
        with self.send_lock:
            fast = _virtual_receivers(bus)
            if fast is None:
                for arbitration_id, data in frames:
                    bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
                    self.frames_out += 1
                return
            queues, channel_id = fast
            Message = can.Message
            stamp = time.time()
            for q in queues:
                batch = [Message(timestamp=stamp, arbitration_id=arbitration_id, data=data, is_extended_id=False,
                                 channel=channel_id, is_rx=True) for arbitration_id, data in frames]
                with q.not_full:  # queue.Queue.put, for the whole batch
                    q.queue.extend(batch)
                    q.unfinished_tasks += len(batch)
                    q.not_empty.notify(len(batch))
            self.frames_out += len(frames)

    def drain(self) -> list[can.Message]:
        """The frames received and not taken yet (never waits)."""
        frames = self.frames
        get = frames.get_nowait
        return [get() for _ in range(frames.qsize())]  # the only consumer: qsize frames are there

    def close(self) -> None:
        try:
            self.network.disconnect()  # stops the notifier and shuts the bus down
        except Exception:
            try:
                self.bus.shutdown()
            except Exception:  # the bus is gone (e.g. a remote bus whose server died)
                can.BusABC.shutdown(self.bus)  # marks it shut down: no second attempt at exit


class _QueueListener(can.Listener):
    def __init__(self, frames: queue.SimpleQueue) -> None:
        self.frames = frames
        self.errors: list[Exception] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.put(msg)

    def on_error(self, exc: Exception) -> bool:
        # The notifier's reader hit a bus error (e.g. bus-off on SocketCAN): hand the
        # driver an error frame (it latches a bus fault); returning False lets the
        # reader stop, so the driver also sees the feedback go stale.
        self.errors.append(exc)
        self.frames.put(can.Message(is_error_frame=True, data=b"", channel=READER_ERROR))
        return False

    def stop(self) -> None:
        pass


class CanProtocol(abc.ABC):
    """Base class of a CAN arm protocol (see the module docstring).

    ``supervises_liveness``: the protocol fills ``FeedbackCache.alive`` (heartbeats), so the
    driver latches a fault when a joint's liveness is older than ``liveness_timeout`` [s].
    ``feedback_period``: see the attribute.
    """

    name: ClassVar[str] = ""
    supervises_liveness: ClassVar[bool] = False
    #: [rad] default following-error window of the driver (CiA 402 0x6065 semantics): the
    #: largest |integrated command - measured position| that is still "following"
    following_window: float = 0.05
    #: None: the arm answers every cycle (e.g. TPDOs on SYNC), so the driver waits for the
    #: feedback; else the period [s] at which the arm streams it on its own (the driver
    #: does not wait, and counts staleness in units of this period)
    feedback_period: float | None = None

    def __init__(self, n_joints: int = 6) -> None:
        self.n = int(n_joints)
        self.cache = FeedbackCache(self.n)
        self.liveness_timeout = float("inf")
        #: (n,) [rad or m] one unit of the position feedback (0: unknown): a joint moving
        #: faster than a few units per feedback period that reports the very same position
        #: again is stalled feedback
        self.position_resolution = np.zeros(self.n)

    @abc.abstractmethod
    def configure(self, link: CanLink, limits, period: float) -> None:
        """Blocking bring-up: after it, feedback flows and the drives are not enabled.

        ``limits`` is a :class:`hal.arm.limits.JointLimits`, ``period`` the cycle period [s].
        Raise :class:`BringUpError` on failure."""

    @abc.abstractmethod
    def encode(self, command: CycleCommand, now: float) -> list[tuple[int, bytes]]:
        """The frames of one cycle for ``command`` (``now``: driver clock [s])."""

    @abc.abstractmethod
    def decode(self, msg: can.Message, now: float) -> bool:
        """Update the cache from one received frame; False if the frame is not this
        protocol's (the driver counts it as foreign).  Raise :class:`BadFrame` for a frame
        on the arm's ids that is malformed (extended id, FD, remote, wrong DLC)."""

    def feedback_complete(self) -> bool:
        """All joints' cyclic feedback arrived since ``cache.begin_cycle()``."""
        return self.cache.missing == 0

    def enabled(self) -> bool:
        """All drives follow velocity targets."""
        return all(self.cache.enabled.tolist())  # (n,) bools: faster than a numpy reduction

    def faults_cleared(self) -> bool:
        """After a fault reset: no drive reports a fault any more."""
        return not any(state.startswith("fault") for state in self.cache.states)

    def await_first_feedback(
        self,
        link: CanLink,
        period: float,
        clock,
        *,
        frames: Callable[[], Iterable[tuple[int, bytes]]],
        ready: Callable[[], bool],
        timeout: float,
        on_frame: Callable[[can.Message], None] | None = None,
    ) -> bool:
        """The end of a bring-up (:meth:`configure`): exchange until the arm's feedback flows.

        Until ``ready()`` or ``timeout`` [s] (wall clock): begin a feedback cycle, send the
        ``frames()`` of one round, tick the stepped ``clock`` (None: wall time) by ``period``
        [s], then decode every frame received within ``max(period, 10 ms)``, calling
        ``on_frame(msg)`` after each.  When ready, the faults decoded meanwhile (boot-up /
        EMCY-reset messages of the bring-up) are dropped and True returned; False on timeout.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.cache.begin_cycle()
            for arbitration_id, data in frames():
                link.send(arbitration_id, data)
            if clock:
                clock.tick(period)
            t_end = time.monotonic() + max(period, 0.01)
            while time.monotonic() < t_end:
                try:
                    msg = link.frames.get(timeout=max(1e-4, t_end - time.monotonic()))
                except queue.Empty:
                    break
                try:
                    self.decode(msg, clock.now() if clock else time.monotonic())
                except BadFrame:
                    continue  # not feedback: the bring-up waits for good frames
                if on_frame is not None:
                    on_frame(msg)
            if ready():
                self.cache.take_faults()
                return True
        return False

    def shutdown(self, link: CanLink) -> None:
        """Best-effort: leave the arm disabled and quiet on the bus (never raises)."""

    def describe(self) -> dict:
        """Protocol settings, for logs and the monitor."""
        return {"protocol": self.name, "joints": self.n}


#: built-in protocols: name -> "module:Class" (or a class registered at run time)
PROTOCOLS: dict[str, str | type] = {
    "cia402": "hal.can.cia402_protocol:Cia402Protocol",
    "piper": "hal.can.piper_protocol:PiperProtocol",
}


_REGISTRY = Registry(PROTOCOLS, base=CanProtocol, group=ENTRY_POINT_GROUP, kind="CAN protocol", unknown=UnknownProtocol)


def register_protocol(name: str, target) -> None:
    """Register (or replace) protocol ``name``: a CanProtocol subclass or "module:Class"."""
    _REGISTRY.register(name, target)


def available_protocols() -> dict[str, str | type]:
    """Built-in, run-time registered and entry-point protocols."""
    return _REGISTRY.available()


def protocol_class(name: str) -> type[CanProtocol]:
    """The class of protocol ``name`` (imports its module). Raises UnknownProtocol."""
    return _REGISTRY.resolve(name)


def make_protocol(name: str, **options) -> CanProtocol:
    return protocol_class(name)(**options)
