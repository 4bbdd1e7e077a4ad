"""``vservo bench control``: time of one control cycle of the control core.

The workload is the paper's: four tasks of 2 + 1 + 1 + 2 rows (centre, alpha, area,
third_order) on six joints, all in the stack, with some joints inside their avoidance
band so that the gradient, its projection and both removal criteria are non-trivial.
Inputs cycle through 64 precomputed random feature sets (well-conditioned interaction
matrices and camera Jacobians) so that nothing is cached between cycles.

Measured, side by side in the same run (median and p99 [µs]):

- ``controller_step``: :meth:`controller.servo.ServoController.step`, variant "full",
  everything a cycle does: task evaluation, stack law (eq. 6-8), projected gradient,
  continuity term, both removal criteria, Ruckig, prediction (eq. 20), the supervisor's
  decision and the status.  (Thresholds set so that no event fires.)
- ``controller_step_near_singularity``: the same with J̃_3 near an algorithmic
  singularity (the law leaves task space for the recursion from that level on).
- ``kernel``: the same computations without the controller object (the public functions
  of controller.law / avoidance / smoothing called directly).
- ``naive_kernel``: the same cycle computed naively: each level's projector from the
  augmented Jacobian by a fresh ``np.linalg.pinv`` (eq. 6 used directly), the
  projected pseudo-inverse by ``pinv``, the criteria by ``pinv`` per task.
- ``pinv_law``: the one-task law of classical servoing, ``np.linalg.pinv(J) @ (-λ e)``
  for a 6x6 J: the yardstick of ``ratios.cycle_over_pinv_law`` (the whole cycle over it).
- ``controller_step_hqp``: the ``hqp`` variant's step on the same inputs, timed in
  alternating blocks with ``controller_step_full`` (variant "full", again): the cycle with
  the hierarchical QP (its fast path where the stack law keeps the bounds, the QPs where it
  does not; ``qp_share`` the fraction of cycles that ran the QPs); ``controller_step_hqp_bounded``:
  the same with a damper horizon so long (T = 30 s) that the bounds are tight at every
  cycle (``active_bound_share``: the cycles that end on a bound).
- ``controller_step_by_variant``: each variant's whole cycle (every task in the stack) on the
  same inputs, one variant after the other in the same run.
- ``hqp_solvers``: the HQP's cascade (:class:`controller.hqp.HierarchicalQP`) with each QP
  solver of :data:`controller.hqp.SOLVERS` on the same problems with active bounds (median
  [µs], failures, and the largest difference from quadprog's velocity).
- ``stack_law``: :func:`controller.law.solve_stack` on well-conditioned stacks
  (``fast``: task space), near a singularity (``near_singularity``: the recursion from
  the bad level) and ``naive``; ``criteria``: :func:`controller.law.removal_criteria`
  vs ``naive``; ``ruckig``: the smoother's step.
"""

from __future__ import annotations

import math
import time

import numpy as np

from controller.avoidance import JointLimitCost
from controller.inputs import ControlInputs
from controller.law import removal_criteria, solve_stack
from controller.servo import ServoConfig, ServoController
from controller.smoothing import VelocitySmoother
from controller.tasks import paper_tasks
from hal.arm.limits import JointLimits
from hal.tools.bench import time_calls, timing_summary

N_JOINTS = 6
SIZES = (2, 1, 1, 2)
PERIOD = 0.01
# The Afma6 limits of the paper (m, m, m, rad, rad, rad); jerk/acceleration illustrative.
LIMITS = JointLimits(
    q_min=np.array([-0.7501, -0.6501, -0.5001, -2.7301, -0.3001, -1.5901]),
    q_max=np.array([0.6001, 0.6701, 0.4601, 2.7301, 2.4801, 1.5901]),
    v_max=np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0]),
    a_max=np.array([1.0, 1.0, 1.0, 3.0, 3.0, 3.0]),
    j_max=np.array([10.0, 10.0, 10.0, 30.0, 30.0, 30.0]),
)


class _Features:
    def __init__(self, s: np.ndarray, lmat: np.ndarray) -> None:
        self.s = s
        self.L = lmat
        self.valid = True
        self.lost_reason = None


def make_inputs(count: int = 64, seed: int = 0, conflicting: bool = False) -> list[ControlInputs]:
    """Random but well-conditioned cycles: q partly inside the avoidance band.

    ``conflicting``: the a_n row of L almost repeats the x_g row, so that J̃_3 is near an
    algorithmic singularity (σ < σ_d): the law takes the recursion path."""
    rng = np.random.default_rng(seed)
    out = []
    width = LIMITS.q_max - LIMITS.q_min
    for k in range(count):
        lmat = np.eye(6) + 0.3 * rng.normal(size=(6, 6))
        jc = np.eye(6) + 0.3 * rng.normal(size=(6, 6))
        if conflicting:
            lmat[3] = lmat[0] + 1e-5 * rng.normal(size=6)
        s = 0.2 * rng.normal(size=6)
        q = LIMITS.q_min + width * rng.uniform(0.2, 0.8, size=6)
        q[k % 3] = LIMITS.q_max[k % 3] - 0.05 * width[k % 3]  # inside the ρ = 0.1 band
        out.append(ControlInputs(k * PERIOD, q, np.zeros(6), _Features(s, lmat), jc))
    return out


def _controller(s_star: np.ndarray, variant: str = "full", **config) -> ServoController:
    cfg = ServoConfig(
        variant=variant,
        **config,
        control_period=PERIOD,
        gain=0.5,
        push_speed_threshold=1e-12,  # never push by itself: the stack is filled below
        removal_depth=1e9,  # never remove (the stop trigger's prediction never goes that deep): every cycle does the same work
    )
    ctrl = ServoController.for_features(cfg, LIMITS, s_star)
    return ctrl


def _filled_controller(inputs: list[ControlInputs], s_star: np.ndarray, variant: str = "full", **config) -> ServoController:
    ctrl = _controller(s_star, variant, **config)
    ctrl.step(inputs[0])
    for _ in range(3):
        ctrl.request_push()
        ctrl.step(inputs[1])
    assert ctrl.stack == ("centre", "alpha", "area", "third_order"), ctrl.stack
    return ctrl


def naive_stack(jacobians, rates):
    """Eq. 6-8 used directly: J̃_i⁺ and P_i = I - J_aug⁺ J_aug by fresh pseudo-inverses."""
    n = jacobians[0].shape[1]
    qdot = np.zeros(n)
    projector = np.eye(n)
    for i, (j, rate) in enumerate(zip(jacobians, rates)):
        jt_pinv = np.linalg.pinv(j @ projector)
        qdot = qdot + jt_pinv @ (rate - j @ qdot)
        aug = np.vstack(jacobians[: i + 1])
        projector = np.eye(n) - np.linalg.pinv(aug) @ aug
    return qdot, projector


def naive_criteria(jacobians, errors, g):
    c1, c2 = [], []
    for j, e in zip(jacobians, errors):
        jp = np.linalg.pinv(j)
        c1.append(-(jp @ e) @ g / np.linalg.norm(e))
        c2.append(np.linalg.norm((np.eye(j.shape[1]) - jp @ j) @ g))
    return np.array(c1), np.array(c2)


class _Kernel:
    """The cycle's computations without the controller object (ours or naive)."""

    def __init__(self, tasks, naive: bool) -> None:
        self.tasks = tasks
        self.naive = naive
        self.cost = JointLimitCost(LIMITS.q_min, LIMITS.q_max, 0.1)
        self.smoother = VelocitySmoother(LIMITS, PERIOD)
        self.offset = 0.01 * np.ones(N_JOINTS)
        self.mu = 5.0
        self.kappa = 1.0
        self.gains = np.repeat([t.gain for t in tasks], SIZES)

    def __call__(self, inp: ControlInputs) -> float:
        q = inp.q
        _, g = self.cost(q)
        s = inp.features.s
        fj = inp.features.L @ inp.camera_jacobian
        errors, jacobians = [], []
        for task in self.tasks:
            e, j = task.error_and_jacobian(s, fj)
            errors.append(e)
            jacobians.append(j)
        if self.naive:
            qdot, projector = naive_stack(jacobians, [-t.gain * e for t, e in zip(self.tasks, errors)])
            qdot = qdot - self.kappa * projector @ g
            naive_criteria(jacobians, errors, g)
        else:
            jac = np.concatenate(jacobians)
            err = np.concatenate(errors)
            sol = solve_stack(jac, SIZES, -self.gains * err, g)
            qdot = sol.qdot - self.kappa * sol.projected_gradient
            removal_criteria(jac, SIZES, err, g, [t.gain for t in self.tasks], gram=sol.gram, jg=sol.jg)
        qdot = qdot + math.exp(-self.mu * 0.05) * self.offset  # continuity term
        sent = self.smoother.step(qdot, q)
        return self.cost.value(q + PERIOD * sent)  # prediction, eq. 20


def _cycler(items):
    state = {"k": 0}
    count = len(items)

    def next_item():
        k = state["k"]
        state["k"] = k + 1
        return items[k % count]

    return next_item


def _alternating(fa, fb, n: int, block: int = 500, warmup: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Durations [s] of ``n`` calls of ``fa`` and of ``fb``, timed in alternating blocks of
    ``block`` calls: both see the same machine load over the run, each with its own
    working set in the caches (calling them in turn would time each one with the other's)."""
    for _ in range(warmup):
        fa()
        fb()
    a, b = np.empty(n), np.empty(n)
    clock = time.perf_counter
    for start in range(0, n, block):
        for out, fn in ((a, fa), (b, fb)):
            for i in range(start, min(start + block, n)):
                t0 = clock()
                fn()
                out[i] = clock() - t0
    return a, b


def _stamped(inputs: list[ControlInputs], count: int) -> list[ControlInputs]:
    return [
        ControlInputs(1.0 + k * PERIOD, inp.q, inp.qdot_measured, inp.features, inp.camera_jacobian)
        for k, inp in enumerate(inputs[k % len(inputs)] for k in range(count + 200))
    ]


def _hqp_results(inputs: list[ControlInputs], s_star: np.ndarray, cycles: int) -> dict:
    """``controller_step_hqp`` / ``_full`` / ``_hqp_bounded`` and ``hqp_solvers`` (module doc)."""
    from controller.hqp import SOLVERS, HierarchicalQP, HQPFailure, damper_bounds

    out: dict = {}
    hqp, full = _filled_controller(inputs, s_star, "hqp"), _filled_controller(inputs, s_star, "full")
    nxt_h, nxt_f = _cycler(_stamped(inputs, cycles)), _cycler(_stamped(inputs, cycles))
    bounded = {"qp": 0, "all": 0}
    qp_cycles = {"qp": 0, "all": 0}

    def step_hqp():
        hqp.step(nxt_h())
        qp_cycles["all"] += 1
        qp_cycles["qp"] += int(hqp._readout[0].bounded.qdot is not hqp._readout[0].solution.qdot)

    def step_full():
        full.step(nxt_f())

    a, b = _alternating(step_hqp, step_full, cycles)
    out["controller_step_hqp"], out["controller_step_full"] = timing_summary(a), timing_summary(b)
    out["controller_step_hqp"]["qp_share"] = qp_cycles["qp"] / max(qp_cycles["all"], 1)
    tight = _filled_controller(inputs, s_star, "hqp", hqp_horizon=30.0)
    nxt_t = _cycler(_stamped(inputs, cycles // 2))
    law = type(tight)._law

    def counted(self, *args, **kwargs):  # which cycles ran the QPs (an active bound, or the fast path declined)
        result = law(self, *args, **kwargs)
        if result.bounded is not None:
            bounded["all"] += 1
            bounded["qp"] += int(result.bounded.active.any())
        return result

    tight._law = counted.__get__(tight)
    out["controller_step_hqp_bounded"] = timing_summary(time_calls(lambda: tight.step(nxt_t()), cycles // 2))
    out["controller_step_hqp_bounded"]["active_bound_share"] = bounded["qp"] / max(bounded["all"], 1)
    # the solvers on the same problems: the paper's four tasks with rates fast enough to meet the bounds
    problems = []
    tasks = paper_tasks(s_star, gain=0.5)
    width = LIMITS.q_max - LIMITS.q_min
    for inp in inputs:
        fj = inp.features.L @ inp.camera_jacobian
        ej = [t.error_and_jacobian(inp.features.s, fj) for t in tasks]
        jac = np.concatenate([j for _, j in ej])
        rates = -5.0 * np.concatenate([e for e, _ in ej])
        problems.append((jac, rates, damper_bounds(inp.q, LIMITS.q_min, LIMITS.q_max, LIMITS.v_max, 1.0, 0.01 * width)))
    reference = [HierarchicalQP("quadprog").solve(j, SIZES, r, bd).qdot for j, r, bd in problems]
    solvers = {}
    for name in SOLVERS:
        cascade = HierarchicalQP(name)
        failures, worst = 0, 0.0
        for (j, r, bd), ref in zip(problems, reference):
            try:
                worst = max(worst, float(np.abs(cascade.solve(j, SIZES, r, bd).qdot - ref).max()))
            except HQPFailure:
                failures += 1
        cases = _cycler(problems)

        def solve(cascade=cascade, cases=cases):
            j, r, bd = cases()
            try:
                cascade.solve(j, SIZES, r, bd)
            except HQPFailure:
                pass

        solvers[name] = {**timing_summary(time_calls(solve, max(cycles // 5, 500))), "failures": failures,
                         "problems": len(problems), "max_abs_difference_vs_quadprog": worst}  # fmt: skip
    out["hqp_solvers"] = solvers
    # every variant's whole cycle on the same inputs, one after the other in this run
    from controller.config import Variant

    by_variant = {}
    for variant in Variant:
        if variant is Variant.CLASSICAL:
            ctrl = _controller(s_star, variant.value)
            ctrl.step(inputs[0])
        else:
            ctrl = _filled_controller(inputs, s_star, variant.value)
        nxt_v = _cycler(_stamped(inputs, cycles // 4))
        by_variant[variant.value] = timing_summary(time_calls(lambda c=ctrl, n=nxt_v: c.step(n()), cycles // 4))
    out["controller_step_by_variant"] = by_variant
    return out


def run(quick: bool = False) -> dict:
    cycles = 2000 if quick else 10000
    inputs = make_inputs()
    s_star = np.zeros(6)
    tasks = paper_tasks(s_star, gain=0.5)

    ctrl = _filled_controller(inputs, s_star)
    # Inputs prepared in advance with increasing stamps (the caller builds them anyway).
    stamped = [
        ControlInputs(1.0 + k * PERIOD, inp.q, inp.qdot_measured, inp.features, inp.camera_jacobian)
        for k, inp in enumerate(inputs[k % len(inputs)] for k in range(cycles + 200))
    ]
    nxt = _cycler(stamped)

    def controller_step():
        ctrl.step(nxt())

    # The one-task pseudo-inverse law of classical servoing (6x6 J), the yardstick, timed
    # in alternating blocks with the cycle (the same machine load for both).
    pinv_cases = _cycler([(inp.features.L @ inp.camera_jacobian, inp.features.s.copy()) for inp in inputs])

    def pinv_law():
        jac, e = pinv_cases()
        return np.linalg.pinv(jac) @ (-0.5 * e)

    results: dict = {"workload": "4 tasks (2+1+1+2 rows), 6 joints, variant full, all in the stack", "cycles": cycles}
    step_times, pinv_times = _alternating(controller_step, pinv_law, cycles)
    results["controller_step"] = timing_summary(step_times)
    results["pinv_law"] = timing_summary(pinv_times)
    assert not ctrl.removed and len(ctrl.stack) == 4

    # Near an algorithmic singularity: the task-space path declines, the recursion runs.
    hard = make_inputs(conflicting=True)
    ctrl_hard = _filled_controller(hard, s_star)
    hard_stamped = [
        ControlInputs(1.0 + k * PERIOD, inp.q, inp.qdot_measured, inp.features, inp.camera_jacobian)
        for k, inp in enumerate(hard[k % len(hard)] for k in range(cycles // 2 + 200))
    ]
    nxt_hard = _cycler(hard_stamped)
    last = {}

    def controller_step_hard():
        last["out"] = ctrl_hard.step(nxt_hard())

    results["controller_step_near_singularity"] = timing_summary(time_calls(controller_step_hard, cycles // 2))
    results["controller_step_near_singularity"]["sigma_min_area"] = float(last["out"].tasks[2].sigma_min)

    ours = _Kernel(tasks, naive=False)
    naive = _Kernel(tasks, naive=True)
    nxt_a, nxt_b = _cycler(inputs), _cycler(inputs)
    results["kernel"] = timing_summary(time_calls(lambda: ours(nxt_a()), cycles))
    results["naive_kernel"] = timing_summary(time_calls(lambda: naive(nxt_b()), cycles))

    # The stack law alone on the same tasks: well conditioned, near a singularity, naive.
    def cases(batch):
        out = []
        for inp in batch:
            fj = inp.features.L @ inp.camera_jacobian
            ej = [t.error_and_jacobian(inp.features.s, fj) for t in tasks]
            jacs = [j for _, j in ej]
            errs = [e for e, _ in ej]
            _, g = ours.cost(inp.q)
            out.append((jacs, errs, [-0.5 * e for e in errs], np.concatenate(jacs), np.concatenate(errs), g))
        return out

    per, per_hard = cases(inputs), cases(hard)
    sub = max(cycles // 2, 2000)
    c1, c2, c3, c4, c5 = _cycler(per), _cycler(per_hard), _cycler(per), _cycler(per), _cycler(per)

    def law_fast():
        *_, jac, err, g = c1()
        return solve_stack(jac, SIZES, -0.5 * err, g)

    def law_near_singularity():
        *_, jac, err, g = c2()
        return solve_stack(jac, SIZES, -0.5 * err, g)

    def naive_law():
        jacs, _, rates, *_ = c3()
        return naive_stack(jacs, rates)

    def crit_ours():
        *_, jac, err, g = c4()
        return removal_criteria(jac, SIZES, err, g, (0.5,) * 4)

    def crit_naive():
        jacs, errs, *_, g = c5()
        return naive_criteria(jacs, errs, g)

    results["stack_law"] = {
        "fast": timing_summary(time_calls(law_fast, sub)),
        "near_singularity": timing_summary(time_calls(law_near_singularity, sub)),
        "naive": timing_summary(time_calls(naive_law, sub)),
    }
    results["criteria"] = {
        "ours": timing_summary(time_calls(crit_ours, sub)),
        "naive": timing_summary(time_calls(crit_naive, sub)),
    }
    results.update(_hqp_results(inputs, s_star, cycles))
    smoother = VelocitySmoother(LIMITS, PERIOD)
    targets = _cycler([0.2 * np.sin(np.arange(6) + k) for k in range(64)])
    q_mid = 0.5 * (LIMITS.q_min + LIMITS.q_max)
    results["ruckig"] = timing_summary(time_calls(lambda: smoother.step(targets(), q_mid), sub))

    # Agreement with the naive values where they are right (well conditioned; near the
    # singularity the naive exact pseudo-inverse spikes, the solver's bounded one does not).
    jacs, _, rates, jac, err, g = per[0]
    sol = solve_stack(jac, SIZES, -0.5 * err, g)
    ref_q, ref_p = naive_stack(jacs, rates)
    results["max_abs_difference_vs_naive"] = float(max(np.abs(sol.qdot - ref_q).max(), np.abs(sol.projected_gradient - ref_p @ g).max()))

    def med(key: str) -> float:
        return results[key]["median_us"]

    law, crit = results["stack_law"], results["criteria"]
    results["ratios"] = {
        "cycle_over_pinv_law": med("controller_step") / med("pinv_law"),
        "naive_kernel_over_kernel": med("naive_kernel") / med("kernel"),
        "naive_kernel_over_controller_step": med("naive_kernel") / med("controller_step"),
        "naive_stack_over_stack_law": law["naive"]["median_us"] / law["fast"]["median_us"],
        "naive_stack_over_stack_law_near_singularity": law["naive"]["median_us"] / law["near_singularity"]["median_us"],
        "naive_criteria_over_criteria": crit["naive"]["median_us"] / crit["ours"]["median_us"],
    }
    results["ratios"]["hqp_over_full"] = results["controller_step_hqp"]["median_us"] / results["controller_step_full"]["median_us"]
    results["target_median_us"] = 100.0
    #: issue 23: the whole cycle within 100 µs, and the HQP's within 3 × full's (same run)
    results["targets"] = {"controller_step": 100.0, "ratios.hqp_over_full": 3.0}
    results["meets_target"] = bool(med("controller_step") < 100.0 and med("controller_step") < med("naive_kernel"))
    return results
