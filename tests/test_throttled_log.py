"""Refusals logged at most once per sender per period, cut, and written off the caller's
thread (issue 26), with a fake clock."""

from __future__ import annotations

import logging
import threading

from hal.logic import HalLogic
from hal.messages import ArmRequest
from hal.runtime.throttled_log import SHORT_ID_CHARS, ThrottledLog, short_id


class Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[tuple[str, str]] = []  # (thread name, message)

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append((record.threadName, record.getMessage()))


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _logger(name: str) -> tuple[logging.Logger, Records]:
    logger = logging.getLogger(f"vservo.test.{name}")
    logger.propagate = False
    records = Records()
    logger.handlers[:] = [records]
    return logger, records


def test_one_line_per_sender_per_period_with_the_count_of_the_others():
    logger, records = _logger("period")
    clock = FakeClock()
    log = ThrottledLog(logger, period=1.0, clock=clock)
    for i in range(50):  # 5 s of 10 refusals a second from each of two senders
        assert log.add("a", f"refused a {i}") == (i % 10 == 0)
        log.add("b", f"refused b {i}")
        clock.t += 0.1001
    log.flush()
    a_lines = [m for _t, m in records.lines if m.startswith("refused a")]
    assert len(a_lines) == 5 and len(records.lines) == 10
    assert a_lines[0] == "refused a 0" and a_lines[1] == "refused a 10 (and 9 more in the last 1 s)"


def test_lines_are_written_by_a_thread_of_their_own():
    logger, records = _logger("thread")
    log = ThrottledLog(logger)
    log.add("a", "refused")
    log.flush()
    assert records.lines == [("throttled-log", "refused")] and threading.current_thread().name != "throttled-log"


def test_a_long_line_and_a_long_id_are_cut():
    assert short_id("c" * SHORT_ID_CHARS) == "c" * SHORT_ID_CHARS
    assert short_id("c" * 10_000) == "c" * SHORT_ID_CHARS + "…(10000 chars)"
    logger, records = _logger("cut")
    log = ThrottledLog(logger, max_chars=100)
    log.add("x", "y" * 1_000_000)
    log.flush()
    (_thread, line), = records.lines
    assert len(line) < 130 and line.endswith("(1000000 chars)")


def test_a_flood_of_fresh_senders_gets_one_line_a_period():
    logger, records = _logger("fresh")
    clock = FakeClock()
    log = ThrottledLog(logger, period=1.0, max_senders=16, clock=clock)
    for i in range(10_000):
        log.add(f"fresh-{i}", f"refused fresh-{i}")
        clock.t += 0.0005  # 2,000 fresh ids a second for 5 s
    log.flush()
    assert 16 <= len(records.lines) <= 16 + 6, len(records.lines)
    assert any("beyond 16" in m for _t, m in records.lines)


def test_a_full_queue_drops_lines_and_counts_them():
    logger, _records = _logger("full")
    gate = threading.Event()
    logger.handlers[0].emit = lambda record: gate.wait(5)  # the writer stuck on a slow file
    log = ThrottledLog(logger, queue_len=4)
    queued = sum(log.add(f"s{i}", "refused") for i in range(20))
    gate.set()
    log.flush()
    assert queued <= 5 and log.lost == 20 - queued


def test_the_gates_refusal_names_a_long_id_by_its_start_and_length():
    import numpy as np

    gate = HalLogic(np.ones(6), np.ones(6))
    long_id = "c" * 64
    assert not gate.on_arm_request(ArmRequest(1, 0.0, long_id), 0.0)
    (refusal,) = gate.drain_refusals()
    assert long_id not in refusal.reason and short_id(long_id) in refusal.reason and refusal.controller_id == long_id
