"""At rest soon after any loss (issue 26): the real programs as separate processes, each
timeout at its default, a loss caused while the arm servos at 0.1-0.3 rad/s
(:data:`hal.tools.bench.stop.BRAKING_BAND`), the time to rest read from the HAL's published
joint state. Each run must be at rest within the mechanism's bound
(:func:`hal.runtime.staleness.stop_time_bound`: the loss's detection timeout, the braking from
the speed at the loss, three HAL periods), which is the 0.1 s goal from speeds whose braking
leaves room for the detection; the lines printed say which runs made the goal.
``vservo bench stop`` runs the same measurement 5 times per loss against the goal."""

import pytest

from hal.runtime.staleness import COMMAND_PERIODS, FEATURE_PERIODS, FEATURE_RATE_HZ, STOP_TIME_GOAL, stale_after, stop_time_bound
from hal.tools.bench.stop import measure_stop, teach

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]

#: runs of each loss
RUNS = 3
#: how long each loss takes to detect at the defaults [s]: the HAL's command timeout (a killed
#: controller's token usually goes sooner), the controller's feature timeout and one of its
#: periods, nothing for the HAL's own freeze (timed from the thaw)
DETECTION_S = {
    "controller_kill": stale_after(COMMAND_PERIODS, 100.0),
    "controller_freeze": stale_after(COMMAND_PERIODS, 100.0),
    "vision_kill": stale_after(FEATURE_PERIODS, FEATURE_RATE_HZ) + 0.01,
    "hal_freeze": 0.0,
}


@pytest.fixture(scope="module")
def desired(tmp_path_factory):
    return teach(tmp_path_factory.mktemp("stop-goal"))


def _runs(loss, tmp_path, desired):
    out = []
    for i in range(RUNS):
        d = tmp_path / f"run{i}"
        d.mkdir()
        r = measure_stop(loss, d, desired)
        print(r.line(), "- within the 0.1 s goal" if r.time_to_rest_s <= STOP_TIME_GOAL else "- OVER the 0.1 s goal")
        out.append(r)
    return out


def _check(runs, hal_stops: bool):
    for r in runs:
        bound = stop_time_bound(DETECTION_S[r.loss], r.braking_s)
        assert r.time_to_rest_s <= bound, (f"over {bound:.3f} s", r.line())
        assert r.travel_rad <= r.speed_at_loss * bound, r.line()  # never faster than the speed at the loss, for at most the bound
        assert r.hal_stopped == hal_stops, r.line()


def test_a_killed_controller_leaves_the_arm_at_rest_within_detection_and_braking(tmp_path, desired):
    runs = _runs("controller_kill", tmp_path, desired)
    _check(runs, hal_stops=True)
    assert all("liveliness token" in r.hal_stop_reason or "no command" in r.hal_stop_reason for r in runs)


def test_a_frozen_controller_leaves_the_arm_at_rest_within_detection_and_braking(tmp_path, desired):
    """SIGSTOP: its session and token stay up; only the HAL's command timeout (5 controller
    periods) sees it."""
    runs = _runs("controller_freeze", tmp_path, desired)
    _check(runs, hal_stops=True)
    assert all(r.hal_stop_reason.startswith("no command for") for r in runs)


def test_a_killed_vision_leaves_the_arm_at_rest_within_detection_and_braking(tmp_path, desired):
    """The controller brakes (its command zero at once) on vision's token gone or its features
    stale, whichever comes first; the HAL stays armed for it and brakes at its deceleration."""
    runs = _runs("vision_kill", tmp_path, desired)
    _check(runs, hal_stops=False)
    assert all("liveliness token disappeared" in r.controller_reason or "old (timeout" in r.controller_reason for r in runs)


def test_every_freeze_of_the_hal_itself_is_seen_as_a_stop(tmp_path, desired):
    """SIGSTOP of the HAL for 0.3 s while commands keep coming: the first cycle after it sees
    the gap on the commands' receive times, whatever was queued meanwhile, and brakes; the
    time runs from the end of the freeze (nothing is published during it)."""
    runs = _runs("hal_freeze", tmp_path, desired)
    _check(runs, hal_stops=True)
    for r in runs:
        assert "the HAL itself ran no cycle for" in r.hal_stop_reason, r.line()
        assert r.largest_step_rad <= r.speed_at_loss * 0.02 + 1e-3, r.line()  # no jump in the published state: at most two periods of motion
