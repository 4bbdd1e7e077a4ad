"""The thin Zenoh side of the recording and of the live view.

:class:`ZenohRecorder` subscribes to everything under ``vservo/<robot>/``, decodes each
sample with :mod:`hal.runtime.codec` and hands it to a :class:`~sim.experiments.foxglove_view.FoxgloveView`
(whose context may have an MCAP writer, a WebSocket server, or both); it also keeps the joint
states, feature sets and controller statuses in memory for the demo's summary and figures.
:class:`LiveSession` puts the pieces together for a program: a context, its sinks, the view,
the recorder and the log follower, closed in the right order (the recording gets its summary
and footer on every exit path).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from hal.runtime.inbox import DropCounters, decode_counted
from hal.runtime.keys import Keys
from sim.experiments.foxglove_view import (
    FoxgloveView,
    FoxgloveViewError,
    LogFollower,
    RobotInfo,
    layout_path,
    open_recording,
    start_live_server,
)


class ZenohRecorder:
    """Subscribes to ``vservo/<robot>/**`` on ``session`` and feeds ``view``.

    ``joint_states`` [(t [s since ``t0``], positions)], ``features`` and ``statuses``
    [(t, message)] are kept for the summary and the figures (``keep_history=False``: only the
    latest status). Payloads that do not decode are counted in ``drops`` (by reason) and
    ``undecodable`` (in all); messages the
    view fails on in ``view_errors`` (the last error, with its type, in ``last_view_error``):
    the callback never raises into Zenoh.
    """

    def __init__(self, session, keys: Keys, view: FoxgloveView, *, keep_history: bool = True) -> None:
        self.keys = keys
        self.view = view
        self.keep_history = keep_history
        self.lock = threading.Lock()
        self.joint_states: list = []
        self.features: list = []
        self.statuses: list = []
        self.hal_status = None
        self.received = 0
        self.drops = DropCounters()
        self.view_errors = 0
        self.last_view_error = ""
        self.t0 = time.time()
        self._closed = False
        self.sub = session.declare_subscriber(f"{keys.root}/**", self._on_sample)

    @property
    def undecodable(self) -> int:
        """Payloads that did not decode."""
        return self.drops.total

    def _on_sample(self, sample) -> None:
        from controller.messages import ControllerStatus
        from hal.messages import HalStatus, JointStateMsg
        from vision.messages import FeatureSetMsg

        t_ns = time.time_ns()
        msg = decode_counted(sample.payload.to_bytes(), None, self.drops)
        if msg is None:
            return
        now = t_ns / 1e9
        with self.lock:
            if self._closed:
                return
            self.received += 1
            if isinstance(msg, JointStateMsg):
                if self.keep_history:
                    self.joint_states.append((now - self.t0, msg.positions.copy()))
            elif isinstance(msg, FeatureSetMsg):
                if self.keep_history:
                    self.features.append((now - self.t0, msg))
            elif isinstance(msg, ControllerStatus):
                if self.keep_history or not self.statuses:
                    self.statuses.append((now - self.t0, msg))
                else:
                    self.statuses[-1] = (now - self.t0, msg)
            elif isinstance(msg, HalStatus):
                self.hal_status = msg
        try:
            self.view.handle(msg, t_ns)
        except Exception as exc:  # noqa: BLE001 - a callback must not raise into Zenoh: counted, reported in the summary
            with self.lock:
                self.view_errors += 1
                self.last_view_error = f"{type(exc).__name__}: {exc}" if not isinstance(exc, FoxgloveViewError) else str(exc)

    def latest_status(self):
        with self.lock:
            return self.statuses[-1][1] if self.statuses else None

    def close(self) -> None:
        """Stop receiving (idempotent); the view's sinks stay open."""
        with self.lock:
            if self._closed:
                return
            self._closed = True
        self.sub.undeclare()


class LiveSession:
    """A foxglove context with its sinks, the view and the Zenoh recorder, for a program.

    :param session: an open Zenoh session.
    :param mcap_path: record to this MCAP file (None: no recording).
    :param ws_port: serve the live view on ``ws://<ws_host>:<ws_port>`` (None: no server;
        0: a free port, see :attr:`ws_port` afterwards); ``ws_host`` default 127.0.0.1.
    :param log_paths: program name -> log file to follow into ``/log``.
    :param metadata: written into the recording as metadata ``vservo.run``.
    :param allow_overwrite: replace an existing ``mcap_path`` (else ``open_mcap`` refuses).

    :meth:`poll_logs` moves new log lines into the view (call it every few tenths of a
    second); :meth:`close` takes the last lines, closes the recording (summary and footer
    written) and stops the server. Usable as a context manager.
    """

    def __init__(self, session, keys: Keys, robot, intrinsics, desired=None, *, mcap_path: Path | None = None, ws_port: int | None = None, ws_host: str = "127.0.0.1",
                 log_paths: dict[str, Path] | None = None, image_rate_hz: float = 5.0, metadata: dict[str, str] | None = None, rho: float = 0.1, allow_overwrite: bool = False) -> None:  # fmt: skip
        import foxglove

        self.context = foxglove.Context()
        self.mcap_path = Path(mcap_path) if mcap_path is not None else None
        self.writer = open_recording(self.mcap_path, self.context, allow_overwrite=allow_overwrite) if self.mcap_path is not None else None
        self.server = None
        self.recorder = None
        try:
            if ws_port is not None:
                self.server = start_live_server(self.context, host=ws_host, port=ws_port, name=f"vservo {keys.robot}")
            self.view = FoxgloveView(self.context, RobotInfo.from_model(robot, rho), intrinsics, desired, image_rate_hz=image_rate_hz)
            self.logs = LogFollower(log_paths or {})
            if self.writer is not None:
                self.writer.write_metadata("vservo.run", {"robot": keys.robot, "model": getattr(robot, "name", ""), **(metadata or {})})
                self.writer.attach(log_time=time.time_ns(), create_time=time.time_ns(), name="foxglove_layout.json",
                                   media_type="application/json", data=layout_path().read_bytes())  # fmt: skip
            self.recorder = ZenohRecorder(session, keys, self.view)
        except BaseException:
            self._close_sinks()
            raise
        self._closed = False

    @property
    def ws_port(self) -> int | None:
        return None if self.server is None else int(self.server.port)

    def poll_logs(self, *, final: bool = False) -> int:
        """Move new program log entries into ``/log``; returns how many."""
        entries = self.logs.poll(final=final)
        for e in entries:
            self.view.log_entry(e)
        return len(entries)

    def _close_sinks(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self.server is not None:
            self.server.stop()

    def close(self, *, final_logs: bool = True) -> None:
        """Stop receiving, take the last log lines, finish the recording, stop the server
        (idempotent)."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            if self.recorder is not None:
                self.recorder.close()
            if final_logs:
                self.poll_logs(final=True)
        finally:
            self._close_sinks()

    def __enter__(self) -> LiveSession:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
