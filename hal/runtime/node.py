"""The small runtime shared by every vservo program: loop clock, inboxes, health, signals.

A program is a transport-free *logic* object whose ``step`` takes inputs and returns
outputs (testable in one process with fake inputs, like a dora node under its test
mock), wrapped by :class:`NodeRuntime`, which owns the Zenoh session:

- ``with NodeRuntime(program, keys, conf) as node:`` opens the session
  (``with zenoh.open(conf)``), declares the liveliness token ``vservo/<robot>/alive/<program>``
  and a health publisher;
- :meth:`NodeRuntime.inbox` subscribes to a key and decodes each sample into a typed
  message (:mod:`hal.runtime.inbox`); a payload that fails to decode (or has an unknown version) is counted in
  :class:`DropCounters` and dropped, never raised into the loop;
- only samples that came on the exact key of an inbox count: one published on a key
  expression with wildcards (``vservo/**``) is counted as dropped (``wildcard``);
- a payload longer than the largest message of its inbox's type (the bounds its fields
  declare) is counted (``oversize``) and dropped on its length alone, before it is copied
  out of Zenoh or decoded;
- :meth:`NodeRuntime.sender_inbox` keeps the latest message *per sender* (a flood from
  one sender never pushes another's message out; the pinned sender, the HAL's owner, keeps
  its slot whatever the others do; each sender and the others together within a budget,
  see :class:`hal.runtime.inbox.SenderInbox`), :meth:`NodeRuntime.watch_instances`
  follows the per-instance liveliness tokens ``alive/<program>/<id>`` (wildcard tokens
  ignored);
- :meth:`NodeRuntime.publish` writes a large message (an image) straight into a Zenoh
  shared-memory buffer (:class:`hal.runtime.shm.ShmWriter`) when the session's configuration allows shared
  memory (one host, see :func:`hal.runtime.config.shared_memory_wanted`), and puts the plain
  bytes otherwise or when shared memory is unavailable or full;
- :meth:`NodeRuntime.spin` runs ``step()`` at a fixed rate with a :class:`LoopClock`,
  publishes :class:`hal.runtime.health.NodeHealth` about once a second, records the last
  error of a step (an exception of ``recoverable``, by default vservo's and the runtime's
  roots, does not stop the loop), and
  returns on SIGINT / SIGTERM.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import zenoh

from hal.runtime.codec import Message, encode, encode_parts
from hal.runtime.inbox import SENDER_BUDGET, STRANGERS_BUDGET, Budget, DropCounters, Inbox, SenderInbox
from hal.runtime.shm import SHM_MIN_BYTES, ShmWriter
from hal.runtime.config import shared_memory_enabled
from hal.runtime.cycles import CycleGrid
from hal.runtime.errors import RuntimeFault, zenoh_error_text
from hal.runtime.health import NodeHealth, now_stamp
from hal.runtime.keys import Keys, is_concrete
from hal.runtime.signing import MessageSigner, signed_keys

log = logging.getLogger("vservo")
M = TypeVar("M", bound=Message)

class SessionOpenError(RuntimeFault):
    """The Zenoh session of ``program`` could not be opened (a port in use, an address this
    host does not have, a bad configuration): ``reason`` is Zenoh's message."""

    def __init__(self, program: str, reason: str, listen: list[str], connect: list[str]) -> None:
        self.program = program
        self.reason = reason
        self.listen = listen
        self.connect = connect
        where = ", ".join([f"listen {e}" for e in listen] + [f"connect {e}" for e in connect]) or "default endpoints"
        super().__init__(f"cannot open the Zenoh session ({where}): {reason}")


class LoopClock:
    """Keeps a loop at ``rate_hz`` [Hz] (after loop-rate-limiters' RateLimiter).

    ``period`` [s]; ``slack`` [s] is how much time was left before the deadline at the
    last :meth:`sleep` (negative when late); a cycle later than ``warn_after`` periods
    is counted in ``late_cycles`` and logged (at most once a second). ``rate_hz_measured``
    is the inverse of an exponential average of the cycle interval.
    """

    def __init__(self, rate_hz: float, name: str = "loop", warn_after: float = 0.5, clock: Callable[[], float] = time.perf_counter) -> None:
        if not rate_hz > 0:
            raise ValueError(f"loop rate must be positive, got {rate_hz!r} Hz")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.name = name
        self.warn_after = warn_after
        self._clock = clock
        self._next = clock() + self.period
        self._last_tick = None
        self._last_warn = -1e9
        self.slack = 0.0
        self.late_cycles = 0
        self.rate_hz_measured = 0.0
        self._dt_mean = 0.0

    def tick(self) -> None:
        """Record one cycle (loops that do their own waiting): updates the measured rate."""
        self._measure(self._clock())

    def _measure(self, now: float) -> None:
        # average the interval, not its inverse: 1 / mean(dt) is the rate of an irregular loop
        if self._last_tick is not None and now > self._last_tick:
            dt = now - self._last_tick
            self._dt_mean = dt if self._dt_mean == 0.0 else 0.95 * self._dt_mean + 0.05 * dt
            self.rate_hz_measured = 1.0 / self._dt_mean
        self._last_tick = now

    def sleep(self) -> None:
        """Sleep until the next deadline (or return at once, counting the cycle late)."""
        now = self._clock()
        self.slack = self._next - now
        if self.slack > 0:
            time.sleep(self.slack)
        elif -self.slack > self.warn_after * self.period:
            self.late_cycles += 1
            if now - self._last_warn > 1.0:
                log.warning("%s: cycle late by %.1f ms (period %.1f ms)", self.name, -self.slack * 1e3, self.period * 1e3)
                self._last_warn = now
        self._next += self.period
        now = self._clock()
        if self._next < now - self.period:  # far behind: do not try to catch up in a burst
            self._next = now + self.period
        self._measure(now)


class StopFlag:
    """Set by SIGINT / SIGTERM (when installed in the main thread) or by :meth:`set`."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal_name = ""

    def set(self, reason: str = "") -> None:
        self.signal_name = self.signal_name or reason
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def handler(signum, _frame):
            self.set(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)


#: the quality of service of every publisher of a program (:meth:`NodeRuntime.publisher`):
#: a message that cannot go out at once is dropped rather than blocking the loop, and is
#: sent at once rather than batched with the next ones (default priority)
PUBLISHER_QOS = {"congestion_control": zenoh.CongestionControl.DROP, "express": True}


class NodeRuntime:
    """The Zenoh side of one program (see the module docstring).

    :param program: the program's name (``hal``, ``vision``, ...), used for its liveliness
        token and health key.
    :param keys: key expressions of the robot.
    :param conf: the session's configuration (see :func:`hal.runtime.config.config_from_args`).
    """

    def __init__(
        self,
        program: str,
        keys: Keys,
        conf: zenoh.Config,
        *,
        target_rate_hz: float = 0.0,
        recoverable: tuple[type[BaseException], ...] = (),
        instance_token: bool = False,
        signer: MessageSigner | None = None,
    ) -> None:
        self.program = program
        #: also declare ``alive/<program>/<instance id>`` (a controller's own token)
        self.instance_token = instance_token
        self._instance_token = None
        #: under TLS, a controller's: signs what it puts on :func:`hal.runtime.signing.signed_keys`
        #: and names its id (:attr:`instance_id`)
        self.signer = signer
        self._signed_keys = signed_keys(keys) if signer is not None else frozenset()
        #: exceptions of a step that are recorded as the last error without stopping the
        #: loop: the runtime's :class:`RuntimeFault` and the program's own roots (the
        #: programs pass :class:`hal.errors.VservoError`).
        self.recoverable = (RuntimeFault, *recoverable)
        self.keys = keys
        self.conf = conf
        self.drops = DropCounters()
        self.stop = StopFlag()
        self.state = "starting"
        self.last_error = ""
        self.target_rate_hz = target_rate_hz
        self.clock: LoopClock | None = None
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._undeclare: list = []
        self._health_seq = 0
        self._t_start = time.monotonic()
        self._last_health = -1e9
        #: large messages are written into shared memory (None: the configuration says no)
        self.shm = ShmWriter(program) if shared_memory_enabled(conf) else None
        # spin's state, shared with request_cycle and run_now (listener threads)
        self._cycle_lock = threading.RLock()
        self._cycle_wake = threading.Event()
        self._grid: CycleGrid | None = None
        self._step: Callable[[], object] | None = None
        self._early_at: float | None = None
        self._early_cycles = False
        self._in_cycle = False
        self._listener_error: BaseException | None = None

    # -- session -----------------------------------------------------------------
    def __enter__(self) -> NodeRuntime:
        try:
            self._session = zenoh.open(self.conf)
        except zenoh.ZError as exc:
            raise SessionOpenError(self.program, zenoh_error_text(exc), _endpoints(self.conf, "listen"), _endpoints(self.conf, "connect")) from None
        self.session_id = str(self._session.zid())
        #: this program's id as a controller: its session id, under TLS named by its certificate
        #: (``<name>.<session id>``, :meth:`hal.runtime.signing.MessageSigner.instance_id`)
        self.instance_id = self.session_id if self.signer is None else self.signer.instance_id(self.session_id)
        self._token = self._session.liveliness().declare_token(self.keys.alive(self.program))
        if self.instance_token:
            self._instance_token = self._session.liveliness().declare_token(self.keys.instance_alive(self.program, self.instance_id))
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._session is None:
            return
        try:
            self.state = "stopped"
            self.publish_health(force=True)
        except Exception:  # pragma: no cover - best effort on the way out
            pass
        for obj in reversed(self._undeclare):
            try:
                obj.undeclare()
            except Exception:  # pragma: no cover
                pass
        for token in (self._instance_token, self._token):
            try:
                if token is not None:
                    token.undeclare()
            except Exception:  # pragma: no cover
                pass
        self._session.close()
        self._session = None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the node's session is not open (use `with NodeRuntime(...) as node:`)")
        return self._session

    # -- messages ----------------------------------------------------------------
    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, **PUBLISHER_QOS)
            self._publishers[key] = pub
            self._undeclare.append(pub)
        return pub

    def publish(self, key: str, msg: Message) -> None:
        """Encode ``msg`` and put it on ``key``: a message that can carry bulk data (an
        image) of at least :data:`SHM_MIN_BYTES` through :attr:`shm` when there is one; signed
        (the signature in the put's attachment) on the signed keys when there is a :attr:`signer`."""
        pub = self._publishers.get(key) or self.publisher(key)
        if key in self._signed_keys:
            payload = encode(msg)
            pub.put(payload, attachment=self.signer.attachment(key, payload))
            return
        if self.shm is not None and msg.LAYOUT.bulk:
            parts = encode_parts(msg)
            size = sum(p.nbytes if type(p) is memoryview else len(p) for p in parts)
            buf = self.shm.buffer(parts, size) if size >= SHM_MIN_BYTES else None
            pub.put(buf if buf is not None else b"".join(parts))
            return
        pub.put(encode(msg))

    def inbox(self, key: str, message_type: type[M], queue_len: int = 64) -> Inbox[M]:
        box: Inbox[M] = Inbox(message_type, self.drops, queue_len)
        self._subscribe(key, box)
        return box

    def sender_inbox(
        self, key: str, message_type: type[M], sender: Callable[[M], str], max_senders: int = 64,
        *, sender_budget: Budget = SENDER_BUDGET, strangers_budget: Budget = STRANGERS_BUDGET,
        verify: Callable[[str, bytes, bytes | None], bool] | None = None,
    ) -> SenderInbox[M]:  # fmt: skip
        """Like :meth:`inbox`, one slot per sender (see :class:`SenderInbox`); ``verify(key,
        payload, attachment)``, when given, is asked first, in the subscriber's callback, and a
        payload it refuses never reaches the inbox (the signatures of
        :class:`hal.runtime.signing.SignatureVerifier`)."""
        box: SenderInbox[M] = SenderInbox(message_type, self.drops, sender, max_senders, sender_budget=sender_budget, strangers_budget=strangers_budget)
        self._subscribe(key, box, verify)
        return box

    def _subscribe(self, key: str, box: Inbox | SenderInbox, verify: Callable[[str, bytes, bytes | None], bool] | None = None) -> None:
        exact = is_concrete(key)
        drops = self.drops
        offer, refuse_oversize = box.offer, box.refuse_oversize

        def cb(sample: zenoh.Sample) -> None:
            got = str(sample.key_expr)
            if exact and got != key:  # published on a wildcard key expression: counts for nothing
                drops.count("wildcard", f"message on key expression {got!r} instead of {key!r} dropped")
                return
            payload = sample.payload
            if refuse_oversize(len(payload)):  # on its length alone: never copied, never read
                return
            data = payload.to_bytes()
            if verify is not None:  # the signature, before the inbox's budgets and decode
                attachment = sample.attachment
                if not verify(got, data, None if attachment is None else attachment.to_bytes()):
                    return
            offer(data)

        self._undeclare.append(self.session.declare_subscriber(key, cb))

    def watch_liveliness(self, program: str, on_change: Callable[[bool], None]) -> None:
        """Call ``on_change(alive)`` when ``program``'s token appears or disappears (with
        the current state first)."""

        def cb(sample: zenoh.Sample) -> None:
            on_change(sample.kind == zenoh.SampleKind.PUT)

        key = self.keys.alive(program)

        def exact_cb(sample: zenoh.Sample) -> None:
            if str(sample.key_expr) == key:  # a wildcard token (vservo/**) is nobody's
                cb(sample)

        sub = self.session.liveliness().declare_subscriber(key, exact_cb, history=True)
        self._undeclare.append(sub)

    def watch_instances(self, program: str, on_change: Callable[[str, bool], None]) -> None:
        """Call ``on_change(instance, alive)`` when a token ``alive/<program>/<instance>``
        appears or disappears (those present first). Tokens declared on wildcard key
        expressions (``alive/controller/*``, ``vservo/**``) name no instance and are ignored."""
        keys = self.keys

        def cb(sample: zenoh.Sample) -> None:
            instance = keys.instance_of(program, str(sample.key_expr))
            if instance is not None:
                on_change(instance, sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(keys.all_instances_alive(program), cb, history=True)
        self._undeclare.append(sub)

    # -- health and loop ---------------------------------------------------------
    def record_error(self, error: BaseException | str) -> None:
        self.last_error = str(error)
        log.warning("%s: %s", self.program, self.last_error)

    def publish_health(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_health < 1.0:
            return
        self._last_health = now
        self._health_seq += 1
        clock = self.clock
        msg = NodeHealth(
            seq=self._health_seq,
            stamp=now_stamp(),
            program=self.program,
            session_id=self.session_id,
            state=self.state,
            rate_hz=clock.rate_hz_measured if clock else 0.0,
            target_rate_hz=self.target_rate_hz,
            late_cycles=clock.late_cycles if clock else 0,
            dropped=self.drops.total,
            last_error=self.last_error or self.drops.last_error,
            uptime_s=now - self._t_start,
            drops_json=json.dumps(self.drops.snapshot()),
        )
        self.publish(self.keys.health(self.program), msg)

    def spin(self, step: Callable[[], None], rate_hz: float, *, install_signals: bool = True, early_cycles: bool = False, min_gap: float = 0.1) -> None:
        """Call ``step()`` at ``rate_hz`` until SIGINT / SIGTERM / :attr:`stop`.

        The cycles follow a fixed grid of ticks, one per period (:class:`hal.runtime.cycles.CycleGrid`).
        With ``early_cycles``, an input's listener calls :meth:`request_cycle` when a fresh
        input arrives, and the cycle of the next tick runs at once, in the listener's thread
        (no thread to wake), instead of at the tick — never sooner than ``min_gap`` periods
        after the previous cycle (then this loop runs it when the gap is over), never more
        than one tick ahead of the grid — so an output follows its input at once rather than
        up to a period later, while the average rate stays exactly ``rate_hz``.  Cycles never
        overlap: one lock serialises them.

        An exception of ``recoverable`` raised by ``step`` is recorded as the last error and the
        loop goes on; any other exception propagates from this call, also when it was raised
        in a listener's thread (after the runtime is closed by the ``with`` block, which the
        caller's finally-code must follow with a safe stop).
        """
        if install_signals:
            self.stop.install()
        self.target_rate_hz = rate_hz
        self.clock = clock = LoopClock(rate_hz, self.program)
        pc = time.perf_counter
        grid = CycleGrid.starting(pc(), clock.period, min_gap)
        self._grid, self._step, self._early_at = grid, step, None
        self._early_cycles = early_cycles
        lock, wake = self._cycle_lock, self._cycle_wake
        try:
            while not self.stop.is_set():
                with lock:
                    due = grid.next_tick if self._early_at is None else self._early_at
                delay = due - pc()
                if delay > 0 and wake.wait(delay):
                    wake.clear()  # an early cycle was deferred by the gap: wait for it instead
                    continue
                with lock:
                    now = pc()
                    due = grid.next_tick if self._early_at is None else self._early_at
                    if now >= due:  # else an early cycle stood for the tick meanwhile
                        self._early_at = None
                        self._run_cycle(now)
                self._raise_listener_error()
                self.publish_health()
        finally:
            with lock:  # no early cycle after the loop: the caller's safe stop comes next
                self._grid = self._step = None
            self._raise_listener_error()

    def request_cycle(self) -> None:
        """A fresh input arrived (called by an input's listener, in its thread, while
        :meth:`spin` runs with ``early_cycles``): run the next tick's cycle now in this
        thread if the grid allows it, else have the loop run it when the gap is over (or
        leave it to the tick when the next tick's cycle already ran early)."""
        if not self._early_cycles or self._grid is None or self.stop.is_set():
            return
        with self._cycle_lock:
            grid = self._grid
            if grid is None or self._in_cycle:  # an input published by this cycle itself
                return
            now = time.perf_counter()
            delay = grid.early_delay(now)
            if delay is None:
                return
            if delay > 0:
                self._early_at = now + delay
                self._cycle_wake.set()
                return
            self._early_at = None
            self._in_listener(lambda: self._run_cycle(now), "an early cycle")

    def _run_cycle(self, now: float) -> None:
        """One cycle of :meth:`spin` at ``now`` [s, perf_counter] (the cycle lock held)."""
        grid, clock = self._grid, self.clock
        late_before = grid.late_cycles
        try:
            self._call(self._step)
        finally:
            grid.ran(now)
            clock.late_cycles += grid.late_cycles - late_before
            clock.tick()

    def _call(self, step: Callable[[], object]) -> object:
        """``step()`` with the cycle lock held, marked as in a cycle (an input it publishes
        itself starts none); a recoverable exception is recorded (then None)."""
        self._in_cycle = True
        try:
            return step()
        except self.recoverable as exc:
            self.record_error(exc)
            return None
        finally:
            self._in_cycle = False

    def _in_listener(self, call: Callable[[], object], what: str) -> None:
        """Run ``call`` in a listener's thread: an exception that is not recoverable stops
        the loop, which raises it in its own thread."""
        try:
            call()
        except BaseException as exc:  # noqa: BLE001 - raised again in the loop's thread
            self._listener_error = exc
            self.stop.set(f"error in {what}: {exc!r}")
            self._cycle_wake.set()

    def _raise_listener_error(self) -> None:
        exc, self._listener_error = self._listener_error, None
        if exc is not None:
            raise exc

    def spin_on(self, wake: threading.Event, step: Callable[[], bool], *, expected_rate_hz: float = 0.0, idle_s: float = 0.1, install_signals: bool = True) -> None:
        """Event-driven loop: wait for ``wake`` (set by an inbox listener), call ``step()``
        (returns whether it did work, for the measured rate), until SIGINT / SIGTERM.  A
        listener may also call the step itself, in its own thread, with :meth:`run_now`."""
        if install_signals:
            self.stop.install()
        self.target_rate_hz = expected_rate_hz
        self.clock = LoopClock(expected_rate_hz or 1.0, self.program)
        try:
            while not self.stop.is_set():
                if wake.wait(idle_s):
                    wake.clear()
                    with self._cycle_lock:
                        self._event_step(step)
                self._raise_listener_error()
                self.publish_health()
        finally:
            self._raise_listener_error()

    def run_now(self, step: Callable[[], bool]) -> bool:
        """Call ``step()`` at once in this thread (an input's listener, while :meth:`spin_on`
        runs: no thread to wake), never at the same time as the loop's own call; a
        recoverable exception is recorded, any other stops the loop and is raised by it.
        Returns False, without calling it, when the loop does not run (not yet, or stopped)
        or when called from the step itself (an input it published): leave it to the loop."""
        if self.clock is None or self.stop.is_set():
            return False
        with self._cycle_lock:
            if self._in_cycle:
                return False
            self._in_listener(lambda: self._event_step(step), "a listener's step")
        return True

    def _event_step(self, step: Callable[[], bool]) -> None:
        """One call of an event-driven step (the cycle lock held); one tick of the measured
        rate when it did work."""
        if self._call(step):
            self.clock.tick()


def _endpoints(conf: zenoh.Config, section: str) -> list[str]:
    try:
        value = json.loads(conf.get_json(f"{section}/endpoints"))
    except Exception:  # noqa: BLE001 - only for the error message
        return []
    if isinstance(value, dict):  # per-mode endpoints
        return [e for v in value.values() for e in (v or [])]
    return list(value or [])


#: loggers of vservo itself: INFO shown by default; every other logger (third-party
#: libraries: PyOpenGL's "OpenGL_accelerate" line, canopen, python-can...) shows only
#: WARNING and above unless ``-v``
OWN_LOGGERS = ("vservo", "hal", "controller", "vision", "sim")


class ThirdPartyInfoFilter(logging.Filter):
    """Lets through vservo's own records and third-party records at WARNING or above."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.WARNING:
            return True
        root = record.name.split(".", 1)[0]
        return root in OWN_LOGGERS


def setup_logging(verbose: bool = False) -> None:
    """Log to stderr: INFO of vservo's loggers, WARNING of the others; everything with
    ``verbose`` (DEBUG)."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    root = logging.getLogger()
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    for handler in root.handlers:
        for f in list(handler.filters):
            if isinstance(f, ThirdPartyInfoFilter):
                handler.removeFilter(f)
        if not verbose:
            handler.addFilter(ThirdPartyInfoFilter())
