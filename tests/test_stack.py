"""The stack law (eq. 6-8) and the removal criteria (eq. 21-27) of controller.law:
pure math, against the plain reference of tests/stack_reference.py."""

import math

import numpy as np
import pytest
import stack_reference as ref

from controller.exceptions import ShapeError
from controller.law import (
    DEFAULT_DAMPING_THRESHOLD,
    bounded_pinv_apply,
    inverse_gains,
    removal_criteria,
    row_svd,
    solve_stack,
    stack_tasks,
)

N = 6
PAPER_SIZES = (2, 1, 1, 2)


def stack_velocity(jacobians, rates):
    """(q̇, P) of the stack given per task, through the one solver."""
    sol = solve(jacobians, rates)
    return sol.qdot, sol.projector


def solve(jacobians, rates, g=None):
    jac, sizes, stacked = stack_tasks(jacobians, rates)
    return solve_stack(jac, sizes, stacked, g, projector=True)


def criteria(jacobians, errors, g, gains=None, speed_scale=1e-2):
    jac, sizes, err = stack_tasks(jacobians, errors)
    return removal_criteria(jac, sizes, err, np.asarray(g, dtype=float), gains, speed_scale=speed_scale)


def random_tasks(rng, sizes, n=N):
    return [rng.normal(size=(m, n)) for m in sizes], [rng.normal(size=m) for m in sizes]


def conflicting_tasks(rng, sizes, n=N):
    """Tasks whose rows partly repeat (rank-deficient J̃_i) or lie in a common subspace."""
    jacs, rates = random_tasks(rng, sizes, n)
    basis = rng.normal(size=(3, n))  # everything in a 3-D row space: conflicts guaranteed
    jacs = [rng.normal(size=(m, 3)) @ basis for m in sizes]
    jacs[-1][0] = jacs[0][0] * 2.0  # a lower task repeats a row of the first one
    if sizes[0] >= 2:
        jacs[0][1] = 3.0 * jacs[0][0]  # task 1 itself is rank deficient
    return jacs, rates


def test_single_task_is_minus_gain_pinv_error():
    rng = np.random.default_rng(0)
    for m in (1, 2, 3, 6):
        j = rng.normal(size=(m, N))
        e = rng.normal(size=m)
        lam = 0.7
        qdot, proj = stack_velocity([j], [-lam * e])
        np.testing.assert_allclose(qdot, -lam * np.linalg.pinv(j) @ e, atol=1e-10)
        np.testing.assert_allclose(proj, np.eye(N) - np.linalg.pinv(j) @ j, atol=1e-10)


@pytest.mark.parametrize("seed", range(20))
def test_independent_full_rank_tasks_equal_stacked_pinv(seed):
    rng = np.random.default_rng(seed)
    sizes = PAPER_SIZES if seed % 2 else (2, 1, 1)
    jacs, rates = random_tasks(rng, sizes)
    qdot, proj = stack_velocity(jacs, rates)
    j_all = np.vstack(jacs)
    np.testing.assert_allclose(qdot, np.linalg.pinv(j_all) @ np.concatenate(rates), atol=1e-9)
    np.testing.assert_allclose(proj, np.eye(N) - np.linalg.pinv(j_all) @ j_all, atol=1e-9)


def _check_priority(jacs, rates):
    """J_j q̇_k == J_j q̇_j for every j whose J̃_j has full row rank."""
    q_levels = [stack_velocity(jacs[: i + 1], rates[: i + 1])[0] for i in range(len(jacs))]
    sol = solve(jacs, rates)
    q_all = q_levels[-1]
    np.testing.assert_allclose(sol.qdot, q_all, atol=1e-12)
    checked = 0
    for j in range(len(jacs)):
        for k in range(j + 1, len(jacs)):
            if sol.rank[j] == jacs[j].shape[0]:
                np.testing.assert_allclose(jacs[j] @ q_levels[k], jacs[j] @ q_levels[j], atol=1e-8)
                checked += 1
            # In every case the lower tasks act in the null space of all rows above them.
            upper = np.vstack(jacs[: j + 1])
            np.testing.assert_allclose(upper @ (q_levels[k] - q_levels[j]), 0.0, atol=1e-8)
    return checked


@pytest.mark.parametrize("seed", range(30))
def test_lower_task_never_perturbs_higher_random(seed):
    rng = np.random.default_rng(100 + seed)
    sizes = [PAPER_SIZES, (2, 2, 2, 2), (3, 2, 1), (1, 1, 1, 1, 1, 1, 1)][seed % 4]
    jacs, rates = random_tasks(rng, sizes)
    assert _check_priority(jacs, rates) > 0


@pytest.mark.parametrize("seed", range(30))
def test_lower_task_never_perturbs_higher_rank_deficient_and_conflicting(seed):
    rng = np.random.default_rng(200 + seed)
    sizes = [PAPER_SIZES, (2, 2, 2), (1, 2, 2, 1)][seed % 3]
    jacs, rates = conflicting_tasks(rng, sizes)
    _check_priority(jacs, rates)
    sol = solve(jacs, rates)
    assert min(sol.rank) < max(sizes)  # the construction really is rank deficient


def test_projector_is_an_orthogonal_projector_on_the_null_space():
    rng = np.random.default_rng(3)
    jacs, rates = conflicting_tasks(rng, PAPER_SIZES)
    _, proj = stack_velocity(jacs, rates)
    np.testing.assert_allclose(proj, proj.T, atol=1e-10)
    np.testing.assert_allclose(proj @ proj, proj, atol=1e-10)
    np.testing.assert_allclose(np.vstack(jacs) @ proj, 0.0, atol=1e-9)
    # rank of the null space = n - rank of the stacked Jacobian (3 here)
    assert round(float(np.trace(proj))) == N - np.linalg.matrix_rank(np.vstack(jacs))


def test_velocity_stays_bounded_through_an_algorithmic_singularity():
    """Task 2 turns towards task 1's row: J̃_2 loses rank; q̇ must not spike and be continuous."""
    j1 = np.array([[1.0, 0.0, 0.0]])
    speeds = []
    angles = np.linspace(-0.01, 0.01, 2001)  # through the singularity at 0
    for a in angles:
        j2 = np.array([[math.cos(a), math.sin(a), 0.0]])
        qdot, _ = stack_velocity([j1, j2], [np.array([0.0]), np.array([1.0])])
        speeds.append(np.linalg.norm(qdot))
    speeds = np.array(speeds)
    bound = 1.0 / DEFAULT_DAMPING_THRESHOLD  # |ė*| / σ_d
    assert speeds.max() <= bound * (1 + 1e-9)
    # an exact pseudo-inverse would reach 1/sin(0.01 / 2000) ≈ 2e5 next to the singularity
    assert np.max(np.abs(np.diff(speeds))) < 0.05 * bound


def test_inverse_gains_continuous_and_bounded():
    sd = 1e-3
    sig = np.linspace(0.0, 5 * sd, 10001)
    f = inverse_gains(sig, sd)
    assert f.max() <= 1.0 / sd + 1e-9
    np.testing.assert_allclose(f[sig >= sd], 1.0 / sig[sig >= sd])
    assert np.max(np.abs(np.diff(f))) < 1.0  # no jump at σ_d


def test_rank_deficient_row_svd_and_bounded_inverse():
    a = np.array([[1.0, 2.0, 0, 0, 0, 0], [2.0, 4.0, 0, 0, 0, 0]])
    svd = row_svd(a)
    assert svd.rank == 1 and svd.sigma_min < 1e-12
    x = np.array([1.0, -0.5])
    np.testing.assert_allclose(bounded_pinv_apply(svd, x), np.linalg.pinv(a) @ x, atol=1e-12)


@pytest.mark.parametrize("seed", range(40))
def test_solver_equals_the_reference_recursion(seed):
    """Task space when well conditioned, the recursion otherwise: the reference's result."""
    rng = np.random.default_rng(300 + seed)
    kind = seed % 4
    sizes = [PAPER_SIZES, (2, 1, 1), (2, 2, 2, 2), PAPER_SIZES][kind]
    if kind == 3:
        jacs, rates = conflicting_tasks(rng, sizes)
    else:
        jacs, rates = random_tasks(rng, sizes)
    g = rng.normal(size=N)
    q_ref, p_ref, smin_ref, rank_ref = ref.recursion(jacs, rates)
    sol = solve(jacs, rates, g)
    np.testing.assert_allclose(sol.qdot, q_ref, atol=1e-8)
    np.testing.assert_allclose(sol.projected_gradient, p_ref @ g, atol=1e-8)
    np.testing.assert_allclose(sol.projector, p_ref, atol=1e-8)
    np.testing.assert_allclose(sol.sigma_min, smin_ref, atol=1e-8)
    assert sol.rank == rank_ref
    if kind in (0, 1):
        assert sol.fast  # well-conditioned random tasks take the task-space path
    if kind in (2, 3):
        assert not sol.fast  # more rows than joints, or conflicts: the recursion


def test_shape_errors_are_specific():
    with pytest.raises(ShapeError) as err:
        stack_tasks([np.zeros((2, 6)), np.zeros((1, 5))], [np.zeros(2), np.zeros(1)])
    assert err.value.name == "jacobians[1]"
    with pytest.raises(ShapeError):
        stack_tasks([np.zeros((2, 6))], [np.zeros(3)])
    with pytest.raises(ShapeError):
        stack_tasks([np.zeros((2, 6))], [])
    with pytest.raises(ShapeError):
        solve_stack(np.zeros((3, 6)), (2, 2), np.zeros(3))  # sizes do not add up to M


def test_empty_stack_leaves_the_gradient_whole():
    g = np.arange(6.0)
    sol = solve_stack(np.zeros((0, 6)), (), np.zeros(0), g, projector=True)
    assert not sol.qdot.any() and sol.sigma_min == () and sol.rank == ()
    np.testing.assert_array_equal(sol.projected_gradient, g)
    np.testing.assert_array_equal(sol.projector, np.eye(6))


# ---------------------------------------------------------------- removal criteria


@pytest.mark.parametrize("seed", range(20))
def test_c2_equals_the_svd_forms_of_eq_24_to_27(seed):
    rng = np.random.default_rng(400 + seed)
    sizes = (2, 1, 1, 2, 3)
    jacs, errors = random_tasks(rng, sizes)
    jacs[1] = np.vstack([jacs[0][0] * 0.5])  # a task repeating another's row
    jacs[4][2] = jacs[4][0] + jacs[4][1]  # a rank-deficient task
    g = rng.normal(size=N)
    crit = criteria(jacs, errors, g)
    c1, c2 = crit.c1, crit.c2
    for i, j in enumerate(jacs):
        u, s, vt = np.linalg.svd(j)
        r = int(np.sum(s > 1e-9))
        v1, v0 = vt[:r].T, vt[r:].T
        c2ab = np.linalg.norm(v1 @ v1.T @ g)  # eq. 26: projection on the image of J⁺
        assert c2[i] == pytest.approx(np.linalg.norm(v0 @ v0.T @ g), abs=1e-9)  # eq. 27
        assert c2[i] == pytest.approx(np.linalg.norm((np.eye(N) - np.linalg.pinv(j) @ j) @ g), abs=1e-9)
        assert c2[i] ** 2 + c2ab**2 == pytest.approx(g @ g, rel=1e-9)  # C2 minimal <=> C2ab maximal
        expected_c1 = -(np.linalg.pinv(j) @ errors[i]) @ g / np.linalg.norm(errors[i])
        assert c1[i] == pytest.approx(expected_c1, abs=1e-8)


def test_c1_is_zero_for_a_task_already_done():
    crit = criteria([np.eye(2, 6)], [np.zeros(2)], np.ones(6))
    assert crit.c1[0] == 0.0 and crit.c2[0] == pytest.approx(2.0)


@pytest.mark.parametrize("seed", range(10))
def test_criteria_equal_the_reference(seed):
    """The closed forms from G = J Jᵀ and J g, and the SVD path of an ill-conditioned task,
    give the reference values (given G and J g or not)."""
    rng = np.random.default_rng(500 + seed)
    sizes = PAPER_SIZES if seed % 2 else (2, 1, 3)
    jacs, errors = random_tasks(rng, sizes)
    if seed % 3 == 0:
        jacs[0][1] = jacs[0][0]  # ill-conditioned block: SVD path inside
    g = rng.normal(size=N)
    gains = rng.uniform(0.2, 2.0, size=len(sizes))
    expected = dict(zip(("c1", "c2", "score", "motion"), ref.criteria(jacs, errors, g, gains, speed_scale=0.05)))
    j_all, _, e_all = stack_tasks(jacs, errors)
    given = removal_criteria(j_all, sizes, e_all, g, gains, gram=(j_all @ j_all.T).tolist(), jg=(j_all @ g).tolist(), speed_scale=0.05)
    computed = removal_criteria(j_all, sizes, e_all, g, gains, speed_scale=0.05)
    for crit in (given, computed):
        for name, value in expected.items():
            np.testing.assert_allclose(getattr(crit, name), value, atol=1e-8, err_msg=name)


def figure_situation(e1_alignment: float = 0.3, e3_alignment: float = 0.25):
    """The paper's Fig. 1/2: robot at the common point of three 1-D tasks in the plane.

    The obstacle is above (y); g = ∇V points up.  Task e1's gradient is nearly along g
    and its motion goes *down* (away); e2's is nearly orthogonal to g; e3's is nearly
    along g and its motion goes *up*, into the obstacle.  ``*_alignment`` is the x
    component of the task's direction (smaller = closer to g, smaller C2).
    """
    g = np.array([0.0, 0.4])
    j1 = np.array([[e1_alignment, 1.0]])
    j2 = np.array([[1.0, 0.05]])
    j3 = np.array([[e3_alignment, 1.0]])
    # motion -λ J⁺ e: e1 > 0 moves down (-y), e3 < 0 moves up (+y)
    errors = [np.array([0.5]), np.array([0.4]), np.array([-0.5])]
    return [j1, j2, j3], errors, g


def test_figure_1_c1_marks_the_task_driving_into_the_obstacle():
    jacs, errors, g = figure_situation()
    c1 = criteria(jacs, errors, g).c1
    assert c1[0] < 0  # e1 moves away from the obstacle
    assert abs(c1[1]) < 0.1 * abs(c1[2])  # e2 almost orthogonal
    assert int(np.argmax(c1)) == 2


def test_figure_2_c2_smallest_for_the_task_driving_into_the_obstacle():
    jacs, errors, g = figure_situation()
    c2 = criteria(jacs, errors, g).c2
    assert int(np.argmin(c2)) == 2
    assert c2[0] < 1.5 * c2[2]  # e1 blocks the avoidance almost as much (Fig. 2's remark)


@pytest.mark.parametrize("e1_alignment", [0.3, 0.2, 0.1])
def test_combined_rule_picks_the_task_driving_into_the_obstacle(e1_alignment):
    """The "sum" rule picks e3 even where C2 alone would pick e1 (e1 more aligned with g)."""
    jacs, errors, g = figure_situation(e1_alignment=e1_alignment, e3_alignment=0.25)
    crit = criteria(jacs, errors, g, [1.0, 1.0, 1.0], speed_scale=0.01)
    assert crit.culprit() == 2
    if e1_alignment < 0.25:
        assert int(np.argmin(crit.c2)) == 0  # C2 alone would remove the wrong task
    assert np.all(crit.score <= 2.0) and np.all(crit.score >= -1.0)


def test_combined_rule_ignores_the_direction_of_a_task_already_done():
    """A converged task (tiny error) has an unstable C1 direction: it must not decide."""
    jacs, errors, g = figure_situation(e1_alignment=0.3, e3_alignment=0.25)
    errors[2] = np.array([-0.5])
    errors[0] = np.array([-1e-7])  # e1 done; its normalised C1 would say "into the obstacle"
    crit = criteria(jacs, errors, g, [1.0, 1.0, 1.0], speed_scale=0.01)
    assert crit.c1[0] > 0  # eq. 22 alone would be fooled (its sign flipped with a 1e-7 error)
    assert crit.culprit() == 2


def test_zero_gradient_gives_zero_scores():
    jacs, errors, _ = figure_situation()
    crit = criteria(jacs, errors, np.zeros(2), [1.0] * 3)
    assert np.all(crit.score == 0.0) and np.all(crit.c1 == 0.0) and np.all(crit.c2 == 0.0)


def test_singular_stack_falls_back_to_the_recursion_without_warnings():
    import warnings

    j1 = np.array([[1.0, 0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0]])
    j2 = np.array([[1.0, 1.0, 0, 0, 0, 0]])  # inside task 1's row space: G singular
    g = np.arange(6.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sol = solve_stack(np.vstack([j1, j2]), (2, 1), np.array([0.1, -0.2, 0.3]), g)
    assert not sol.fast
    q_ref, p_ref, _, _ = ref.recursion([j1, j2], [np.array([0.1, -0.2]), np.array([0.3])])
    np.testing.assert_allclose(sol.qdot, q_ref, atol=1e-12)
    np.testing.assert_allclose(sol.projected_gradient, p_ref @ g, atol=1e-12)
    assert sol.rank == (2, 0) and sol.sigma_min[1] < 1e-9


@pytest.mark.parametrize("seed", range(10))
def test_near_a_singularity_the_recursion_takes_over_from_the_bad_level(seed):
    """Level 3 nearly repeats a row of level 1 (σ(J̃_3) < σ_d, G still positive definite):
    levels 1-2 in task space, 3-4 by the recursion; the result is the reference's."""
    rng = np.random.default_rng(600 + seed)
    jacs, rates = random_tasks(rng, PAPER_SIZES)
    jacs[2] = jacs[0][:1] + 1e-5 * rng.normal(size=(1, N))
    g = rng.normal(size=N)
    q_ref, p_ref, smin_ref, rank_ref = ref.recursion(jacs, rates)
    sol = solve(jacs, rates, g)
    assert not sol.fast and smin_ref[2] < DEFAULT_DAMPING_THRESHOLD
    np.testing.assert_allclose(sol.qdot, q_ref, atol=1e-8)
    np.testing.assert_allclose(sol.projected_gradient, p_ref @ g, atol=1e-8)
    np.testing.assert_allclose(sol.sigma_min, smin_ref, rtol=1e-6, atol=1e-10)
    assert sol.rank == rank_ref
