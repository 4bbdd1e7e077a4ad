"""The tick grid of fixed-rate loops with early cycles (hal.runtime.cycles.CycleGrid), and
NodeRuntime.spin / request_cycle / run_now driving it from listener threads."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from hal.runtime.cycles import CycleGrid

P = 0.01  # [s] a 100 Hz loop


def test_ticks_alone_run_one_cycle_per_period():
    grid = CycleGrid.starting(0.0, P)
    times = []
    for _ in range(50):
        now = grid.next_tick
        assert grid.due_in(now) == 0.0
        grid.ran(now)
        times.append(now)
    assert np.allclose(np.diff(times), P)
    assert grid.early_cycles == grid.late_cycles == 0


def test_an_input_runs_the_next_ticks_cycle_at_once_and_the_grid_keeps_its_rate():
    grid = CycleGrid.starting(0.0, P)
    grid.ran(grid.next_tick)  # tick 1 at 0.01
    arrival = 0.0155  # half a period after it
    assert grid.early_delay(arrival) == 0.0
    grid.ran(arrival)  # stands for tick 2 (0.02)
    assert grid.next_tick == pytest.approx(0.03)
    assert grid.early_cycles == 1
    # another input before tick 2 has passed: the next cycle (tick 3) may not run early
    assert grid.early_delay(0.018) is None
    # once tick 2's time is over, the input may take tick 3's cycle (gap from 0.0155 is 0.6 P)
    assert grid.early_delay(0.0215) == 0.0


def test_an_input_just_after_a_cycle_waits_for_the_gap():
    grid = CycleGrid.starting(0.0, P, min_gap=0.3)
    grid.ran(0.01)
    delay = grid.early_delay(0.011)  # 0.1 P after the cycle: wait until 0.3 P
    assert delay == pytest.approx(0.002)


def test_the_gap_never_pushes_a_cycle_past_its_tick():
    grid = CycleGrid(P, next_tick=0.0201, min_gap=0.3, last_cycle=0.0199)
    assert grid.early_delay(0.02) == pytest.approx(0.0001)  # the tick comes first


def test_over_many_random_inputs_the_rate_is_exact_and_the_intervals_bounded():
    rng = np.random.default_rng(3)
    grid = CycleGrid.starting(0.0, P, min_gap=0.3)
    arrivals = list(np.cumsum(rng.uniform(0.2 * P, 4 * P, size=400)))
    cycles: list[float] = []
    now = 0.0
    pending = None
    while arrivals or now < 1.0:
        # the next event: a tick, a deferred early cycle, or an input
        candidates = [grid.next_tick if pending is None else pending]
        if arrivals:
            candidates.append(arrivals[0])
        now = min(candidates)
        if arrivals and now == arrivals[0]:
            arrivals.pop(0)
            delay = grid.early_delay(now)
            if delay is None:
                continue
            if delay > 0:
                pending = now + delay
                continue
        elif pending is None and now < grid.next_tick:
            continue
        pending = None
        grid.ran(now)
        cycles.append(now)
        if now > 4.0:
            break
    intervals = np.diff(cycles)
    assert intervals.min() >= 0.3 * P - 1e-12
    assert intervals.max() <= 2.0 * P + 1e-12
    # one cycle per tick: the count over the span is the span over the period
    assert len(cycles) == pytest.approx((cycles[-1] - cycles[0]) / P + 1, abs=1.5)
    assert grid.early_cycles > 100


@pytest.mark.parametrize("period, min_gap", [(0.0, 0.3), (-1.0, 0.3), (P, 1.0), (P, -0.1)])
def test_bad_settings_are_refused(period, min_gap):
    with pytest.raises(ValueError):
        CycleGrid(period, 0.0, min_gap)


class _Runtime:
    """A NodeRuntime without a session: spin's scheduling alone (publish_health a no-op)."""

    def __new__(cls):
        from hal.runtime.config import make_config
        from hal.runtime.keys import Keys
        from hal.runtime.node import NodeRuntime

        node = NodeRuntime("test", Keys("cycles"), make_config())  # never opened
        node.publish_health = lambda force=False: None
        return node


def _requests(node, count: int, interval: float, *, delay: float, stop: bool = True) -> threading.Thread:
    """A started thread named "listener" that calls ``node.request_cycle()`` ``count`` times
    every ``interval`` [s] after ``delay`` [s], then stops the node (``stop``)."""

    def listener():
        time.sleep(delay)
        for _ in range(count):
            node.request_cycle()
            time.sleep(interval)
        if stop:
            node.stop.set("done")

    t = threading.Thread(target=listener, name="listener", daemon=True)
    t.start()
    return t


def test_spin_runs_an_early_cycle_in_the_listeners_thread_and_keeps_the_rate():
    node = _Runtime()
    threads, stamps = [], []

    def step():
        threads.append(threading.current_thread().name)
        stamps.append(time.perf_counter())

    t0 = time.perf_counter()
    t = _requests(node, 10, 0.033, delay=0.2)
    node.spin(step, 50.0, install_signals=False, early_cycles=True)
    elapsed = time.perf_counter() - t0
    t.join()
    assert "listener" in threads  # early cycles ran in the listener's thread
    assert threads.count("listener") >= 5
    # one cycle per tick on average, early ones included (50 Hz)
    assert len(stamps) == pytest.approx(elapsed * 50.0, abs=5)
    assert np.diff(stamps).min() >= 0.1 * 0.02 - 1e-3  # the default gap, 0.1 period


def test_an_error_in_an_early_cycle_is_raised_by_spin():
    node = _Runtime()
    calls = [0]

    def step():
        calls[0] += 1
        if threading.current_thread().name == "listener":
            raise RuntimeError("broken step")

    t = _requests(node, 20, 0.015, delay=0.1, stop=False)
    with pytest.raises(RuntimeError, match="broken step"):
        node.spin(step, 50.0, install_signals=False, early_cycles=True)
    t.join()


def test_request_cycle_without_early_cycles_runs_nothing():
    node = _Runtime()
    threads = []

    t = _requests(node, 5, 0.01, delay=0.05)
    node.spin(lambda: threads.append(threading.current_thread().name), 50.0, install_signals=False)
    t.join()
    assert "listener" not in threads


def test_run_now_calls_the_step_in_the_listener_exclusive_with_the_loop():
    node = _Runtime()
    wake = threading.Event()
    inside = [0]
    overlaps = [0]
    threads = []

    def step():
        inside[0] += 1
        if inside[0] > 1:
            overlaps[0] += 1
        threads.append(threading.current_thread().name)
        time.sleep(0.002)
        inside[0] -= 1
        return True

    def listener():
        time.sleep(0.05)
        for k in range(40):
            if k % 2:
                wake.set()
            else:
                node.run_now(step)
            time.sleep(0.003)
        node.stop.set("done")

    t = threading.Thread(target=listener, name="listener")
    t.start()
    node.spin_on(wake, step, install_signals=False, idle_s=0.01)
    t.join()
    assert overlaps[0] == 0
    assert threads.count("listener") == 20
    assert 0 < len(threads) - 20 <= 20


def test_vision_processes_in_the_callback_only_while_processing_is_fast_against_the_frames():
    from vision.logic import FramePacing

    pacing = FramePacing(fraction=0.5)
    assert pacing.inline(0.0)  # the first frame: nothing known, processed at once
    pacing.processed(0.004)
    assert pacing.inline(0.033)  # 4 ms against 33 ms frames
    pacing.processed(0.020)
    assert not pacing.inline(0.066)  # 20 ms against 33 ms: to the loop, which skips stale frames
    pacing.processed(0.003)
    assert pacing.inline(0.099)
    assert not pacing.inline(0.1)  # a burst: frames 1 ms apart go to the loop
