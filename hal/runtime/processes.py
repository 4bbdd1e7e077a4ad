"""Start vservo programs as separate processes and stop them cleanly (demo, tests, bench).

Each program runs as ``python -m hal.tools.cli <program> ...`` with its output in a log file;
:meth:`Program.stop` sends SIGINT (like Ctrl-C: the program brakes the arm, undeclares its
liveliness token and closes its Zenoh session), waits, then SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path


def python_module(module: str) -> list[str]:
    """The command that runs ``python -m module`` in this interpreter, without the working
    folder on ``sys.path`` (``-P``): a ``hal/``, ``vision/``, ``sim/`` or ``controller/``
    folder where the user runs vservo must not hide vservo's packages from the children."""
    return [sys.executable, "-P", "-m", module]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Program:
    """One vservo program in its own process.

    :param name: label (log file ``<log_dir>/<name>.log``).
    :param argv: ``vservo`` arguments, e.g. ``["hal", "--camera", "analytic", ...]``.
    :param env: extra environment variables.
    :param prefix: a command the program runs under, e.g. ``["ip", "netns", "exec", "ns1"]``
        (a Linux network namespace).
    """

    def __init__(self, name: str, argv: Sequence[str], log_dir: Path, env: dict[str, str] | None = None, prefix: Sequence[str] = ()) -> None:
        self.name = name
        self.argv = list(argv)
        self.log_path = Path(log_dir) / f"{name}.log"
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            [*prefix, *python_module("hal.tools.cli"), *self.argv],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=full_env,
        )
        self.started = time.monotonic()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def kill(self) -> None:
        """SIGKILL: the program gets no chance to clean up (a crash)."""
        if self.alive():
            self.proc.kill()
        self.proc.wait(10)
        self._log.close()

    def stop(self, timeout: float = 8.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code."""
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            if not self.alive():
                break
            self.proc.send_signal(sig)
            try:
                self.proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        self._log.close()
        return int(self.proc.returncode if self.proc.returncode is not None else -9)

    def log_tail(self, lines: int = 20) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class Watcher:
    """Records, with their receive time [s, monotonic], the decoded messages of some keys
    (for tests, the benchmark and the demo): ``watcher.messages[key]`` is a list of
    (receive time, message); undecodable payloads are counted in ``drops`` (by reason) and
    ``bad`` (in all)."""

    def __init__(self, session, keys: Sequence[str]) -> None:
        import threading

        from hal.runtime.inbox import DropCounters

        self.lock = threading.Lock()
        self.messages: dict[str, list] = {k: [] for k in keys}
        self.drops = DropCounters()
        self._subs = [session.declare_subscriber(k, self._callback(k)) for k in keys]

    @property
    def bad(self) -> int:
        """Payloads that did not decode, on every key."""
        return self.drops.total

    def _callback(self, key: str):
        from hal.runtime.inbox import decode_counted

        def cb(sample) -> None:
            rx = time.monotonic()
            msg = decode_counted(sample.payload.to_bytes(), None, self.drops)
            if msg is not None:
                with self.lock:
                    self.messages[key].append((rx, msg))

        return cb

    def latest(self, key: str):
        with self.lock:
            items = self.messages[key]
            return items[-1][1] if items else None

    def since(self, key: str, t: float) -> list:
        with self.lock:
            return [(rx, m) for rx, m in self.messages[key] if rx >= t]

    def wait_for(self, predicate, timeout: float, poll: float = 0.02) -> bool:
        """Poll ``predicate()`` until true (returns True) or ``timeout`` [s] (returns False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(poll)
        return bool(predicate())

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
