"""The stack of tasks (paper eq. 6-8) and the removal criteria (eq. 21-27).

Tasks (e_i, J_i), i = 1..k, task 1 has the highest priority, desired rates ė_i*
(usually -λ_i e_i).  The recursion of eq. 6-8::

    q̇_0 = 0,  P_0 = I
    J̃_i = J_i P_{i-1}
    q̇_i = q̇_{i-1} + J̃_i⁺ (ė_i* - J_i q̇_{i-1})
    P_i = P_{i-1} - J̃_i⁺ J̃_i

**Pseudo-inverse through algorithmic singularities.**  When two tasks conflict, J̃_i
loses rank and an exact pseudo-inverse would give a velocity spike.  With the singular
value decomposition J̃_i = Σ_r σ_r u_r v_rᵀ, this module uses:

- for the *velocity* update, a continuously truncated inverse: each singular value σ
  is inverted as ``1/σ`` when ``σ >= σ_d`` and as ``σ/σ_d²`` below (``σ_d`` =
  ``damping_threshold``).  The gain ``f(σ)`` is continuous in σ, equals the exact
  inverse for well-conditioned directions and is bounded by ``1/σ_d``: through a
  singularity the task's contribution fades smoothly to zero instead of exploding
  (this is a damped least-squares inverse whose damping ε(σ)² = σ_d² - σ² vanishes at
  σ_d and is zero above it);
- for the *projector*, the exact orthogonal projector: P_i = P_{i-1} - Σ v_r v_rᵀ over
  the singular values above ``rank_tolerance``.  It stays a true projector, so a lower
  task can never perturb a higher one: for every j < i, J_j q̇_k = J_j q̇_j whenever
  J̃_j has full row rank (range(J̃_i⁺) ⊂ range(P_{i-1}) ⊂ ker(J_j)).

The singular values are computed in closed form for tasks of one or two rows (the
paper's tasks have 2, 1, 1 and 2 rows): the 2x2 Gram matrix J̃ J̃ᵀ is diagonalised
analytically, and each σ_r is recovered as ‖J̃ᵀ u_r‖, which keeps full relative accuracy
for small σ.  Larger tasks use ``numpy.linalg.svd``.  This avoids ``np.linalg.pinv``
and its overhead in the control loop (see ``vservo bench control``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from controller.exceptions import ShapeError

#: σ_d: singular values below it are inverted as σ/σ_d² (bounded inverse), see module doc.
DEFAULT_DAMPING_THRESHOLD = 1e-3
#: Singular values at or below this are treated as zero in the projectors.
DEFAULT_RANK_TOLERANCE = 1e-9


class RowSVD(NamedTuple):
    """Thin singular value decomposition of a wide matrix A (m, n), m small.

    ``sigma`` (min(m, n),) all singular values, decreasing; ``u`` (m, r) and ``v`` (n, r)
    the left and right singular vectors of the ``r`` singular values above the rank
    tolerance (``sigma[:r]``).
    """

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
    """Thin SVD of ``a`` (m, n); closed form for m <= 2, LAPACK otherwise.

    Only the singular pairs with σ > ``rank_tolerance`` are kept in ``u``/``v``.
    """
    m, n = a.shape
    if m == 1:
        row = a[0]
        s = math.sqrt(float(row @ row))
        if s > rank_tolerance:
            return RowSVD(np.array([s]), np.ones((1, 1)), (row / s).reshape(n, 1))
        return RowSVD(np.array([s]), np.empty((1, 0)), np.empty((n, 0)))
    if m == 2 and n >= 2:
        g = a @ a.T
        p, b, c = float(g[0, 0]), float(g[0, 1]), float(g[1, 1])
        half = 0.5 * (p - c)
        d = math.hypot(half, b)
        # Eigenvector of the largest eigenvalue (p + c)/2 + d of [[p, b], [b, c]].
        if d == 0.0:
            u1 = (1.0, 0.0)
        elif half >= 0.0:
            x, y = half + d, b
            h = math.hypot(x, y)
            u1 = (x / h, y / h)
        else:
            x, y = b, d - half
            h = math.hypot(x, y)
            u1 = (x / h, y / h)
        u = np.array([[u1[0], -u1[1]], [u1[1], u1[0]]])
        w = a.T @ u  # (n, 2): columns σ_r v_r
        s1 = math.sqrt(float(w[:, 0] @ w[:, 0]))
        s2 = math.sqrt(float(w[:, 1] @ w[:, 1]))
        sigma = np.array([s1, s2])
        if s2 > rank_tolerance:
            return RowSVD(sigma, u, w / sigma)
        if s1 > rank_tolerance:
            return RowSVD(sigma, u[:, :1], w[:, :1] / s1)
        return RowSVD(sigma, np.empty((2, 0)), np.empty((n, 0)))
    uu, ss, vt = np.linalg.svd(a, full_matrices=False)
    r = int(np.count_nonzero(ss > rank_tolerance))
    return RowSVD(ss, uu[:, :r], vt[:r].T)


def inverse_gains(sigma: np.ndarray, damping_threshold: float = DEFAULT_DAMPING_THRESHOLD) -> np.ndarray:
    """Bounded inverse f(σ) of singular values: 1/σ for σ >= σ_d, σ/σ_d² below (≤ 1/σ_d)."""
    sd = damping_threshold
    return np.where(sigma >= sd, 1.0 / np.maximum(sigma, sd), sigma / (sd * sd))


def bounded_pinv_apply(svd: RowSVD, x: np.ndarray, damping_threshold: float = DEFAULT_DAMPING_THRESHOLD) -> np.ndarray:
    """A⁺ x with the bounded inverse of the module doc, A given by its ``row_svd``."""
    r = svd.rank
    if r == 0:
        return np.zeros(svd.v.shape[0])
    if r <= 2:  # the gains in plain floats (cheaper than array ops at this size)
        sd = damping_threshold
        gains = [1.0 / s if s >= sd else s / (sd * sd) for s in svd.sigma[:r].tolist()]
        return svd.v @ (np.array(gains) * (svd.u.T @ x))
    return svd.v @ (inverse_gains(svd.sigma[:r], damping_threshold) * (svd.u.T @ x))


@dataclass(frozen=True)
class StackSolution:
    """Result of :func:`solve_stack`.

    ``qdot`` (n,) joint velocity of the whole stack [rad/s or m/s]; ``projector`` (n, n)
    onto the null space of all the tasks; ``sigma_min`` and ``rank`` per level, of the
    projected Jacobians J̃_i = J_i P_{i-1} (a small σ_min warns of an algorithmic
    singularity: the task conflicts with those above it).
    """

    qdot: np.ndarray
    projector: np.ndarray
    sigma_min: tuple[float, ...]
    rank: tuple[int, ...]


def _as_task_arrays(jacobians: Sequence[np.ndarray], desired_rates: Sequence[np.ndarray]) -> tuple[list, list, int]:
    if len(jacobians) != len(desired_rates):
        raise ShapeError("desired_rates", f"{len(jacobians)} entries (one per Jacobian)", (len(desired_rates),))
    js, rs = [], []
    n = None
    for i, (j, r) in enumerate(zip(jacobians, desired_rates)):
        j = np.asarray(j, dtype=float)
        if j.ndim == 1:
            j = j.reshape(1, -1)
        if j.ndim != 2:
            raise ShapeError(f"jacobians[{i}]", "(m_i, n)", j.shape)
        if n is None:
            n = j.shape[1]
        elif j.shape[1] != n:
            raise ShapeError(f"jacobians[{i}]", f"(m_i, {n})", j.shape, "all tasks act on the same joints")
        r = np.asarray(r, dtype=float).reshape(-1)
        if r.shape[0] != j.shape[0]:
            raise ShapeError(f"desired_rates[{i}]", f"({j.shape[0]},)", r.shape)
        js.append(j)
        rs.append(r)
    return js, rs, (0 if n is None else n)


def _recurse(js, rs, qdot, projector, fresh, damping_threshold, rank_tolerance):
    """The eq. 6-8 recursion over the levels ``js``/``rs`` from ``qdot``/``projector``
    (``fresh``: they are 0 and I, which the first level skips).  Returns
    (qdot, projector, sigma_min list, rank list)."""
    sigma_min: list[float] = []
    ranks: list[int] = []
    sd2 = damping_threshold * damping_threshold
    for level, (j, rate) in enumerate(zip(js, rs)):
        jt = j if fresh and level == 0 else j @ projector
        if jt.shape[0] == 1:  # one row: σ = ‖j̃‖, v = j̃/σ, in floats
            row = jt[0]
            sig = math.sqrt(float(row @ row))
            sigma_min.append(sig)
            if sig <= rank_tolerance:
                ranks.append(0)
                continue
            ranks.append(1)
            residual = float(rate[0]) - (0.0 if fresh and level == 0 else float(j[0] @ qdot))
            gain = 1.0 / (sig * sig) if sig >= damping_threshold else 1.0 / sd2  # f(σ)/σ
            qdot = qdot + (gain * residual) * row
            v = row / sig
            projector = projector - np.outer(v, v)
            continue
        svd = row_svd(jt, rank_tolerance)
        sigma_min.append(svd.sigma_min)
        r = svd.rank
        ranks.append(r)
        if r == 0:
            continue
        residual = rate if fresh and level == 0 else rate - j @ qdot
        if r <= 2:  # J̃⁺ x = V diag(f(σ)) Uᵀ x, gains in floats
            coef = (svd.u.T @ residual).tolist()
            sig = svd.sigma.tolist()
            scaled = [c / s if s >= damping_threshold else c * s / sd2 for c, s in zip(coef, sig)]
            qdot = qdot + svd.v @ np.array(scaled)
        else:
            qdot = qdot + bounded_pinv_apply(svd, residual, damping_threshold)
        projector = projector - svd.v @ svd.v.T
    return qdot, projector, sigma_min, ranks


def solve_stack(
    jacobians: Sequence[np.ndarray],
    desired_rates: Sequence[np.ndarray],
    n: int | None = None,
    *,
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD,
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE,
    validate: bool = True,
) -> StackSolution:
    """The eq. 6-8 recursion, with the per-level diagnostics (see :class:`StackSolution`).

    ``jacobians``: (m_i, n) arrays in priority order; ``desired_rates``: the matching
    ė_i* (m_i,).  ``n`` is only needed for an empty stack.  ``validate=False`` skips the
    shape checks (for the control loop, whose tasks are checked when evaluated).
    """
    if validate:
        js, rs, n_found = _as_task_arrays(jacobians, desired_rates)
        if not js:
            if n is None:
                raise ShapeError("jacobians", "at least one task, or n given", (0,))
            n_found = n
        elif n is not None and n != n_found:
            raise ShapeError("jacobians", f"(m_i, {n})", js[0].shape)
        n = n_found
    else:
        js, rs = jacobians, desired_rates
        n = js[0].shape[1] if len(js) else int(n)
    qdot, projector, sigma_min, ranks = _recurse(
        js, rs, np.zeros(n), np.eye(n), True, damping_threshold, rank_tolerance
    )
    return StackSolution(qdot, projector, tuple(sigma_min), tuple(ranks))


def stack_velocity(
    jacobians: Sequence[np.ndarray],
    desired_rates: Sequence[np.ndarray],
    *,
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD,
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint velocity of a stack of tasks, eq. 6-8: returns ``(qdot (n,), projector (n, n))``.

    ``jacobians`` is a sequence of (m_i, n) arrays in priority order (task 1 first),
    ``desired_rates`` the matching ė_i* (m_i,) (e.g. -λ_i e_i).  ``projector`` is the
    orthogonal projector onto the null space of the whole stack.  The pseudo-inverse
    is bounded through algorithmic singularities (module doc).  Raises
    :class:`~controller.exceptions.ShapeError` on inconsistent shapes.
    """
    sol = solve_stack(
        jacobians, desired_rates, damping_threshold=damping_threshold, rank_tolerance=rank_tolerance
    )
    return sol.qdot, sol.projector


# ---------------------------------------------------------------------------
# Removal criteria (section 4.2)


class RemovalCriteria(NamedTuple):
    """The criteria of every task of the stack, in stack order.

    - ``c1`` (k,): eq. 22, C1_i = -<J_i⁺ e_i, g> / ‖e_i‖ (0 when e_i = 0).  Large
      positive: the task's own motion -λ_i J_i⁺ e_i climbs the avoidance cost.
    - ``c2`` (k,): eq. 23, C2_i = ‖P_i g‖, P_i = I - J_i⁺ J_i.  Small: the task's
      projection blocks the avoidance gradient.
    - ``score`` (k,): the combination rule (:func:`removal_scores`); the task with the
      largest score is the one to remove.
    - ``motion`` (k,): ‖λ_i J_i⁺ e_i‖, the speed of each task's own motion.
    - ``gradient_norm``: ‖g‖.
    """

    c1: np.ndarray
    c2: np.ndarray
    score: np.ndarray
    motion: np.ndarray
    gradient_norm: float

    def culprit(self) -> int:
        """Index (in stack order) of the task to remove: the largest score."""
        return int(np.argmax(self.score))


#: removal rules: "sum" (the default, see removal_scores), "c1" (largest C1 only),
#: "c2" (smallest C2 only).
REMOVAL_RULES = ("sum", "c1", "c2")


def removal_scores(
    c1: np.ndarray,
    c2: np.ndarray,
    climb: np.ndarray,
    motion: np.ndarray,
    gradient_norm: float,
    speed_scale: float,
    rule: str = "sum",
) -> np.ndarray:
    """The combination rule: a score per task, the largest marks the task to remove.

    ``rule="sum"`` (default): with ĝ = g/‖g‖ and m_i = ‖λ_i J_i⁺ e_i‖ the speed of the
    task's own motion::

        direction_i = -<λ_i J_i⁺ e_i, ĝ> / (m_i + v_ref)      in (-1, 1)
        blocking_i  = 1 - C2_i / ‖g‖                           in [0, 1]
        score_i     = direction_i + blocking_i

    ``direction_i`` is C1 of eq. 22 made scale free: a cosine between the task's motion
    and the direction that increases the cost, which fades to 0 for a task whose own
    motion is below the speed scale ``v_ref`` (a task already done drives nowhere; this
    is the instability of eq. 22 for ‖e_i‖ → 0 that the paper leaves to C2).
    ``blocking_i`` is C2 of eq. 23 normalised: 1 when the task's null space is
    orthogonal to g (the task forbids any avoidance), 0 when g lies in it.  The sum
    follows the paper (its Fig. 8 plots the sum of both criteria): in the situation of
    its Fig. 1 / Fig. 2, the task driving into the obstacle has the largest C1 and the
    smallest C2, while a task that blocks the gradient without driving into the obstacle
    (e_1 of Fig. 2) has a C2 as small but a negative C1, so the sum separates them.

    ``climb`` (k,) is -<λ_i J_i⁺ e_i, g> and ``motion`` (k,) is m_i (both from
    :func:`compute_criteria`).  ``rule="c1"``: largest C1 (eq. 22) only;
    ``rule="c2"``: smallest C2 only.  With g = 0 every "sum" score is 0.
    """
    if rule == "c1":
        return np.asarray(c1, dtype=float).copy()
    if rule == "c2":
        return -np.asarray(c2, dtype=float)
    if rule != "sum":
        raise ValueError(f"unknown removal rule {rule!r}; known: {REMOVAL_RULES}")
    if gradient_norm <= 0.0:
        return np.zeros(len(c1))
    return climb / (gradient_norm * (motion + speed_scale)) + (1.0 - c2 / gradient_norm)


def compute_criteria(
    jacobians: Sequence[np.ndarray],
    errors: Sequence[np.ndarray],
    gradient: np.ndarray,
    gains: Sequence[float] | None = None,
    *,
    speed_scale: float = 1e-2,
    rule: str = "sum",
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD,
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE,
) -> RemovalCriteria:
    """C1, C2 and the combined score of each task (see :func:`removal_scores`).

    ``jacobians`` (m_i, n) and ``errors`` (m_i,) of the tasks in the stack, ``gradient``
    (n,) the avoidance gradient g; ``gains`` the λ_i (default 1) used for the motion
    speed; ``speed_scale`` v_ref [rad/s] (the controller passes its push threshold).
    J_i⁺ is the bounded inverse of the module doc.
    """
    g = np.asarray(gradient, dtype=float).reshape(-1)
    k = len(jacobians)
    if len(errors) != k:
        raise ShapeError("errors", f"{k} entries (one per Jacobian)", (len(errors),))
    if gains is None:
        gains = (1.0,) * k
    gnorm = math.sqrt(float(g @ g))
    c1 = np.zeros(k)
    c2 = np.zeros(k)
    motion = np.zeros(k)
    climb = np.zeros(k)  # -<λ J⁺ e, g>
    for i in range(k):
        j = np.asarray(jacobians[i], dtype=float)
        if j.ndim == 1:
            j = j.reshape(1, -1)
        e = np.asarray(errors[i], dtype=float).reshape(-1)
        if j.shape != (e.shape[0], g.shape[0]):
            raise ShapeError(f"jacobians[{i}]", f"({e.shape[0]}, {g.shape[0]})", j.shape)
        svd = row_svd(j, rank_tolerance)
        step = bounded_pinv_apply(svd, e, damping_threshold)  # J⁺ e
        enorm = math.sqrt(float(e @ e))
        inner = float(step @ g)
        if enorm > 0.0:
            c1[i] = -inner / enorm
        lam = float(gains[i])
        motion[i] = abs(lam) * math.sqrt(float(step @ step))
        climb[i] = -lam * inner
        if svd.rank:
            proj = svd.v.T @ g
            c2[i] = math.sqrt(max(gnorm * gnorm - float(proj @ proj), 0.0))
        else:
            c2[i] = gnorm
    score = removal_scores(c1, c2, climb, motion, gnorm, speed_scale, rule)
    return RemovalCriteria(c1, c2, score, motion, gnorm)


def removal_criteria(
    jacobians: Sequence[np.ndarray],
    errors: Sequence[np.ndarray],
    gradient: np.ndarray,
    *,
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD,
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """The two removal criteria of each task: ``(c1 (k,), c2 (k,))``.

    C1_i = -<J_i⁺ e_i, g> / ‖e_i‖ (eq. 21-22; the largest marks the culprit, 0 when
    e_i = 0) and C2_i = ‖P_i g‖ with P_i = I - J_i⁺ J_i (eq. 23; the smallest marks the
    culprit), for the tasks' own Jacobians (not the projected ones).  C2 is computed
    as sqrt(‖g‖² - ‖V_1ᵀ g‖²), V_1 the right singular vectors of the non-zero singular
    values (eq. 24-27).  :func:`compute_criteria` also gives the combined score.
    """
    crit = compute_criteria(
        jacobians, errors, gradient, damping_threshold=damping_threshold, rank_tolerance=rank_tolerance
    )
    return crit.c1, crit.c2


# ---------------------------------------------------------------------------
# Fast path of the control loop: the same law computed in task space.
#
# When the stacked Jacobian J = [J_1; ...; J_k] (M rows, M <= n) has full row rank and
# every projected Jacobian J̃_i is well conditioned (all its singular values >= σ_d),
# the recursion of eq. 6-8 satisfies every task exactly with a q̇ in the row space of
# J, i.e. it equals the minimum-norm solution q̇ = Jᵀ G⁻¹ ė* with G = J Jᵀ, and the
# projector is P = I - Jᵀ G⁻¹ J.  Moreover the Cholesky factor G = L Lᵀ is block
# Gram-Schmidt on the rows of J in priority order: J̃_i J̃_iᵀ = L_ii L_iiᵀ, so the
# singular values of J̃_i are those of the diagonal block L_ii.  The fast path
# factorises the small M x M Gram matrix (one LAPACK call), checks the blocks' σ_min in
# plain floats and solves with G⁻¹.  From the first block below σ_d on, it runs the
# recursion (starting from the task-space solution of the leading well-conditioned
# levels): the result is the recursion's in every case.


class GramSolution(NamedTuple):
    """Result of :func:`solve_stack_gram`: ``qdot`` (n,) of the stack, ``projected_gradient``
    P g (n,), ``sigma_min``/``rank`` per level (of J̃_i), ``fast`` whether the task-space
    path was used, and ``gram`` (M x M nested lists, G = J Jᵀ) / ``jg`` (M,) = J g for
    :func:`criteria_from_gram`."""

    qdot: np.ndarray
    projected_gradient: np.ndarray
    sigma_min: tuple[float, ...]
    rank: tuple[int, ...]
    fast: bool
    gram: list
    jg: list


try:  # numpy's LAPACK gufuncs without the per-call wrappers (about 3x faster on 6x6)
    from numpy.linalg import _umath_linalg as _lapack

    def _cholesky_and_solve(gram: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(L, G⁻¹ rhs); NaN where G is not positive definite / singular (no exception)."""
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return _lapack.cholesky_lo(gram, signature="d->d"), _lapack.solve(gram, rhs, signature="dd->d")

except (ImportError, AttributeError):  # pragma: no cover - other numpy layouts
    _lapack = None

    def _cholesky_and_solve(gram: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        try:
            return np.linalg.cholesky(gram), np.linalg.solve(gram, rhs)
        except np.linalg.LinAlgError:
            nan = np.full_like(gram, np.nan)
            return nan, np.full_like(rhs, np.nan)


def _solve_pd(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """G⁻¹ rhs for a positive definite G (already checked by its Cholesky factor)."""
    if _lapack is not None:
        return _lapack.solve(gram, rhs, signature="dd->d")
    return np.linalg.solve(gram, rhs)  # pragma: no cover


def _block_sigma_min(chol: np.ndarray, sizes: Sequence[int], sigma_floor: float) -> list[float]:
    """σ_min of the diagonal blocks of the Cholesky factor ``chol`` (the σ_min of each
    J̃_i), for the leading blocks that are all at or above ``sigma_floor``: the list is
    shorter than ``sizes`` from the first block below it (or NaN: G not positive definite)."""
    lo = chol.tolist()
    sigma_min = []
    start = 0
    for m in sizes:
        if m == 1:
            smin = lo[start][start]
        elif m == 2:
            p, q, r = lo[start][start], lo[start + 1][start], lo[start + 1][start + 1]
            tr = p * p + q * q + r * r
            det = p * r
            smax = math.sqrt(0.5 * (tr + math.sqrt(max(tr * tr - 4.0 * det * det, 0.0))))
            smin = abs(det) / smax if smax > 0.0 else 0.0
        else:
            smin = float(np.linalg.svd(chol[start : start + m, start : start + m], compute_uv=False)[-1])
        if not smin >= sigma_floor:  # also catches NaN
            break
        sigma_min.append(smin)
        start += m
    return sigma_min


def solve_stack_gram(
    jacobian: np.ndarray,
    sizes: Sequence[int],
    desired_rates: np.ndarray,
    gradient: np.ndarray,
    *,
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD,
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE,
) -> GramSolution:
    """The stack law of :func:`solve_stack` for the stacked ``jacobian`` (M, n) made of
    tasks of ``sizes`` rows in priority order, with ``desired_rates`` (M,) stacked, and
    the projected gradient P g.  Same result as the recursion (see the comment above):
    task-space Cholesky when well conditioned, the recursion otherwise."""
    n = jacobian.shape[1]
    gram_m = jacobian @ jacobian.T
    jg_v = jacobian @ gradient
    gram, jg = gram_m.tolist(), jg_v.tolist()
    if len(gram) <= n:
        chol, solved = _cholesky_and_solve(gram_m, np.array((desired_rates, jg_v)).T)
        sigma_min = _block_sigma_min(chol, sizes, damping_threshold)
        if len(sigma_min) == len(sizes):
            # q̇ = Jᵀ G⁻¹ ė*,  P g = g - Jᵀ G⁻¹ J g
            both = jacobian.T @ solved
            return GramSolution(both[:, 0], gradient - both[:, 1], tuple(sigma_min), tuple(sizes), True, gram, jg)
    else:
        sigma_min = []
    # The well-conditioned leading levels in task space, the recursion from the first
    # ill-conditioned one on (same result as the recursion throughout).
    good = len(sigma_min)
    rows = sum(sizes[:good])
    if good:
        head = jacobian[:rows]
        solved = _solve_pd(gram_m[:rows, :rows], np.column_stack((desired_rates[:rows], head)))
        qdot0 = head.T @ solved[:, 0]
        projector0 = np.eye(n) - head.T @ solved[:, 1:]
    else:
        qdot0, projector0 = np.zeros(n), np.eye(n)
    jacs, rates = [], []
    start = rows
    for m in sizes[good:]:
        jacs.append(jacobian[start : start + m])
        rates.append(desired_rates[start : start + m])
        start += m
    qdot, projector, smin_rest, rank_rest = _recurse(
        jacs, rates, qdot0, projector0, good == 0, damping_threshold, rank_tolerance
    )
    return GramSolution(
        qdot,
        projector @ gradient,
        tuple(sigma_min) + tuple(smin_rest),
        tuple(sizes[:good]) + tuple(rank_rest),
        False,
        gram,
        jg,
    )


def criteria_from_gram(
    jacobian: np.ndarray,
    sizes: Sequence[int],
    errors: np.ndarray,
    gradient: np.ndarray,
    gains: Sequence[float],
    gram: list,
    jg: list,
    *,
    speed_scale: float = 1e-2,
    rule: str = "sum",
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD,
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE,
) -> RemovalCriteria:
    """:func:`compute_criteria` for stacked tasks, from G = J Jᵀ and J g.

    For a task of one or two rows whose Jacobian has all singular values >= σ_d,
    J⁺ = Jᵀ G_ii⁻¹, so  <J⁺e, g> = eᵀ G_ii⁻¹ (J g)_i,  ‖J⁺e‖² = eᵀ G_ii⁻¹ e  and
    C2² = ‖g‖² - (J g)_iᵀ G_ii⁻¹ (J g)_i: plain floats.  Other tasks use
    :func:`compute_criteria`'s SVD path.  Same values either way.
    """
    k = len(sizes)
    e = errors.tolist()
    g2 = float(gradient @ gradient)
    gnorm = math.sqrt(g2)
    floor2 = damping_threshold * damping_threshold
    c1 = [0.0] * k
    c2 = [0.0] * k
    motion = [0.0] * k
    climb = [0.0] * k
    start = 0
    for i, m in enumerate(sizes):
        done = False
        if m == 1:
            a = gram[start][start]
            if a >= floor2:
                e0, j0 = e[start], jg[start]
                inner = e0 * j0 / a
                step2 = e0 * e0 / a
                grad_in = j0 * j0 / a
                enorm = abs(e0)
                done = True
        elif m == 2:
            a, b, c = gram[start][start], gram[start][start + 1], gram[start + 1][start + 1]
            half = 0.5 * (a - c)
            lam_min = 0.5 * (a + c) - math.hypot(half, b)
            if lam_min >= floor2:
                det = a * c - b * b
                e0, e1 = e[start], e[start + 1]
                j0, j1 = jg[start], jg[start + 1]
                y0, y1 = (c * e0 - b * e1) / det, (a * e1 - b * e0) / det
                inner = y0 * j0 + y1 * j1
                step2 = y0 * e0 + y1 * e1
                grad_in = ((c * j0 - b * j1) * j0 + (a * j1 - b * j0) * j1) / det
                enorm = math.hypot(e0, e1)
                done = True
        if done:
            lam = float(gains[i])
            if enorm > 0.0:
                c1[i] = -inner / enorm
            motion[i] = abs(lam) * math.sqrt(max(step2, 0.0))
            climb[i] = -lam * inner
            c2[i] = math.sqrt(max(g2 - grad_in, 0.0))
        else:
            one = compute_criteria(
                [jacobian[start : start + m]],
                [errors[start : start + m]],
                gradient,
                [gains[i]],
                speed_scale=speed_scale,
                rule="c1",
                damping_threshold=damping_threshold,
                rank_tolerance=rank_tolerance,
            )
            c1[i], c2[i], motion[i] = float(one.c1[0]), float(one.c2[0]), float(one.motion[0])
            climb[i] = float(one.score[0]) * float(np.linalg.norm(errors[start : start + m])) * float(gains[i])
        start += m
    if rule == "sum":  # removal_scores in floats
        if gnorm > 0.0:
            score = [cl / (gnorm * (mo + speed_scale)) + 1.0 - cc / gnorm for cl, mo, cc in zip(climb, motion, c2)]
        else:
            score = [0.0] * k
        return RemovalCriteria(np.array(c1), np.array(c2), np.array(score), np.array(motion), gnorm)
    c1a, c2a, ma, cla = np.array(c1), np.array(c2), np.array(motion), np.array(climb)
    return RemovalCriteria(c1a, c2a, removal_scores(c1a, c2a, cla, ma, gnorm, speed_scale, rule), ma, gnorm)
