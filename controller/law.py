"""The stack law (paper eq. 6-8) and the removal criteria (eq. 21-27): one solver, one
criteria function.

Tasks (e_i, J_i), i = 1..k, task 1 has the highest priority, desired rates ė_i*
(usually -λ_i e_i).  They are given *stacked*: ``jacobian`` J = [J_1; ...; J_k] (M, n),
``sizes`` (m_1, ..., m_k) and the stacked rates (M,) (:func:`stack_tasks` builds them from
per-task arrays, with shape checks).  The recursion of eq. 6-8::

    q̇_0 = 0,  P_0 = I
    J̃_i = J_i P_{i-1}
    q̇_i = q̇_{i-1} + J̃_i⁺ (ė_i* - J_i q̇_{i-1})
    P_i = P_{i-1} - J̃_i⁺ J̃_i

**Pseudo-inverse through algorithmic singularities.**  When two tasks conflict, J̃_i
loses rank and an exact pseudo-inverse would give a velocity spike.  With the singular
value decomposition J̃_i = Σ_r σ_r u_r v_rᵀ, the velocity update inverts each σ as
``1/σ`` when ``σ >= σ_d`` and as ``σ/σ_d²`` below (``σ_d`` = ``damping_threshold``): the
gain f(σ) is continuous, exact for well-conditioned directions and bounded by 1/σ_d (a
damped least-squares inverse whose damping ε(σ)² = σ_d² - σ² vanishes at σ_d).  The
projector is the exact orthogonal one, P_i = P_{i-1} - Σ v_r v_rᵀ over the σ_r above
``rank_tolerance``, so a lower task never perturbs a higher one: for every j < i,
J_j q̇_k = J_j q̇_j whenever J̃_j has full row rank.

**Task space when well conditioned.**  When M <= n and every J̃_i has all its singular
values >= σ_d, the recursion satisfies every task exactly with a q̇ in the row space of J:
q̇ = Jᵀ G⁻¹ ė* with G = J Jᵀ, and P = I - Jᵀ G⁻¹ J.  The Cholesky factor G = L Lᵀ is block
Gram-Schmidt on the rows of J in priority order (J̃_i J̃_iᵀ = L_ii L_iiᵀ), so the σ of J̃_i
are those of the diagonal block L_ii.  :func:`solve_stack` factorises G and solves with it
in one LAPACK call (``scipy.linalg.lapack.dposv``) and checks the blocks' σ_min in plain
floats: this is the law's one shortcut (the control period, ``vservo bench control``).  When
a block is below σ_d, or M > n, it runs the recursion, each J̃_i⁺ by ``numpy.linalg.svd``
(:func:`row_svd`).  Both give the recursion's result; the tests hold them to each other and
to the plain SVD recursion of ``tests/stack_reference.py``.

The criteria (:func:`removal_criteria`) reuse G and J g of the solution: for a task of one
or two rows with all σ >= σ_d, J_i⁺ = J_iᵀ G_ii⁻¹ and everything is a few floats.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy.linalg.lapack import dposv, dpotrs

from controller.exceptions import ConfigError, ShapeError

#: σ_d: singular values below it are inverted as σ/σ_d² (bounded inverse), see module doc.
DEFAULT_DAMPING_THRESHOLD = 1e-3
#: Singular values at or below this are treated as zero in the projectors.
DEFAULT_RANK_TOLERANCE = 1e-9


class RowSVD(NamedTuple):
    """Thin SVD of a wide matrix A (m, n), m small: ``sigma`` (min(m, n),) all singular
    values, decreasing; ``u`` (m, r) and ``v`` (n, r) the singular vectors of the ``r``
    singular values above the rank tolerance."""

    sigma: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def rank(self) -> int:
        return self.u.shape[1]

    @property
    def sigma_min(self) -> float:
        """Smallest singular value [units of A] (0.0 for an empty matrix)."""
        return float(self.sigma[-1]) if self.sigma.size else 0.0


def row_svd(a: np.ndarray, rank_tolerance: float = DEFAULT_RANK_TOLERANCE) -> RowSVD:
    """Thin SVD of ``a`` (m, n) (``numpy.linalg.svd``), its singular vectors kept for the
    singular values above ``rank_tolerance``."""
    uu, ss, vt = np.linalg.svd(a, full_matrices=False)
    r = int(np.count_nonzero(ss > rank_tolerance))
    return RowSVD(ss, uu[:, :r], vt[:r].T)


def inverse_gains(sigma: np.ndarray, damping_threshold: float = DEFAULT_DAMPING_THRESHOLD) -> np.ndarray:
    """Bounded inverse f(σ) of singular values: 1/σ for σ >= σ_d, σ/σ_d² below (<= 1/σ_d)."""
    sd = damping_threshold
    return np.where(sigma >= sd, 1.0 / np.maximum(sigma, sd), sigma / (sd * sd))


def bounded_pinv_apply(svd: RowSVD, x: np.ndarray, damping_threshold: float = DEFAULT_DAMPING_THRESHOLD) -> np.ndarray:
    """A⁺ x with the bounded inverse of the module doc, A given by its :func:`row_svd`."""
    if svd.rank == 0:
        return np.zeros(svd.v.shape[0])
    return svd.v.dot(inverse_gains(svd.sigma[: svd.rank], damping_threshold) * svd.u.T.dot(x))


def stack_tasks(jacobians: Sequence[np.ndarray], vectors: Sequence[np.ndarray]) -> tuple[np.ndarray, tuple[int, ...], np.ndarray]:
    """Per-task ``jacobians`` (m_i, n) (a 1-D array is one row) and ``vectors`` (m_i,)
    (rates or errors) -> ``(jacobian (M, n), sizes, stacked (M,))`` for :func:`solve_stack`
    and :func:`removal_criteria`.  Raises :class:`~controller.exceptions.ShapeError` on
    inconsistent shapes."""
    if len(jacobians) != len(vectors):
        raise ShapeError("vectors", f"{len(jacobians)} entries (one per Jacobian)", (len(vectors),))
    js, vs = [], []
    n = None
    for i, (j, v) in enumerate(zip(jacobians, vectors)):
        j = np.asarray(j, dtype=float)
        j = j.reshape(1, -1) if j.ndim == 1 else j
        if j.ndim != 2:
            raise ShapeError(f"jacobians[{i}]", "(m_i, n)", j.shape)
        if n is None:
            n = j.shape[1]
        elif j.shape[1] != n:
            raise ShapeError(f"jacobians[{i}]", f"(m_i, {n})", j.shape, "all tasks act on the same joints")
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.shape[0] != j.shape[0]:
            raise ShapeError(f"vectors[{i}]", f"({j.shape[0]},)", v.shape)
        js.append(j)
        vs.append(v)
    if not js:
        raise ShapeError("jacobians", "at least one task", (0,))
    return np.concatenate(js), tuple(j.shape[0] for j in js), np.concatenate(vs)


class StackSolution(NamedTuple):
    """Result of :func:`solve_stack`.

    ``qdot`` (n,) joint velocity of the stack [rad/s or m/s]; ``projected_gradient`` P g
    (n,), P the projector onto the null space of the whole stack; ``sigma_min`` and
    ``rank`` per level, of J̃_i = J_i P_{i-1} (a small σ_min warns of an algorithmic
    singularity: the task conflicts with those above it); ``fast``: every level was solved
    in task space; ``gram`` G = J Jᵀ (M x M nested lists) and ``jg`` J g (M,) for
    :func:`removal_criteria`; ``projector`` P (n, n) when asked for, else None.
    """

    qdot: np.ndarray
    projected_gradient: np.ndarray
    sigma_min: tuple[float, ...]
    rank: tuple[int, ...]
    fast: bool
    gram: list
    jg: list
    projector: np.ndarray | None = None


def _recurse(js, rs, n, damping_threshold, rank_tolerance):
    """The eq. 6-8 recursion over the levels ``js``/``rs`` from q̇_0 = 0, P_0 = I, each
    J̃_i⁺ by its SVD and the bounded inverse (module doc).  Returns (qdot, projector,
    sigma_min list, rank list)."""
    qdot, projector = np.zeros(n), np.eye(n)
    sigma_min: list[float] = []
    ranks: list[int] = []
    for j, rate in zip(js, rs):
        svd = row_svd(j.dot(projector), rank_tolerance)
        sigma_min.append(svd.sigma_min)
        ranks.append(svd.rank)
        if svd.rank == 0:
            continue
        qdot = qdot + bounded_pinv_apply(svd, rate - j.dot(qdot), damping_threshold)
        projector = projector - svd.v.dot(svd.v.T)
    return qdot, projector, sigma_min, ranks


def _block_sigma_min(chol: list, sizes: Sequence[int], rows: int, sigma_floor: float) -> list[float]:
    """σ_min of the diagonal blocks of the lower Cholesky factor ``chol`` (nested lists;
    only its first ``rows`` rows are valid), i.e. the σ_min of each J̃_i, for the leading
    blocks that are all at or above ``sigma_floor`` (the list stops at the first other)."""
    sigma_min = []
    start = 0
    for m in sizes:
        if start + m > rows:
            break
        if m == 1:
            smin = chol[start][start]
        elif m == 2:
            p, q, r = chol[start][start], chol[start + 1][start], chol[start + 1][start + 1]
            tr = p * p + q * q + r * r
            det = p * r
            smax = math.sqrt(0.5 * (tr + math.sqrt(max(tr * tr - 4.0 * det * det, 0.0))))
            smin = abs(det) / smax if smax > 0.0 else 0.0
        else:
            block = np.tril(np.array([row[start : start + m] for row in chol[start : start + m]]))
            smin = float(np.linalg.svd(block, compute_uv=False)[-1])
        if not smin >= sigma_floor:  # also catches NaN
            break
        sigma_min.append(smin)
        start += m
    return sigma_min


def solve_stack(
    jacobian: np.ndarray,
    sizes: Sequence[int],
    desired_rates: np.ndarray,
    gradient: np.ndarray | None = None,
    *,
    projector: bool = False,
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD,
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE,
) -> StackSolution:
    """The stack law of eq. 6-8 (module doc) for the stacked ``jacobian`` (M, n) made of
    tasks of ``sizes`` rows in priority order, ``desired_rates`` ė* (M,) stacked, and the
    projected gradient P g of ``gradient`` g (n,) (default 0).  ``projector=True`` also
    returns P (n, n) (tests, diagnostics).  Raises ShapeError when ``sizes`` do not add
    up to M."""
    m_rows, n = jacobian.shape
    if sum(sizes) != m_rows:
        raise ShapeError("jacobian", f"({sum(sizes)}, n) for sizes {tuple(sizes)}", jacobian.shape)
    g = np.zeros(n) if gradient is None else gradient
    gram_m = jacobian.dot(jacobian.T)  # (.dot: the same BLAS call as @, less overhead)
    jg_v = jacobian.dot(g)
    gram, jg = gram_m.tolist(), jg_v.tolist()
    sigma_min: list[float] = []
    if 0 < m_rows <= n:
        # G is symmetric: its transpose is the Fortran-ordered G LAPACK wants, factorised in place
        chol, solved, info = dposv(gram_m.T, np.array((desired_rates, jg_v)).T, 1, 1, 1)  # lower, overwrite a, b
        chol_rows = chol.tolist()
        valid = m_rows if info == 0 else max(info - 1, 0)  # info > 0: leading minor not positive definite
        sigma_min = _block_sigma_min(chol_rows, sizes, valid, damping_threshold)
        if len(sigma_min) == len(sizes):
            # q̇ = Jᵀ G⁻¹ ė*,  P g = g - Jᵀ G⁻¹ J g
            both = solved.T.dot(jacobian)
            proj = None
            if projector:
                proj = np.eye(n) - jacobian.T.dot(dpotrs(chol, jacobian, lower=1)[0])
            fields = (both[0], g - both[1], tuple(sigma_min), tuple(sizes), True, gram, jg, proj)
            return StackSolution(*fields)
    # an ill-conditioned level (or more rows than joints): the recursion
    jacs, rates, start = [], [], 0
    for m in sizes:
        jacs.append(jacobian[start : start + m])
        rates.append(desired_rates[start : start + m])
        start += m
    qdot, proj, smin, ranks = _recurse(jacs, rates, n, damping_threshold, rank_tolerance)
    return StackSolution(qdot, proj.dot(g), tuple(smin), tuple(ranks), False, gram, jg, proj if projector else None)


# ---------------------------------------------------------------------------
# Removal criteria (section 4.2)


class RemovalCriteria(tuple):
    """The criteria of every task of the stack, in stack order (arrays (k,)):

    - ``c1``: eq. 22, C1_i = -<J_i⁺ e_i, g> / ‖e_i‖ (0 when e_i = 0).  Large positive:
      the task's own motion -λ_i J_i⁺ e_i climbs the avoidance cost.
    - ``c2``: eq. 23, C2_i = ‖P_i g‖, P_i = I - J_i⁺ J_i.  Small: the task's projection
      blocks the avoidance gradient.
    - ``score``: the combination rule (:func:`removal_scores`); the task with the largest
      score is the one to remove (:meth:`culprit`).
    - ``motion``: ‖λ_i J_i⁺ e_i‖ [rad/s or m/s], the speed of each task's own motion.
    - ``gradient_norm``: ‖g‖.

    Built from lists or arrays (an immutable record); the arrays are made when read (the
    control loop reads the floats through :meth:`lists`).
    """

    __slots__ = ()

    def __new__(cls, c1, c2, score, motion, gradient_norm: float) -> RemovalCriteria:
        return tuple.__new__(cls, (c1, c2, score, motion, float(gradient_norm)))

    c1 = property(lambda self: np.asarray(self[0], dtype=float), doc="C1 of eq. 22 (k,)")
    c2 = property(lambda self: np.asarray(self[1], dtype=float), doc="C2 of eq. 23 (k,)")
    score = property(lambda self: np.asarray(self[2], dtype=float), doc="combined score (k,)")
    motion = property(lambda self: np.asarray(self[3], dtype=float), doc="‖λ_i J_i⁺ e_i‖ (k,)")
    gradient_norm = property(operator.itemgetter(4), doc="‖g‖")

    def lists(self) -> tuple[list[float], list[float], list[float]]:
        """(c1, c2, score) as lists of floats."""
        c1, c2, score = self[0], self[1], self[2]
        if type(c1) is list and type(c2) is list and type(score) is list:
            return c1, c2, score
        return tuple(np.asarray(v, dtype=float).tolist() for v in (c1, c2, score))

    def culprit(self, skip: Sequence[int] = ()) -> int | None:
        """Index (in stack order) of the task to remove: the largest score among the tasks
        not in ``skip`` (indices of protected tasks); None when every task is skipped."""
        score = np.array(self[2], dtype=float)
        if len(set(skip)) >= score.size:
            return None
        score[list(skip)] = -np.inf
        return int(np.argmax(score))

    def __repr__(self) -> str:
        c1, c2, score = self.lists()
        return f"RemovalCriteria(c1={c1}, c2={c2}, score={score}, gradient_norm={self.gradient_norm})"


#: removal rules: "sum" (the default, see removal_scores), "c1" (largest C1 only),
#: "c2" (smallest C2 only), "lowest" (the lowest-priority task, whatever C1 and C2).
REMOVAL_RULES = ("sum", "c1", "c2", "lowest")


def removal_scores(c1, c2, climb, motion, gradient_norm: float, speed_scale: float, rule: str = "sum") -> np.ndarray:
    """The combination rule: a score per task, the largest marks the task to remove.

    ``rule="sum"`` (default): with ĝ = g/‖g‖ and m_i = ‖λ_i J_i⁺ e_i‖ the speed of the
    task's own motion::

        direction_i = -<λ_i J_i⁺ e_i, ĝ> / (m_i + v_ref)      in (-1, 1)
        blocking_i  = 1 - C2_i / ‖g‖                           in [0, 1]
        score_i     = direction_i + blocking_i

    ``direction_i`` is C1 of eq. 22 made scale free: a cosine between the task's motion
    and the direction that increases the cost, which fades to 0 for a task whose own
    motion is below the speed scale ``v_ref`` [rad/s] (a task already done drives nowhere;
    this is the instability of eq. 22 for ‖e_i‖ → 0 that the paper leaves to C2).
    ``blocking_i`` is C2 of eq. 23 normalised: 1 when the task's null space is orthogonal
    to g (the task forbids any avoidance), 0 when g lies in it.  The sum follows the paper
    (its Fig. 8 plots the sum of both criteria): in the situation of its Fig. 1 / Fig. 2,
    the task driving into the obstacle has the largest C1 and the smallest C2, while a
    task that blocks the gradient without driving into the obstacle (e_1 of Fig. 2) has a
    C2 as small but a negative C1, so the sum separates them.

    ``climb`` (k,) is -<λ_i J_i⁺ e_i, g> and ``motion`` (k,) is m_i.  ``rule="c1"``:
    largest C1 (eq. 22) only; ``rule="c2"``: smallest C2 only; ``rule="lowest"``: the score
    is the task's level (0 the highest priority), so the lowest-priority task leaves, the
    last one the stack took in (the hierarchy's own order, no criterion).  With g = 0 every
    "sum" score is 0.  Raises ConfigError for an unknown rule.
    """
    if rule == "lowest":
        return np.arange(len(c1), dtype=float)
    if rule == "c1":
        return np.array(c1, dtype=float)
    if rule == "c2":
        return -np.asarray(c2, dtype=float)
    if rule != "sum":
        raise ConfigError("removal_rule", rule, f"one of {REMOVAL_RULES}")
    if gradient_norm <= 0.0:
        return np.zeros(len(c1))
    return np.asarray(climb) / (gradient_norm * (np.asarray(motion) + speed_scale)) + (1.0 - np.asarray(c2) / gradient_norm)


def _task_terms_svd(j: np.ndarray, e: np.ndarray, g: np.ndarray, damping_threshold, rank_tolerance):
    """(<J⁺e, g>, ‖J⁺e‖², ‖g‖² - C2²) of one task by its SVD (bounded J⁺, module doc)."""
    svd = row_svd(j, rank_tolerance)
    step = bounded_pinv_apply(svd, e, damping_threshold)  # J⁺ e
    proj = svd.v.T.dot(g)
    return float(step.dot(g)), float(step.dot(step)), float(proj.dot(proj))


def removal_criteria(
    jacobian: np.ndarray,
    sizes: Sequence[int],
    errors: np.ndarray,
    gradient: np.ndarray,
    gains: Sequence[float] | None = None,
    *,
    gram: list | None = None,
    jg: list | None = None,
    speed_scale: float = 1e-2,
    rule: str = "sum",
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD,
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE,
) -> RemovalCriteria:
    """C1 (eq. 21-22), C2 (eq. 23) and the combined score (:func:`removal_scores`) of each
    task of the stacked ``jacobian`` (M, n) / ``errors`` (M,) (tasks of ``sizes`` rows)
    against the avoidance gradient ``gradient`` g (n,), for the tasks' own Jacobians (not
    the projected ones).  ``gains`` the λ_i [1/s] (default 1) of the motion speed;
    ``speed_scale`` v_ref [rad/s]; ``gram``/``jg``: G = J Jᵀ and J g when already known
    (:class:`StackSolution`), else computed.

    C2 is sqrt(‖g‖² - ‖V_1ᵀ g‖²), V_1 the right singular vectors of the non-zero singular
    values (eq. 24-27).  A task of one or two rows whose Jacobian has all σ >= σ_d uses
    J⁺ = Jᵀ G_ii⁻¹: <J⁺e, g> = eᵀ G_ii⁻¹ (J g)_i, ‖J⁺e‖² = eᵀ G_ii⁻¹ e and
    ‖V_1ᵀ g‖² = (J g)_iᵀ G_ii⁻¹ (J g)_i, in floats; other tasks use the bounded J⁺ of
    their SVD (the module doc).  Same values either way.
    """
    k = len(sizes)
    if gram is None:
        gram = jacobian.dot(jacobian.T).tolist()
    if jg is None:
        jg = jacobian.dot(gradient).tolist()
    gains = (1.0,) * k if gains is None else gains
    e = errors.tolist()
    gl = gradient.tolist()
    g2 = sum(map(operator.mul, gl, gl))
    gnorm = math.sqrt(g2)
    floor2 = damping_threshold * damping_threshold
    summed = rule == "sum" and gnorm > 0.0  # the "sum" scores in floats, in the loop
    c1, c2, motion, climb, score = [], [], [], [], []
    start = 0
    sqrt = math.sqrt
    for m, lam in zip(sizes, gains):
        row0 = gram[start]
        if m == 1 and row0[start] >= floor2:
            a, e0, j0 = row0[start], e[start], jg[start]
            inner, step2, grad_in, enorm = e0 * j0 / a, e0 * e0 / a, j0 * j0 / a, abs(e0)
        elif m == 2 and (row0[start] - floor2) * (gram[start + 1][start + 1] - floor2) >= row0[start + 1] ** 2 and row0[start] >= floor2:
            # λ_min(G_ii) = σ_min(J_i)² >= σ_d²  <=>  det(G_ii - σ_d² I) >= 0 and a >= σ_d²
            a, b, c = row0[start], row0[start + 1], gram[start + 1][start + 1]
            det = a * c - b * b
            e0, e1, j0, j1 = e[start], e[start + 1], jg[start], jg[start + 1]
            y0, y1 = (c * e0 - b * e1) / det, (a * e1 - b * e0) / det
            inner, step2 = y0 * j0 + y1 * j1, y0 * e0 + y1 * e1
            grad_in = ((c * j0 - b * j1) * j0 + (a * j1 - b * j0) * j1) / det
            enorm = math.hypot(e0, e1)
        else:
            ei = errors[start : start + m]
            inner, step2, grad_in = _task_terms_svd(jacobian[start : start + m], ei, gradient, damping_threshold, rank_tolerance)
            enorm = sqrt(float(ei.dot(ei)))
        start += m
        mo = abs(lam) * sqrt(step2) if step2 > 0.0 else 0.0
        d = g2 - grad_in
        cc = sqrt(d) if d > 0.0 else 0.0
        c1.append(-inner / enorm if enorm > 0.0 else 0.0)
        c2.append(cc)
        motion.append(mo)
        if summed:
            score.append(-lam * inner / (gnorm * (mo + speed_scale)) + 1.0 - cc / gnorm)
        else:
            climb.append(-lam * inner)
    if not summed:
        score = [0.0] * k if rule == "sum" else removal_scores(c1, c2, climb, motion, gnorm, speed_scale, rule)
    return RemovalCriteria(c1, c2, score, motion, gnorm)
