"""What every emulated CAN arm shares: its end of the bus, its clock (stepped or real
time), the physics loop over a joint model, and fault injection on its outgoing frames."""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections.abc import Callable

import can
import numpy as np

log = logging.getLogger(__name__)

CLOCKS = ("stepped", "realtime")
#: the real-time thread drops lag beyond this [s] instead of racing to catch up
MAX_REALTIME_LAG = 0.25


class _Listener(can.Listener):
    def __init__(self, emulator: EmulatedCanArm) -> None:
        self.emulator = emulator

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        try:
            self.emulator.on_frame(msg)
        except Exception:  # a bad frame must not kill the emulator's reader
            log.exception("emulator: frame 0x%03X not handled", msg.arbitration_id)

    def stop(self) -> None:
        pass


class EmulatedCanArm(abc.ABC):
    """Base of the emulated arms.

    ``bus``: the emulator's own python-can bus (shut down by :meth:`close`); ``joints``: a
    :class:`~sim.can_emulator.joints.JointModel`; ``clock``: "stepped" (physics advances
    by ``period`` [s] per cycle trigger, and by :meth:`advance`) or "realtime" (a thread
    follows the wall clock); ``physics_dt`` [s]: physics sub-step.
    ``drop_filter(arbitration_id) -> bool``: drop that outgoing frame (fault injection).
    The bus reader is a ``canopen`` network's notifier (subclasses may add nodes to it).
    """

    def __init__(self, bus: can.BusABC, joints, clock: str = "stepped", period: float = 0.004, physics_dt: float = 0.002) -> None:
        import canopen

        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        if not (period > 0 and physics_dt > 0):
            raise ValueError("period and physics_dt must be > 0 s")
        self.bus = bus
        self.joints = joints
        self.n = joints.n
        self.clock = clock
        self.period = float(period)
        self.physics_dt = float(physics_dt)
        self.time = 0.0
        self.lock = threading.RLock()
        self.drop_filter: Callable[[int], bool] | None = None
        self.frames_out = 0
        self.frames_dropped = 0
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.05  # [s] reader wake-up: fast shutdown
        self.network.listeners.append(_Listener(self))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._started = False

    # ------------------------------------------------------------------ to implement
    @abc.abstractmethod
    def on_frame(self, msg: can.Message) -> None:
        """A frame from the bus (called in the reader thread)."""

    @abc.abstractmethod
    def physics_step(self, h: float) -> None:
        """Advance drives + joints by ``h`` [s] (lock held); update ``self.time``."""

    def boot(self) -> None:
        """Called by start() with the lock held, once connected."""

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
            except Exception:  # pragma: no cover
                log.exception("emulator disconnect")

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ bus
    def send(self, arbitration_id: int, data: bytes) -> None:
        """Send one frame unless ``drop_filter`` drops it."""
        if self.drop_filter is not None and self.drop_filter(arbitration_id):
            self.frames_dropped += 1
            return
        try:
            self.network.send_message(arbitration_id, data)
            self.frames_out += 1
        except can.CanError as exc:
            log.warning("emulator send failed: %s", exc)

    def send_error_frame(self) -> None:
        """Put an error frame on the bus (what a CAN controller reports on a bus error)."""
        self.bus.send(can.Message(is_error_frame=True, arbitration_id=0, data=b""))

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

    def _realtime_loop(self) -> None:
        while not self._stop.is_set():
            with self.lock:
                lag = (time.monotonic() - self._t0) - self.time
                if lag > MAX_REALTIME_LAG:
                    self._t0 += lag - self.physics_dt
                    lag = self.physics_dt
                while lag >= self.physics_dt * 0.5:
                    self.physics_step(self.physics_dt)
                    lag -= self.physics_dt
            self._stop.wait(self.physics_dt / 2)

    # ------------------------------------------------------------------ inspection
    def positions(self) -> np.ndarray:
        with self.lock:
            return self.joints.positions()

    def velocities(self) -> np.ndarray:
        with self.lock:
            return self.joints.velocities()
