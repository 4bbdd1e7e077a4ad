"""``vservo bench``'s table: one row per measurement (timing summaries and ratios), with its
target and whether it passes."""

from __future__ import annotations

import contextlib

from hal.tools.bench import format_table, table_rows, timing_summary

REPORT = {
    "machine": {"python": "3.11", "machine": "x86_64", "cpus": "2", "time": "t"},
    "groups": {
        "control": {
            "workload": "4 tasks",
            "controller_step": timing_summary([50e-6, 60e-6, 70e-6]),
            "stack_law": {"gram": timing_summary([20e-6] * 3)},
            "ratios": {"cycle_over_pinv_law": 3.5, "flag": True},
            "cycles": 10000,
            "targets": {"controller_step": 100.0, "ratios.cycle_over_pinv_law": 3.0},
        },
        "zenoh": {"hop_command": timing_summary([300e-6] * 5)},
    },
}


def test_rows_are_the_timings_and_ratios_with_their_targets():
    rows = {(g, m): (med, p99, tgt, ok) for g, m, med, p99, tgt, ok in table_rows(REPORT)}
    assert set(rows) == {
        ("control", "controller_step"),
        ("control", "stack_law.gram"),
        ("control", "ratios.cycle_over_pinv_law"),
        ("zenoh", "hop_command"),
    }
    assert rows[("control", "controller_step")][2:] == (100.0, True)
    assert abs(rows[("control", "controller_step")][0] - 60.0) < 1e-9
    assert rows[("control", "ratios.cycle_over_pinv_law")] == (3.5, None, 3.0, False)
    assert rows[("zenoh", "hop_command")][2:] == (None, None)


def test_table_has_the_columns_and_names_what_missed_its_target():
    text = format_table(REPORT)
    lines = text.splitlines()
    assert lines[1].split() == ["group", "measurement", "median", "p99", "target", "pass"]
    assert any(line.split()[:2] == ["control", "ratios.cycle_over_pinv_law"] and line.split()[-1] == "NO" for line in lines)
    assert "1 over target: control.ratios.cycle_over_pinv_law" in lines[-1]


def test_latency_bench_times_the_programs_steps_warm_and_after_an_idle_wait():
    """The steps ``vservo bench latency`` times in its own process (the vision program's frame,
    the controller's cycle), warm and after the programs' idle wait: real work, finite times."""
    import time

    from hal.tools.bench import time_calls
    from hal.tools.bench.latency import controller_cycle, target_image, vision_processing

    image, desired = target_image()
    for summary in (vision_processing(image, desired, 5), vision_processing(image, desired, 3, idle_s=0.01),
                    controller_cycle(image, desired, 5), controller_cycle(image, desired, 3, idle_s=0.005)):
        assert summary["n"] in (3, 5) and 0.0 < summary["median_us"] < 1e6
    t0 = time.perf_counter()
    durations = time_calls(lambda: None, 4, warmup=0, idle_s=0.02)
    assert time.perf_counter() - t0 >= 4 * 0.02 and durations.max() < 0.02  # the idle wait is not timed


def test_vision_benchs_tracked_frames_time_both_window_measurements():
    """``vservo bench vision``'s tracked case on a few frames: every timed frame tracked, with
    the compiled code and with the portable paths (the same-run baseline), which the switch
    restores after."""
    import vision.features
    import vision.pose
    from hal.tools.bench.vision import DESIRED_POSE, _frames, portable_paths, tracked_case
    from hal.tools.doctor import compiled_vision
    from vision.camera import CameraIntrinsics
    from vision.desired import DesiredFeatures
    from vision.target import TargetModel
    from vision.tracking import COMPILED

    K, target = CameraIntrinsics.from_fovy(640, 480, 50.0), TargetModel()
    desired = DesiredFeatures.from_pose(*DESIRED_POSE, K, target)
    _, images = _frames(K, target, 24)  # the bench's frames: a smooth motion, tracked throughout
    assert compiled_vision()["vision._window_moments"] == COMPILED
    saved = vision.pose._compiled_ippe, vision.features._compiled_moment_terms
    for compiled in ((None, False) if COMPILED else (False,)):
        with portable_paths() if compiled is False else contextlib.nullcontext():
            if compiled is False:
                assert vision.pose._compiled_ippe is None and vision.features._compiled_moment_terms is None
            case = tracked_case(K, target, desired, images + images[-2:0:-1], 20, compiled=compiled)
        assert case["total"]["n"] == 20 and case["counts"]["tracked"] >= 20
        assert set(case["split"]) == {"detect", "label", "pose", "features", "other"}
    assert (vision.pose._compiled_ippe, vision.features._compiled_moment_terms) == saved


def _fake_group(quick: bool = False) -> dict:
    """A group whose one measurement misses its target and whose other meets it."""
    return {"slow_step": timing_summary([200e-6] * 3), "fast_step": timing_summary([10e-6] * 3),
            "targets": {"slow_step": 100.0, "fast_step": 100.0}}  # fmt: skip


def test_check_exits_1_on_a_missed_target_and_plain_bench_only_reports(monkeypatch, capsys, tmp_path):
    import sys
    import types

    from hal.tools import bench
    from hal.tools.cli import main

    module = types.ModuleType("fake_bench_group")
    module.run = _fake_group
    monkeypatch.setitem(sys.modules, "fake_bench_group", module)
    monkeypatch.setitem(bench.GROUPS, "fake", "fake_bench_group:run")
    assert main(["bench", "fake"]) == 0  # reports, the table marks it
    assert "1 over target: fake.slow_step" in capsys.readouterr().out
    out = tmp_path / "report.json"
    assert main(["bench", "fake", "--check", "--output", str(out)]) == 1
    err = capsys.readouterr().err
    assert "vservo bench --check: 1 measurement(s) over target: fake.slow_step" in err
    assert out.is_file()  # the report is written before the verdict
    module.run = lambda quick=False: {"fast_step": timing_summary([10e-6] * 3), "targets": {"fast_step": 100.0}}
    assert main(["bench", "fake", "--check"]) == 0
