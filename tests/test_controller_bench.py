"""`vservo bench control` runs and its solver agrees with the naive reference
(a smoke test of the benchmark script; the timings themselves are not asserted)."""

import numpy as np

from controller.law import solve_stack
from hal.tools.bench import control as bench


def test_bench_inputs_take_the_intended_paths():
    easy = bench.make_inputs(count=4)
    hard = bench.make_inputs(count=4, conflicting=True)
    tasks = bench.paper_tasks(np.zeros(6))
    for inputs, fast in ((easy, True), (hard, False)):
        for inp in inputs:
            fj = inp.features.L @ inp.camera_jacobian
            jac = np.vstack([t.error_and_jacobian(inp.features.s, fj)[1] for t in tasks])
            sol = solve_stack(jac, bench.SIZES, np.ones(6), np.zeros(6))
            assert sol.fast is fast


def test_bench_control_quick_runs_and_agrees_with_naive():
    report = bench.run(quick=True)
    for key in ("controller_step", "controller_step_near_singularity", "kernel", "naive_kernel", "pinv_law", "ruckig"):
        assert report[key]["n"] >= 1000 and report[key]["median_us"] > 0
    assert report["max_abs_difference_vs_naive"] < 1e-9
    assert set(report["ratios"]) >= {"cycle_over_pinv_law", "naive_kernel_over_kernel", "naive_stack_over_stack_law"}
    assert report["ratios"]["cycle_over_pinv_law"] > 0
