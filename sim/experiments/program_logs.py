"""The programs' log files as structured entries, for the ``/log`` channel (``foxglove.Log``):
:func:`parse_log_lines` (one entry a record, tracebacks kept whole) and :class:`LogFollower`
(follows the files of a run directory as they grow)."""

from __future__ import annotations

import re
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

#: a line of :func:`hal.runtime.node.setup_logging`: "2026-12-17 13:24:33,686 vservo.hal INFO text"
LOG_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) (\S+) (DEBUG|INFO|WARNING|ERROR|CRITICAL) (.*)$")


@dataclass(frozen=True)
class LogEntry:
    """One log entry of a program: ``stamp`` [s since the epoch], ``level`` (Python's level
    name, or "" when the line had no header), ``logger`` name, ``message`` (continuation
    lines, e.g. a traceback, joined with newlines)."""

    program: str
    stamp: float
    level: str
    logger: str
    message: str


def parse_log_lines(program: str, lines: Iterable[str], fallback_stamp: float) -> list[LogEntry]:
    """Group log lines into entries: a line with the ``setup_logging`` header starts an
    entry, the lines after it without one (tracebacks) are part of it; lines before any
    header are entries of their own at ``fallback_stamp`` [s since the epoch] (level "")."""
    entries: list[LogEntry] = []
    for raw in lines:
        line = raw.rstrip("\n")
        if not line.strip():
            continue
        m = LOG_LINE.match(line)
        if m:
            stamp = time.mktime(time.strptime(m.group(1), "%Y-%m-%d %H:%M:%S")) + int(m.group(2)) / 1000.0
            entries.append(LogEntry(program, stamp, m.group(4), m.group(3), m.group(5)))
        elif entries and entries[-1].level:
            last = entries[-1]
            entries[-1] = LogEntry(last.program, last.stamp, last.level, last.logger, f"{last.message}\n{line}")
        else:
            entries.append(LogEntry(program, fallback_stamp, "", "", line))
    return entries


class LogFollower:
    """Follows programs' log files (``<dir>/<program>.log``) and turns new complete lines
    into :class:`LogEntry`; call :meth:`poll` periodically (live) and :meth:`poll` with
    ``final=True`` once the programs have stopped (the rest, an unfinished last line too).

    An entry is held back until the next header line, or until a poll finds nothing new
    (so a traceback written in pieces stays one entry)."""

    def __init__(self, paths: dict[str, Path]) -> None:
        self.paths = {name: Path(p) for name, p in paths.items()}
        self._offset = {name: 0 for name in self.paths}
        self._partial = {name: "" for name in self.paths}
        self._held: dict[str, list[str]] = {name: [] for name in self.paths}

    def poll(self, *, final: bool = False) -> list[LogEntry]:
        out: list[LogEntry] = []
        now = time.time()
        for name, path in self.paths.items():
            try:
                with open(path, "rb") as f:
                    f.seek(self._offset[name])
                    chunk = f.read()
            except FileNotFoundError:
                continue
            self._offset[name] += len(chunk)
            text = self._partial[name] + chunk.decode("utf-8", errors="replace")
            lines = text.split("\n")
            self._partial[name] = "" if final else lines.pop()
            if final and lines and lines[-1] == "":
                lines.pop()
            held = self._held[name] + lines
            if not final and lines:
                # keep the last entry (header + continuation lines) until more comes
                starts = [i for i, ln in enumerate(held) if LOG_LINE.match(ln)]
                cut = starts[-1] if starts else len(held)
                self._held[name], held = held[cut:], held[:cut]
            else:
                self._held[name] = []
            out += parse_log_lines(name, held, now)
        out.sort(key=lambda e: e.stamp)
        return out
