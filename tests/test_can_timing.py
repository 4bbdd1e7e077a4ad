"""The timing pieces of the emulated CAN arm and of the demo that need no bus: the priority a
thread that stands in for hardware takes (:func:`hal.can.clock.raise_thread_priority`), the
lateness log of the emulator's status line, and the demo's reading of a latched HAL status."""

from __future__ import annotations

import os
import threading

import pytest

from hal.can.clock import HARDWARE_FIFO_PRIORITY, raise_thread_priority
from hal.messages import HalStatus
from sim.can_emulator.base import LatenessLog, format_lateness
from sim.experiments.demo import hal_latch


def in_a_thread(fn):
    """``fn()``'s result, called in a thread of its own (a priority change stays there), and
    that thread's scheduling policy and niceness afterwards."""
    out = {}

    def body() -> None:
        out["got"] = fn()
        tid = threading.get_native_id()
        out["policy"] = os.sched_getscheduler(tid)
        out["nice"] = os.getpriority(os.PRIO_PROCESS, tid)

    t = threading.Thread(target=body)
    t.start()
    t.join(5)
    return out


def test_fifo_raises_only_the_calling_thread():
    out = in_a_thread(lambda: raise_thread_priority("fifo"))
    if out["got"].startswith("unchanged"):
        pytest.skip(f"SCHED_FIFO not permitted here: {out['got']}")
    assert out["got"] == f"SCHED_FIFO {HARDWARE_FIFO_PRIORITY}"
    assert out["policy"] == os.SCHED_FIFO
    assert os.sched_getscheduler(threading.get_native_id()) == os.SCHED_OTHER  # this thread untouched


def test_nice_lowers_the_calling_threads_niceness_only():
    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    out = in_a_thread(lambda: raise_thread_priority("nice", niceness=before - 1))
    if out["got"].startswith("unchanged"):
        pytest.skip(f"a lower niceness is not permitted here: {out['got']}")
    assert out["got"] == f"nice {before - 1}" and out["nice"] == before - 1
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before


def test_none_changes_nothing_and_a_bad_policy_is_refused():
    out = in_a_thread(lambda: raise_thread_priority("none"))
    assert out["got"].startswith("unchanged") and out["policy"] == os.SCHED_OTHER
    with pytest.raises(ValueError, match="priority policy"):
        raise_thread_priority("realtime")


def test_the_lateness_log_summarises_the_samples_since_the_last_take():
    log = LatenessLog()
    assert log.take() is None and format_lateness("SYNC", None) == ""
    for i in range(1, 101):
        log.add(i * 1e-4)  # 0.1 .. 10 ms
    summary = log.take()
    assert summary["n"] == 100 and summary["max"] == pytest.approx(0.01)
    assert summary["median"] == pytest.approx(0.00505) and 0.0098 < summary["p99"] < 0.01
    assert format_lateness("SYNC", summary) == "SYNC late [ms] median 5.1 p99 9.9 max 10.0 (n 100)"
    assert log.take() is None  # afresh
    small = LatenessLog(size=3)
    for x in (5.0, 1.0, 2.0, 3.0):
        small.add(x)
    assert small.take()["max"] == 3.0  # the newest three kept


def hal_status(**fields) -> HalStatus:
    base = dict(seq=1, stamp=0.0, gate="armed", lifecycle="active", controller_id="c", stop_reason="", rejected_commands=0, arm_count=1)
    return HalStatus(**{**base, **fields})


def test_the_demo_reads_a_latched_stop_or_a_faulted_arm_as_the_end_of_the_run():
    assert hal_latch(None) is None
    assert hal_latch(hal_status()) is None
    assert hal_latch(hal_status(gate="stopping", stop_reason="no command for 0.2 s")) is None  # transient: it may resume
    fault = "arm faulted: no feedback from joint shoulder_pan_joint for 10 cycles"
    assert hal_latch(hal_status(gate="stopping", latched=True, stop_reason=fault, last_stop=fault)) == f"the HAL latched a stop: {fault}"
    assert hal_latch(hal_status(gate="disarmed", lifecycle="faulted")) == "the HAL latched a stop: arm faulted"
