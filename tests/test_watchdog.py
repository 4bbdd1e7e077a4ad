"""The command watchdog shared by the arm backends (hal.arm.watchdog), with a fake clock."""

import logging

import numpy as np

from hal.arm.watchdog import CommandWatchdog


def test_watchdog_brakes_once_per_expiry_and_rearms(caplog):
    counters = {}
    dog = CommandWatchdog(0.125, counters, logger=logging.getLogger("test.watchdog"), name="test arm")
    v = np.array([0.2, -0.1])
    assert counters["watchdog"] == 0
    assert np.all(dog.command(0.0, v) == 0.0)  # nothing written yet: brake
    assert counters["watchdog"] == 1
    dog.feed(1.0)
    assert dog.command(1.125, v) is v  # exactly timeout old (binary-exact times): still fresh
    with caplog.at_level(logging.INFO, logger="test.watchdog"):
        for t in (1.2, 1.3, 1.4):
            assert np.array_equal(dog.command(t, v), np.zeros(2))
    assert counters["watchdog"] == 2  # counted and logged once per expiry
    assert [r.getMessage() for r in caplog.records] == ["test arm: no command for 0.125 s, braking (watchdog)"]
    dog.feed(2.0)
    assert dog.command(2.05, v) is v and not dog.tripped
    dog.forget()
    assert not dog.fresh(2.05)


def test_watchdog_does_not_count_a_zero_command_and_honours_the_tolerance():
    counters = {}
    dog = CommandWatchdog(0.1, counters, logger=logging.getLogger("test.watchdog"), name="x", tolerance=1e-9)
    dog.feed(0.0)
    assert dog.fresh(0.1 + 5e-10) and not dog.fresh(0.1 + 2e-9)
    dog.command(1.0, np.zeros(3))  # a stale zero command: brakes, nothing to report
    assert counters["watchdog"] == 0 and dog.tripped
